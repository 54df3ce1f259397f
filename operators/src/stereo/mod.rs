//! Stereo matching with OpenCV: `stereo.bm` and `stereo.sgbm`, and what they
//! share — zero-copy views of images as `Mat`s and the density of a disparity map.

pub mod bm;
pub mod pointcloud;
pub mod rectify;
pub mod sgbm;

use std::ffi::c_void;
use std::sync::Arc;

use flow_engine::payload::{Disparity, Image, PixelFormat};
use flow_engine::{BuildError, Message, NodeError, Outputs, Payload, PortSpec, PortType, Problems, Transform};
use opencv::calib3d::StereoMatcherTrait;
use opencv::core::{CV_8UC1, CV_16SC1, Mat};

/// A `Mat` header over an 8-bit gray image's pixels: no copy. Other formats are converted.
pub(crate) fn gray_mat(image: &Image) -> Result<Mat, NodeError> {
    let (rows, cols) = (image.height() as i32, image.width() as i32);
    match image.format() {
        // SAFETY: the Mat only reads the pixels, which `image` keeps alive for the call.
        PixelFormat::Gray8 => Ok(unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                rows,
                cols,
                CV_8UC1,
                image.data().as_ptr() as *mut c_void,
                image.stride(),
            )?
        }),
        other => Err(format!("stereo matching takes gray 8-bit images, got {other:?} (convert it upstream)").into()),
    }
}

/// Pixels an OpenCV call writes in full: allocated, not zeroed (zeroing a
/// 720p map costs about as much as the copy we avoid).
pub(crate) struct OutputPixels {
    data: Vec<u8>,
    width: u32,
    height: u32,
    bytes_per_pixel: usize,
}

impl OutputPixels {
    pub(crate) fn new(width: u32, height: u32, bytes_per_pixel: usize) -> Self {
        let data = Vec::with_capacity(width as usize * height as usize * bytes_per_pixel);
        Self { data, width, height, bytes_per_pixel }
    }

    /// Lets `write` fill the pixels through a `Mat` header of type `mat_type`, then keeps them.
    pub(crate) fn fill(
        mut self,
        mat_type: i32,
        write: impl FnOnce(&mut Mat) -> opencv::Result<()>,
    ) -> Result<Vec<u8>, NodeError> {
        let stride = self.width as usize * self.bytes_per_pixel;
        // SAFETY: the header spans exactly the allocated capacity and is dropped before the Vec is touched.
        let mut mat = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                self.height as i32,
                self.width as i32,
                mat_type,
                self.data.as_mut_ptr() as *mut c_void,
                stride,
            )?
        };
        write(&mut mat)?;
        // OpenCV reallocates rather than write into a header of the wrong size or type.
        if opencv::prelude::MatTraitConst::data(&mat) != self.data.as_ptr() {
            return Err("OpenCV did not write the output in place".into());
        }
        drop(mat);
        // SAFETY: the call wrote every pixel of the map (StereoBM, StereoSGBM and remap do).
        unsafe { self.data.set_len(stride * self.height as usize) };
        Ok(self.data)
    }
}

/// The part of the image a matcher can compute, and what counts as a match.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Window {
    pub min_disparity: i32,
    pub num_disparities: i32,
    pub block_size: i32,
}

impl Window {
    /// Percentage of matched pixels over the region the matcher can fill: the
    /// left `min + num − 1` columns have no candidates in the right image, and a
    /// half block is lost at every border.
    pub(crate) fn density(&self, data: &[u8], width: u32, height: u32) -> f32 {
        let half = self.block_size / 2;
        let x0 = (self.min_disparity + self.num_disparities - 1 + half).max(half) as usize;
        let x1 = (width as i32 - half).max(0) as usize;
        let (y0, y1) = (half as usize, (height as i32 - half).max(0) as usize);
        if x0 >= x1 || y0 >= y1 {
            return 0.0;
        }
        // OpenCV marks unmatched pixels with (min_disparity − 1) × 16.
        let invalid = ((self.min_disparity - 1) * 16) as i16;
        let mut matched = 0usize;
        for y in y0..y1 {
            let row = &data[(y * width as usize) * 2..((y + 1) * width as usize) * 2];
            matched +=
                row[x0 * 2..x1 * 2].chunks_exact(2).filter(|p| i16::from_ne_bytes([p[0], p[1]]) > invalid).count();
        }
        100.0 * matched as f32 / ((x1 - x0) * (y1 - y0)) as f32
    }
}

/// The ports of both matchers.
pub(crate) fn matcher_inputs() -> Vec<PortSpec> {
    vec![PortSpec::new("stereo", PortType::Stereo, "Rectified gray stereo pairs")]
}

/// The ports of both matchers.
pub(crate) fn matcher_outputs() -> Vec<PortSpec> {
    vec![PortSpec::new(
        "disparity",
        PortType::Disparity,
        "16-bit fixed-point disparity (×16), its density, the left image",
    )]
}

/// The checks OpenCV would otherwise fail on at the first frame.
pub(crate) fn check_window(window: &Window, problems: &mut Problems) {
    problems.require(window.num_disparities % 16 == 0, || {
        BuildError::param("num_disparities", "`num_disparities` must be a multiple of 16")
    });
    problems.require(window.block_size % 2 == 1, || BuildError::param("block_size", "`block_size` must be odd"));
}

/// A running matcher (StereoBM or StereoSGBM).
pub(crate) struct Matcher<M> {
    pub(crate) matcher: M,
    pub(crate) window: Window,
}

// OpenCV's matcher objects are used by one thread at a time; the engine never shares a node.
unsafe impl<M> Send for Matcher<M> {}

impl<M: StereoMatcherTrait> Transform for Matcher<M> {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("stereo matching takes stereo pairs".into()) };
        let (left, right) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let (width, height) = (pair.left.width(), pair.left.height());
        let data = OutputPixels::new(width, height, 2)
            .fill(CV_16SC1, |disparity| self.matcher.compute(&left, &right, disparity))?;
        let density = self.window.density(&data, width, height);
        let map = Image::packed(width, height, PixelFormat::Gray16, data)?;
        let disparity = Disparity { map, density, left: Some(pair.left.clone()) };
        Ok(out.send(0, Payload::Disparity(Arc::new(disparity)))?)
    }
}

/// Sets how many threads OpenCV's parallel loops use (process-wide; 0 = OpenCV's default).
pub fn set_opencv_threads(threads: i32) -> Result<(), NodeError> {
    Ok(opencv::core::set_num_threads(threads)?)
}
