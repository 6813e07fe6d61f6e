//! liploc-synth: a synthetic driving world that writes the KITTI odometry and KITTI-360
//! on-disk layouts, so the whole pipeline runs, and is measured, without the real data.
//!
//! A town ([`town`]) is a street grid with buildings, trees, poles, walls and parked cars,
//! fixed by its seed and style. Drives ([`drive`]) follow routes through it (other
//! routes, lanes, the opposite direction), at a time of day, with parked cars changed.
//! Sensors ([`sensors`]) simulate a Velodyne HDL-64E and the KITTI colour camera by ray
//! casting through a uniform grid ([`world`]). [`layout`] writes the files.
//!
//! ```no_run
//! use liploc_synth::{generate, SynthConfig};
//! let config = SynthConfig::small("/tmp/synth".into());
//! generate(&config, &|| {}).unwrap();
//! ```

pub mod drive;
pub mod geometry;
pub mod layout;
pub mod rng;
pub mod rosbag;
pub mod sensors;
pub mod town;
pub mod world;

use drive::{trajectory, DriveParams};
use layout::{frame_paths, png_bytes, scan_bytes, write_sequence_files, Layout, SequenceFiles};
use liploc_core::{Error, Result};
use liploc_io::atomic::write_atomic;
use rayon::prelude::*;
use rng::{hash, unit, Rng};
use sensors::{lidar_scan, render_camera, Intrinsics, LidarParams, Lighting, Rig, CAM2_OFFSET_M};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use town::{Town, TownParams};

pub const SYNTH_FORMAT: &str = "liploc.synth/1";

/// Everything that determines the files written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub out: PathBuf,
    pub layout: Layout,
    /// Sequence names (`00`, `01`, ...); sequence k drives route `route_seed + k`.
    pub sequences: Vec<String>,
    pub frames: usize,
    /// Sensor noise seed.
    pub seed: u64,
    pub town: TownParams,
    pub drive: DriveParams,
    /// 0 = the town's own parked cars; another value moves, adds, removes some.
    pub parked_cars_seed: u64,
    pub lighting: Lighting,
    pub image_scale: f64,
    pub lidar: LidarParams,
    /// First frame number (KITTI-360 numbering need not start at 0).
    pub start_frame: u64,
    /// Fraction of frames written without a pose (KITTI-360 only).
    pub pose_dropout: f64,
    /// Fraction of frames whose scan is left out (the image stays), as on real drives.
    #[serde(default)]
    pub scan_dropout: f64,
    /// Fraction of frames whose camera image is left out (the scan stays).
    #[serde(default)]
    pub image_dropout: f64,
    /// KITTI-360 layout: also render the two fisheye cameras at this scale of their
    /// 1400 x 1400 images (`None`: no fisheye images).
    #[serde(default)]
    pub fisheye_scale: Option<f64>,
    /// Rosbag layout: how the camera images travel.
    #[serde(default)]
    pub bag_camera: rosbag::BagCamera,
}

impl SynthConfig {
    /// A short, cheap run (tests, smoke checks).
    pub fn small(out: PathBuf) -> Self {
        Self {
            out,
            layout: Layout::Kitti,
            sequences: vec!["00".into()],
            frames: 10,
            seed: 1,
            town: TownParams {
                blocks: 3,
                ..TownParams::new(1, town::Style::Downtown)
            },
            drive: DriveParams {
                route_seed: 1,
                reverse: false,
                lane_offset_m: 0.0,
                step_m: 1.0,
            },
            parked_cars_seed: 0,
            lighting: Lighting {
                time_of_day_h: 12.0,
                shadows: true,
            },
            image_scale: 0.25,
            lidar: LidarParams {
                azimuth_steps: 500,
                ..LidarParams::default()
            },
            start_frame: 0,
            pose_dropout: 0.0,
            scan_dropout: 0.0,
            image_dropout: 0.0,
            fisheye_scale: None,
            bag_camera: rosbag::BagCamera::Raw,
        }
    }

    /// The fisheye cameras, when they are rendered.
    pub fn fisheyes(&self) -> Option<[sensors::FisheyeCamera; 2]> {
        self.fisheye_scale.map(sensors::kitti360_fisheyes)
    }

    pub fn intrinsics(&self) -> Intrinsics {
        match self.layout {
            Layout::Kitti | Layout::Rosbag => Intrinsics::kitti(self.image_scale),
            Layout::Kitti360 => Intrinsics::kitti360(self.image_scale),
        }
    }

    /// Camera offset from camera 0 of the camera whose images are written.
    pub fn camera_offset(&self) -> [f64; 3] {
        match self.layout {
            Layout::Kitti | Layout::Rosbag => CAM2_OFFSET_M,
            Layout::Kitti360 => [0.0; 3],
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Usage(m));
        if self.frames == 0 {
            return bad("--frames must be at least 1".into());
        }
        if self.image_scale.is_nan() || self.image_scale <= 0.0 || self.image_scale > 2.0 {
            return bad(format!(
                "--image-scale {} must be in (0, 2]",
                self.image_scale
            ));
        }
        if self.drive.step_m.is_nan() || self.drive.step_m <= 0.05 {
            return bad("--step must be above 0.05 m".into());
        }
        if self.drive.lane_offset_m.abs() > 3.0 {
            return bad("--lane-offset beyond 3 m leaves the road".into());
        }
        for (flag, v) in [
            ("--pose-dropout", self.pose_dropout),
            ("--scan-dropout", self.scan_dropout),
            ("--image-dropout", self.image_dropout),
        ] {
            if !(0.0..1.0).contains(&v) {
                return bad(format!("{flag} must be in [0, 1)"));
            }
        }
        if let Some(f) = self.fisheye_scale {
            if self.layout != Layout::Kitti360 {
                return bad("--fisheye: KITTI-360's fisheye cameras need --layout kitti360".into());
            }
            if f.is_nan() || f <= 0.0 || f > 1.0 {
                return bad(format!("--fisheye-scale {f} must be in (0, 1]"));
            }
        }
        if self.sequences.is_empty() {
            return bad("no --sequences given".into());
        }
        Ok(())
    }
}

/// Simulate one frame: the LiDAR returns and the camera image (RGB8). With `ids`, the
/// camera also reports what each pixel's ray hit (tests use it for consistency checks).
pub fn render_frame(
    config: &SynthConfig,
    world: &world::World,
    seq_no: usize,
    index: u64,
    rig: &Rig,
    ids: Option<&mut Vec<world::Target>>,
) -> (Vec<sensors::Return>, Vec<u8>) {
    let mut rng = Rng::from_parts(&[config.seed, seq_no as u64, index, 0x5e45]);
    let returns = lidar_scan(world, rig, &config.lidar, &mut rng);
    let k = config.intrinsics();
    let rgb = render_camera(
        world,
        rig,
        &k,
        config.camera_offset(),
        &config.lighting,
        &mut rng,
        ids,
    );
    (returns, rgb)
}

/// Render the two fisheye cameras' images (RGB8), left then right, when the config has
/// them. Their noise is drawn apart from the perspective camera's, which stays the same.
pub fn render_fisheye_pair(
    config: &SynthConfig,
    world: &world::World,
    seq_no: usize,
    index: u64,
    rig: &Rig,
    mut ids: Option<&mut [Vec<world::Target>; 2]>,
) -> Option<[Vec<u8>; 2]> {
    let cameras = config.fisheyes()?;
    let mut rng = Rng::from_parts(&[config.seed, seq_no as u64, index, 0xf15e]);
    Some([0, 1].map(|k| {
        let ids = ids.as_deref_mut().map(|i| &mut i[k]);
        sensors::render_fisheye(world, rig, &cameras[k], &config.lighting, &mut rng, ids)
    }))
}

/// Render and write one frame; returns the number of LiDAR points.
fn write_frame(
    config: &SynthConfig,
    world: &world::World,
    seq_no: usize,
    seq: &str,
    index: u64,
    rig: &Rig,
) -> Result<usize> {
    let (returns, rgb) = render_frame(config, world, seq_no, index, rig, None);
    let points: Vec<[f32; 4]> = returns.iter().map(|r| r.point).collect();
    let k = config.intrinsics();
    let (scan_path, image_path) = frame_paths(config.layout, &config.out, seq, index);
    write_atomic(&scan_path, &scan_bytes(&points))?;
    write_atomic(&image_path, &png_bytes(&rgb, k.width, k.height))?;
    if let (Some(images), Some(cameras)) = (
        render_fisheye_pair(config, world, seq_no, index, rig, None),
        config.fisheyes(),
    ) {
        for ((img, camera), path) in
            images
                .iter()
                .zip(&cameras)
                .zip(layout::fisheye_paths(&config.out, seq, index))
        {
            let c = &camera.calibration;
            write_atomic(&path, &png_bytes(img, c.width, c.height))?;
        }
    }
    Ok(points.len())
}

/// The vehicle's poses at a sequence's frames.
fn trajectory_of(config: &SynthConfig, town: &Town, seq_no: usize) -> Vec<drive::VehiclePose> {
    let drive = DriveParams {
        route_seed: config.drive.route_seed.wrapping_add(seq_no as u64),
        ..config.drive
    };
    trajectory(&town.ground, &drive, config.frames)
}

/// The rigs of a sequence's frames.
pub fn sequence_rigs(config: &SynthConfig, town: &Town, seq_no: usize) -> Vec<Rig> {
    trajectory_of(config, town, seq_no)
        .iter()
        .map(|p| Rig::at(p.x, p.y, p.yaw))
        .collect()
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    pub frames: usize,
    pub points: usize,
    pub objects: usize,
}

/// Generate every sequence of `config`; `progress` is called once per finished frame.
pub fn generate(config: &SynthConfig, progress: &(dyn Fn() + Sync)) -> Result<Summary> {
    config.validate()?;
    if config.layout == Layout::Rosbag {
        return generate_bags(config, progress);
    }
    let town = Town::generate(config.town);
    let world = town.world(config.parked_cars_seed);
    let mut summary = Summary {
        objects: world.objects.len(),
        ..Summary::default()
    };
    for (seq_no, seq) in config.sequences.iter().enumerate() {
        let rigs = sequence_rigs(config, &town, seq_no);
        let indices: Vec<u64> = (0..config.frames as u64)
            .map(|i| config.start_frame + i)
            .collect();
        let points: Vec<Result<usize>> = indices
            .par_iter()
            .zip(rigs.par_iter())
            .map(|(&index, rig)| {
                let n = write_frame(config, &world, seq_no, seq, index, rig);
                progress();
                n
            })
            .collect();
        for p in points {
            summary.points += p?;
        }
        summary.frames += indices.len();
        drop_files(config, seq_no, seq, &indices)?;
        let without_pose: Vec<bool> = indices
            .iter()
            .map(|&i| {
                config.layout == Layout::Kitti360
                    && unit(hash(&[config.seed, seq_no as u64, i, 0xd0])) < config.pose_dropout
            })
            .collect();
        // ~1 m per frame at 10 m/s: 10 Hz timestamps.
        let timestamps_s: Vec<f64> = (0..indices.len())
            .map(|i| i as f64 * 0.1 * config.drive.step_m)
            .collect();
        let world_from_velo: Vec<_> = rigs.iter().map(|r| r.world_from_velo).collect();
        write_sequence_files(&SequenceFiles {
            layout: config.layout,
            root: &config.out,
            seq,
            intrinsics: config.intrinsics(),
            indices: &indices,
            timestamps_s: &timestamps_s,
            world_from_velo: &world_from_velo,
            without_pose: &without_pose,
            fisheyes: config.fisheyes(),
        })?;
    }
    write_synth_json(config)?;
    Ok(summary)
}

/// The rosbag layout: each sequence rendered into a staging KITTI layout, then written
/// as `<out>/<sequence>.mcap` from it (crate::rosbag), and the staging removed.
fn generate_bags(config: &SynthConfig, progress: &(dyn Fn() + Sync)) -> Result<Summary> {
    if config.scan_dropout > 0.0 || config.image_dropout > 0.0 {
        return Err(Error::Usage(
            "--scan-dropout / --image-dropout: a bag's gaps come from its clocks (liploc-preprocess --max-dt); use the kitti layout for missing files".into(),
        ));
    }
    let staging = config.out.join(".kitti-staging");
    let kitti = SynthConfig {
        out: staging.clone(),
        layout: Layout::Kitti,
        ..config.clone()
    };
    let summary = generate(&kitti, progress)?;
    let town = Town::generate(config.town);
    for (seq_no, seq) in config.sequences.iter().enumerate() {
        let rigs = sequence_rigs(config, &town, seq_no);
        let indices: Vec<u64> = (0..config.frames as u64)
            .map(|i| config.start_frame + i)
            .collect();
        let timestamps_s: Vec<f64> = (0..indices.len())
            .map(|i| i as f64 * 0.1 * config.drive.step_m)
            .collect();
        let world_from_velo: Vec<_> = rigs.iter().map(|r| r.world_from_velo).collect();
        let world = town.world(config.parked_cars_seed);
        let path = trajectory_of(config, &town, seq_no);
        let render_between = |pos: usize| -> Result<Vec<u8>> {
            let (a, b) = (&path[pos], &path[pos + 1]);
            let yaw = a.yaw
                + 0.5 * (b.yaw - a.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - 0.5 * std::f64::consts::PI;
            let rig = Rig::at(0.5 * (a.x + b.x), 0.5 * (a.y + b.y), yaw);
            // Noise drawn apart from the frames' own images.
            let mut rng = Rng::from_parts(&[config.seed, seq_no as u64, indices[pos], 0xb7e3]);
            Ok(render_camera(
                &world,
                &rig,
                &config.intrinsics(),
                config.camera_offset(),
                &config.lighting,
                &mut rng,
                None,
            ))
        };
        rosbag::write_bag(
            &rosbag::BagDrive {
                kitti_root: &staging,
                seq,
                indices: &indices,
                timestamps_s: &timestamps_s,
                world_from_velo: &world_from_velo,
                intrinsics: config.intrinsics(),
                camera: config.bag_camera,
                render_between: &render_between,
            },
            &config.out.join(format!("{seq}.mcap")),
        )?;
    }
    std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
    write_synth_json(config)?;
    Ok(summary)
}

/// Remove the scans and images that `scan_dropout` / `image_dropout` leave out (never
/// both of one frame), so readers meet the gaps real drives have.
fn drop_files(config: &SynthConfig, seq_no: usize, seq: &str, indices: &[u64]) -> Result<()> {
    for &i in indices {
        let (scan, image) = layout::frame_paths(config.layout, &config.out, seq, i);
        let draw = |salt: u64| unit(hash(&[config.seed, seq_no as u64, i, salt]));
        let gone = if draw(0xd1) < config.scan_dropout {
            Some(scan)
        } else if draw(0xd2) < config.image_dropout {
            Some(image)
        } else {
            None
        };
        if let Some(p) = gone {
            std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    Ok(())
}

/// `synth.json` beside the data: one entry per sequence, merged with earlier runs into
/// the same folder (a mapping drive and later query drives).
fn write_synth_json(config: &SynthConfig) -> Result<()> {
    let path = config.out.join("synth.json");
    let mut doc = match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str::<serde_json::Value>(&text)
            .map_err(|e| Error::invalid(&path, format!("not JSON: {e}")))?,
        Err(_) => serde_json::json!({}),
    };
    if doc
        .get("format")
        .and_then(|f| f.as_str())
        .is_some_and(|f| f != SYNTH_FORMAT)
    {
        return Err(Error::Format {
            path,
            expected: SYNTH_FORMAT.into(),
            found: doc["format"].to_string(),
        });
    }
    doc["format"] = SYNTH_FORMAT.into();
    doc["tool"] = "liploc-synth".into();
    doc["tool_version"] = env!("CARGO_PKG_VERSION").into();
    doc["pose_frame_note"] =
        "KITTI layout: camera-0 poses relative to the first frame. KITTI-360 layout: \
        the pose frame is the Velodyne frame (calib_cam_to_pose = calib_cam_to_velo)."
            .into();
    if !doc["sequences"].is_object() {
        doc["sequences"] = serde_json::json!({});
    }
    for (k, seq) in config.sequences.iter().enumerate() {
        let mut entry = serde_json::to_value(config).expect("config serialises");
        entry["route_seed_of_this_sequence"] =
            config.drive.route_seed.wrapping_add(k as u64).into();
        entry["intrinsics"] = serde_json::to_value(config.intrinsics()).expect("serialises");
        doc["sequences"][seq] = entry;
    }
    let text = serde_json::to_string_pretty(&doc).expect("serialises");
    write_atomic(&path, text.as_bytes())
}
