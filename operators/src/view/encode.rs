//! flow's payloads as Foxglove's messages, the one encoding `mcap.record`
//! and `foxglove.live` share.

use bytes::Bytes;
use flow_engine::payload::{Disparity, GpsFix, Image, PixelFormat, PointCloud, Pose};
use foxglove::messages::{
    CompressedImage, FrameTransform, LocationFix, PackedElementField, PointCloud as FoxglovePointCloud, PoseInFrame,
    Quaternion, RawImage, Vector3, packed_element_field::NumericType,
};
use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::frames::{BASE, Link, to_view};
use crate::mcap::foxglove_time;

/// How images are sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    /// Lossless PNG in `foxglove.CompressedImage` (about 3x smaller than raw).
    #[default]
    Png,
    /// JPEG in `foxglove.CompressedImage` (lossy, about 10x smaller; 16-bit images go as PNG).
    Jpeg,
    /// Uncompressed pixels in `foxglove.RawImage` (fastest, exact).
    Raw,
}

/// An image in the schema its encoding takes.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageMessage {
    /// `foxglove.RawImage`.
    Raw(RawImage),
    /// `foxglove.CompressedImage`.
    Compressed(CompressedImage),
}

/// Why an image could not be encoded.
pub type EncodeError = image::ImageError;

/// An image stamped `stamp_ns` in `frame_id`, encoded as asked.
pub fn image(
    image: &Image,
    encoding: ImageEncoding,
    jpeg_quality: u8,
    frame_id: &str,
    stamp_ns: i64,
) -> Result<ImageMessage, EncodeError> {
    let timestamp = Some(foxglove_time(stamp_ns));
    let compressed = |data, format: &str| {
        ImageMessage::Compressed(CompressedImage { timestamp, frame_id: frame_id.into(), data, format: format.into() })
    };
    let raw = || {
        // A view cut from a wider frame ends before its last row's stride does: send it packed.
        let (step, data) = if image.data().len() == image.stride() * image.height() as usize {
            (image.stride() as u32, image.data().clone())
        } else {
            ((image.width() as usize * image.format().bytes_per_pixel()) as u32, Bytes::from(packed_rows(image)))
        };
        ImageMessage::Raw(RawImage {
            timestamp,
            frame_id: frame_id.into(),
            width: image.width(),
            height: image.height(),
            encoding: image.format().ros_encoding().into(),
            step,
            data,
        })
    };
    Ok(match encoding {
        // Mosaics and shared chroma have no codec here; Foxglove shows them raw.
        ImageEncoding::Raw => raw(),
        _ if !image.format().is_plain() => raw(),
        ImageEncoding::Jpeg if image.format() != PixelFormat::Gray16 => compressed(jpeg(image, jpeg_quality)?, "jpeg"),
        ImageEncoding::Png | ImageEncoding::Jpeg => compressed(png(image)?, "png"),
    })
}

/// The pixels row after row, without the rows' padding.
fn packed_rows(image: &Image) -> Vec<u8> {
    (0..image.height()).flat_map(|y| image.row(y).iter().copied()).collect()
}

/// The pixels packed row after row, as an 8-bit image codec takes them
/// (BGR turned to RGB, 16-bit samples big-endian as PNG stores them).
fn packed_for_codec(image: &Image) -> (Vec<u8>, image::ExtendedColorType) {
    let packed = packed_rows(image);
    match image.format() {
        PixelFormat::Gray8 => (packed, image::ExtendedColorType::L8),
        PixelFormat::Rgb8 => (packed, image::ExtendedColorType::Rgb8),
        PixelFormat::Bgr8 => {
            (packed.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]).collect(), image::ExtendedColorType::Rgb8)
        }
        PixelFormat::Rgba8 => (packed, image::ExtendedColorType::Rgba8),
        PixelFormat::Bgra8 => {
            (packed.chunks_exact(4).flat_map(|p| [p[2], p[1], p[0], p[3]]).collect(), image::ExtendedColorType::Rgba8)
        }
        PixelFormat::Gray16 => (
            packed.chunks_exact(2).flat_map(|p| u16::from_ne_bytes([p[0], p[1]]).to_be_bytes()).collect(),
            image::ExtendedColorType::L16,
        ),
        // `image` sends these raw (above); as a codec's input they are their bytes.
        PixelFormat::Yuyv
        | PixelFormat::Uyvy
        | PixelFormat::BayerRggb8
        | PixelFormat::BayerBggr8
        | PixelFormat::BayerGbrg8
        | PixelFormat::BayerGrbg8 => (packed, image::ExtendedColorType::Unknown(8)),
    }
}

/// The image through an encoder that writes packed pixels into a buffer.
fn encoded(
    image: &Image,
    write: impl FnOnce(&mut Vec<u8>, &[u8], u32, u32, image::ExtendedColorType) -> image::ImageResult<()>,
) -> Result<Bytes, EncodeError> {
    let (pixels, color) = packed_for_codec(image);
    let mut out = Vec::new();
    write(&mut out, &pixels, image.width(), image.height(), color)?;
    Ok(Bytes::from(out))
}

/// Lossless PNG of an image, compressed fast (recording must keep up with capture).
pub fn png(image: &Image) -> Result<Bytes, EncodeError> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    encoded(image, |out, pixels, width, height, color| {
        PngEncoder::new_with_quality(out, CompressionType::Fast, FilterType::Sub)
            .write_image(pixels, width, height, color)
    })
}

/// JPEG of an 8-bit image at `quality` (1-100): libjpeg-turbo through
/// OpenCV where flow is built with it, else the portable `image` encoder.
pub fn jpeg(image: &Image, quality: u8) -> Result<Bytes, EncodeError> {
    #[cfg(feature = "opencv")]
    return crate::cv::jpeg(image, quality).map(Bytes::from).map_err(|e| {
        image::ImageError::Encoding(image::error::EncodingError::new(image::ImageFormat::Jpeg.into(), e.to_string()))
    });
    #[cfg(not(feature = "opencv"))]
    {
        use image::ImageEncoder;
        encoded(image, |out, pixels, width, height, color| {
            image::codecs::jpeg::JpegEncoder::new_with_quality(out, quality.clamp(1, 100))
                .write_image(pixels, width, height, color)
        })
    }
}

/// A GPS fix as `foxglove.LocationFix`: covariance from the reported
/// accuracy (1 sigma, diagonal), heading in radians as the schema says.
pub fn location_fix(fix: &GpsFix, stamp_ns: i64) -> LocationFix {
    let (covariance, kind) = match fix.accuracy_m {
        Some(sigma) => (vec![sigma * sigma, 0.0, 0.0, 0.0, sigma * sigma, 0.0, 0.0, 0.0, sigma * sigma], 2),
        None => (vec![0.0; 9], 0),
    };
    LocationFix {
        timestamp: Some(foxglove_time(stamp_ns)),
        // The phone rides on the rig: a fix is the rig's position.
        frame_id: BASE.into(),
        latitude: fix.latitude_deg,
        longitude: fix.longitude_deg,
        altitude: fix.altitude_m.unwrap_or(0.0),
        position_covariance: covariance,
        position_covariance_type: kind,
        heading: fix.bearing_deg.map(f64::to_radians),
        velocity: None,
        color: None,
        metadata: Vec::new(),
    }
}

fn vector(t: &Isometry3<f64>) -> Vector3 {
    let t = t.translation.vector;
    Vector3 { x: t.x, y: t.y, z: t.z }
}

fn quaternion(t: &Isometry3<f64>) -> Quaternion {
    let q = t.rotation;
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

/// A pose as `foxglove.PoseInFrame`: the rig's (`base`) pose, so its arrow
/// points forward (see [`super::frames`]).
pub fn pose_in_frame(pose: &Pose, stamp_ns: i64) -> PoseInFrame {
    let (frame_id, base) = to_view(pose);
    PoseInFrame {
        timestamp: Some(foxglove_time(stamp_ns)),
        frame_id,
        pose: Some(foxglove::messages::Pose { position: Some(vector(&base)), orientation: Some(quaternion(&base)) }),
    }
}

/// A link of the tree as `foxglove.FrameTransform`.
pub fn frame_transform(link: &Link, stamp_ns: i64) -> FrameTransform {
    FrameTransform {
        timestamp: Some(foxglove_time(stamp_ns)),
        parent_frame_id: link.parent.into(),
        child_frame_id: link.child.into(),
        translation: Some(vector(&link.transform)),
        rotation: Some(quaternion(&link.transform)),
    }
}

/// A disparity map coloured for viewing (`rgb8`, near warm, far cool,
/// unmatched black), scaled to `max_disparity` px.
pub fn disparity(map: &Disparity, max_disparity: f32, frame_id: &str, stamp_ns: i64) -> RawImage {
    let (width, height) = (map.map.width(), map.map.height());
    // One colour per raw value (1/16 px steps) up to max_disparity, unmatched
    // (0 and below) black, looked up per pixel: the ramp's arithmetic per
    // pixel cost more than the rest of the view.
    let top = (max_disparity * 16.0).ceil().clamp(1.0, f32::from(i16::MAX)) as usize;
    let palette: Vec<[u8; 3]> =
        (0..=top).map(|d| if d == 0 { [0, 0, 0] } else { turbo(d as f32 / 16.0 / max_disparity) }).collect();
    let row_bytes = width as usize * 3;
    let mut rgb = vec![0; row_bytes * height as usize];
    for (y, out) in (0..height).zip(rgb.chunks_exact_mut(row_bytes.max(1))) {
        for (px, colour) in map.map.row(y).chunks_exact(2).zip(out.chunks_exact_mut(3)) {
            let d = i16::from_ne_bytes([px[0], px[1]]).max(0) as usize;
            colour.copy_from_slice(&palette[d.min(top)]);
        }
    }
    RawImage {
        timestamp: Some(foxglove_time(stamp_ns)),
        frame_id: frame_id.into(),
        width,
        height,
        encoding: "rgb8".into(),
        step: width * 3,
        data: Bytes::from(rgb),
    }
}

/// A blue-to-red ramp for `t` in 0..1 (a piecewise approximation of the turbo map).
fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let ramp = |centre: f32| (1.5 - (4.0 * (t - centre)).abs()).clamp(0.0, 1.0);
    [(ramp(0.75) * 255.0) as u8, (ramp(0.5) * 255.0) as u8, (ramp(0.25) * 255.0) as u8]
}

/// A point cloud as `foxglove.PointCloud` (x y z float32, red green blue
/// alpha uint8), every `step`-th point.
pub fn point_cloud(cloud: &PointCloud, step: usize, frame_id: &str, stamp_ns: i64) -> FoxglovePointCloud {
    const STRIDE: u32 = 16;
    let field =
        |name: &str, offset: u32, ty: NumericType| PackedElementField { name: name.into(), offset, r#type: ty as i32 };
    let fields = vec![
        field("x", 0, NumericType::Float32),
        field("y", 4, NumericType::Float32),
        field("z", 8, NumericType::Float32),
        field("red", 12, NumericType::Uint8),
        field("green", 13, NumericType::Uint8),
        field("blue", 14, NumericType::Uint8),
        field("alpha", 15, NumericType::Uint8),
    ];
    let mut data = Vec::with_capacity(cloud.points.len() / step.max(1) * STRIDE as usize + STRIDE as usize);
    let colours = cloud.colors.iter().copied().chain(std::iter::repeat([255, 255, 255]));
    for (point, [r, g, b]) in cloud.points.iter().zip(colours).step_by(step.max(1)) {
        for v in [point.x, point.y, point.z] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&[r, g, b, 255]);
    }
    FoxglovePointCloud {
        timestamp: Some(foxglove_time(stamp_ns)),
        frame_id: frame_id.into(),
        pose: Some(foxglove::messages::Pose {
            position: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
            orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
        }),
        point_stride: STRIDE,
        fields,
        data: Bytes::from(data),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headings_are_radians() {
        let fix = GpsFix {
            latitude_deg: -29.7,
            longitude_deg: -53.7,
            altitude_m: Some(95.0),
            accuracy_m: Some(3.0),
            speed_mps: None,
            bearing_deg: Some(90.0),
        };
        let location = location_fix(&fix, 1);
        assert!((location.heading.unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(location.position_covariance[0], 9.0);
    }

    #[test]
    fn jpeg_and_png_decode_to_the_image() {
        let pixels: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        let gray = Image::packed(64, 48, PixelFormat::Gray8, pixels.clone()).unwrap();
        let png = image::load_from_memory(&png(&gray).unwrap()).unwrap();
        assert_eq!(png.into_luma8().into_raw(), pixels);
        let jpeg = image::load_from_memory(&jpeg(&gray, 90).unwrap()).unwrap();
        assert_eq!((jpeg.width(), jpeg.height()), (64, 48));
    }

    #[test]
    fn colour_jpegs_keep_their_channels() {
        let red_rgb = Image::packed(16, 8, PixelFormat::Rgb8, [255, 0, 0].repeat(16 * 8)).unwrap();
        let red_bgr = Image::packed(16, 8, PixelFormat::Bgr8, [0, 0, 255].repeat(16 * 8)).unwrap();
        for image in [red_rgb, red_bgr] {
            let decoded = image::load_from_memory(&jpeg(&image, 95).unwrap()).unwrap().into_rgb8();
            let [r, g, b] = decoded.get_pixel(8, 4).0;
            assert!(r > 240 && g < 15 && b < 15, "{:?} came back as {:?}", image.format(), [r, g, b]);
        }
        let deep = Image::packed(4, 4, PixelFormat::Gray16, vec![0; 32]).unwrap();
        assert!(jpeg(&deep, 90).is_err(), "16-bit images are not JPEG's");
    }

    #[test]
    fn disparities_are_coloured_by_value_and_clamped() {
        let raw: [i16; 4] = [-16, 0, 32 * 16, 200 * 16];
        let bytes: Vec<u8> = raw.iter().flat_map(|d| d.to_ne_bytes()).collect();
        let map =
            Disparity { map: Image::packed(4, 1, PixelFormat::Gray16, bytes).unwrap(), density: 50.0, left: None };
        let coloured = disparity(&map, 64.0, "camera_left", 0);
        let pixel = |i: usize| &coloured.data[i * 3..i * 3 + 3];
        assert_eq!((pixel(0), pixel(1)), (&[0, 0, 0][..], &[0, 0, 0][..]), "unmatched pixels are black");
        assert_eq!(pixel(2), turbo(0.5));
        assert_eq!(pixel(3), turbo(1.0), "beyond max_disparity is the far end of the ramp");
    }

    #[test]
    fn clouds_are_decimated_with_their_colours() {
        let cloud = PointCloud {
            points: (0..10).map(|i| nalgebra::Point3::new(i as f32, 0.0, 1.0)).collect(),
            colors: (0..10).map(|i| [i as u8, 0, 0]).collect(),
        };
        let message = point_cloud(&cloud, 3, "enu", 0);
        assert_eq!(message.data.len(), 4 * 16);
        assert_eq!(f32::from_le_bytes(message.data[16..20].try_into().unwrap()), 3.0);
        assert_eq!(message.data[16 + 12], 3);
    }
}
