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
pub fn remap_linear_u8(
    src: &[u8],
    width: u32,
    height: u32,
    channels: usize,
    map: &SampleMap,
) -> Vec<u8> {
    let (w, h) = (width as i64, height as i64);
    assert_eq!(src.len(), (w * h) as usize * channels, "source bytes");
    let out_w = map.width as usize;
    let mut out = vec![0u8; out_w * map.height as usize * channels];
    out.par_chunks_mut(out_w * channels)
        .enumerate()
        .for_each(|(row, dst)| {
            for col in 0..out_w {
                let i = row * out_w + col;
                let (mx, my) = (map.x[i], map.y[i]);
                if !(mx.is_finite() && my.is_finite()) {
                    continue;
                }
                let fixed = |m: f32| (m * 32.0).round_ties_even().clamp(-1e9, 1e9) as i64;
                let (x, y) = (fixed(mx), fixed(my));
                let (ix, iy, fx, fy) = (x >> 5, y >> 5, x & 31, y & 31);
                if ix >= w || ix + 1 < 0 || iy >= h || iy + 1 < 0 {
                    continue;
                }
                // (1 - a)(1 - b) etc. in units of 1/32 x 1/32, times 32: 15 bits in all.
                let weights = [
                    (32 - fx) * (32 - fy) * 32,
                    fx * (32 - fy) * 32,
                    (32 - fx) * fy * 32,
                    fx * fy * 32,
                ];
                let taps = [(ix, iy), (ix + 1, iy), (ix, iy + 1), (ix + 1, iy + 1)];
                for c in 0..channels {
                    let mut sum = 0i64;
                    for (&(tx, ty), &wt) in taps.iter().zip(&weights) {
                        if tx >= 0 && ty >= 0 && tx < w && ty < h {
                            sum += wt * src[((ty * w + tx) as usize) * channels + c] as i64;
                        }
                    }
                    dst[col * channels + c] = ((sum + (1 << 14)) >> 15).clamp(0, 255) as u8;
                }
            }
        });
    out
}
