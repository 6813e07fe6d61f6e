//! The KITTI sensor rig: a Velodyne HDL-64E and a pinhole colour camera, with the
//! extrinsics written to the calibration files; for KITTI-360, optionally its two
//! fisheye cameras ([`kitti360_fisheyes`]).
//!
//! Frames (all right-handed): world (x, y on the ground, z up); Velodyne (x forward,
//! y left, z up, 1.73 m above the ground); camera 0 (x right, y down, z forward,
//! 0.27 m ahead of and 0.08 m below the Velodyne, as on the KITTI car); camera 2 (the
//! left colour camera) is camera 0 shifted 6 cm to the left.

use crate::geometry::V3;
use crate::rng::Rng;
use crate::world::{Target, World};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};
use serde::{Deserialize, Serialize};

pub const LIDAR_HEIGHT_M: f64 = 1.73;
pub const LIDAR_MAX_RANGE_M: f64 = 120.0;

/// `T_cam0_from_velo` (KITTI's `Tr`): the axis change plus the camera's offset.
pub fn t_cam0_from_velo() -> Matrix4<f64> {
    Matrix4::new(
        0.0, -1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0, -0.08, //
        1.0, 0.0, 0.0, -0.27, //
        0.0, 0.0, 0.0, 1.0,
    )
}

/// Camera 2's offset from camera 0 in camera-0 coordinates: `X_cam2 = X_cam0 + b`.
pub const CAM2_OFFSET_M: [f64; 3] = [0.06, 0.0, 0.0];

/// Pinhole intrinsics and image size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// KITTI odometry's left colour camera (sequence 00), scaled.
    pub fn kitti(scale: f64) -> Self {
        Self::scaled(718.856, 718.856, 607.1928, 185.2157, 1241.0, 376.0, scale)
    }
    /// KITTI-360's rectified perspective camera `image_00`, scaled.
    pub fn kitti360(scale: f64) -> Self {
        Self::scaled(
            552.554261, 552.554261, 682.049453, 238.769549, 1408.0, 376.0, scale,
        )
    }
    fn scaled(fx: f64, fy: f64, cx: f64, cy: f64, w: f64, h: f64, s: f64) -> Self {
        Self {
            fx: fx * s,
            fy: fy * s,
            cx: cx * s,
            cy: cy * s,
            width: ((w * s).round() as u32).max(1),
            height: ((h * s).round() as u32).max(1),
        }
    }
    /// `P = K [I | b]` for a camera offset `b` from camera 0.
    pub fn projection(&self, b: [f64; 3]) -> Matrix3x4<f64> {
        let k = Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0);
        let mut m = Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&k);
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&(k * Vector3::from(b)));
        m
    }
}

/// HDL-64E beam elevations (degrees): an upper block of 32 lasers from +2.0 to -8.33 deg
/// (1/3 deg apart) and a lower block of 32 from -8.83 to -24.9 deg (about 0.52 deg apart).
pub fn hdl64_elevations_deg() -> Vec<f64> {
    let upper = (0..32).map(|i| 2.0 - i as f64 * (10.33 / 31.0));
    let lower = (0..32).map(|i| -8.83 - i as f64 * ((24.9 - 8.83) / 31.0));
    upper.chain(lower).collect()
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LidarParams {
    pub azimuth_steps: usize,
    pub range_noise_m: f64,
    pub dropout: f64,
}

impl Default for LidarParams {
    fn default() -> Self {
        Self {
            azimuth_steps: 2000,
            range_noise_m: 0.02,
            dropout: 0.01,
        }
    }
}

/// The vehicle's sensor poses in the world for one frame.
#[derive(Debug, Clone, Copy)]
pub struct Rig {
    pub world_from_velo: Matrix4<f64>,
}

impl Rig {
    pub fn at(x: f64, y: f64, yaw: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        Rig {
            world_from_velo: Matrix4::new(
                c,
                -s,
                0.0,
                x, //
                s,
                c,
                0.0,
                y, //
                0.0,
                0.0,
                1.0,
                LIDAR_HEIGHT_M, //
                0.0,
                0.0,
                0.0,
                1.0,
            ),
        }
    }
    pub fn world_from_cam0(&self) -> Matrix4<f64> {
        self.world_from_velo * t_cam0_from_velo().try_inverse().expect("rigid")
    }
}

fn v3(v: Vector3<f64>) -> V3 {
    V3::new(v.x, v.y, v.z)
}

/// One LiDAR return: the point in the Velodyne frame, its reflectance, what it hit.
#[derive(Debug, Clone, Copy)]
pub struct Return {
    pub point: [f32; 4],
    pub target: Target,
}

/// Simulate one revolution. Deterministic given `rng`.
pub fn lidar_scan(world: &World, rig: &Rig, p: &LidarParams, rng: &mut Rng) -> Vec<Return> {
    let m = rig.world_from_velo;
    let rot = m.fixed_view::<3, 3>(0, 0).into_owned();
    let origin = V3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    let elevations: Vec<(f64, f64)> = hdl64_elevations_deg()
        .iter()
        .map(|e| e.to_radians().sin_cos())
        .collect();
    let mut out = Vec::with_capacity(p.azimuth_steps * 64 * 9 / 10);
    for a in 0..p.azimuth_steps {
        // The head spins clockwise seen from above, starting behind the car.
        let az = std::f64::consts::PI - a as f64 * std::f64::consts::TAU / p.azimuth_steps as f64;
        let (sa, ca) = az.sin_cos();
        for &(se, ce) in &elevations {
            let local = Vector3::new(ce * ca, ce * sa, se);
            let d = v3(rot * local);
            let hit = world.trace(origin, d, LIDAR_MAX_RANGE_M);
            if hit.target == Target::Sky {
                continue;
            }
            if rng.chance(p.dropout) {
                continue;
            }
            let (_, reflectance) = world.albedo_at(&hit, origin + d * hit.t);
            let r = hit.t + rng.normal() * p.range_noise_m;
            let incidence = hit.normal.dot(d).abs();
            let intensity =
                (reflectance * (0.3 + 0.7 * incidence) + rng.normal() * 0.02).clamp(0.0, 1.0);
            out.push(Return {
                point: [
                    (local.x * r) as f32,
                    (local.y * r) as f32,
                    (local.z * r) as f32,
                    intensity as f32,
                ],
                target: hit.target,
            });
        }
    }
    out
}

/// Sun, sky and exposure for a time of day.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    pub time_of_day_h: f64,
    pub shadows: bool,
}

struct Light {
    sun_dir: V3,
    sun: [f64; 3],
    ambient: [f64; 3],
    zenith: [f64; 3],
    horizon: [f64; 3],
}

impl Lighting {
    fn light(&self) -> Light {
        let day = ((self.time_of_day_h - 6.0) / 12.0).clamp(0.02, 0.98);
        let arc = (std::f64::consts::PI * day).sin();
        let elevation = (65.0 * arc).max(6.0).to_radians();
        let azimuth = std::f64::consts::PI * day; // east (+x) in the morning, west at dusk
        let sun_dir = V3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        );
        let k = elevation.sin();
        let bright = 0.55 + 0.55 * arc;
        let sun = [bright, bright * (0.78 + 0.22 * k), bright * (0.6 + 0.4 * k)];
        let ambient =
            [0.30 + 0.1 * (1.0 - k), 0.32, 0.36 + 0.06 * k].map(|c| c * (0.6 + 0.4 * arc));
        let zenith = [0.25, 0.45, 0.85].map(|c| c * (0.6 + 0.4 * arc));
        let horizon = [
            0.75 + 0.2 * (1.0 - k),
            0.75 - 0.15 * (1.0 - k),
            0.85 - 0.35 * (1.0 - k),
        ];
        Light {
            sun_dir,
            sun,
            ambient,
            zenith,
            horizon,
        }
    }
}

/// Render the camera image (RGB8) seen from camera-0 coordinates offset `b`.
/// `ids`, when given, receives per pixel what the pixel's ray hit.
pub fn render_camera(
    world: &World,
    rig: &Rig,
    k: &Intrinsics,
    b: [f64; 3],
    lighting: &Lighting,
    rng: &mut Rng,
    ids: Option<&mut Vec<Target>>,
) -> Vec<u8> {
    let m = rig.world_from_cam0();
    let origin = m * nalgebra::Vector4::new(-b[0], -b[1], -b[2], 1.0);
    let pose = (
        m.fixed_view::<3, 3>(0, 0).into_owned(),
        V3::new(origin.x, origin.y, origin.z),
    );
    render_rays(
        world,
        pose,
        k.width,
        k.height,
        lighting,
        rng,
        ids,
        |u, v| {
            Some([
                (u as f64 + 0.5 - k.cx) / k.fx,
                (v as f64 + 0.5 - k.cy) / k.fy,
                1.0,
            ])
        },
    )
}

/// A fisheye camera of the rig: its MEI calibration and where it sits on the car.
#[derive(Debug, Clone, PartialEq)]
pub struct FisheyeCamera {
    pub calibration: liploc_fisheye::MeiCalibration,
    /// `T_velo_from_cam`: camera axes x right, y down, z along the optical axis.
    pub velo_from_cam: Matrix4<f64>,
}

/// KITTI-360's two fisheye cameras, `image_02` looking left of the car and `image_03`
/// looking right, each 0.75 m to its side of the Velodyne and 0.25 m below it, with
/// MEI calibrations like KITTI-360's own, scaled by `scale` (1.0 = 1400 x 1400).
pub fn kitti360_fisheyes(scale: f64) -> [FisheyeCamera; 2] {
    let (left, right) = (
        liploc_fisheye::kitti360_like_image_02(),
        liploc_fisheye::kitti360_like_image_03(),
    );
    // Columns: the camera's x, y, z axes in Velodyne coordinates (x forward, y left, z up).
    let mount = |x: [f64; 3], z: [f64; 3], y_offset: f64| {
        Matrix4::new(
            x[0], 0.0, z[0], 0.0, //
            x[1], 0.0, z[1], y_offset, //
            x[2], -1.0, z[2], -0.25, //
            0.0, 0.0, 0.0, 1.0,
        )
    };
    [
        FisheyeCamera {
            calibration: left.scaled(scale),
            velo_from_cam: mount([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.75),
        },
        FisheyeCamera {
            calibration: right.scaled(scale),
            velo_from_cam: mount([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], -0.75),
        },
    ]
}

/// Render one fisheye camera's image (RGB8): each pixel's ray through the MEI model,
/// black outside the lens's image. `ids` as for [`render_camera`] (`Sky` outside).
pub fn render_fisheye(
    world: &World,
    rig: &Rig,
    camera: &FisheyeCamera,
    lighting: &Lighting,
    rng: &mut Rng,
    ids: Option<&mut Vec<Target>>,
) -> Vec<u8> {
    let cal = &camera.calibration;
    let m = rig.world_from_velo * camera.velo_from_cam;
    let pose = (
        m.fixed_view::<3, 3>(0, 0).into_owned(),
        V3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
    );
    render_rays(
        world,
        pose,
        cal.width,
        cal.height,
        lighting,
        rng,
        ids,
        |u, v| cal.unproject(u as f64, v as f64),
    )
}

/// Trace and shade one ray per pixel from a camera at `(rotation, origin)` in the world;
/// `ray(u, v)` gives the direction in camera coordinates, or `None` for a pixel that sees
/// nothing (black).
#[allow(clippy::too_many_arguments)]
fn render_rays(
    world: &World,
    (rot, origin): (Matrix3<f64>, V3),
    width: u32,
    height: u32,
    lighting: &Lighting,
    rng: &mut Rng,
    mut ids: Option<&mut Vec<Target>>,
    ray: impl Fn(u32, u32) -> Option<[f64; 3]>,
) -> Vec<u8> {
    let l = lighting.light();
    let mut img = Vec::with_capacity((width * height * 3) as usize);
    if let Some(ids) = ids.as_deref_mut() {
        ids.clear();
    }
    for v in 0..height {
        for u in 0..width {
            let Some(dc) = ray(u, v) else {
                if let Some(ids) = ids.as_deref_mut() {
                    ids.push(Target::Sky);
                }
                img.extend_from_slice(&[0, 0, 0]);
                continue;
            };
            let d = v3(rot * Vector3::from(dc).normalize());
            let hit = world.trace(origin, d, 2000.0);
            if let Some(ids) = ids.as_deref_mut() {
                ids.push(hit.target);
            }
            let rgb = if hit.target == Target::Sky {
                let t = d.z.clamp(0.0, 1.0).sqrt();
                let glow = d.dot(l.sun_dir).max(0.0).powi(64) * 0.8;
                [0, 1, 2].map(|c| l.horizon[c] * (1.0 - t) + l.zenith[c] * t + glow)
            } else {
                let p = origin + d * hit.t;
                let (albedo, _) = world.albedo_at(&hit, p);
                let mut lambert = hit.normal.dot(l.sun_dir).max(0.0);
                if lambert > 0.0
                    && lighting.shadows
                    && world.occluded(p + hit.normal * 1e-4, l.sun_dir, 400.0)
                {
                    lambert = 0.0;
                }
                let haze = 1.0 - (-hit.t / 400.0).exp();
                [0, 1, 2].map(|c| {
                    let lit = albedo[c] * (l.ambient[c] + l.sun[c] * lambert);
                    lit * (1.0 - haze) + l.horizon[c] * haze
                })
            };
            for c in rgb {
                let srgb = c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + rng.normal() * 1.5;
                img.push(srgb.round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    img
}
