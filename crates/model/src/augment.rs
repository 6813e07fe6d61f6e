//! Training augmentation on plain buffers: the release's coarse dropout, liploc's camera
//! set (colour jitter, hue, gamma, greyscale, a small affine), cast shadows, and mirrored
//! pairs. Their settings are part of [`crate::transforms::InputConfig`]; the input
//! pipeline (`transforms::camera_input`) applies them in training only.

use liploc_core::rng::Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraAugment {
    /// Brightness, contrast, saturation jitter amplitude (0.5: factors in [0.5, 1.5]).
    pub jitter: f32,
    /// Hue shift amplitude in turns (0.05 = +-18 deg).
    pub hue: f32,
    /// Gamma drawn from [1/g, g].
    pub gamma: f32,
    pub greyscale_p: f32,
    /// Affine: scale in [1 - s, 1 + s], shift up to `shift` of the size.
    pub scale: f32,
    pub shift: f32,
}

impl CameraAugment {
    pub const NONE: CameraAugment = CameraAugment {
        jitter: 0.0,
        hue: 0.0,
        gamma: 1.0,
        greyscale_p: 0.0,
        scale: 0.0,
        shift: 0.0,
    };
    /// liploc's strong camera set (lighting is what fails to transfer between drives).
    pub const STRONG: CameraAugment = CameraAugment {
        jitter: 0.5,
        hue: 0.05,
        gamma: 1.5,
        greyscale_p: 0.2,
        scale: 0.08,
        shift: 0.06,
    };
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoarseDropout {
    pub p: f32,
    pub max_holes: usize,
    /// Hole side range in pixels at 224 px input (scaled with the input size).
    pub min_px_at_224: f32,
    pub max_px_at_224: f32,
}

impl CoarseDropout {
    /// The release: p = 0.9, up to 5 holes of 50..100 px.
    pub const RELEASE: CoarseDropout = CoarseDropout {
        p: 0.9,
        max_holes: 5,
        min_px_at_224: 50.0,
        max_px_at_224: 100.0,
    };
    pub const NONE: CoarseDropout = CoarseDropout {
        p: 0.0,
        max_holes: 0,
        min_px_at_224: 0.0,
        max_px_at_224: 0.0,
    };
}

pub(crate) fn coarse_dropout(x: &mut [f32], h: usize, w: usize, cd: &CoarseDropout, rng: &mut Rng) {
    if cd.max_holes == 0 || !rng.chance(cd.p as f64) {
        return;
    }
    let scale = h.min(w) as f32 / 224.0;
    let holes = 1 + rng.below(cd.max_holes);
    for _ in 0..holes {
        let side_h = ((rng.range(cd.min_px_at_224 as f64, cd.max_px_at_224 as f64) as f32 * scale)
            .round() as usize)
            .clamp(1, h);
        let side_w = ((rng.range(cd.min_px_at_224 as f64, cd.max_px_at_224 as f64) as f32 * scale)
            .round() as usize)
            .clamp(1, w);
        let y0 = rng.below(h - side_h + 1);
        let x0 = rng.below(w - side_w + 1);
        for c in 0..3 {
            for y in y0..y0 + side_h {
                x[(c * h + y) * w + x0..(c * h + y) * w + x0 + side_w].fill(0.0);
            }
        }
    }
}

pub(crate) fn camera_photometric(x: &mut [f32], n: usize, a: &CameraAugment, rng: &mut Rng) {
    let f = |rng: &mut Rng, amp: f32| 1.0 + rng.range(-amp as f64, amp as f64) as f32;
    let (brightness, contrast, saturation) = (f(rng, a.jitter), f(rng, a.jitter), f(rng, a.jitter));
    let hue = rng.range(-a.hue as f64, a.hue as f64) as f32 * std::f32::consts::TAU;
    let gamma = if a.gamma > 1.0 {
        (rng.range(-1.0, 1.0) as f32 * a.gamma.ln()).exp()
    } else {
        1.0
    };
    let grey = rng.chance(a.greyscale_p as f64);
    let luma = |r: f32, g: f32, b: f32| 0.299 * r + 0.587 * g + 0.114 * b;
    let mean = (0..n)
        .map(|i| luma(x[i], x[n + i], x[2 * n + i]))
        .sum::<f32>()
        / n as f32;
    let (hs, hc) = hue.sin_cos();
    for i in 0..n {
        let (mut r, mut g, mut b) = (
            x[i] * brightness,
            x[n + i] * brightness,
            x[2 * n + i] * brightness,
        );
        r = (r - mean) * contrast + mean;
        g = (g - mean) * contrast + mean;
        b = (b - mean) * contrast + mean;
        let l = luma(r, g, b);
        r = l + (r - l) * saturation;
        g = l + (g - l) * saturation;
        b = l + (b - l) * saturation;
        if hue != 0.0 {
            // Rotate chroma in YIQ space.
            let (yy, ii, qq) = (
                l,
                0.596 * r - 0.274 * g - 0.322 * b,
                0.211 * r - 0.523 * g + 0.312 * b,
            );
            let (i2, q2) = (ii * hc - qq * hs, ii * hs + qq * hc);
            r = yy + 0.956 * i2 + 0.621 * q2;
            g = yy - 0.272 * i2 - 0.647 * q2;
            b = yy - 1.106 * i2 + 1.703 * q2;
        }
        let mut px = [r, g, b].map(|v| v.clamp(0.0, 1.0).powf(gamma));
        if grey {
            let l = luma(px[0], px[1], px[2]);
            px = [l; 3];
        }
        x[i] = px[0];
        x[n + i] = px[1];
        x[2 * n + i] = px[2];
    }
}

pub(crate) fn affine(x: &[f32], h: usize, w: usize, a: &CameraAugment, rng: &mut Rng) -> Vec<f32> {
    let s = 1.0 + rng.range(-a.scale as f64, a.scale as f64) as f32;
    let tx = rng.range(-a.shift as f64, a.shift as f64) as f32 * w as f32;
    let ty = rng.range(-a.shift as f64, a.shift as f64) as f32 * h as f32;
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let mut out = vec![0.0; x.len()];
    for y in 0..h {
        for xo in 0..w {
            // Inverse map: source = centre + (dest - centre - shift) / scale.
            let sx = cx + (xo as f32 + 0.5 - cx - tx) / s - 0.5;
            let sy = cy + (y as f32 + 0.5 - cy - ty) / s - 0.5;
            if sx < 0.0 || sy < 0.0 || sx > (w - 1) as f32 || sy > (h - 1) as f32 {
                continue; // outside: black, as a border fill of 0
            }
            let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
            for c in 0..3 {
                let p = &x[c * h * w..];
                let v = (p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx) * (1.0 - fy)
                    + (p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx) * fy;
                out[(c * h + y) * w + xo] = v;
            }
        }
    }
    out
}

/// A cast shadow, as a building or a tree throws one across a street under a low sun: the
/// pixels of a vertical band (columns `left..right` of the width, as fractions) that lie
/// below a slanted edge (from `edge_left` at the left border to `edge_right` at the right,
/// as fractions of the height) are scaled by `darkness`. Lighting that the colour
/// jitter cannot make: part of an image dark, the rest not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shadow {
    pub left: f32,
    pub right: f32,
    pub edge_left: f32,
    pub edge_right: f32,
    pub darkness: f32,
}

impl Shadow {
    /// A band 20-70 % of the width, its edge in the lower 70 % of the image, darkened to
    /// 35-75 % of its light.
    pub fn draw(rng: &mut Rng) -> Shadow {
        let width = rng.range(0.2, 0.7) as f32;
        let left = rng.range(0.0, 1.0 - width as f64) as f32;
        Shadow {
            left,
            right: left + width,
            edge_left: rng.range(0.3, 1.0) as f32,
            edge_right: rng.range(0.3, 1.0) as f32,
            darkness: rng.range(0.35, 0.75) as f32,
        }
    }

    /// Whether pixel (`row`, `col`) of an `h` x `w` image is in the shadow (pixel centres).
    pub fn covers(&self, row: usize, col: usize, h: usize, w: usize) -> bool {
        let x = (col as f32 + 0.5) / w as f32;
        let y = (row as f32 + 0.5) / h as f32;
        let edge = self.edge_left + (self.edge_right - self.edge_left) * x;
        (self.left..self.right).contains(&x) && y >= edge
    }

    /// Darken planar [c, h, w] values in [0, 1] (before normalisation), in place.
    pub fn apply(&self, x: &mut [f32], h: usize, w: usize) {
        for plane in x.chunks_exact_mut(h * w) {
            for (i, v) in plane.iter_mut().enumerate() {
                if self.covers(i / w, i % w, h, w) {
                    *v *= self.darkness;
                }
            }
        }
    }
}

/// Mirror a planar [c, h, w] image left to right, in place (`x` holds rows of `w`).
///
/// Applied to both inputs of a pair, this makes the pair of a mirrored place: the camera's
/// axis and the centre column of the range-image crop both point straight ahead, so a
/// point at yaw a seen in column u moves to yaw -a in column w - 1 - u of both images.
/// The mirrored town is a plausible new one, which trains like more towns.
pub fn mirror_rows(x: &mut [f32], w: usize) {
    for row in x.chunks_exact_mut(w) {
        row.reverse();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shadow_darkens_the_band_below_its_edge_only() {
        // 4 rows x 5 columns; band x in [0.2, 0.8) holds the centres of columns 1, 2, 3
        // (0.3, 0.5, 0.7); the edge falls from y 0.25 on the left to 0.75 on the right, so
        // at column 1 it is 0.25 + 0.5 * 0.3 = 0.4, at 2 0.5, at 3 0.6; row centres 0.125,
        // 0.375, 0.625, 0.875.
        let s = Shadow {
            left: 0.2,
            right: 0.8,
            edge_left: 0.25,
            edge_right: 0.75,
            darkness: 0.5,
        };
        #[rustfmt::skip]
        let want = [
            [false, false, false, false, false],
            [false, false, false, false, false],
            [false, true,  true,  true,  false],
            [false, true,  true,  true,  false],
        ];
        for (r, row) in want.iter().enumerate() {
            for (c, &covered) in row.iter().enumerate() {
                assert_eq!(s.covers(r, c, 4, 5), covered, "row {r} col {c}");
            }
        }
        // Edge at 0.52 on column 2 instead: its row 2 (0.625) stays covered, column 1
        // (edge 0.46) too, row 1 nowhere.
        let steeper = Shadow {
            edge_left: 0.37,
            edge_right: 0.67,
            ..s
        };
        assert!(steeper.covers(2, 2, 4, 5) && !steeper.covers(1, 2, 4, 5));
        // Every channel darkened by the factor where covered, untouched elsewhere.
        let mut x: Vec<f32> = (0..2 * 20).map(|i| i as f32 / 40.0).collect();
        let before = x.clone();
        s.apply(&mut x, 4, 5);
        for (i, (&a, &b)) in x.iter().zip(&before).enumerate() {
            let p = i % 20;
            let want = if want[p / 5][p % 5] { b * 0.5 } else { b };
            assert_eq!(a, want, "value {i}");
        }
    }

    #[test]
    fn mirror_reverses_each_row_of_each_channel() {
        // [2 channels, 2 rows, 3 columns]
        let mut x: Vec<f32> = (0..12).map(|v| v as f32).collect();
        mirror_rows(&mut x, 3);
        let want = [2., 1., 0., 5., 4., 3., 8., 7., 6., 11., 10., 9.];
        assert_eq!(x, want);
        mirror_rows(&mut x, 3);
        assert_eq!(x, (0..12).map(|v| v as f32).collect::<Vec<_>>());
    }
}
