//! `test.cameras`: two simulated free-running cameras behind the same
//! capture rig as `v4l2.stereo`, with the faults real ones have: timestamp
//! jitter, delivery latency, a phase offset and clock drift between the
//! cameras, dropped frames, and a camera that is unplugged mid-run; or one
//! simulated stereo module that delivers both views in each frame.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use flow_engine::message::engine_now_ns;
use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec};
use opencv::core::{Mat, Vector, VectorToVec};
use opencv::imgcodecs::imencode_def;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::rig::{CaptureRig, OnSkew, RigConfig};
use super::{Camera, CaptureError, FrameFormat, RawFrame};
use crate::layout::Layout;

/// Two simulated cameras: the capture, decoding and pairing of
/// `v4l2.stereo` without the hardware, for tests and for trying a live graph.
/// They film a textured wall that sways left and right; the right camera
/// sees it shifted by `disparity_px`. Each camera fires on its own clock;
/// with a `layout`, one camera delivers both views in each frame.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TestCameras {
    /// Width of each view, px.
    #[schemars(range(min = 16, max = 4096))]
    pub width: u32,
    /// Height of each view, px.
    #[schemars(range(min = 16, max = 4096))]
    pub height: u32,
    /// `separate` cameras, or one camera whose frames hold both views `side-by-side` or `top-bottom`.
    pub layout: Layout,
    /// Frames per second of each camera.
    #[schemars(range(min = 1.0, max = 240.0))]
    pub fps: f64,
    /// What the cameras deliver.
    pub format: FrameFormat,
    /// Decode to BGR instead of gray.
    pub color: bool,
    /// When the right camera fires after the left one, ms.
    pub offset_ms: f64,
    /// The right camera's clock runs this much faster, parts per million (the phase drifts).
    pub drift_ppm: f64,
    /// Capture-time jitter, ± ms.
    #[schemars(range(min = 0.0, max = 100.0))]
    pub jitter_ms: f64,
    /// Frames reach the host up to this long after capture (random), ms.
    #[schemars(range(min = 0.0, max = 1000.0))]
    pub latency_ms: f64,
    /// The left camera's driver loses every n-th frame; 0: none.
    pub left_drop_every: u64,
    /// The right camera's driver loses every n-th frame; 0: none.
    pub right_drop_every: u64,
    /// The right camera is unplugged after this many seconds; 0: never.
    #[schemars(range(min = 0.0))]
    pub unplug_after_s: f64,
    /// The cameras stop after this many seconds; 0: when the run is stopped.
    #[schemars(range(min = 0.0))]
    pub duration_s: f64,
    /// Right-left disparity of the wall, px.
    #[schemars(range(min = 0.0, max = 256.0))]
    pub disparity_px: u32,
    /// Pairs whose cameras fired further apart are over the limit, ms.
    #[schemars(range(min = 0.0))]
    pub max_skew_ms: f64,
    /// What happens to pairs over the limit.
    pub on_skew: OnSkew,
    /// Seed of the wall's texture and the jitter.
    pub seed: u64,
}

impl Default for TestCameras {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            layout: Layout::Separate,
            fps: 30.0,
            format: FrameFormat::Mjpeg,
            color: false,
            offset_ms: 7.0,
            drift_ppm: 0.0,
            jitter_ms: 1.0,
            latency_ms: 8.0,
            left_drop_every: 0,
            right_drop_every: 0,
            unplug_after_s: 0.0,
            duration_s: 0.0,
            disparity_px: 12,
            max_skew_ms: 11.0,
            on_skew: OnSkew::Drop,
            seed: 1,
        }
    }
}

impl BuiltinOperator for TestCameras {
    const NAME: &'static str = "test.cameras";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        super::rig::outputs()
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let wall = Arc::new(Wall::new(self.width + SWAY_PX * 2 + self.disparity_px, self.height, self.seed));
        let epoch = Arc::new(OnceLock::new());
        let camera = |name: &str, offset_ms: f64, rate: f64, drop_every: u64, unplug_after_s: f64, shift: u32| {
            Box::new(FakeCamera {
                name: name.into(),
                config: self.clone(),
                wall: wall.clone(),
                epoch: epoch.clone(),
                offset_ns: (offset_ms * 1e6) as i64,
                period_ns: 1e9 / self.fps / rate,
                drop_every,
                unplug_after_ns: (unplug_after_s * 1e9) as i64,
                shift,
                right_shift: self.disparity_px,
                index: 0,
                pending: None,
                rng: ChaCha8Rng::seed_from_u64(self.seed ^ shift as u64),
            }) as Box<dyn Camera>
        };
        let config = RigConfig {
            fps: self.fps,
            max_skew_ns: (self.max_skew_ms * 1e6) as i64,
            on_skew: self.on_skew,
            color: self.color,
            timeout: Duration::from_secs(2),
        };
        if self.layout != Layout::Separate {
            let stereo = camera("fake-stereo", 0.0, 1.0, self.left_drop_every, self.unplug_after_s, 0);
            return Ok(NodeImpl::Source(Box::new(CaptureRig::one_device(stereo, self.layout, config))));
        }
        let left = camera("fake-left", 0.0, 1.0, self.left_drop_every, 0.0, 0);
        let right = camera(
            "fake-right",
            self.offset_ms,
            1.0 + self.drift_ppm * 1e-6,
            self.right_drop_every,
            self.unplug_after_s,
            self.disparity_px,
        );
        Ok(NodeImpl::Source(Box::new(CaptureRig::new(left, right, config))))
    }
}

/// How far the wall sways either way, px.
const SWAY_PX: u32 = 24;

/// The textured wall both cameras film.
struct Wall {
    width: u32,
    height: u32,
    pixels: Vec<u8>,
}

impl Wall {
    /// Blobs of random gray on a 4 px grid, smoothly interpolated, plus fine noise: enough texture for block matching.
    fn new(width: u32, height: u32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cell = 4u32;
        let (gw, gh) = (width / cell + 2, height / cell + 2);
        let grid: Vec<f32> = (0..gw * gh).map(|_| rng.random::<f32>() * 255.0).collect();
        let at = |x: u32, y: u32| grid[(y * gw + x) as usize];
        let mut pixels = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            for x in 0..width {
                let (cx, cy) = (x / cell, y / cell);
                let (fx, fy) = ((x % cell) as f32 / cell as f32, (y % cell) as f32 / cell as f32);
                let top = at(cx, cy) * (1.0 - fx) + at(cx + 1, cy) * fx;
                let bottom = at(cx, cy + 1) * (1.0 - fx) + at(cx + 1, cy + 1) * fx;
                let noise = rng.random::<f32>() * 16.0 - 8.0;
                pixels.push((top * (1.0 - fy) + bottom * fy + noise).clamp(0.0, 255.0) as u8);
            }
        }
        Self { width, height, pixels }
    }

    /// What a camera `shift` px to the right sees at `t_s`: the wall sways ±SWAY_PX over 4 s.
    fn view(&self, width: u32, t_s: f64, shift: u32) -> Vec<u8> {
        let sway = (SWAY_PX as f64 * (1.0 + (t_s * std::f64::consts::TAU / 4.0).sin())).round() as u32;
        let x0 = (sway + shift) as usize;
        (0..self.height as usize)
            .flat_map(|y| &self.pixels[y * self.width as usize + x0..y * self.width as usize + x0 + width as usize])
            .copied()
            .collect()
    }
}

/// One simulated camera.
struct FakeCamera {
    name: String,
    config: TestCameras,
    wall: Arc<Wall>,
    /// Engine time of both cameras' frame 0, set by whichever starts first.
    epoch: Arc<OnceLock<i64>>,
    offset_ns: i64,
    period_ns: f64,
    drop_every: u64,
    unplug_after_ns: i64,
    shift: u32,
    /// The right view's shift, for a camera that films both views.
    right_shift: u32,
    index: u64,
    /// The next frame's capture and arrival times, once drawn.
    pending: Option<(i64, i64)>,
    rng: ChaCha8Rng,
}

impl FakeCamera {
    /// The frame this camera takes at `t_s`: its view, or both views as its layout puts them; with its size.
    fn frame(&self, t_s: f64) -> (Vec<u8>, u32, u32) {
        let (width, height) = (self.config.width, self.config.height);
        let view = |shift| self.wall.view(width, t_s, shift);
        match self.config.layout {
            Layout::Separate => (view(self.shift), width, height),
            Layout::SideBySide => {
                let (left, right) = (view(0), view(self.right_shift));
                let rows = left.chunks(width as usize).zip(right.chunks(width as usize));
                (rows.flat_map(|(l, r)| l.iter().chain(r).copied()).collect(), width * 2, height)
            }
            Layout::TopBottom => ([view(0), view(self.right_shift)].concat(), width, height * 2),
        }
    }

    fn encode(&self, gray: Vec<u8>, width: u32, height: u32) -> Result<(Vec<u8>, usize), CaptureError> {
        match self.config.format {
            FrameFormat::Grey => Ok((gray, width as usize)),
            FrameFormat::Yuyv => Ok((gray.iter().flat_map(|&y| [y, 128]).collect(), width as usize * 2)),
            FrameFormat::Mjpeg => {
                let mat = Mat::new_rows_cols_with_data(height as i32, width as i32, &gray)
                    .map_err(|e| CaptureError::Gone(e.to_string()))?;
                let mut jpeg = Vector::<u8>::new();
                imencode_def(".jpg", &mat, &mut jpeg).map_err(|e| CaptureError::Gone(e.to_string()))?;
                Ok((jpeg.to_vec(), 0))
            }
        }
    }
}

impl Camera for FakeCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self) -> Result<RawFrame, CaptureError> {
        let epoch = *self.epoch.get_or_init(|| engine_now_ns() as i64 + 50_000_000);
        loop {
            let sequence = self.index;
            let (stamp_ns, arrival) = *self.pending.get_or_insert_with(|| {
                let nominal = epoch + self.offset_ns + (sequence as f64 * self.period_ns) as i64;
                let stamp = nominal + ((self.rng.random::<f64>() * 2.0 - 1.0) * self.config.jitter_ms * 1e6) as i64;
                (stamp, stamp + (self.rng.random::<f64>() * self.config.latency_ms * 1e6) as i64)
            });
            let since_epoch = stamp_ns - epoch;
            if self.config.duration_s > 0.0 && since_epoch as f64 > self.config.duration_s * 1e9 {
                return Err(CaptureError::Ended);
            }
            if self.unplug_after_ns > 0 && since_epoch > self.unplug_after_ns {
                return Err(CaptureError::Gone("No such device (os error 19)".into()));
            }
            let wait_ns = arrival - engine_now_ns() as i64;
            if wait_ns > 100_000_000 {
                std::thread::sleep(Duration::from_millis(100));
                return Err(CaptureError::Timeout(Duration::from_millis(100)));
            }
            if wait_ns > 0 {
                std::thread::sleep(Duration::from_nanos(wait_ns as u64));
            }
            self.index += 1;
            self.pending = None;
            if self.drop_every > 0 && (sequence + 1).is_multiple_of(self.drop_every) {
                continue;
            }
            let (gray, width, height) = self.frame(since_epoch as f64 / 1e9);
            let (data, stride) = self.encode(gray, width, height)?;
            return Ok(RawFrame { stamp_ns, sequence, width, height, stride, format: self.config.format, data });
        }
    }
}
