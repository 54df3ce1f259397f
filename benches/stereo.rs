//! Stereo matching cost per 1280x720 pair: `cargo bench --bench stereo`.
//!
//! Times flow's block matcher (64 disparities, blocks 15 and 21; its
//! AVX-512 and portable searches, on 1 and 2 row bands) against OpenCV's
//! StereoBM on 1 and 2 threads, on the same images in the same run; then
//! `rectify` (both images; flow's remap and OpenCV's), `stereo.bm` and `stereo.sgbm` through the
//! operator, single-threaded and with 2 threads (OpenCV's, and the native
//! matcher's bands); then `rectify` and `stereo.bm` fed colour, YUYV and
//! Bayer pairs beside gray ones, and OpenCV's conversions of those formats
//! alone (to gray for matching and odometry, to BGR for rectification).

mod common;

use std::sync::Arc;

use common::{interleaved_ms, median_ms};

use flow_engine::payload::{Image, PixelFormat, StereoPair};
use flow_engine::{BuildContext, Header, Message, NodeImpl, Outputs, Payload, PortType, Timestamp};

fn pair(width: u32, height: u32) -> StereoPair {
    // A textured pair with a known 20 px shift, like a rectified outdoor scene.
    let pixel = |x: u32, y: u32| ((x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 7) as u8;
    let left: Vec<u8> = (0..height).flat_map(|y| (0..width).map(move |x| pixel(x + 20, y))).collect();
    let right: Vec<u8> = (0..height).flat_map(|y| (0..width).map(move |x| pixel(x, y))).collect();
    StereoPair {
        left: Image::packed(width, height, PixelFormat::Gray8, left).unwrap(),
        right: Image::packed(width, height, PixelFormat::Gray8, right).unwrap(),
        skew_ns: Some(0),
        geometry: None,
    }
}

/// One operator on `threads` of its own (OpenCV's pool, the native matcher's bands).
fn time_operator(op: &str, params: &str, output: PortType, pair: &StereoPair, threads: usize, runs: u32) -> f64 {
    let registry = flow_operators::builtin_registry();
    let params: toml::Table = toml::from_str(params).unwrap();
    let ctx = BuildContext { threads, ..BuildContext::standalone("bench", std::path::Path::new(".")) };
    let NodeImpl::Transform(mut node) = registry.get(op).unwrap().factory.build(&params, &ctx).unwrap() else {
        panic!()
    };
    let msg = Message {
        header: Header { stamp: Timestamp::dataset(0), seq: 0, origin_ns: 0 },
        payload: Payload::Stereo(Arc::new(pair.clone())),
    };
    let mut out = Outputs::detached(&[output]);
    median_ms(runs, || {
        node.process(0, &msg, &mut out).unwrap();
        // Outputs are freed as downstream nodes would free them.
        drop(out.take_captured());
    })
}

/// The gray pair's pixels in `format`, as a camera would deliver the same
/// scene (R = G = B, neutral chroma, a mosaic sampling each pixel).
fn pair_in(pair: &StereoPair, format: PixelFormat) -> StereoPair {
    let convert = |image: &Image| {
        let gray: Vec<u8> = (0..image.height()).flat_map(|y| image.row(y).to_vec()).collect();
        let pixels: Vec<u8> = match format {
            PixelFormat::Bgr8 | PixelFormat::Rgb8 => gray.iter().flat_map(|&g| [g; 3]).collect(),
            PixelFormat::Yuyv => gray.iter().flat_map(|&g| [g, 128]).collect(),
            _ => gray,
        };
        Image::packed(image.width(), image.height(), format, pixels).unwrap()
    };
    StereoPair { left: convert(&pair.left), right: convert(&pair.right), ..pair.clone() }
}

/// An image as an OpenCV Mat of its own.
fn mat(image: &Image) -> opencv::core::Mat {
    use opencv::prelude::MatTraitConst;
    let data: Vec<u8> = image.data().to_vec();
    opencv::core::Mat::new_rows_cols_with_data(image.height() as i32, image.width() as i32, &data)
        .unwrap()
        .try_clone()
        .unwrap()
}

/// This core's peak of 16-bit vector lane operations per second: 512-bit
/// adds, eight independent chains (AVX-512BW only; `None` elsewhere).
fn vector_peak() -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512bw") {
        let rounds: u64 = 50_000_000;
        let started = std::time::Instant::now();
        // SAFETY: the CPU has AVX-512BW; the loop only adds registers it declares clobbered.
        unsafe {
            std::arch::asm!(
                "2:",
                "vpaddw zmm0, zmm0, zmm8", "vpaddw zmm1, zmm1, zmm8", "vpaddw zmm2, zmm2, zmm8", "vpaddw zmm3, zmm3, zmm8",
                "vpaddw zmm4, zmm4, zmm8", "vpaddw zmm5, zmm5, zmm8", "vpaddw zmm6, zmm6, zmm8", "vpaddw zmm7, zmm7, zmm8",
                "dec {n}", "jnz 2b",
                n = inout(reg) rounds => _,
                out("zmm0") _, out("zmm1") _, out("zmm2") _, out("zmm3") _,
                out("zmm4") _, out("zmm5") _, out("zmm6") _, out("zmm7") _, out("zmm8") _,
            );
        }
        return Some((rounds * 8 * 32) as f64 / started.elapsed().as_secs_f64());
    }
    None
}

/// OpenCV alone: StereoBM::compute on Mats made once, output reused.
fn opencv_bm(pair: &StereoPair, block_size: i32) -> impl FnMut() {
    use opencv::calib3d::{StereoBM, StereoMatcherTrait};
    use opencv::core::{CV_8UC1, Mat};
    use opencv::prelude::MatTraitConst;
    let (left, right) = (mat(&pair.left), mat(&pair.right));
    assert_eq!(left.typ(), CV_8UC1);
    let mut bm = StereoBM::create(64, block_size).unwrap();
    let mut disparity = Mat::default();
    move || bm.compute(&left, &right, &mut disparity).unwrap()
}

/// The native matcher alone, on the same pair, output reused.
fn native_bm(pair: &StereoPair, block_size: i32, threads: usize, portable: bool) -> impl FnMut() + '_ {
    use flow_operators::block_match::{BlockMatchParams, BlockMatcher, GrayView};
    use flow_operators::stereo::bm::StereoBm;
    let params = BlockMatchParams { block_size, ..StereoBm::default().block_match_params() };
    let bm = BlockMatcher::new(params, threads).unwrap();
    let mut bm = if portable { bm.portable() } else { bm };
    fn view(image: &Image) -> GrayView<'_> {
        GrayView {
            data: image.data(),
            width: image.width() as usize,
            height: image.height() as usize,
            stride: image.stride(),
        }
    }
    let (left, right) = (view(&pair.left), view(&pair.right));
    let mut disparity = vec![0i16; left.width * left.height];
    move || bm.compute(left, right, &mut disparity).unwrap()
}

/// OpenCV's conversion of both images of a pair in `format` to gray and to
/// BGR (what `stereo.bm`/`vo.stereo` and `rectify` pay per pair), ms.
fn time_conversions(pair: &StereoPair, format: PixelFormat, runs: u32) -> (f64, Option<f64>) {
    use opencv::core::Mat;
    use opencv::imgproc::{
        COLOR_BGR2GRAY, COLOR_BayerRGGB2BGR, COLOR_BayerRGGB2GRAY, COLOR_YUV2BGR_YUY2, COLOR_YUV2GRAY_YUY2,
        cvt_color_def,
    };
    use opencv::prelude::MatTraitConst;
    let (to_gray, to_bgr) = match format {
        PixelFormat::Bgr8 => (COLOR_BGR2GRAY, None),
        PixelFormat::Yuyv => (COLOR_YUV2GRAY_YUY2, Some(COLOR_YUV2BGR_YUY2)),
        PixelFormat::BayerRggb8 => (COLOR_BayerRGGB2GRAY, Some(COLOR_BayerRGGB2BGR)),
        other => panic!("no conversion timed for {other:?}"),
    };
    let input = pair_in(pair, format);
    // 8-bit formats: as many channels as bytes per pixel.
    let mats = [&input.left, &input.right].map(|image| {
        let flat = Mat::from_slice(image.data()).unwrap();
        let channels = image.format().bytes_per_pixel() as i32;
        flat.reshape(channels, image.height() as i32).unwrap().try_clone().unwrap()
    });
    let time = |code: i32| {
        let mut out = Mat::default();
        median_ms(runs, || mats.iter().for_each(|m| cvt_color_def(m, &mut out, code).unwrap()))
    };
    (time(to_gray), to_bgr.map(time))
}

/// OpenCV alone: both images remapped with fixed-point maps made once, outputs reused.
fn time_opencv_remap(pair: &StereoPair, calibration: &std::path::Path, runs: u32) -> f64 {
    use opencv::core::{BORDER_CONSTANT, CV_16SC2, Mat, Scalar, Size};
    use opencv::prelude::MatTraitConst;
    use opencv::{calib3d, imgproc};
    let c = flow_operators::calib::StereoCalibration::read(calibration).unwrap();
    let m = |values: &[f64], rows: i32| Mat::from_slice(values).unwrap().reshape(1, rows).unwrap().try_clone().unwrap();
    let cameras = &c.cameras;
    let size = Size::new(cameras.image_size.0 as i32, cameras.image_size.1 as i32);
    let maps =
        [(&cameras.m1, &cameras.d1, &c.r1, &c.p1), (&cameras.m2, &cameras.d2, &c.r2, &c.p2)].map(|(k, d, r, p)| {
            let (mut map1, mut map2) = (Mat::default(), Mat::default());
            calib3d::init_undistort_rectify_map(
                &m(k, 3),
                &m(d, 1),
                &m(r, 3),
                &m(p, 3),
                size,
                CV_16SC2,
                &mut map1,
                &mut map2,
            )
            .unwrap();
            (map1, map2)
        });
    let images = [mat(&pair.left), mat(&pair.right)];
    let mut outputs = [Mat::default(), Mat::default()];
    median_ms(runs, || {
        for ((image, (map1, map2)), output) in images.iter().zip(&maps).zip(outputs.iter_mut()) {
            imgproc::remap(image, output, map1, map2, imgproc::INTER_LINEAR, BORDER_CONSTANT, Scalar::all(0.0))
                .unwrap();
        }
    })
}

/// A plausible 1280x720 calibration (70° field of view, mild distortion, 12 cm baseline).
fn calibration(dir: &std::path::Path) -> std::path::PathBuf {
    use flow_operators::calib::{Cameras, StereoCalibration};
    let f = 914.0;
    let m = vec![f, 0.0, 640.0, 0.0, f, 360.0, 0.0, 0.0, 1.0];
    let identity = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let p1 = vec![f, 0.0, 640.0, 0.0, 0.0, f, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let mut p2 = p1.clone();
    p2[3] = -f * 0.12;
    let calibration = StereoCalibration {
        cameras: Cameras {
            image_size: (1280, 720),
            m1: m.clone(),
            d1: vec![-0.18, 0.05, 0.0008, -0.0005, 0.0],
            m2: m,
            d2: vec![-0.18, 0.05, 0.0008, -0.0005, 0.0],
            r: identity.clone(),
            t: vec![-0.12, 0.0, 0.0],
        },
        r1: identity.clone(),
        r2: identity,
        p1,
        p2,
        q: vec![1.0, 0.0, 0.0, -640.0, 0.0, 1.0, 0.0, -360.0, 0.0, 0.0, 0.0, f, 0.0, 0.0, 1.0 / 0.12, 0.0],
        accel_bias: None,
        report: Vec::new(),
    };
    let path = dir.join("bench-calibration.yaml");
    calibration.write(&path, &[]).unwrap();
    path
}

fn main() {
    let pair = pair(1280, 720);
    let bm = "num_disparities = 64\nblock_size = 15\n";
    let sgbm = "num_disparities = 64\nblock_size = 5\np1 = 200\np2 = 800\nmode = \"sgbm3way\"\n";
    println!("stereo matching per 1280x720 pair, ms (median of 30)\n");
    println!("{:<22} {:>10} {:>10}", "", "1 thread", "2 threads");
    for block in [15, 21] {
        // OpenCV's, then the native search and the portable one, in turn on
        // the same pair: the speed-up is the median of each round's.
        let mut rows = Vec::new();
        for threads in [1, 2] {
            flow_operators::stereo::set_opencv_threads(threads).unwrap();
            let (mut opencv, mut native) = (opencv_bm(&pair, block), native_bm(&pair, block, threads as usize, false));
            let mut portable = native_bm(&pair, block, threads as usize, true);
            rows.push(interleaved_ms(30, &mut [&mut opencv, &mut native, &mut portable]));
        }
        let column = |i: usize| (rows[0].0[i], rows[1].0[i]);
        let ((opencv_one, opencv_two), (native_one, native_two)) = (column(0), column(1));
        let (portable_one, portable_two) = column(2);
        println!("{:<22} {opencv_one:>10.1} {opencv_two:>10.1}", format!("OpenCV StereoBM {block}"));
        println!("{:<22} {native_one:>10.1} {native_two:>10.1}", format!("native StereoBM {block}"));
        println!("{:<22} {portable_one:>10.1} {portable_two:>10.1}", "  portable search");
        println!("{:<22} {:>9.2}x {:>9.2}x", "  speed-up over OpenCV", rows[0].1[1], rows[1].1[1]);
        println!("{:<22} {:>9.2}x {:>9.2}x", "  portable's", rows[0].1[2], rows[1].1[2]);
        if let (15, Some(peak)) = (block, vector_peak()) {
            // A cost takes at least five lane operations: the entering and
            // leaving rows' differences, the column's update, the window's.
            let costs = (1280 * 720 * 64) as f64 / (native_one / 1e3);
            println!(
                "  {:.1} G costs/s on 1 thread: {:.1}% of this core's {:.0} G 16-bit lane-ops/s at one a cost, {:.0}% at five",
                costs / 1e9,
                100.0 * costs / peak,
                peak / 1e9,
                500.0 * costs / peak
            );
        }
    }
    let dir = std::env::temp_dir();
    let calibration = calibration(&dir);
    flow_operators::stereo::set_opencv_threads(1).unwrap();
    let remap_one = time_opencv_remap(&pair, &calibration, 30);
    flow_operators::stereo::set_opencv_threads(2).unwrap();
    let remap_two = time_opencv_remap(&pair, &calibration, 30);
    println!("{:<22} {remap_one:>10.1} {remap_two:>10.1}", "OpenCV remap alone (2)");
    let rectify = format!("calibration = {:?}\n", calibration.to_str().unwrap());
    let opencv_rectify = format!("{rectify}engine = \"opencv\"\n");
    let opencv_bm = format!("{bm}engine = \"opencv\"\n");
    for (label, op, params, output) in [
        ("rectify", "rectify", rectify.as_str(), PortType::Stereo),
        ("rectify (OpenCV's)", "rectify", opencv_rectify.as_str(), PortType::Stereo),
        ("stereo.bm", "stereo.bm", bm, PortType::Disparity),
        ("stereo.bm (OpenCV's)", "stereo.bm", opencv_bm.as_str(), PortType::Disparity),
        ("stereo.sgbm", "stereo.sgbm", sgbm, PortType::Disparity),
    ] {
        let one = time_operator(op, params, output, &pair, 1, 30);
        let two = time_operator(op, params, output, &pair, 2, 30);
        println!("{label:<22} {one:>10.1} {two:>10.1}");
    }
    println!("\nby pixel format, 1 thread, ms per pair: the operators, and OpenCV's conversions alone\n");
    println!("{:<22} {:>10} {:>10} {:>10} {:>10}", "", "rectify", "stereo.bm", "to gray", "to BGR");
    for format in [PixelFormat::Gray8, PixelFormat::Bgr8, PixelFormat::Yuyv, PixelFormat::BayerRggb8] {
        let input = pair_in(&pair, format);
        let rectify_ms = time_operator("rectify", &rectify, PortType::Stereo, &input, 1, 30);
        let bm_ms = time_operator("stereo.bm", bm, PortType::Disparity, &input, 1, 30);
        let (gray, bgr) = match format {
            PixelFormat::Gray8 => ("-".to_string(), "-".to_string()),
            other => {
                let (gray, bgr) = time_conversions(&pair, other, 30);
                (format!("{gray:.2}"), bgr.map_or("-".into(), |ms| format!("{ms:.2}")))
            }
        };
        let label = format!("{format:?}");
        println!("{label:<22} {rectify_ms:>10.1} {bm_ms:>10.1} {gray:>10} {bgr:>10}");
    }
}
