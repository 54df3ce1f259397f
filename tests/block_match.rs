//! The native StereoBM against OpenCV's, pixel for pixel: real pairs
//! (Middlebury, KITTI, Aloe), simulated ones, at several sizes and parameter
//! sets. One differing pixel fails.

mod common;

use std::path::{Path, PathBuf};

use flow_operators::block_match::{BlockMatchError, BlockMatchParams, BlockMatcher, GrayView, PreFilter};
use flow_operators::stereo::bm::StereoBm;
use opencv::calib3d::{StereoBM, StereoBMTrait, StereoMatcherTrait};
use opencv::core::{Mat, Rect, Size};
use opencv::prelude::*;

/// A gray image: pixels, width, height.
#[derive(Clone)]
struct Gray {
    pixels: Vec<u8>,
    width: usize,
    height: usize,
}

impl Gray {
    fn open(path: &Path) -> Gray {
        let image = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).into_luma8();
        let (w, h) = image.dimensions();
        Gray { pixels: image.into_raw(), width: w as usize, height: h as usize }
    }

    fn view(&self) -> GrayView<'_> {
        GrayView { data: &self.pixels, width: self.width, height: self.height, stride: self.width }
    }

    fn mat(&self) -> Mat {
        Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, &self.pixels).unwrap().try_clone().unwrap()
    }

    /// Resized by OpenCV (area interpolation), as a camera at another resolution would see the scene.
    fn resized(&self, width: usize, height: usize) -> Gray {
        let mut out = Mat::default();
        let size = Size::new(width as i32, height as i32);
        opencv::imgproc::resize(&self.mat(), &mut out, size, 0.0, 0.0, opencv::imgproc::INTER_AREA).unwrap();
        Gray { pixels: out.data_bytes().unwrap().to_vec(), width, height }
    }
}

fn data_dir() -> PathBuf {
    std::env::var_os("FLOW_DATA").map(PathBuf::from).unwrap_or_else(|| common::root().join("../shared/data"))
}

/// Every pair the test has: name, left, right.
fn pairs() -> Vec<(String, Gray, Gray)> {
    let mut pairs = Vec::new();
    let data = data_dir();
    let middlebury = data.join("middlebury");
    for (scene, l, r) in
        [("tsukuba", "im3.png", "im4.png"), ("venus", "im2.png", "im6.png"), ("cones", "im2.png", "im6.png")]
    {
        let dir = middlebury.join(scene);
        if dir.is_dir() {
            pairs.push((scene.to_string(), Gray::open(&dir.join(l)), Gray::open(&dir.join(r))));
        } else {
            eprintln!("skipped {scene}: {} is absent", dir.display());
        }
    }
    let kitti = data.join("kitti06_0-50");
    for frame in ["000000", "000037"] {
        let (l, r) = (kitti.join(format!("image_l/{frame}.png")), kitti.join(format!("image_r/{frame}.png")));
        if l.is_file() {
            pairs.push((format!("kitti {frame}"), Gray::open(&l), Gray::open(&r)));
        } else {
            eprintln!("skipped KITTI: {} is absent", l.display());
        }
    }
    let aloe = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if aloe.join("aloeL.jpg").is_file() {
        pairs.push(("aloe".into(), Gray::open(&aloe.join("aloeL.jpg")), Gray::open(&aloe.join("aloeR.jpg"))));
    } else {
        eprintln!("skipped Aloe: install Debian's opencv-doc");
    }
    pairs.push(simulated(640, 360));
    pairs
}

/// A textured scene with a slanted plane: disparity 8 px at the top to 40 at the bottom, plus noise.
fn simulated(width: usize, height: usize) -> (String, Gray, Gray) {
    let texture = |x: f64, y: usize| {
        let xi = x.floor() as i64;
        let h = |x: i64| ((x.wrapping_mul(2654435761) ^ (y as i64).wrapping_mul(40503)) >> 5) as u8 as f64;
        let t = x - x.floor();
        h(xi) * (1.0 - t) + h(xi + 1) * t
    };
    let mut left = Vec::with_capacity(width * height);
    let mut right = Vec::with_capacity(width * height);
    for y in 0..height {
        let shift = 8.0 + 32.0 * y as f64 / height as f64;
        for x in 0..width {
            let noise = ((x * 7 + y * 13) % 5) as f64;
            left.push((texture(x as f64 / 3.0, y / 3) * 0.9 + noise) as u8);
            right.push((texture((x as f64 + shift) / 3.0, y / 3) * 0.9 + noise) as u8);
        }
    }
    ("simulated".into(), Gray { pixels: left, width, height }, Gray { pixels: right, width, height })
}

fn opencv_bm(p: &BlockMatchParams, left: &Gray, right: &Gray) -> Vec<i16> {
    let rect = |r: [i32; 4]| Rect::new(r[0], r[1], r[2], r[3]);
    let mut bm = StereoBM::create(p.num_disparities, p.block_size).unwrap();
    bm.set_min_disparity(p.min_disparity).unwrap();
    bm.set_pre_filter_type(match p.pre_filter {
        PreFilter::NormalizedResponse => opencv::calib3d::StereoBM_PREFILTER_NORMALIZED_RESPONSE,
        PreFilter::Xsobel => opencv::calib3d::StereoBM_PREFILTER_XSOBEL,
    })
    .unwrap();
    bm.set_pre_filter_size(p.pre_filter_size).unwrap();
    bm.set_pre_filter_cap(p.pre_filter_cap).unwrap();
    bm.set_texture_threshold(p.texture_threshold).unwrap();
    bm.set_uniqueness_ratio(p.uniqueness_ratio).unwrap();
    bm.set_speckle_window_size(p.speckle_window_size).unwrap();
    bm.set_speckle_range(p.speckle_range).unwrap();
    bm.set_roi1(rect(p.roi1)).unwrap();
    bm.set_roi2(rect(p.roi2)).unwrap();
    let mut out = Mat::default();
    bm.compute(&left.mat(), &right.mat(), &mut out).unwrap();
    assert_eq!(out.typ(), opencv::core::CV_16SC1);
    out.data_typed::<i16>().unwrap().to_vec()
}

/// The parameter sets: OpenCV's defaults, then each parameter moved alone.
fn parameter_sets(width: usize, height: usize) -> Vec<(String, BlockMatchParams)> {
    let base = usual();
    let mut sets = vec![("defaults".to_string(), base.clone())];
    let mut add = |name: &str, p: BlockMatchParams| sets.push((name.to_string(), p));
    add("block 5", BlockMatchParams { block_size: 5, ..base.clone() });
    add("block 9, 16 disparities", BlockMatchParams { block_size: 9, num_disparities: 16, ..base.clone() });
    add("block 15, 128 disparities", BlockMatchParams { block_size: 15, num_disparities: 128, ..base.clone() });
    // The AVX-512 search's widest (four registers of disparities), and one with padding in its second.
    add("block 11, 256 disparities", BlockMatchParams { block_size: 11, num_disparities: 256, ..base.clone() });
    add("min disparity 3, 80 disparities", BlockMatchParams { min_disparity: 3, num_disparities: 80, ..base.clone() });
    add("block 31 (32-bit sums)", BlockMatchParams { block_size: 31, ..base.clone() });
    add("cap 63 (32-bit sums)", BlockMatchParams { pre_filter_cap: 63, block_size: 23, ..base.clone() });
    add("cap 9", BlockMatchParams { pre_filter_cap: 9, ..base.clone() });
    add("min disparity 5", BlockMatchParams { min_disparity: 5, num_disparities: 48, ..base.clone() });
    add("min disparity -12", BlockMatchParams { min_disparity: -12, num_disparities: 32, ..base.clone() });
    add(
        "normalised response 9",
        BlockMatchParams { pre_filter: PreFilter::NormalizedResponse, block_size: 15, ..base.clone() },
    );
    add(
        "normalised response 21",
        BlockMatchParams { pre_filter: PreFilter::NormalizedResponse, pre_filter_size: 21, ..base.clone() },
    );
    add("no texture threshold", BlockMatchParams { texture_threshold: 0, ..base.clone() });
    add("texture 300", BlockMatchParams { texture_threshold: 300, block_size: 11, ..base.clone() });
    add("no uniqueness", BlockMatchParams { uniqueness_ratio: 0, ..base.clone() });
    add("uniqueness 40", BlockMatchParams { uniqueness_ratio: 40, block_size: 7, ..base.clone() });
    add(
        "speckles 100/32",
        BlockMatchParams { speckle_window_size: 100, speckle_range: 32, block_size: 9, ..base.clone() },
    );
    let (w, h) = (width as i32, height as i32);
    add(
        "rectification ROIs",
        BlockMatchParams { roi1: [7, 11, w - 30, h - 20], roi2: [2, 5, w - 9, h - 16], block_size: 11, ..base.clone() },
    );
    sets.retain(|(_, p)| (p.block_size as usize) < width.min(height));
    sets
}

#[test]
fn native_block_matching_equals_opencvs_on_every_pixel() {
    let mut compared = 0;
    let mut failures = Vec::new();
    for (name, left, right) in pairs() {
        let mut sizes = vec![(left.width, left.height)];
        // Odd sizes too: the prefilter and the bands have edge cases there.
        sizes.push(((left.width * 3 / 4) | 1, (left.height * 3 / 4) | 1));
        for (width, height) in sizes {
            let (l, r) = if (width, height) == (left.width, left.height) {
                (left.clone(), right.clone())
            } else {
                (left.resized(width, height), right.resized(width, height))
            };
            for (set, params) in parameter_sets(width, height) {
                let expected = opencv_bm(&params, &l, &r);
                // The fastest search this CPU runs, on one thread and in bands, and the portable one.
                for (threads, portable) in [(1, false), (3, false), (1, true)] {
                    let bm = BlockMatcher::new(params.clone(), threads).unwrap();
                    let mut bm = if portable { bm.portable() } else { bm };
                    let mut got = vec![0i16; width * height];
                    bm.compute(l.view(), r.view(), &mut got).unwrap();
                    // With a positive minimum, OpenCV 4.6's search runs `min_disparity` columns
                    // past each row's end and writes into the next row's first columns, which
                    // its valid region excludes; there the native map must be invalid.
                    let overrun = params.min_disparity.max(0) as usize;
                    let spilled = (0..width * height).filter(|&i| i % width < overrun);
                    assert!(spilled.clone().all(|i| got[i] == params.invalid()), "{name} {set}: left columns");
                    let mut expected = expected.clone();
                    spilled.for_each(|i| expected[i] = params.invalid());
                    let differing = got.iter().zip(&expected).filter(|(a, b)| a != b).count();
                    compared += 1;
                    if differing > 0 {
                        let first = got.iter().zip(&expected).position(|(a, b)| a != b).unwrap();
                        failures.push(format!(
                            "{name} {width}x{height} {set}, {threads} threads{}: {differing} pixels differ, first at ({}, {}): {} against OpenCV's {}",
                            if portable { ", portable" } else { "" },
                            first % width,
                            first / width,
                            got[first],
                            expected[first]
                        ));
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "{} of {compared} maps differ:\n{}", failures.len(), failures.join("\n"));
    eprintln!("{compared} disparity maps equal OpenCV's pixel for pixel");
}

/// `stereo.bm` through the operator with `engine` set to each.
fn operator_map(engine: &str, left: &Gray, right: &Gray) -> (Vec<u8>, f32) {
    use flow_engine::payload::{Image, PixelFormat, StereoPair};
    use flow_engine::{BuildContext, Header, Message, NodeImpl, Outputs, Payload, PortType, Timestamp};
    let registry = flow_operators::builtin_registry();
    let params: toml::Table = toml::from_str(&format!(
        "num_disparities = 64\nblock_size = 15\nspeckle_window_size = 50\nspeckle_range = 16\nengine = \"{engine}\"\nthreads = 2\n"
    ))
    .unwrap();
    let ctx = BuildContext::standalone("test", Path::new("."));
    let NodeImpl::Transform(mut node) = registry.get("stereo.bm").unwrap().factory.build(&params, &ctx).unwrap() else {
        panic!("stereo.bm is a transform")
    };
    let image =
        |g: &Gray| Image::packed(g.width as u32, g.height as u32, PixelFormat::Gray8, g.pixels.clone()).unwrap();
    let pair = StereoPair { left: image(left), right: image(right), skew_ns: Some(0), geometry: None };
    let msg = Message {
        header: Header { stamp: Timestamp::dataset(0), seq: 0, origin_ns: 0 },
        payload: Payload::Stereo(std::sync::Arc::new(pair)),
    };
    let mut out = Outputs::detached(&[PortType::Disparity]);
    node.process(0, &msg, &mut out).unwrap();
    let Payload::Disparity(d) = &out.captured()[0].1.payload else { panic!("a disparity") };
    (d.map.data().to_vec(), d.density)
}

#[test]
fn the_operator_gives_the_same_map_and_density_with_either_engine() {
    let (_, left, right) = simulated(640, 360);
    let (native, native_density) = operator_map("native", &left, &right);
    let (opencv, opencv_density) = operator_map("opencv", &left, &right);
    assert!(native == opencv, "the maps differ");
    assert_eq!(native_density, opencv_density);
    // Not an empty map compared with an empty map.
    assert!(native_density > 10.0, "the textured plane is matched in part, got {native_density}%");
}

#[test]
fn the_native_engine_refuses_the_left_right_check_and_names_the_way_out() {
    let registry = flow_operators::builtin_registry();
    let ctx = flow_engine::BuildContext::standalone("test", Path::new("."));
    let build = |params: &str| {
        let params: toml::Table = toml::from_str(params).unwrap();
        registry.get("stereo.bm").unwrap().factory.build(&params, &ctx).err().map(|e| e.to_string())
    };
    let refused = build("disp12_max_diff = 1").expect("refused");
    assert!(refused.contains("left-right check") && refused.contains("engine = \"opencv\""), "{refused}");
    assert!(build("disp12_max_diff = 1\nengine = \"opencv\"").is_none());
    let capped = build("pre_filter_cap = 64").expect("refused");
    assert!(capped.contains("`pre_filter_cap` must be within 1..=63"), "{capped}");
    assert!(build("threads = 65").expect("refused").contains("`threads` must be at most 64"));
}

/// OpenCV's defaults, as `stereo.bm` has them.
fn usual() -> BlockMatchParams {
    StereoBm::default().block_match_params()
}

#[test]
fn parameters_out_of_range_name_themselves() {
    let bad = |p: BlockMatchParams| p.check().unwrap_err().to_string();
    assert!(bad(BlockMatchParams { block_size: 4, ..usual() }).contains("`block_size`"));
    assert!(bad(BlockMatchParams { num_disparities: 40, ..usual() }).contains("multiple of 16"));
    assert!(bad(BlockMatchParams { pre_filter_cap: 64, ..usual() }).contains("`pre_filter_cap`"));
    assert!(bad(BlockMatchParams { uniqueness_ratio: -1, ..usual() }).contains("`uniqueness_ratio`"));
}

#[test]
fn the_searched_region_is_opencvs_valid_roi() {
    let p = usual();
    // getValidDisparityROI: x from 63 + 10, to width − 10; y from 10 to height − 10.
    assert_eq!(p.searched(640, 480), Some((73..630, 10..470)));
    let narrow = BlockMatchParams { roi1: [5, 20, 600, 400], ..p.clone() };
    assert_eq!(narrow.searched(640, 480), Some((73..595, 30..410)));
    assert_eq!(p.searched(80, 480), None);
}

#[test]
fn images_that_do_not_fit_are_refused() {
    let mut bm = BlockMatcher::new(usual(), 1).unwrap();
    let pixels = vec![0u8; 100 * 50];
    let view = GrayView { data: &pixels, width: 100, height: 50, stride: 100 };
    let short = GrayView { data: &pixels[..4000], ..view };
    let mut out = vec![0i16; 100 * 50];
    assert!(matches!(bm.compute(view, short, &mut out), Err(BlockMatchError::Images(_))));
    let tall = GrayView { data: &pixels, width: 20, height: 250, stride: 20 };
    assert!(matches!(bm.compute(tall, tall, &mut out), Err(BlockMatchError::BlockTooLarge { .. })));
}
