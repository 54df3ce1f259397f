//! Turns what a camera delivered (MJPEG, YUYV, GREY) into an image for the
//! graph. Runs on a decode thread per camera, never on a capture thread.

use bytes::Bytes;
use flow_engine::payload::{Image, PixelFormat};
use opencv::core::{CV_8UC1, CV_8UC2, CV_8UC3, Mat};
use opencv::imgcodecs::{IMREAD_COLOR, IMREAD_GRAYSCALE, imdecode};
use opencv::imgproc::{COLOR_GRAY2BGR, COLOR_YUV2BGR_YUYV, COLOR_YUV2GRAY_YUYV, cvt_color_def};
use opencv::prelude::*;

use super::{FrameFormat, RawFrame};
use crate::cv::{OutputPixels, mat_over};

/// Why a frame could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The bytes are not an image of the expected kind.
    #[error("{format:?} frame of {len} bytes does not decode: {reason}")]
    Corrupt {
        /// What it should have been.
        format: FrameFormat,
        /// How many bytes came.
        len: usize,
        /// What the decoder said.
        reason: String,
    },
    /// It decoded, but not to the size the camera was set to.
    #[error("frame decodes to {got:?}, the camera was set to {want:?}")]
    WrongSize {
        /// (width, height) it decoded to.
        got: (u32, u32),
        /// (width, height) expected.
        want: (u32, u32),
    },
}

/// Decodes a frame to 8-bit gray, or to BGR when `color`.
pub fn decode(frame: &RawFrame, color: bool) -> Result<Image, DecodeError> {
    let corrupt = |reason: String| DecodeError::Corrupt { format: frame.format, len: frame.data.len(), reason };
    let (width, height) = (frame.width, frame.height);
    let uncompressed_row = match frame.format {
        FrameFormat::Mjpeg => 0,
        FrameFormat::Yuyv => width as usize * 2,
        FrameFormat::Grey => width as usize,
    };
    if uncompressed_row > 0 {
        let needed = frame.stride * (height as usize).saturating_sub(1) + uncompressed_row;
        if frame.stride < uncompressed_row || frame.data.len() < needed {
            return Err(corrupt(format!("{width}x{height} needs {needed} bytes")));
        }
    }
    let format = if color { PixelFormat::Bgr8 } else { PixelFormat::Gray8 };
    let image = |data: Vec<u8>| {
        Image::new(width, height, width as usize * format.bytes_per_pixel(), format, Bytes::from(data))
            .map_err(|e| corrupt(e.to_string()))
    };
    match (frame.format, color) {
        (FrameFormat::Mjpeg, _) => decode_jpeg(frame, color).map_err(corrupt).and_then(|decoded| {
            let got = (decoded.cols() as u32, decoded.rows() as u32);
            if got != (width, height) {
                return Err(DecodeError::WrongSize { got, want: (width, height) });
            }
            image(decoded.data_bytes().map_err(|e| corrupt(e.to_string()))?.to_vec())
        }),
        (FrameFormat::Yuyv, false) => image(convert(frame, (CV_8UC2, 2), COLOR_YUV2GRAY_YUYV, 1).map_err(corrupt)?),
        (FrameFormat::Yuyv, true) => image(convert(frame, (CV_8UC2, 2), COLOR_YUV2BGR_YUYV, 3).map_err(corrupt)?),
        (FrameFormat::Grey, false) => image(
            frame
                .data
                .chunks(frame.stride)
                .take(height as usize)
                .flat_map(|row| &row[..uncompressed_row])
                .copied()
                .collect(),
        ),
        (FrameFormat::Grey, true) => image(convert(frame, (CV_8UC1, 1), COLOR_GRAY2BGR, 3).map_err(corrupt)?),
    }
}

/// Converts an uncompressed frame (a `Mat` of `input` = (type, bytes per
/// pixel) over its rows) with OpenCV's `cvtColor` straight into packed output pixels.
fn convert(frame: &RawFrame, input: (i32, usize), code: i32, channels: usize) -> Result<Vec<u8>, String> {
    let output_type = if channels == 1 { CV_8UC1 } else { CV_8UC3 };
    let (input_type, input_bpp) = input;
    let view = mat_over(&frame.data, frame.height, frame.width, input_type, input_bpp, frame.stride)
        .map_err(|e| e.to_string())?;
    OutputPixels::new(frame.width, frame.height, channels)
        .fill(output_type, |out| cvt_color_def(&view, out, code))
        .map_err(|e| e.to_string())
}

fn decode_jpeg(frame: &RawFrame, color: bool) -> Result<Mat, String> {
    // A header over the frame's bytes: the JPEG is not copied.
    let buffer = Mat::from_slice(&frame.data).map_err(|e| e.to_string())?;
    let decoded = imdecode(&buffer, if color { IMREAD_COLOR } else { IMREAD_GRAYSCALE }).map_err(|e| e.to_string())?;
    if decoded.empty() {
        return Err("not a JPEG image".into());
    }
    Ok(decoded)
}

#[cfg(test)]
mod tests {
    use opencv::core::Vector;
    use opencv::imgcodecs::imencode_def;

    use super::*;

    fn gradient(width: u32, height: u32) -> Vec<u8> {
        (0..height).flat_map(|y| (0..width).map(move |x| ((x * 3 + y * 5) % 256) as u8)).collect()
    }

    fn raw(format: FrameFormat, width: u32, height: u32, stride: usize, data: Vec<u8>) -> RawFrame {
        RawFrame { stamp_ns: 0, sequence: 0, width, height, stride, format, data }
    }

    #[test]
    fn yuyv_gives_its_luma_and_a_padded_stride_is_skipped() {
        let (w, h) = (8u32, 4u32);
        let luma = gradient(w, h);
        let stride = w as usize * 2 + 6;
        let mut data = vec![0u8; stride * h as usize];
        for y in 0..h as usize {
            for x in 0..w as usize {
                data[y * stride + 2 * x] = luma[y * w as usize + x];
                data[y * stride + 2 * x + 1] = 128;
            }
        }
        let image = decode(&raw(FrameFormat::Yuyv, w, h, stride, data.clone()), false).unwrap();
        assert_eq!(image.data().as_ref(), &luma[..]);
        let bgr = decode(&raw(FrameFormat::Yuyv, w, h, stride, data), true).unwrap();
        assert_eq!(bgr.format(), PixelFormat::Bgr8);
        // Neutral chroma: gray BGR close to the luma.
        let gray_of = |i: usize| bgr.data()[3 * i] as i32;
        assert!((0..luma.len()).all(|i| (gray_of(i) - luma[i] as i32).abs() <= 20));
    }

    #[test]
    fn mjpeg_decodes_to_the_picture_and_bad_bytes_are_an_error() {
        let (w, h) = (64u32, 48u32);
        let pixels = gradient(w, h);
        let mat = Mat::new_rows_cols_with_data(h as i32, w as i32, &pixels).unwrap();
        let mut jpeg = Vector::<u8>::new();
        imencode_def(".jpg", &mat, &mut jpeg).unwrap();
        let image = decode(&raw(FrameFormat::Mjpeg, w, h, 0, jpeg.to_vec()), false).unwrap();
        let error: f64 = image.data().iter().zip(&pixels).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>()
            / pixels.len() as f64;
        assert!(error < 4.0, "mean error {error}");
        let wrong = decode(&raw(FrameFormat::Mjpeg, 32, 48, 0, jpeg.to_vec()), false).unwrap_err();
        assert!(matches!(wrong, DecodeError::WrongSize { got: (64, 48), .. }), "{wrong}");
        let mut truncated = jpeg.to_vec();
        truncated.truncate(20);
        assert!(decode(&raw(FrameFormat::Mjpeg, w, h, 0, truncated), false).is_err());
        assert!(decode(&raw(FrameFormat::Grey, w, h, w as usize, vec![0; 10]), false).is_err(), "short buffer");
    }
}
