//! Fisheye images to equirectangular ones: where each output pixel samples the fisheye
//! image ([`SampleMap`]), and the sampling itself ([`remap_linear_u8`]).
//!
//! Two maps, both `size` x `size` per camera, longitude across and latitude down, each
//! covering one camera's half-sphere:
//! - [`release_map`]: the authors' release (after Paul Bourke's `fish2sphere`): an ideal
//!   equidistant 180-degree lens centred in the image, radius = image width x angle / pi,
//!   no calibration. It builds a `2 size` x `size` panorama, longitude
//!   `2 pi (u / 2size - 0.5)` and latitude `pi (v / size - 0.5)` at pixel corners (no
//!   half-pixel shift), and keeps its middle half (columns `2size/4 .. 3 (2size/4)`).
//!   Computed in `f32` in the release's order of operations, as its NumPy code does.
//! - [`calibrated_map`]: a true equirectangular image through the camera's MEI model,
//!   at pixel centres, longitude and latitude in (-90, 90) degrees about the optical axis.

use crate::mei::MeiCalibration;
use rayon::prelude::*;

/// The release's intermediate size: 1400 x 1400 per camera (`equi_width`, `equi_height`).
pub const RELEASE_SIZE: u32 = 1400;

/// Coordinates that sample nothing (black): far outside any image.
const OUTSIDE: f32 = -1.0e4;

/// For each output pixel (row-major), the fisheye image coordinates it samples, with
/// pixel centres at integers (OpenCV's `remap` convention).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleMap {
    pub width: u32,
    pub height: u32,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
}

/// The release's map for fisheye images `fisheye_width` pixels wide (it uses the width for
/// both axes, as the release does; KITTI-360's images are square).
pub fn release_map(fisheye_width: u32, size: u32) -> SampleMap {
    let out_w = 2 * size; // the intermediate panorama is twice as wide as high
    let clip = out_w / 4;
    let (two_pi, pi) = (std::f64::consts::TAU as f32, std::f64::consts::PI as f32);
    let fw = fisheye_width as f32;
    let half = (0.5 * fisheye_width as f64) as f32;
    let width = 2 * clip;
    let mut map = SampleMap {
        width,
        height: size,
        x: Vec::with_capacity((width * size) as usize),
        y: Vec::with_capacity((width * size) as usize),
    };
    for v in 0..size {
        let phi = pi * (v as f32 / size as f32 - 0.5);
        for u in clip..3 * clip {
            let theta = two_pi * (u as f32 / out_w as f32 - 0.5);
            let x = phi.cos() * theta.sin();
            let y = phi.cos() * theta.cos();
            let z = phi.sin();
            let fish_theta = z.atan2(x);
            let fish_phi = (x * x + z * z).sqrt().atan2(y);
            let r = fw * fish_phi / pi;
            map.x.push(half + r * fish_theta.cos());
            map.y.push(half + r * fish_theta.sin());
        }
    }
    map
}

/// The equirectangular map of one calibrated camera: output pixel `(u, v)` looks at
/// longitude `pi ((u + 0.5) / size - 0.5)` (positive towards the image's right) and
/// latitude `pi ((v + 0.5) / size - 0.5)` (positive downwards) about the optical axis.
pub fn calibrated_map(cal: &MeiCalibration, size: u32) -> SampleMap {
    let n = size as f64;
    let mut map = SampleMap {
        width: size,
        height: size,
        x: Vec::with_capacity((size * size) as usize),
        y: Vec::with_capacity((size * size) as usize),
    };
    for v in 0..size {
        let lat = std::f64::consts::PI * ((v as f64 + 0.5) / n - 0.5);
        let (sl, cl) = lat.sin_cos();
        for u in 0..size {
            let lon = std::f64::consts::PI * ((u as f64 + 0.5) / n - 0.5);
            let (so, co) = lon.sin_cos();
            match cal.project([cl * so, sl, cl * co]) {
                Some([x, y]) => {
                    map.x.push(x as f32);
                    map.y.push(y as f32);
                }
                None => {
                    map.x.push(OUTSIDE);
                    map.y.push(OUTSIDE);
                }
            }
        }
    }
    map
}

/// OpenCV's `cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR)` on an 8-bit image with
/// interleaved channels and the default constant (0) border, byte for byte: coordinates
/// rounded to 1/32 pixel, weights in 15-bit fixed point, neighbours outside the image 0.
/// For many images through one map, make a [`FixedMap`] once.
pub fn remap_linear_u8(
    src: &[u8],
    width: u32,
    height: u32,
    channels: usize,
    map: &SampleMap,
) -> Vec<u8> {
    FixedMap::new(map).apply(src, width, height, channels)
}

/// A [`SampleMap`] in OpenCV's fixed point: per output pixel, the top-left source pixel
/// and the position inside it in 1/32 pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct FixedMap {
    pub width: u32,
    pub height: u32,
    taps: Vec<Tap>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Tap {
    x: i32,
    y: i32,
    fx: u16,
    fy: u16,
}

/// A tap that samples nothing (non-finite coordinates).
const NO_TAP: Tap = Tap {
    x: i32::MIN / 2,
    y: i32::MIN / 2,
    fx: 0,
    fy: 0,
};

impl FixedMap {
    pub fn new(map: &SampleMap) -> Self {
        // cvRound: to nearest, ties to even; beyond any image it is clamped (black either way).
        let fixed = |m: f32| (m * 32.0).round_ties_even().clamp(-1e9, 1e9) as i64;
        let taps = map
            .x
            .iter()
            .zip(&map.y)
            .map(|(&mx, &my)| {
                if !(mx.is_finite() && my.is_finite()) {
                    return NO_TAP;
                }
                let (x, y) = (fixed(mx), fixed(my));
                Tap {
                    x: (x >> 5).clamp(i32::MIN as i64 / 2, i32::MAX as i64 / 2) as i32,
                    y: (y >> 5).clamp(i32::MIN as i64 / 2, i32::MAX as i64 / 2) as i32,
                    fx: (x & 31) as u16,
                    fy: (y & 31) as u16,
                }
            })
            .collect();
        Self {
            width: map.width,
            height: map.height,
            taps,
        }
    }

    /// Sample `src` (`width` x `height`, `channels` interleaved) through the map.
    pub fn apply(&self, src: &[u8], width: u32, height: u32, channels: usize) -> Vec<u8> {
        let (w, h) = (width as i64, height as i64);
        assert_eq!(src.len(), (w * h) as usize * channels, "source bytes");
        let out_w = self.width as usize;
        let mut out = vec![0u8; out_w * self.height as usize * channels];
        let stride = w as usize * channels;
        out.par_chunks_mut(out_w * channels)
            .zip(self.taps.par_chunks(out_w))
            .for_each(|(dst, taps)| {
                for (px, t) in dst.chunks_exact_mut(channels).zip(taps) {
                    let (x, y) = (t.x as i64, t.y as i64);
                    if x >= w || x + 1 < 0 || y >= h || y + 1 < 0 {
                        continue;
                    }
                    // (1 - a)(1 - b) etc. in units of 1/32 x 1/32, times 32: 15 bits in all.
                    let (fx, fy) = (t.fx as u32, t.fy as u32);
                    let wt = [
                        (32 - fx) * (32 - fy) * 32,
                        fx * (32 - fy) * 32,
                        (32 - fx) * fy * 32,
                        fx * fy * 32,
                    ];
                    if x >= 0 && y >= 0 && x + 1 < w && y + 1 < h {
                        let i = y as usize * stride + x as usize * channels;
                        let (r0, r1) = (
                            &src[i..i + 2 * channels],
                            &src[i + stride..i + stride + 2 * channels],
                        );
                        for c in 0..channels {
                            let sum = wt[0] * r0[c] as u32
                                + wt[1] * r0[c + channels] as u32
                                + wt[2] * r1[c] as u32
                                + wt[3] * r1[c + channels] as u32;
                            px[c] = ((sum + (1 << 14)) >> 15).min(255) as u8;
                        }
                        continue;
                    }
                    // At the border: neighbours outside the image count as 0.
                    let taps = [(x, y), (x + 1, y), (x, y + 1), (x + 1, y + 1)];
                    for (c, value) in px.iter_mut().enumerate() {
                        let mut sum = 0u32;
                        for (&(tx, ty), &k) in taps.iter().zip(&wt) {
                            if tx >= 0 && ty >= 0 && tx < w && ty < h {
                                sum += k * src[ty as usize * stride + tx as usize * channels + c]
                                    as u32;
                            }
                        }
                        *value = ((sum + (1 << 14)) >> 15).min(255) as u8;
                    }
                }
            });
        out
    }
}
