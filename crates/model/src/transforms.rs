//! Input transforms, on plain buffers (worker threads run them, not the device):
//! resize to the model input, scale to [0, 1], normalise (ImageNet's mean/std, or each
//! image's own); range images through the release's 8-bit rendering first. [`InputConfig`]
//! holds the training augmentation's settings; the augmentations, and their own settings'
//! types, are in [`crate::augment`].

use liploc_core::frames::{RangeImage, RgbImage};
use liploc_core::rng::Rng;
use liploc_lidar::{render_u8, EmptyPixel};
use serde::{Deserialize, Serialize};

use crate::augment::{affine, camera_photometric, coarse_dropout};
pub use crate::augment::{mirror_rows, CameraAugment, CoarseDropout, Shadow};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RangeRendering {
    /// The release: uint8(range * 5.1), empty pixels as the release writes them (251).
    Release,
    /// uint8(range * 5.1) with empty pixels 0.
    ReleaseZeroEmpty,
    /// Metres / 50 as a float, no 8-bit rounding; empty 0.
    Metres,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LidarAugment {
    /// Circular column shift up to this many pixels.
    pub roll_px: usize,
    /// Multiplicative range noise (std).
    pub range_jitter: f32,
    /// Fraction of returns removed.
    pub point_dropout: f32,
}

impl LidarAugment {
    pub const NONE: LidarAugment = LidarAugment {
        roll_px: 0,
        range_jitter: 0.0,
        point_dropout: 0.0,
    };
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputConfig {
    pub range_rendering: RangeRendering,
    pub coarse_dropout: CoarseDropout,
    pub camera_augment: CameraAugment,
    pub lidar_augment: LidarAugment,
    /// How the 8-bit range image is resized to the model input (checkpoints from before
    /// this setting resized floats).
    #[serde(default)]
    pub lidar_resize: LidarResize,
    /// Probability that a training pair is mirrored left to right, camera image and range
    /// image together (see [`mirror_rows`]); 0 in checkpoints from before this setting.
    #[serde(default)]
    pub mirror: f32,
    /// Probability that a training camera image has a cast shadow darkening part of it
    /// (see [`Shadow`]); absent in checkpoints from before this setting: none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub camera_shadows: f32,
    /// How camera values are normalised for the encoder (after any augmentation); absent
    /// in checkpoints from before this setting: ImageNet's.
    #[serde(default, skip_serializing_if = "CameraNormalise::is_imagenet")]
    pub camera_normalise: CameraNormalise,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

/// How a camera image's values in [0, 1] become the encoder's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraNormalise {
    /// ImageNet's per-channel mean and standard deviation (timm's, the release's).
    #[default]
    Imagenet,
    /// Each image's own per-channel mean and standard deviation: a change of exposure or
    /// of the light's colour, which scales and shifts each channel of the whole image, leaves
    /// the input unchanged (the light of another day or hour; what it cannot undo is where
    /// the sun's shading and shadows fall).
    PerImage,
}

impl CameraNormalise {
    fn is_imagenet(&self) -> bool {
        *self == CameraNormalise::Imagenet
    }
}

liploc_core::named!(
    CameraNormalise,
    "camera normalisation",
    Imagenet => "imagenet": "ImageNet's per-channel mean and standard deviation",
    PerImage => "per-image": "each image's own per-channel mean and standard deviation",
);

/// Resizing of the range image to the LiDAR encoder's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarResize {
    /// Bilinear on the floats (value / 255), pixel centres aligned.
    #[default]
    Float,
    /// The release's: the 8-bit image through OpenCV's INTER_LINEAR (rounded to whole
    /// levels, as `cv2.resize` on uint8 does), then / 255.
    ReleaseU8,
}

impl InputConfig {
    pub fn release() -> Self {
        InputConfig {
            range_rendering: RangeRendering::Release,
            coarse_dropout: CoarseDropout::RELEASE,
            camera_augment: CameraAugment::NONE,
            lidar_augment: LidarAugment::NONE,
            lidar_resize: LidarResize::ReleaseU8,
            mirror: 0.0,
            camera_shadows: 0.0,
            camera_normalise: CameraNormalise::Imagenet,
        }
    }
    /// liploc's default: the release's pipeline plus the strong camera set, resizing the
    /// range image in floats.
    pub fn liploc() -> Self {
        InputConfig {
            camera_augment: CameraAugment::STRONG,
            lidar_resize: LidarResize::Float,
            ..Self::release()
        }
    }
}

/// Bilinear resize of planar [c, h, w] data with pixel-centre alignment (as OpenCV's
/// INTER_LINEAR and PyTorch's align_corners=False for upsampling).
pub fn resize_bilinear(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    if (h, w) == (oh, ow) {
        return src.to_vec();
    }
    let mut out = vec![0.0; c * oh * ow];
    let sy = h as f32 / oh as f32;
    let sx = w as f32 / ow as f32;
    let taps = |o: usize, s: f32, n: usize| {
        let f = ((o as f32 + 0.5) * s - 0.5).max(0.0);
        let i0 = (f.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, f - i0 as f32)
    };
    let xs: Vec<_> = (0..ow).map(|x| taps(x, sx, w)).collect();
    for y in 0..oh {
        let (y0, y1, fy) = taps(y, sy, h);
        for ch in 0..c {
            let plane = &src[ch * h * w..(ch + 1) * h * w];
            let dst = &mut out[(ch * oh + y) * ow..(ch * oh + y + 1) * ow];
            for (x, &(x0, x1, fx)) in xs.iter().enumerate() {
                let top = plane[y0 * w + x0] * (1.0 - fx) + plane[y0 * w + x1] * fx;
                let bot = plane[y1 * w + x0] * (1.0 - fx) + plane[y1 * w + x1] * fx;
                dst[x] = top * (1.0 - fy) + bot * fy;
            }
        }
    }
    out
}

fn rgb_planar01(img: &RgbImage) -> Vec<f32> {
    let n = (img.width * img.height) as usize;
    let mut out = vec![0.0; 3 * n];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * n + i] = px[c] as f32 / 255.0;
        }
    }
    out
}

fn normalize_imagenet(x: &mut [f32], n: usize) {
    for c in 0..3 {
        for v in &mut x[c * n..(c + 1) * n] {
            *v = (*v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
}

/// Each of the `x.len() / n` planes of `n` values to mean 0 and standard deviation 1 (the
/// population's, summed in f64). A flat plane has no contrast to keep: its values become 0
/// (the standard deviation floored at 1/255, one level of an 8-bit image).
pub fn standardize_planes(x: &mut [f32], n: usize) {
    for plane in x.chunks_mut(n) {
        let mean = plane.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = plane
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        let std = var.sqrt().max(1.0 / 255.0);
        for v in plane.iter_mut() {
            *v = ((*v as f64 - mean) / std) as f32;
        }
    }
}

/// Camera image -> [3, h, w] model input. `rng` = Some(..) applies training augmentation.
pub fn camera_input(
    img: &RgbImage,
    size: [usize; 2],
    cfg: &InputConfig,
    rng: Option<&mut Rng>,
) -> Vec<f32> {
    let [h, w] = size;
    let mut x = resize_bilinear(
        &rgb_planar01(img),
        3,
        img.height as usize,
        img.width as usize,
        h,
        w,
    );
    if let Some(rng) = rng {
        let a = &cfg.camera_augment;
        if a.jitter > 0.0 || a.hue > 0.0 || a.gamma > 1.0 || a.greyscale_p > 0.0 {
            camera_photometric(&mut x, h * w, a, rng);
        }
        // A stream of its own, so that runs without shadows draw what they drew before.
        if cfg.camera_shadows > 0.0 {
            let mut shadow_rng = Rng::new(rng.next_u64() ^ 0x5ad0);
            if shadow_rng.chance(cfg.camera_shadows as f64) {
                Shadow::draw(&mut shadow_rng).apply(&mut x, h, w);
            }
        }
        if a.scale > 0.0 || a.shift > 0.0 {
            x = affine(&x, h, w, a, rng);
        }
        coarse_dropout(&mut x, h, w, &cfg.coarse_dropout, rng);
    }
    match cfg.camera_normalise {
        CameraNormalise::Imagenet => normalize_imagenet(&mut x, h * w),
        CameraNormalise::PerImage => standardize_planes(&mut x, h * w),
    }
    x
}

/// Range image -> [3, h, w] model input (rendering replicated to three channels).
pub fn lidar_input(
    img: &RangeImage,
    size: [usize; 2],
    cfg: &InputConfig,
    mut rng: Option<&mut Rng>,
) -> Vec<f32> {
    let (ih, iw) = (img.height as usize, img.width as usize);
    let mut range = img.clone();
    if let Some(rng) = rng.as_deref_mut() {
        let a = &cfg.lidar_augment;
        if a.roll_px > 0 {
            let shift = rng.below(2 * a.roll_px + 1) as isize - a.roll_px as isize;
            for row in range.range_m.chunks_exact_mut(iw) {
                row.rotate_right(shift.rem_euclid(iw as isize) as usize);
            }
        }
        for r in range.range_m.iter_mut().filter(|r| **r > 0.0) {
            if a.point_dropout > 0.0 && rng.chance(a.point_dropout as f64) {
                *r = 0.0;
            } else if a.range_jitter > 0.0 {
                *r = (*r * (1.0 + a.range_jitter * rng.normal() as f32)).clamp(0.01, 49.99);
            }
        }
    }
    let [h, w] = size;
    let (plane, (ph, pw)): (Vec<f32>, _) = match cfg.range_rendering {
        RangeRendering::Metres => (range.range_m.iter().map(|&r| r / 50.0).collect(), (ih, iw)),
        rendering => {
            let empty = if rendering == RangeRendering::Release {
                EmptyPixel::ReleaseCompat
            } else {
                EmptyPixel::Zero
            };
            let levels = render_u8(&range, empty);
            match cfg.lidar_resize {
                LidarResize::Float => {
                    (levels.iter().map(|&v| v as f32 / 255.0).collect(), (ih, iw))
                }
                LidarResize::ReleaseU8 => (
                    liploc_resize::linear_u8(&levels, 1, iw, ih, w, h)
                        .iter()
                        .map(|&v| v as f32 / 255.0)
                        .collect(),
                    (h, w),
                ),
            }
        }
    };
    let mut three = Vec::with_capacity(3 * plane.len());
    for _ in 0..3 {
        three.extend_from_slice(&plane);
    }
    let mut x = resize_bilinear(&three, 3, ph, pw, h, w);
    if let Some(rng) = rng {
        coarse_dropout(&mut x, h, w, &cfg.coarse_dropout, rng);
    }
    match cfg.camera_normalise {
        CameraNormalise::Imagenet => normalize_imagenet(&mut x, h * w),
        CameraNormalise::PerImage => standardize_planes(&mut x, h * w),
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shadows_are_drawn_within_their_ranges_and_only_when_asked() {
        let mut rng = Rng::new(3);
        for _ in 0..200 {
            let s = Shadow::draw(&mut rng);
            let width = s.right - s.left;
            assert!((0.2..=0.7).contains(&width) && s.left >= 0.0 && s.right <= 1.0 + 1e-6);
            assert!((0.3..=1.0).contains(&s.edge_left) && (0.3..=1.0).contains(&s.edge_right));
            assert!((0.35..=0.75).contains(&s.darkness));
        }
        // Without shadows the augmented input is what it was; with p = 1 it is darker.
        let img = RgbImage {
            width: 20,
            height: 8,
            data: vec![200; 20 * 8 * 3],
        };
        let mut cfg = InputConfig::liploc();
        cfg.camera_augment = CameraAugment::NONE;
        cfg.coarse_dropout = CoarseDropout::NONE;
        let plain = camera_input(&img, [8, 20], &cfg, Some(&mut Rng::new(9)));
        cfg.camera_shadows = 1.0;
        let shaded = camera_input(&img, [8, 20], &cfg, Some(&mut Rng::new(9)));
        let darker = plain.iter().zip(&shaded).filter(|(a, b)| b < a).count();
        assert!(darker > 0 && plain.iter().zip(&shaded).all(|(a, b)| b <= a));
        let unaugmented = camera_input(&img, [8, 20], &cfg, None);
        assert_eq!(unaugmented, plain);
    }

    #[test]
    fn per_image_standardisation_by_hand_and_under_a_change_of_light() {
        // One plane of four values 0.2, 0.4, 0.6, 0.8: mean 0.5, population variance
        // (0.09 + 0.01 + 0.01 + 0.09) / 4 = 0.05, so (v - 0.5) / sqrt(0.05).
        let mut x = vec![0.2f32, 0.4, 0.6, 0.8];
        standardize_planes(&mut x, 4);
        let s = 0.05f32.sqrt();
        for (got, want) in x.iter().zip([-0.3 / s, -0.1 / s, 0.1 / s, 0.3 / s]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        // A flat plane becomes zeros, not NaN.
        let mut flat = vec![0.7f32; 6];
        standardize_planes(&mut flat, 6);
        assert_eq!(flat, vec![0.0; 6]);
        // An image under another light (each channel scaled and shifted, as a dimmer,
        // warmer sun does) gives the same input; ImageNet's normalisation does not.
        let (h, w) = (4usize, 6usize);
        let img = |gain: [f32; 3], offset: [f32; 3]| RgbImage {
            width: w as u32,
            height: h as u32,
            data: (0..h * w * 3)
                .map(|i| {
                    let (p, c) = (i / 3, i % 3);
                    let v = ((p * 7 + c * 3) % 11) as f32 / 10.0 * 0.5 + 0.2;
                    ((v * gain[c] + offset[c]) * 255.0).round() as u8
                })
                .collect(),
        };
        let noon = img([1.0, 1.0, 1.0], [0.0; 3]);
        let evening = img([0.6, 0.5, 0.4], [0.1, 0.05, 0.0]);
        let per_image = InputConfig {
            camera_normalise: CameraNormalise::PerImage,
            ..InputConfig::liploc()
        };
        let (a, b) = (
            camera_input(&noon, [h, w], &per_image, None),
            camera_input(&evening, [h, w], &per_image, None),
        );
        // Equal up to the 8-bit rounding of both images (half a level against the
        // darkest channel's standard deviation, about 0.16 * 0.4: 0.03, plus noon's 0.01).
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max);
        assert!(worst < 0.06, "per-image inputs differ by {worst}");
        let imagenet = InputConfig::liploc();
        let (a, b) = (
            camera_input(&noon, [h, w], &imagenet, None),
            camera_input(&evening, [h, w], &imagenet, None),
        );
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max);
        assert!(worst > 0.5, "ImageNet inputs differ by only {worst}");
    }

    #[test]
    fn resize_by_hand() {
        // 1x2 -> 1x4: centres at 0.25, 0.75 of a pixel: 0, 0.25, 0.75, 1 of the way.
        let out = resize_bilinear(&[0.0, 1.0], 1, 1, 2, 1, 4);
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
        // 2x2 -> 1x1 averages the four.
        let out = resize_bilinear(&[0.0, 1.0, 2.0, 3.0], 1, 2, 2, 1, 1);
        assert_eq!(out, vec![1.5]);
    }

    #[test]
    fn normalisation_and_release_rendering() {
        let img = RgbImage {
            width: 1,
            height: 1,
            data: vec![255, 0, 128],
        };
        let x = camera_input(&img, [1, 1], &InputConfig::release(), None);
        assert!((x[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((x[1] - (0.0 - 0.456) / 0.224).abs() < 1e-6);
        let range = RangeImage {
            width: 2,
            height: 1,
            range_m: vec![10.0, 0.0],
        };
        let x = lidar_input(&range, [1, 2], &InputConfig::release(), None);
        // 10 m -> 51 / 255; empty -> 251 / 255; channel 0 normalised.
        assert!((x[0] - (51.0 / 255.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((x[1] - (251.0 / 255.0 - 0.485) / 0.229).abs() < 1e-6);
    }

    #[test]
    fn augmentation_is_deterministic_and_changes_the_input() {
        let img = RgbImage {
            width: 32,
            height: 16,
            data: (0..32 * 16 * 3).map(|i| (i * 7 % 256) as u8).collect(),
        };
        let cfg = InputConfig::liploc();
        let a = camera_input(&img, [16, 32], &cfg, Some(&mut Rng::new(5)));
        let b = camera_input(&img, [16, 32], &cfg, Some(&mut Rng::new(5)));
        let plain = camera_input(&img, [16, 32], &cfg, None);
        assert_eq!(a, b);
        assert_ne!(a, plain);
    }

    #[test]
    fn release_lidar_input_is_the_rounded_8_bit_resize() {
        // 3 columns -> 2 (scale 1.5): the first output centre falls at 0.25 of the way
        // from column 0 to 1. The release resizes the 8-bit image, so every value is a
        // whole level: 51 -> 102 at a quarter is 63.75, which OpenCV rounds to 64; the
        // float resize keeps 63.75.
        let range = RangeImage {
            width: 3,
            height: 1,
            range_m: vec![10.0, 20.0, 30.0], // levels 51, 102, 153
        };
        let level = |x: f32| (x * 0.229 + 0.485) * 255.0;
        let release = lidar_input(&range, [1, 2], &InputConfig::release(), None);
        assert!(
            (level(release[0]) - 64.0).abs() < 1e-3,
            "{}",
            level(release[0])
        );
        assert!(
            (level(release[1]) - 140.0).abs() < 1e-3,
            "{}",
            level(release[1])
        );
        let float = lidar_input(&range, [1, 2], &InputConfig::liploc(), None);
        assert!(
            (level(float[0]) - 63.75).abs() < 1e-3,
            "{}",
            level(float[0])
        );
        // Older checkpoints (no lidar_resize in their config) keep the float resize.
        let mut v = serde_json::to_value(InputConfig::release()).unwrap();
        v.as_object_mut().unwrap().remove("lidar_resize");
        let old: InputConfig = serde_json::from_value(v).unwrap();
        assert_eq!(old.lidar_resize, LidarResize::Float);
    }
}
