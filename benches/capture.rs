//! Capture cost per 1280x720 frame: `cargo bench --bench capture`.
//!
//! Times what the decode threads do to a camera's frame (MJPEG and YUYV, to
//! gray and to BGR) against, in the same run, OpenCV's `imdecode` alone (the
//! MJPEG floor) and a bare copy of the frame (the YUYV floor), and what
//! pairing costs per frame.

mod common;

use std::time::Instant;

use common::median_ms;

use flow_operators::capture::decode::decode;
use flow_operators::capture::pairing::{Pairer, Side, Stamped};
use flow_operators::capture::{FrameFormat, RawFrame};
use opencv::core::{Mat, Vector, VectorToVec};
use opencv::imgcodecs::{IMREAD_GRAYSCALE, IMWRITE_JPEG_QUALITY, imdecode, imencode};
use opencv::prelude::MatTraitConst;

const WIDTH: u32 = 1280;
const HEIGHT: u32 = 720;

/// A textured gray scene: smooth blobs plus fine noise, like a webcam's view of a street.
fn scene() -> Vec<u8> {
    let mut noise = 0x9e3779b97f4a7c15u64;
    (0..HEIGHT)
        .flat_map(|y| (0..WIDTH).map(move |x| (x, y)))
        .map(|(x, y)| {
            noise = noise.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let blob = 128.0 + 60.0 * ((x as f64 / 23.0).sin() * (y as f64 / 17.0).cos());
            (blob + ((noise >> 59) as f64 - 16.0)).clamp(0.0, 255.0) as u8
        })
        .collect()
}

fn frame(format: FrameFormat, stride: usize, data: Vec<u8>) -> RawFrame {
    RawFrame { stamp_ns: 0, sequence: 0, width: WIDTH, height: HEIGHT, stride, format, data }
}

fn main() {
    opencv::core::set_num_threads(1).unwrap();
    let gray = scene();
    let mat = Mat::new_rows_cols_with_data(HEIGHT as i32, WIDTH as i32, &gray).unwrap();
    let mut jpeg = Vector::<u8>::new();
    // Webcams' MJPEG is about quality 80.
    imencode(".jpg", &mat, &mut jpeg, &Vector::from_slice(&[IMWRITE_JPEG_QUALITY, 80])).unwrap();
    let mjpeg = frame(FrameFormat::Mjpeg, 0, jpeg.to_vec());
    let yuyv = frame(FrameFormat::Yuyv, WIDTH as usize * 2, gray.iter().flat_map(|&y| [y, 128]).collect());
    let runs = 60;
    println!("capture, {WIDTH}x{HEIGHT}, one thread, median of {runs} (ms per frame)");
    println!("  MJPEG frame: {} KiB", mjpeg.data.len() / 1024);
    let opencv_alone = median_ms(runs, || {
        let decoded = imdecode(&jpeg, IMREAD_GRAYSCALE).unwrap();
        assert_eq!(decoded.cols(), WIDTH as i32);
    });
    let copy_alone = median_ms(runs, || {
        std::hint::black_box(yuyv.data.clone());
    });
    let time = |raw: &RawFrame, color: bool| {
        median_ms(runs, || {
            std::hint::black_box(decode(raw, color).unwrap());
        })
    };
    let (mjpeg_gray, mjpeg_bgr) = (time(&mjpeg, false), time(&mjpeg, true));
    let (yuyv_gray, yuyv_bgr) = (time(&yuyv, false), time(&yuyv, true));
    println!("  OpenCV imdecode alone (gray)   {opencv_alone:7.2}");
    println!("  decode MJPEG -> gray           {mjpeg_gray:7.2}   x{:.2} of imdecode alone", mjpeg_gray / opencv_alone);
    println!("  decode MJPEG -> BGR            {mjpeg_bgr:7.2}");
    println!("  copy of a YUYV frame alone     {copy_alone:7.2}");
    println!("  decode YUYV -> gray            {yuyv_gray:7.2}   x{:.2} of the copy", yuyv_gray / copy_alone);
    println!("  decode YUYV -> BGR             {yuyv_bgr:7.2}");
    println!("  two cameras at 30 fps, MJPEG -> gray: {:.0}% of one core", 2.0 * 30.0 * mjpeg_gray / 10.0);
    let period = 33_333_333i64;
    let frames = 200_000i64;
    let mut pairer = Pairer::new(period, 8);
    let started = Instant::now();
    let mut pairs = 0usize;
    for i in 0..frames {
        pairs += pairer.push(Side::Left, Stamped { stamp_ns: i * period, item: () }).len();
        pairs += pairer.push(Side::Right, Stamped { stamp_ns: i * period + 7_000_000, item: () }).len();
    }
    let per_frame_ns = started.elapsed().as_nanos() as f64 / (2 * frames) as f64;
    println!("  pairing: {per_frame_ns:.0} ns per frame ({pairs} pairs)");
}
