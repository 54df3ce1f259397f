//! The OpenCV bridge: every conversion between flow's buffers and OpenCV's
//! `Mat`, and every `unsafe` block that takes, in one place.
//!
//! Images cross as `Mat` headers over flow's own bytes (no copy), and
//! outputs are written by OpenCV straight into the buffer that becomes the
//! output message. The headers borrow: [`BoxedRef`] ties each to the bytes
//! it points into, so one cannot outlive them.

use std::ffi::c_void;

use flow_engine::NodeError;
use flow_engine::payload::{Image, PixelFormat};
use opencv::boxed_ref::BoxedRef;
use opencv::core::{CV_8UC1, Mat};
use opencv::prelude::MatTraitConst;

/// A read-only `Mat` header over `rows` rows of `stride` bytes in `data`.
///
/// Fails (rather than reading out of bounds) if `data` is shorter than the
/// rows need or the stride is shorter than a row.
pub(crate) fn mat_over<'a>(
    data: &'a [u8],
    rows: u32,
    cols: u32,
    mat_type: i32,
    bytes_per_pixel: usize,
    stride: usize,
) -> Result<BoxedRef<'a, Mat>, NodeError> {
    let row = cols as usize * bytes_per_pixel;
    let needed = if rows == 0 { 0 } else { stride * (rows as usize - 1) + row };
    if stride < row || data.len() < needed {
        return Err(
            format!("a {cols}x{rows} view with stride {stride} needs {needed} bytes, got {}", data.len()).into()
        );
    }
    // SAFETY: the header spans `needed` bytes, which `data` holds (checked
    // above); OpenCV only reads through a header passed as an input; and the
    // BoxedRef borrows `data` for as long as the header lives.
    let mat = unsafe {
        Mat::new_rows_cols_with_data_unsafe(rows as i32, cols as i32, mat_type, data.as_ptr() as *mut c_void, stride)
    }?;
    Ok(BoxedRef::from(mat))
}

/// A `Mat` header over an 8-bit gray image's pixels: no copy.
pub(crate) fn gray_mat(image: &Image) -> Result<BoxedRef<'_, Mat>, NodeError> {
    match image.format() {
        PixelFormat::Gray8 => mat_over(image.data(), image.height(), image.width(), CV_8UC1, 1, image.stride()),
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
    /// Room for a `width`×`height` image of `bytes_per_pixel`, packed.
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
        // SAFETY: the header spans exactly the allocated capacity, and is
        // dropped before the Vec is touched again.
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
        // OpenCV reallocates rather than write into a header of the wrong
        // size or type: then the capacity was not written, and is not kept.
        if mat.data() != self.data.as_ptr() {
            return Err("OpenCV did not write the output in place".into());
        }
        let size = mat.size()?;
        drop(mat);
        if (size.width, size.height) != (self.width as i32, self.height as i32) {
            return Err("OpenCV wrote an output of another size".into());
        }
        // SAFETY: the call wrote every pixel of the header's full size, in
        // place (both checked above; StereoBM, StereoSGBM, remap and
        // cvtColor write whole outputs), which is the whole capacity.
        unsafe { self.data.set_len(stride * self.height as usize) };
        Ok(self.data)
    }
}

#[cfg(test)]
mod tests {
    use opencv::prelude::MatTrait;

    use super::*;

    #[test]
    fn a_view_needs_every_byte_it_spans() {
        let data = vec![0u8; 4 * 3];
        assert!(mat_over(&data, 3, 4, CV_8UC1, 1, 4).is_ok());
        let short = mat_over(&data[..11], 3, 4, CV_8UC1, 1, 4).unwrap_err();
        assert_eq!(short.to_string(), "a 4x3 view with stride 4 needs 12 bytes, got 11");
        assert!(mat_over(&data, 3, 4, CV_8UC1, 1, 3).is_err(), "a stride shorter than a row");
    }

    #[test]
    fn outputs_are_written_in_place_or_refused() {
        let filled = OutputPixels::new(4, 2, 1)
            .fill(CV_8UC1, |mat| mat.set_to_def(&opencv::core::Scalar::all(7.0)).map(|_| ()))
            .unwrap();
        assert_eq!(filled, vec![7; 8]);
        let reallocated = OutputPixels::new(4, 2, 1).fill(CV_8UC1, |mat| {
            *mat = Mat::new_rows_cols_with_default(5, 5, CV_8UC1, opencv::core::Scalar::all(1.0))?;
            Ok(())
        });
        assert!(reallocated.is_err());
    }
}
