//! How one frame holds both views of a stereo camera, and the two views of
//! such a frame, cut without copying a pixel.

use flow_engine::payload::{Image, ImageSizeError};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Where a stereo camera's two views are.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// Each view in a frame (or file) of its own.
    #[default]
    Separate,
    /// Both in one frame, the left view in its left half (e.g. 2560x720 for two 1280x720 views).
    SideBySide,
    /// Both in one frame, the left view in its top half.
    TopBottom,
}

/// Why a frame cannot be cut into two views.
#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    /// The frame's size does not halve into whole views.
    #[error("a {width}x{height} frame does not split {layout:?} into two equal views")]
    Uneven {
        /// The frame's width.
        width: u32,
        /// The frame's height.
        height: u32,
        /// The layout asked for.
        layout: Layout,
    },
    /// The frame's buffer is too short for its size.
    #[error(transparent)]
    Size(#[from] ImageSizeError),
}

impl Layout {
    /// The left and right views of a frame holding both; the views share
    /// the frame's pixels (each is a window with the frame's row stride).
    /// `None` for [`Layout::Separate`].
    pub fn split(self, frame: &Image) -> Result<Option<(Image, Image)>, SplitError> {
        let (width, height, stride, format) = (frame.width(), frame.height(), frame.stride(), frame.format());
        let uneven = || SplitError::Uneven { width, height, layout: self };
        // YUV 4:2:2 shares chroma between pixel pairs and a Bayer mosaic
        // repeats every two pixels: each view must start on a whole pair.
        let unit = if format.is_plain() { 2 } else { 4 };
        let data = frame.data();
        match self {
            Layout::Separate => Ok(None),
            Layout::SideBySide => {
                if width % unit != 0 {
                    return Err(uneven());
                }
                let half = width / 2;
                let offset = half as usize * format.bytes_per_pixel();
                let view = |start: usize| Image::new(half, height, stride, format, data.slice(start..));
                Ok(Some((view(0)?, view(offset)?)))
            }
            Layout::TopBottom => {
                if height % unit != 0 {
                    return Err(uneven());
                }
                let half = height / 2;
                let offset = (stride * half as usize).min(data.len());
                let view = |start: usize| Image::new(width, half, stride, format, data.slice(start..));
                Ok(Some((view(0)?, view(offset)?)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use flow_engine::payload::PixelFormat;

    use super::*;

    /// A frame whose pixel at (x, y) is `10 * y + x`.
    fn frame(width: u32, height: u32) -> Image {
        let pixels: Vec<u8> = (0..height).flat_map(|y| (0..width).map(move |x| (10 * y + x) as u8)).collect();
        Image::packed(width, height, PixelFormat::Gray8, pixels).unwrap()
    }

    #[test]
    fn side_by_side_frames_split_into_left_and_right_halves() {
        let whole = frame(8, 3);
        let (left, right) = Layout::SideBySide.split(&whole).unwrap().unwrap();
        assert_eq!((left.width(), left.height(), right.width()), (4, 3, 4));
        assert_eq!((left.row(2), right.row(2)), (&[20, 21, 22, 23][..], &[24, 25, 26, 27][..]));
        assert_eq!(left.data().as_ptr(), whole.data().as_ptr(), "the views share the frame's pixels");
        assert_eq!(right.data().as_ptr(), whole.data()[4..].as_ptr());
    }

    #[test]
    fn top_bottom_frames_split_into_upper_and_lower_halves() {
        let (left, right) = Layout::TopBottom.split(&frame(3, 4)).unwrap().unwrap();
        assert_eq!((left.height(), right.height()), (2, 2));
        assert_eq!((left.row(0), right.row(0)), (&[0, 1, 2][..], &[20, 21, 22][..]));
    }

    #[test]
    fn frames_that_do_not_halve_are_refused() {
        assert!(matches!(Layout::SideBySide.split(&frame(7, 2)), Err(SplitError::Uneven { .. })));
        assert!(matches!(Layout::TopBottom.split(&frame(4, 3)), Err(SplitError::Uneven { .. })));
        let yuyv = Image::packed(6, 1, PixelFormat::Yuyv, vec![0; 12]).unwrap();
        assert!(Layout::SideBySide.split(&yuyv).is_err(), "3-pixel views would cut a YUYV pixel pair");
        assert!(Layout::Separate.split(&frame(4, 4)).unwrap().is_none());
    }
}
