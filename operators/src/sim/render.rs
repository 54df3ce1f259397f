//! Rendering a camera's view: one exact ray per pixel of the distorted image
//! (the ray table inverts the lens model once), cast against the ground, the
//! boxes and the board, shaded at the pixel's footprint, plus sensor noise.

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::texture::{Material, chessboard, shade};

/// A pinhole camera with OpenCV's radial-tangential distortion.
pub struct Camera {
    /// Image size, px.
    pub width: u32,
    /// Image size, px.
    pub height: u32,
    /// Focal lengths, px.
    pub fx: f64,
    /// Focal lengths, px.
    pub fy: f64,
    /// Principal point, px.
    pub cx: f64,
    /// Principal point, px.
    pub cy: f64,
    /// k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
    /// The unit ray (camera axes) through each pixel's centre, row by row.
    rays: Vec<[f32; 3]>,
}

impl Camera {
    /// A camera; builds its ray table.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64, distortion: [f64; 5]) -> Self {
        let mut camera = Self { width, height, fx, fy, cx, cy, distortion, rays: Vec::new() };
        camera.rays = (0..height)
            .flat_map(|v| (0..width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let (x, y) = camera.undistort((u as f64 - cx) / fx, (v as f64 - cy) / fy);
                let n = (x * x + y * y + 1.0).sqrt();
                [(x / n) as f32, (y / n) as f32, (1.0 / n) as f32]
            })
            .collect();
        camera
    }

    /// Applies the distortion to normalised coordinates.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Inverts [`Camera::distort`] by fixed-point iteration (as OpenCV's undistortPoints).
    fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (dx, dy) = self.distort(x, y);
            x += xd - dx;
            y += yd - dy;
        }
        (x, y)
    }

    /// Pixel of a point in camera axes, if it is in front.
    fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        (p.z > 0.05).then(|| {
            let (x, y) = self.distort(p.x / p.z, p.y / p.z);
            (self.fx * x + self.cx, self.fy * y + self.cy)
        })
    }
}

/// An axis-aligned box in the world.
#[derive(Debug, Clone)]
pub struct SceneBox {
    /// Lower corner (east, north, up), m.
    pub min: Vector3<f64>,
    /// Upper corner, m.
    pub max: Vector3<f64>,
    /// Its material.
    pub material: Material,
    /// Shifts its texture, so boxes of one material differ.
    pub offset: f32,
}

/// The calibration chessboard: a rectangle in its own plane.
#[derive(Debug, Clone, Copy)]
pub struct BoardSurface {
    /// Board to world.
    pub pose: Isometry3<f64>,
    /// Squares across and up.
    pub squares: (u32, u32),
    /// Square side, m.
    pub square_m: f64,
}

/// Everything a camera can see.
pub struct Scene {
    /// The ground's material (the plane z = 0).
    pub ground: Material,
    /// Boxes.
    pub boxes: Vec<SceneBox>,
}

/// How to turn light into pixels.
#[derive(Debug, Clone, Copy)]
pub struct Exposure {
    /// Brightness multiplier.
    pub gain: f64,
    /// Noise, gray levels (1 sigma).
    pub noise: f64,
    /// Seed of this image's noise.
    pub seed: u64,
}

/// What a ray hit first.
enum Hit {
    Sky,
    Ground { t: f32 },
    Box { index: usize, t: f32, axis: usize },
    Board { t: f32, u: f32, v: f32 },
}

fn ray_box(origin: &[f32; 3], inv: &[f32; 3], b: &SceneBox) -> Option<(f32, usize)> {
    let (mut near, mut far, mut axis) = (0.0f32, f32::INFINITY, 0);
    for k in 0..3 {
        let t0 = (b.min[k] as f32 - origin[k]) * inv[k];
        let t1 = (b.max[k] as f32 - origin[k]) * inv[k];
        let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        if lo > near {
            near = lo;
            axis = k;
        }
        far = far.min(hi);
        if near > far {
            return None;
        }
    }
    (near > 0.0).then_some((near, axis))
}

/// Renders the view of `camera` at `pose` (camera to world) as 8-bit gray.
pub fn render(
    camera: &Camera,
    pose: &Isometry3<f64>,
    scene: &Scene,
    board: Option<&BoardSurface>,
    exposure: Exposure,
) -> Vec<u8> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let world_to_camera = pose.inverse();
    // Per row, the boxes whose image (a conservative bounding rectangle)
    // reaches it, nearest first: a ray stops testing once a box is farther
    // than what it already hit.
    let mut rows: Vec<Vec<(f32, usize, usize, usize)>> = vec![Vec::new(); h];
    let eye = pose.translation.vector;
    for (index, b) in scene.boxes.iter().enumerate() {
        let closest =
            Vector3::new(eye.x.clamp(b.min.x, b.max.x), eye.y.clamp(b.min.y, b.max.y), eye.z.clamp(b.min.z, b.max.z));
        let distance = (closest - eye).norm();
        if distance > 150.0 {
            continue;
        }
        // Corners and edge midpoints: a distorted edge may bulge past its corners.
        let samples = (0..27).filter(|i| i % 3 != 1 || i / 3 % 3 != 1 || i / 9 != 1).map(|i| {
            let pick = |k: usize, lo: f64, hi: f64| [lo, (lo + hi) / 2.0, hi][k];
            Vector3::new(
                pick(i % 3, b.min.x, b.max.x),
                pick(i / 3 % 3, b.min.y, b.max.y),
                pick(i / 9, b.min.z, b.max.z),
            )
        });
        let in_camera: Vec<Vector3<f64>> = samples.map(|c| (world_to_camera * Point3::from(c)).coords).collect();
        if in_camera.iter().all(|p| p.z < 0.05) {
            continue;
        }
        let projected: Option<Vec<(f64, f64)>> = in_camera.iter().map(|p| camera.project(p)).collect();
        let (x0, x1, y0, y1) = match projected {
            Some(points) => {
                let margin = 3.0;
                let xs = points.iter().map(|p| p.0);
                let ys = points.iter().map(|p| p.1);
                (
                    xs.clone().fold(f64::MAX, f64::min) - margin,
                    xs.fold(f64::MIN, f64::max) + margin,
                    ys.clone().fold(f64::MAX, f64::min) - margin,
                    ys.fold(f64::MIN, f64::max) + margin,
                )
            }
            // A corner behind the camera: the box may cover anything.
            None => (0.0, w as f64, 0.0, h as f64),
        };
        let (x0, x1) = (x0.max(0.0) as usize, (x1.min(w as f64 - 1.0)).max(0.0) as usize);
        let (y0, y1) = (y0.max(0.0) as usize, (y1.min(h as f64 - 1.0)).max(0.0) as usize);
        if x0 > x1 || y0 > y1 || x0 >= w || y0 >= h {
            continue;
        }
        for row in &mut rows[y0..=y1] {
            row.push((distance as f32, x0, x1, index));
        }
    }
    for row in &mut rows {
        row.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let rotation = pose.rotation.to_rotation_matrix();
    let r = rotation.matrix().map(|v| v as f32);
    let origin = [pose.translation.x as f32, pose.translation.y as f32, pose.translation.z as f32];
    let pixel_angle = (1.0 / camera.fx) as f32;
    let board = board.map(|b| {
        let n = b.pose.rotation * Vector3::z();
        let o = b.pose.translation.vector;
        let to_board = b.pose.inverse();
        (b, n.map(|v| v as f32), o.map(|v| v as f32), to_board)
    });
    let mut rng = ChaCha8Rng::seed_from_u64(exposure.seed);
    let mut image = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let c = camera.rays[y * w + x];
            let d = [
                r[(0, 0)] * c[0] + r[(0, 1)] * c[1] + r[(0, 2)] * c[2],
                r[(1, 0)] * c[0] + r[(1, 1)] * c[1] + r[(1, 2)] * c[2],
                r[(2, 0)] * c[0] + r[(2, 1)] * c[1] + r[(2, 2)] * c[2],
            ];
            let mut hit = if d[2] < -1e-6 { Hit::Ground { t: -origin[2] / d[2] } } else { Hit::Sky };
            let mut nearest = match hit {
                Hit::Ground { t } => t,
                _ => f32::INFINITY,
            };
            let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
            for &(distance, x0, x1, index) in &rows[y] {
                if distance > nearest {
                    break;
                }
                if x < x0 || x > x1 {
                    continue;
                }
                if let Some((t, axis)) = ray_box(&origin, &inv, &scene.boxes[index])
                    && t < nearest
                {
                    nearest = t;
                    hit = Hit::Box { index, t, axis };
                }
            }
            if let Some((b, n, o, to_board)) = &board {
                let denom = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
                if denom.abs() > 1e-6 {
                    let t = (n[0] * (o[0] - origin[0]) + n[1] * (o[1] - origin[1]) + n[2] * (o[2] - origin[2])) / denom;
                    if t > 0.0 && t < nearest {
                        let p = Point3::new(origin[0] + d[0] * t, origin[1] + d[1] * t, origin[2] + d[2] * t)
                            .map(f64::from);
                        let local = to_board * p;
                        // The board: squares plus a white margin of one square around them.
                        let (half_w, half_h) =
                            ((b.squares.0 + 2) as f64 * b.square_m / 2.0, (b.squares.1 + 2) as f64 * b.square_m / 2.0);
                        if local.x.abs() <= half_w && local.y.abs() <= half_h {
                            hit = Hit::Board { t, u: local.x as f32, v: local.y as f32 };
                        }
                    }
                }
            }
            let value = match hit {
                Hit::Sky => 185.0 + 45.0 * d[2].max(0.0),
                Hit::Ground { t } => {
                    let footprint = t * pixel_angle / d[2].abs().max(0.05);
                    shade(scene.ground, origin[0] + d[0] * t, origin[1] + d[1] * t, footprint, 0.0)
                }
                Hit::Box { index, t, axis } => {
                    let b = &scene.boxes[index];
                    let p = [origin[0] + d[0] * t, origin[1] + d[1] * t, origin[2] + d[2] * t];
                    let (u, v) = match axis {
                        0 => (p[1], p[2]),
                        1 => (p[0], p[2]),
                        _ => (p[0], p[1]),
                    };
                    let footprint = t * pixel_angle / d[axis].abs().max(0.05);
                    // Faces turned from the sun are darker.
                    let light = [0.85, 1.0, 1.1][axis];
                    light * shade(b.material, u, v, footprint, b.offset)
                }
                Hit::Board { t, u, v } => {
                    let (b, n, ..) = board.as_ref().expect("a board was hit");
                    let cos = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).abs().max(0.05);
                    let footprint = t * pixel_angle / cos;
                    let (half_w, half_h) =
                        (b.squares.0 as f32 * b.square_m as f32 / 2.0, b.squares.1 as f32 * b.square_m as f32 / 2.0);
                    if u.abs() < half_w && v.abs() < half_h {
                        chessboard(u + half_w, v + half_h, b.square_m as f32, footprint)
                    } else {
                        225.0
                    }
                }
            };
            let noise =
                (rng.random::<f32>() + rng.random::<f32>() + rng.random::<f32>() - 1.5) * 2.0 * exposure.noise as f32;
            image[y * w + x] = (value * exposure.gain as f32 + noise).clamp(0.0, 255.0) as u8;
        }
    }
    image
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distortion_round_trips_through_the_ray_table() {
        let camera = Camera::new(64, 48, 50.0, 50.0, 32.0, 24.0, [-0.2, 0.05, 0.001, -0.001, 0.0]);
        for (u, v) in [(0u32, 0u32), (63, 47), (10, 40)] {
            let ray = camera.rays[(v * 64 + u) as usize];
            let p = Vector3::new(ray[0] as f64, ray[1] as f64, ray[2] as f64);
            let (pu, pv) = camera.project(&p).unwrap();
            assert!((pu - u as f64).abs() < 1e-3 && (pv - v as f64).abs() < 1e-3, "({u},{v}) → ({pu},{pv})");
        }
    }
}
