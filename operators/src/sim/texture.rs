//! Surface materials: procedural gray textures with mip pyramids, sampled
//! with trilinear filtering at each pixel's footprint, so surfaces show fine
//! grain up close and never alias (shimmer) far away.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

/// Texels per side of a material's tile (a power of two).
const TILE: usize = 1024;

/// What a surface is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Material {
    /// Fine-grained road surface.
    Asphalt,
    /// Streaky lawn.
    Grass,
    /// Brick walls.
    Brick,
    /// Leafy bushes, high contrast.
    Foliage,
    /// Car bodies: smooth panels and dark windows.
    Car,
    /// Concrete and plaster.
    Concrete,
}

impl Material {
    const ALL: [Material; 6] =
        [Material::Asphalt, Material::Grass, Material::Brick, Material::Foliage, Material::Car, Material::Concrete];

    /// Size of one texel on the surface, m.
    fn texel_m(self) -> f32 {
        match self {
            Material::Asphalt => 0.006,
            Material::Grass => 0.008,
            Material::Brick => 0.005,
            Material::Foliage => 0.004,
            Material::Car => 0.006,
            Material::Concrete => 0.007,
        }
    }
}

/// A texture and its mip levels (level 0 is `TILE` texels wide).
struct Pyramid(Vec<Vec<f32>>);

/// Integer hash → [0, 1).
fn hash(x: i32, y: i32, seed: u32) -> f32 {
    let mut h =
        (x as u32).wrapping_mul(0x27d4_eb2d) ^ (y as u32).wrapping_mul(0x1656_67b1) ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 13;
    h = h.wrapping_mul(0xc2b2_ae35);
    h ^= h >> 16;
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Smooth value noise on a lattice of `period` texels that wraps every `TILE` texels.
fn value_noise(x: f32, y: f32, period: f32, seed: u32) -> f32 {
    let cells = (TILE as f32 / period) as i32;
    let (gx, gy) = (x / period, y / period);
    let (x0, y0) = (gx.floor() as i32, gy.floor() as i32);
    let (fx, fy) = (gx - x0 as f32, gy - y0 as f32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let at = |i: i32, j: i32| hash(i.rem_euclid(cells), j.rem_euclid(cells), seed);
    let top = at(x0, y0) + (at(x0 + 1, y0) - at(x0, y0)) * s(fx);
    let bottom = at(x0, y0 + 1) + (at(x0 + 1, y0 + 1) - at(x0, y0 + 1)) * s(fx);
    top + (bottom - top) * s(fy)
}

/// Fractal noise: octaves from `largest` texels down to 2, in [0, 1].
fn fbm(x: f32, y: f32, largest: f32, seed: u32, gain: f32) -> f32 {
    let (mut sum, mut norm, mut amplitude, mut period) = (0.0, 0.0, 1.0, largest);
    let mut octave = 0;
    while period >= 2.0 {
        sum += amplitude * value_noise(x, y, period, seed.wrapping_add(octave));
        norm += amplitude;
        amplitude *= gain;
        period /= 2.0;
        octave += 1;
    }
    sum / norm
}

/// Level 0 of a material's tile: brightness 0..255 per texel.
fn generate(material: Material) -> Vec<f32> {
    let seed = material as u32 * 7919 + 17;
    let mut texels = vec![0.0f32; TILE * TILE];
    for (i, t) in texels.iter_mut().enumerate() {
        let (x, y) = ((i % TILE) as f32, (i / TILE) as f32);
        let grain = hash(x as i32, y as i32, seed ^ 0xabc);
        *t = match material {
            Material::Asphalt => {
                let base = fbm(x, y, 128.0, seed, 0.6);
                let speck = if grain > 0.985 { 60.0 } else { 0.0 };
                70.0 + 90.0 * base + 25.0 * grain + speck
            }
            Material::Grass => {
                // Blades: noise stretched along one axis.
                let blades = fbm(x * 4.0, y * 0.5, 64.0, seed, 0.7);
                60.0 + 110.0 * blades + 20.0 * fbm(x, y, 256.0, seed ^ 9, 0.5)
            }
            Material::Brick => {
                let (bw, bh, mortar) = (48.0, 14.0, 2.0);
                let row = (y / bh).floor();
                let shifted = x + if row as i32 % 2 == 0 { 0.0 } else { bw / 2.0 };
                let col = (shifted / bw).floor();
                let in_mortar = y - row * bh < mortar || shifted - col * bw < mortar;
                if in_mortar {
                    175.0 + 30.0 * grain
                } else {
                    let brick = hash(col as i32, row as i32, seed);
                    60.0 + 70.0 * brick + 45.0 * fbm(x, y, 32.0, seed ^ 3, 0.6)
                }
            }
            Material::Foliage => {
                let leaves = fbm(x, y, 32.0, seed, 0.8);
                let shade = fbm(x, y, 256.0, seed ^ 5, 0.5);
                (20.0 + 230.0 * ((leaves - 0.5) * 2.2 + 0.5).clamp(0.0, 1.0)) * (0.5 + 0.6 * shade)
            }
            Material::Car => {
                let panel = hash((x / 200.0) as i32, (y / 120.0) as i32, seed);
                let (px, py) = (x % 200.0, y % 120.0);
                let seam = px < 2.0 || py < 2.0;
                let window = py > 10.0 && py < 50.0 && px > 20.0 && px < 180.0;
                if seam {
                    30.0
                } else if window {
                    35.0 + 40.0 * fbm(x, y, 64.0, seed ^ 7, 0.5)
                } else {
                    110.0 + 80.0 * panel + 20.0 * fbm(x, y, 128.0, seed ^ 11, 0.5)
                }
            }
            Material::Concrete => 120.0 + 70.0 * fbm(x, y, 256.0, seed, 0.55) + 30.0 * grain,
        };
    }
    texels
}

impl Pyramid {
    fn new(level0: Vec<f32>) -> Self {
        let mut levels = vec![level0];
        let mut size = TILE;
        while size > 1 {
            let prev = levels.last().expect("level 0");
            let half = size / 2;
            let next = (0..half * half)
                .map(|i| {
                    let (x, y) = (2 * (i % half), 2 * (i / half));
                    (prev[y * size + x]
                        + prev[y * size + x + 1]
                        + prev[(y + 1) * size + x]
                        + prev[(y + 1) * size + x + 1])
                        / 4.0
                })
                .collect();
            levels.push(next);
            size = half;
        }
        Self(levels)
    }

    /// Bilinear sample of level `level` at texel coordinates of level 0.
    fn bilinear(&self, level: usize, x: f32, y: f32) -> f32 {
        let size = TILE >> level;
        let scale = 1.0 / (1 << level) as f32;
        let (fx, fy) = (x * scale - 0.5, y * scale - 0.5);
        let (x0, y0) = (floor(fx), floor(fy));
        let (tx, ty) = (fx - x0, fy - y0);
        let mask = size as i64 - 1;
        let at = |i: i64, j: i64| self.0[level][((j & mask) as usize) * size + (i & mask) as usize];
        let (i, j) = (x0 as i64, y0 as i64);
        let top = at(i, j) + (at(i + 1, j) - at(i, j)) * tx;
        let bottom = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * tx;
        top + (bottom - top) * ty
    }

    /// Trilinear sample at surface coordinates (m), for a pixel covering `footprint_m`.
    fn sample(&self, texel_m: f32, u: f32, v: f32, footprint_m: f32) -> f32 {
        let (x, y) = (u / texel_m, v / texel_m);
        let lod = (footprint_m / texel_m).max(1.0).log2().min((self.0.len() - 1) as f32);
        let level = lod.floor() as usize;
        let t = lod - level as f32;
        let a = self.bilinear(level, x, y);
        if t == 0.0 || level + 1 >= self.0.len() { a } else { a + (self.bilinear(level + 1, x, y) - a) * t }
    }
}

/// `f32::floor` without a libm call (the baseline x86-64 target has no SSE4.1 rounding).
fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

/// Side of the brightness-drift grid.
const DRIFT: usize = 256;

/// A coarse value-noise grid for [`shade`]'s brightness drift, built once.
fn drift_grid() -> &'static [f32] {
    static GRID: OnceLock<Vec<f32>> = OnceLock::new();
    GRID.get_or_init(|| {
        (0..DRIFT * DRIFT).map(|i| value_noise((i % DRIFT) as f32 * 4.0, (i / DRIFT) as f32 * 4.0, 64.0, 99)).collect()
    })
}

/// Bilinear lookup in the drift grid, which wraps every `DRIFT` cells.
fn drift(u: f32, v: f32) -> f32 {
    let grid = drift_grid();
    let (x0, y0) = (floor(u), floor(v));
    let (tx, ty) = (u - x0, v - y0);
    let mask = DRIFT as i64 - 1;
    let at = |i: i64, j: i64| grid[((j & mask) as usize) * DRIFT + (i & mask) as usize];
    let (i, j) = (x0 as i64, y0 as i64);
    let top = at(i, j) + (at(i + 1, j) - at(i, j)) * tx;
    let bottom = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * tx;
    top + (bottom - top) * ty
}

fn pyramids() -> &'static [Pyramid] {
    static PYRAMIDS: OnceLock<Vec<Pyramid>> = OnceLock::new();
    PYRAMIDS.get_or_init(|| {
        std::thread::scope(|s| {
            let handles: Vec<_> = Material::ALL.iter().map(|m| s.spawn(move || Pyramid::new(generate(*m)))).collect();
            handles.into_iter().map(|h| h.join().expect("texture generation")).collect()
        })
    })
}

/// Brightness (0-255) of `material` at surface coordinates `u`, `v` (m) for a
/// pixel that covers `footprint_m` of the surface. `offset` shifts the
/// pattern, so two surfaces of one material do not look alike.
pub fn shade(material: Material, u: f32, v: f32, footprint_m: f32, offset: f32) -> f32 {
    let pyramid = &pyramids()[material as usize];
    let base = pyramid.sample(material.texel_m(), u + offset, v + offset * 0.61, footprint_m);
    // A slow brightness drift (cells of 1.37 m, incommensurate with the
    // tile) hides the tile's repetition.
    base * (0.8 + 0.4 * drift((u + offset) / 1.37, v / 1.37))
}

/// A chessboard with `square_m` squares, box-filtered over the footprint:
/// black and white within a square, exact edges, no aliasing.
pub fn chessboard(u: f32, v: f32, square_m: f32, footprint_m: f32) -> f32 {
    let w = (footprint_m / square_m).max(1e-4);
    let filtered = |p: f32| {
        let f = |t: f32| (t / 2.0).fract().abs() - 0.5;
        2.0 * (f(p - 0.5 * w).abs() - f(p + 0.5 * w).abs()) / w
    };
    let value = 0.5 - 0.5 * filtered(u / square_m) * filtered(v / square_m);
    30.0 + 195.0 * value
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn materials_have_texture_and_mip_levels_average() {
        for material in Material::ALL {
            let samples: Vec<f32> =
                (0..400).map(|i| shade(material, i as f32 * 0.013, i as f32 * 0.007, 0.001, 0.0)).collect();
            let mean = samples.iter().sum::<f32>() / samples.len() as f32;
            let spread = samples.iter().map(|s| (s - mean).abs()).sum::<f32>() / samples.len() as f32;
            assert!(spread > 5.0, "{material:?} has too little texture ({spread})");
            assert!((20.0..240.0).contains(&mean), "{material:?} mean {mean}");
        }
        // Far away (huge footprint) a surface is its average: no aliasing.
        let far: Vec<f32> = (0..50).map(|i| shade(Material::Asphalt, i as f32 * 1.3, 0.0, 50.0, 0.0)).collect();
        let range = far.iter().cloned().fold(f32::MIN, f32::max) - far.iter().cloned().fold(f32::MAX, f32::min);
        assert!(range < 60.0, "distant asphalt flickers by {range}");
    }

    #[test]
    fn chessboard_squares_alternate_and_edges_blend() {
        assert!(chessboard(0.01, 0.01, 0.04, 0.0001) < 60.0 || chessboard(0.01, 0.01, 0.04, 0.0001) > 200.0);
        let a = chessboard(0.02, 0.02, 0.04, 0.0001);
        let b = chessboard(0.06, 0.02, 0.04, 0.0001);
        assert!((a - b).abs() > 150.0, "neighbouring squares differ: {a} {b}");
        let blurred = chessboard(0.04, 0.02, 0.04, 0.02);
        assert!((blurred - 127.5).abs() < 30.0, "an edge seen through a wide pixel is grey: {blurred}");
    }
}
