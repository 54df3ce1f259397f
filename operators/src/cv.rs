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

use crate::block_match::GrayView;
use opencv::boxed_ref::BoxedRef;
use opencv::core::{CV_8UC1, CV_8UC2, CV_8UC3, CV_8UC4, CV_16UC1, Mat, Vector};
use opencv::imgcodecs::{IMWRITE_JPEG_QUALITY, imencode};
use opencv::imgproc::{
    COLOR_BGR2GRAY, COLOR_BGRA2GRAY, COLOR_BayerBGGR2BGR, COLOR_BayerBGGR2GRAY, COLOR_BayerGBRG2BGR,
    COLOR_BayerGBRG2GRAY, COLOR_BayerGRBG2BGR, COLOR_BayerGRBG2GRAY, COLOR_BayerRGGB2BGR, COLOR_BayerRGGB2GRAY,
    COLOR_RGB2BGR, COLOR_RGB2GRAY, COLOR_RGBA2BGR, COLOR_RGBA2GRAY, COLOR_YUV2BGR_UYVY, COLOR_YUV2BGR_YUY2,
    COLOR_YUV2GRAY_UYVY, COLOR_YUV2GRAY_YUY2, cvt_color_def,
};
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

/// OpenCV's element type for a format's pixels.
pub(crate) fn mat_type(format: PixelFormat) -> i32 {
    match format {
        PixelFormat::Gray8
        | PixelFormat::BayerRggb8
        | PixelFormat::BayerBggr8
        | PixelFormat::BayerGbrg8
        | PixelFormat::BayerGrbg8 => CV_8UC1,
        PixelFormat::Gray16 => CV_16UC1,
        PixelFormat::Yuyv | PixelFormat::Uyvy => CV_8UC2,
        PixelFormat::Rgb8 | PixelFormat::Bgr8 => CV_8UC3,
        PixelFormat::Rgba8 | PixelFormat::Bgra8 => CV_8UC4,
    }
}

/// A `Mat` header over an image's pixels as they are: no copy.
fn header(image: &Image) -> Result<BoxedRef<'_, Mat>, NodeError> {
    let format = image.format();
    mat_over(image.data(), image.height(), image.width(), mat_type(format), format.bytes_per_pixel(), image.stride())
}

/// The image converted with OpenCV's `cvtColor` `code`.
fn converted(image: &Image, code: i32) -> Result<BoxedRef<'static, Mat>, NodeError> {
    let mut out = Mat::default();
    cvt_color_def(&header(image)?, &mut out, code)?;
    Ok(BoxedRef::from(out))
}

/// An 8-bit gray `Mat` of an image of any 8-bit format: a header over the
/// pixels for gray (no copy), else OpenCV's conversion (luma of colour and
/// YUV, demosaiced Bayer).
pub(crate) fn gray_mat(image: &Image) -> Result<BoxedRef<'_, Mat>, NodeError> {
    let code = match image.format() {
        PixelFormat::Gray8 => return header(image),
        PixelFormat::Gray16 => {
            return Err("takes 8-bit images, got 16-bit gray (Gray16); record or decode 8-bit images".into());
        }
        PixelFormat::Rgb8 => COLOR_RGB2GRAY,
        PixelFormat::Bgr8 => COLOR_BGR2GRAY,
        PixelFormat::Rgba8 => COLOR_RGBA2GRAY,
        PixelFormat::Bgra8 => COLOR_BGRA2GRAY,
        PixelFormat::Yuyv => COLOR_YUV2GRAY_YUY2,
        PixelFormat::Uyvy => COLOR_YUV2GRAY_UYVY,
        PixelFormat::BayerRggb8 => COLOR_BayerRGGB2GRAY,
        PixelFormat::BayerBggr8 => COLOR_BayerBGGR2GRAY,
        PixelFormat::BayerGbrg8 => COLOR_BayerGBRG2GRAY,
        PixelFormat::BayerGrbg8 => COLOR_BayerGRBG2GRAY,
    };
    converted(image, code)
}

/// The pixels of an 8-bit gray `Mat` (from [`gray_mat`]), for flow's own matcher.
pub(crate) fn gray_view(mat: &impl MatTraitConst) -> Result<GrayView<'_>, NodeError> {
    if mat.typ() != CV_8UC1 {
        return Err("expected an 8-bit gray image".into());
    }
    let (height, width) = (mat.rows() as usize, mat.cols() as usize);
    let stride = mat.step1(0)?;
    let len = height.checked_sub(1).map_or(0, |rows| rows * stride + width);
    // SAFETY: a Mat of `height` rows `stride` bytes apart, `width` bytes each,
    // holds `len` bytes from its data pointer, for as long as it lives.
    let data = unsafe { std::slice::from_raw_parts(mat.data(), len) };
    Ok(GrayView { data, width, height, stride })
}

/// The whole buffer an 8-bit gray `Mat` is a region of (its parent's, for a
/// region of interest), and the index of the Mat's first pixel in it.
pub(crate) fn gray_buffer(mat: &impl MatTraitConst) -> Result<(&[u8], usize), NodeError> {
    if mat.typ() != CV_8UC1 {
        return Err("expected an 8-bit gray image".into());
    }
    let (start, end, first) = (mat.datastart(), mat.dataend(), mat.data());
    if start.is_null() || end < start || first < start || first > end {
        return Err("an image without its buffer".into());
    }
    // SAFETY: OpenCV's `datastart..dataend` is the allocation every region of
    // it reads from, alive for as long as the Mat (which shares it) lives.
    let data = unsafe { std::slice::from_raw_parts(start, end.offset_from(start) as usize) };
    Ok((data, first as usize - start as usize))
}

/// OpenCV's conversion of a format to BGR; `None` for gray and BGR(A),
/// which OpenCV's codecs take as they are.
fn to_bgr(format: PixelFormat) -> Option<i32> {
    Some(match format {
        PixelFormat::Gray8 | PixelFormat::Gray16 | PixelFormat::Bgr8 | PixelFormat::Bgra8 => return None,
        PixelFormat::Rgb8 => COLOR_RGB2BGR,
        PixelFormat::Rgba8 => COLOR_RGBA2BGR,
        PixelFormat::Yuyv => COLOR_YUV2BGR_YUY2,
        PixelFormat::Uyvy => COLOR_YUV2BGR_UYVY,
        PixelFormat::BayerRggb8 => COLOR_BayerRGGB2BGR,
        PixelFormat::BayerBggr8 => COLOR_BayerBGGR2BGR,
        PixelFormat::BayerGbrg8 => COLOR_BayerGBRG2BGR,
        PixelFormat::BayerGrbg8 => COLOR_BayerGRBG2BGR,
    })
}

/// A `Mat` whose pixels each hold their own colour, with its format: plain
/// formats as they are (no copy), YUV 4:2:2 and Bayer converted to BGR, so
/// that resampling (remap) keeps the colours.
pub(crate) fn plain_mat(image: &Image) -> Result<(BoxedRef<'_, Mat>, PixelFormat), NodeError> {
    match to_bgr(image.format()) {
        Some(code) if !image.format().is_plain() => Ok((converted(image, code)?, PixelFormat::Bgr8)),
        _ => Ok((header(image)?, image.format())),
    }
}

/// An 8-bit image as JPEG at `quality` (1-100), through OpenCV's
/// libjpeg-turbo: SIMD, several times faster than a portable encoder, which
/// is what lets a live view keep up without taking the pipeline's cores.
pub(crate) fn jpeg(image: &Image, quality: u8) -> Result<Vec<u8>, NodeError> {
    if image.format() == PixelFormat::Gray16 {
        return Err("JPEG takes 8-bit images, got Gray16".into());
    }
    let mat = match to_bgr(image.format()) {
        Some(code) => converted(image, code)?,
        None => header(image)?,
    };
    let params = Vector::from_slice(&[IMWRITE_JPEG_QUALITY, i32::from(quality.clamp(1, 100))]);
    let mut out = Vector::<u8>::new();
    if !imencode(".jpg", &mat, &mut out, &params)? {
        return Err("OpenCV could not encode the image as JPEG".into());
    }
    Ok(out.into())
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
    use opencv::prelude::{MatTrait, MatTraitConstManual};

    use super::*;

    #[test]
    fn a_view_needs_every_byte_it_spans() {
        let data = vec![0u8; 4 * 3];
        assert!(mat_over(&data, 3, 4, CV_8UC1, 1, 4).is_ok());
        let short = mat_over(&data[..11], 3, 4, CV_8UC1, 1, 4).unwrap_err();
        assert_eq!(short.to_string(), "a 4x3 view with stride 4 needs 12 bytes, got 11");
        assert!(mat_over(&data, 3, 4, CV_8UC1, 1, 3).is_err(), "a stride shorter than a row");
    }

    /// A `width`x`height` image of `format` whose every pixel shows gray level `g`.
    fn uniform(format: PixelFormat, g: u8) -> Image {
        let (w, h) = (8, 4);
        let pixel: Vec<u8> = match format {
            PixelFormat::Gray16 => (u16::from(g) << 8).to_ne_bytes().to_vec(),
            // Gray in YUV: luma g, chroma neutral.
            PixelFormat::Yuyv => vec![g, 128],
            PixelFormat::Uyvy => vec![128, g],
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => vec![g, g, g, 255],
            other => vec![g; other.bytes_per_pixel()],
        };
        Image::packed(w, h, format, pixel.repeat((w * h) as usize)).unwrap()
    }

    #[test]
    fn every_8_bit_format_turns_gray() {
        for format in PixelFormat::ALL.into_iter().filter(|f| *f != PixelFormat::Gray16) {
            let image = uniform(format, 90);
            let gray = gray_mat(&image).unwrap();
            assert_eq!((gray.cols(), gray.rows(), gray.typ()), (8, 4, CV_8UC1), "{format:?}");
            let values: Vec<u8> = gray.data_bytes().unwrap().to_vec();
            assert!(values.iter().all(|v| v.abs_diff(90) <= 1), "{format:?} came out {values:?}");
        }
        let deep = gray_mat(&uniform(PixelFormat::Gray16, 90)).unwrap_err();
        assert!(deep.to_string().contains("8-bit"), "{deep}");
    }

    #[test]
    fn colour_keeps_its_format_and_mosaics_become_bgr() {
        for format in PixelFormat::ALL {
            let image = uniform(format, 90);
            let (mat, plain) = plain_mat(&image).unwrap();
            let expected = if format.is_plain() { format } else { PixelFormat::Bgr8 };
            assert_eq!(plain, expected, "{format:?}");
            assert_eq!(mat.typ(), mat_type(expected), "{format:?}");
        }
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
