//! The synthetic world's promises: determinism, sensor geometry, camera/LiDAR consistency
//! through the written calibration, pose chaining with `Tr`, readable layouts, and places
//! that differ from each other.

use liploc_datasets::calib::{read_key_values, read_odometry_calibration, transform};
use liploc_datasets::{
    open_fisheye, open_sequence, read_image, read_scan, DatasetKind, MissingFisheye,
};
use liploc_fisheye::MeiCalibration;
use liploc_synth::geometry::{Shape, V3};
use liploc_synth::layout::{write_sequence_files, Layout, SequenceFiles};
use liploc_synth::rng::Rng;
use liploc_synth::sensors::{
    hdl64_elevations_deg, lidar_scan, t_cam0_from_velo, Intrinsics, LidarParams, Rig,
};
use liploc_synth::town::Town;
use liploc_synth::world::{Ground, Kind, Material, Object, Surface, Target, World};
use liploc_synth::{generate, render_fisheye_pair, render_frame, sequence_rigs, SynthConfig};
use nalgebra::{Matrix4, Vector4};
use std::collections::BTreeMap;
use std::path::Path;

fn all_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn generate_with_threads(config: &SynthConfig, threads: usize) {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| generate(config, &|| {}).unwrap());
}

#[test]
fn same_seed_same_bytes_on_any_thread_count_and_other_seed_differs() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let mut config = SynthConfig::small(a.path().to_path_buf());
    config.frames = 4;
    generate_with_threads(&config, 1);
    config.out = b.path().to_path_buf();
    generate_with_threads(&config, 2);
    let (fa, fb) = (all_files(a.path()), all_files(b.path()));
    assert!(fa.len() > 8);
    // synth.json records the output folder, which differs; everything else is identical.
    for (name, bytes) in &fa {
        if name != "synth.json" {
            assert_eq!(
                Some(bytes),
                fb.get(name),
                "{name} differs between 1 and 2 threads"
            );
        }
    }
    config.out = c.path().to_path_buf();
    config.town.seed = 2;
    generate_with_threads(&config, 2);
    let fc = all_files(c.path());
    let differing = fa
        .iter()
        .filter(|(n, b)| n.ends_with(".bin") && fc.get(*n) != Some(b))
        .count();
    assert_eq!(differing, 4, "another town must give other scans");
}

fn plain(albedo: [f64; 3]) -> Material {
    Material {
        albedo,
        reflectance: 0.5,
        surface: Surface::Plain,
    }
}

fn wall(min: V3, max: V3) -> Object {
    Object {
        shape: Shape::Box { min, max },
        material: plain([0.7, 0.6, 0.5]),
        kind: Kind::Wall,
    }
}

#[test]
fn lidar_sees_a_wall_at_its_distance_with_hdl64_beams() {
    let world = World::new(
        vec![wall(V3::new(10.0, -50.0, 0.0), V3::new(10.5, 50.0, 30.0))],
        Ground::plain(),
    );
    let rig = Rig::at(0.0, 0.0, 0.0);
    let params = LidarParams {
        azimuth_steps: 720,
        range_noise_m: 0.02,
        dropout: 0.0,
    };
    let returns = lidar_scan(&world, &rig, &params, &mut Rng::new(3));
    let elevations = hdl64_elevations_deg();
    assert_eq!(elevations.len(), 64);
    assert!((elevations[0] - 2.0).abs() < 1e-9 && (elevations[63] + 24.9).abs() < 1e-9);
    let mut wall_beams = std::collections::BTreeSet::new();
    for r in &returns {
        let [x, y, z, i] = r.point;
        let range = (x * x + y * y + z * z).sqrt();
        let elevation = (z / range).asin().to_degrees() as f64;
        let beam = elevations.iter().position(|e| (e - elevation).abs() < 0.01);
        assert!(
            beam.is_some(),
            "elevation {elevation} is not an HDL-64E beam"
        );
        assert!((0.0..=1.0).contains(&i));
        match r.target {
            Target::Object(0) => {
                // The wall face is at x = 10 m; noise is 2 cm along the ray.
                assert!((x - 10.0).abs() < 0.12, "wall point at x = {x}");
                wall_beams.insert(beam.unwrap());
            }
            Target::Ground => {
                // Ground is 1.73 m below the sensor.
                assert!((z + 1.73).abs() < 0.12, "ground point at z = {z}");
            }
            other => panic!("unexpected target {other:?}"),
        }
    }
    // Beams that reach the wall before the ground: tan(e) > -1.73 / 10.
    let expected = elevations
        .iter()
        .filter(|e| e.to_radians().tan() > -1.73 / 10.0)
        .count();
    assert_eq!(wall_beams.len(), expected);
    // The lowest beam pointing backwards meets the ground at 1.73 / sin(24.9 deg) = 4.107 m.
    let behind: Vec<f32> = returns
        .iter()
        .filter(|r| r.point[0] < 0.0 && r.point[1].abs() < 0.05)
        .map(|r| r.point)
        .filter(|p| {
            ((p[2] / (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
                .asin()
                .to_degrees()
                + 24.9)
                .abs()
                < 0.01
        })
        .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
        .collect();
    assert!(!behind.is_empty());
    for r in behind {
        assert!((r - 4.107).abs() < 0.1, "range {r}");
    }
}

#[test]
fn lidar_points_project_onto_the_same_object_through_the_written_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::small(dir.path().to_path_buf());
    config.frames = 3;
    config.image_scale = 0.5;
    generate(&config, &|| {}).unwrap();
    let seq = open_sequence(DatasetKind::Kitti, dir.path(), "00").unwrap();
    let calib = read_odometry_calibration(&dir.path().join("sequences/00/calib.txt")).unwrap();
    let town = Town::generate(config.town);
    let world = town.world(config.parked_cars_seed);
    let rigs = sequence_rigs(&config, &town, 0);
    let k = config.intrinsics();
    let (mut checked, mut agree) = (0usize, 0usize);
    for (f, rig) in seq.frames.iter().zip(&rigs) {
        let mut ids = Vec::new();
        let (returns, rgb) = render_frame(&config, &world, 0, f.index, rig, Some(&mut ids));
        // What was rendered is what was written.
        let written = read_scan(&f.scan_path).unwrap().points;
        assert_eq!(written, returns.iter().map(|r| r.point).collect::<Vec<_>>());
        let img = read_image(&f.image_path).unwrap();
        assert_eq!(
            (img.width, img.height, &img.data),
            (k.width, k.height, &rgb)
        );
        for r in returns
            .iter()
            .filter(|r| matches!(r.target, Target::Object(_)))
        {
            let p = r.point;
            let cam = calib.p2
                * (calib.t_cam0_from_velo
                    * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0));
            if cam.z < 1.0 {
                continue;
            }
            let (u, v) = (cam.x / cam.z, cam.y / cam.z);
            if u < 1.0 || v < 1.0 || u >= k.width as f64 - 1.0 || v >= k.height as f64 - 1.0 {
                continue;
            }
            checked += 1;
            // Object edges and the small camera-LiDAR parallax: accept the 3x3 neighbourhood.
            let hit = (-1i64..=1).any(|dv| {
                (-1i64..=1).any(|du| {
                    ids[((v as i64 + dv) as u32 * k.width + (u as i64 + du) as u32) as usize]
                        == r.target
                })
            });
            agree += hit as usize;
        }
    }
    assert!(checked > 1000, "only {checked} points in view");
    let fraction = agree as f64 / checked as f64;
    assert!(
        fraction > 0.95,
        "only {fraction:.3} of projected points land on their object"
    );
}

#[test]
fn fisheye_images_agree_with_lidar_through_the_mei_model_read_back_from_disk() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::small(dir.path().to_path_buf());
    config.layout = Layout::Kitti360;
    config.sequences = vec!["0".into()];
    config.frames = 2;
    config.fisheye_scale = Some(0.25);
    generate(&config, &|| {}).unwrap();
    let seq = open_fisheye(dir.path(), "0", MissingFisheye::Drop).unwrap();
    assert_eq!(seq.frames.len(), 2);
    let cal_dir = dir.path().join("calibration");
    let cam_to_pose = cal_dir.join("calib_cam_to_pose.txt");
    let kv = read_key_values(&cam_to_pose).unwrap();
    let town = Town::generate(config.town);
    let world = town.world(config.parked_cars_seed);
    let rigs = sequence_rigs(&config, &town, 0);
    let (mut checked, mut agree, mut both_sides) = (0usize, 0usize, [0usize; 2]);
    for (f, rig) in seq.frames.iter().zip(&rigs) {
        let mut ids = [Vec::new(), Vec::new()];
        let images = render_fisheye_pair(&config, &world, 0, f.index, rig, Some(&mut ids)).unwrap();
        let (returns, _) = render_frame(&config, &world, 0, f.index, rig, None);
        let written = [&f.image_path, f.right_image_path.as_ref().unwrap()];
        for (k, camera) in ["image_02", "image_03"].iter().enumerate() {
            // Everything from the files: the model, the mounting, the image.
            let cal = MeiCalibration::read(&cal_dir.join(format!("{camera}.yaml"))).unwrap();
            let velo_from_cam = transform(&cam_to_pose, &kv, camera).unwrap();
            let cam_from_velo = velo_from_cam.try_inverse().unwrap();
            let img = read_image(written[k]).unwrap();
            assert_eq!(
                (img.width, img.height, &img.data),
                (cal.width, cal.height, &images[k])
            );
            for r in returns
                .iter()
                .filter(|r| matches!(r.target, Target::Object(_)))
            {
                let p = r.point;
                let c = cam_from_velo * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
                if (c.x * c.x + c.y * c.y + c.z * c.z).sqrt() < 2.0 {
                    continue;
                }
                let Some([u, v]) = cal.project([c.x, c.y, c.z]) else {
                    continue;
                };
                let (u, v) = (u.round() as i64, v.round() as i64);
                let (w, h) = (cal.width as i64, cal.height as i64);
                if u < 1 || v < 1 || u >= w - 1 || v >= h - 1 {
                    continue;
                }
                checked += 1;
                both_sides[k] += 1;
                // Object edges and the 0.75 m camera-LiDAR parallax: the 3x3 neighbourhood.
                let hit = (-1i64..=1).any(|dv| {
                    (-1i64..=1).any(|du| ids[k][((v + dv) * w + u + du) as usize] == r.target)
                });
                agree += hit as usize;
            }
        }
    }
    assert!(
        both_sides.iter().all(|&n| n > 500),
        "points in view per camera: {both_sides:?}"
    );
    let fraction = agree as f64 / checked as f64;
    eprintln!("fisheye consistency: {agree} of {checked} ({both_sides:?})");
    assert!(
        fraction > 0.93,
        "only {fraction:.3} of {checked} projected points land on their object"
    );
}

#[test]
fn poses_chain_with_tr_on_a_wall_facing_the_direction_of_travel() {
    // A wall across the road 40 m ahead, poles beside it; the car drives straight at it.
    let objects = vec![
        wall(V3::new(40.0, -30.0, 0.0), V3::new(41.0, 30.0, 15.0)),
        wall(V3::new(30.0, 6.0, 0.0), V3::new(30.3, 6.3, 8.0)),
    ];
    let world = World::new(objects, Ground::plain());
    let rigs: Vec<Rig> = (0..6)
        .map(|i| Rig::at(i as f64 * 1.5, 0.0, 0.02 * i as f64))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let params = LidarParams {
        azimuth_steps: 900,
        range_noise_m: 0.0,
        dropout: 0.0,
    };
    let mut scans = Vec::new();
    for (i, rig) in rigs.iter().enumerate() {
        let returns = lidar_scan(&world, rig, &params, &mut Rng::new(i as u64));
        let points: Vec<[f32; 4]> = returns
            .iter()
            .filter(|r| r.target == Target::Object(0))
            .map(|r| r.point)
            .collect();
        let (scan, image) =
            liploc_synth::layout::frame_paths(Layout::Kitti, dir.path(), "00", i as u64);
        std::fs::create_dir_all(scan.parent().unwrap()).unwrap();
        std::fs::write(&scan, liploc_synth::layout::scan_bytes(&points)).unwrap();
        std::fs::create_dir_all(image.parent().unwrap()).unwrap();
        std::fs::write(&image, liploc_synth::layout::png_bytes(&[0; 12], 2, 2)).unwrap();
        scans.push(points);
    }
    let indices: Vec<u64> = (0..6).collect();
    write_sequence_files(&SequenceFiles {
        layout: Layout::Kitti,
        root: dir.path(),
        seq: "00",
        intrinsics: Intrinsics::kitti(0.1),
        indices: &indices,
        timestamps_s: &[0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
        world_from_velo: &rigs.iter().map(|r| r.world_from_velo).collect::<Vec<_>>(),
        without_pose: &[false; 6],
        fisheyes: None,
    })
    .unwrap();
    // Everything below comes from the files: poses/00.txt and calib.txt's Tr.
    let seq = open_sequence(DatasetKind::Kitti, dir.path(), "00").unwrap();
    let tr = read_odometry_calibration(&dir.path().join("sequences/00/calib.txt"))
        .unwrap()
        .t_cam0_from_velo;
    assert_eq!(tr, t_cam0_from_velo());
    let pose = |i: usize| seq.frames[i].pose.unwrap().matrix4();
    let velo_i_from_velo_j = |i: usize, j: usize| -> Matrix4<f64> {
        tr.try_inverse().unwrap() * pose(i).try_inverse().unwrap() * pose(j) * tr
    };
    for (j, scan) in scans.iter().enumerate().skip(1) {
        let m = velo_i_from_velo_j(0, j);
        // Wall points of frame j, moved into frame 0, lie on the wall face as frame 0 sees it:
        // in frame 0 (at the origin, heading 0) the face is the plane x = 40.
        let mut worst: f64 = 0.0;
        for p in scan {
            let q = m * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
            worst = worst.max((q.x - 40.0).abs());
        }
        assert!(!scan.is_empty());
        assert!(
            worst < 0.01,
            "frame {j}: wall points off the wall by {worst} m"
        );
        // Without the chain the error is the distance driven.
        let raw = scans[j]
            .iter()
            .map(|p| (p[0] as f64 - 40.0).abs())
            .fold(0.0, f64::max);
        assert!(raw > 1.0);
    }
}

#[test]
fn trajectory_spacing_and_kitti_poses_match_the_render_rigs() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::small(dir.path().to_path_buf());
    config.frames = 12;
    config.lidar.azimuth_steps = 100;
    generate(&config, &|| {}).unwrap();
    let seq = open_sequence(DatasetKind::Kitti, dir.path(), "00").unwrap();
    let rigs = sequence_rigs(&config, &Town::generate(config.town), 0);
    let w0_inv = rigs[0].world_from_cam0().try_inverse().unwrap();
    for (f, rig) in seq.frames.iter().zip(&rigs) {
        let expected = w0_inv * rig.world_from_cam0();
        let got = f.pose.unwrap().matrix4();
        assert!((got - expected).abs().max() < 1e-6, "frame {}", f.index);
    }
    for w in seq.frames.windows(2) {
        let (a, b) = (
            w[0].pose.unwrap().translation(),
            w[1].pose.unwrap().translation(),
        );
        let step = ((b[0] - a[0]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
        assert!((0.9..1.1).contains(&step), "step {step} m");
        assert!((b[1] - a[1]).abs() < 1e-6, "height changes on flat ground");
    }
    assert_eq!(seq.frames[3].timestamp_ns, 300_000_000);
}

#[test]
fn both_layouts_read_back_and_preprocess() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::small(dir.path().to_path_buf());
    config.frames = 6;
    config.lidar.azimuth_steps = 1000;
    generate(&config, &|| {}).unwrap();
    let seq = open_sequence(DatasetKind::Kitti, dir.path(), "00").unwrap();
    assert_eq!(seq.frames.len(), 6);
    let semantic = open_sequence(DatasetKind::SemanticKitti, dir.path(), "00").unwrap();
    assert_eq!(semantic.frames[5].pose, seq.frames[5].pose);

    let dir360 = tempfile::tempdir().unwrap();
    let mut c360 = config.clone();
    c360.out = dir360.path().to_path_buf();
    c360.layout = Layout::Kitti360;
    c360.sequences = vec!["0002".into()];
    c360.start_frame = 100;
    c360.pose_dropout = 0.4;
    c360.frames = 10;
    generate(&c360, &|| {}).unwrap();
    let seq360 = open_sequence(DatasetKind::Kitti360, dir360.path(), "2").unwrap();
    assert_eq!(seq360.frames.first().unwrap().index, 100);
    assert_eq!(seq360.frames.len(), 10);
    let without = seq360.frames_without_pose();
    assert!(without > 0 && without < 10, "{without} frames without pose");
    // KITTI-360 poses are the rigs' world_from_velo.
    let rigs = sequence_rigs(&c360, &Town::generate(c360.town), 0);
    for (f, rig) in seq360.frames.iter().zip(&rigs) {
        if let Some(p) = f.pose {
            assert!((p.matrix4() - rig.world_from_velo).abs().max() < 1e-6);
        }
    }
    assert_eq!(
        read_image(&seq360.frames[0].image_path).unwrap().width,
        Intrinsics::kitti360(0.25).width
    );

    for (s, name) in [(&seq, "kitti.mcap"), (&seq360, "kitti360.mcap")] {
        let out = dir.path().join(name);
        let params = liploc_preprocess::PreprocessParams::default();
        let outcome =
            liploc_preprocess::run(s, &params, &Default::default(), &out, |_| {}).unwrap();
        assert_eq!(outcome.meta.frame_count as usize, s.frames.len());
        let valid = outcome.stats.valid_pixels as f64 / outcome.stats.pixels as f64;
        assert!((0.3..0.99).contains(&valid), "valid fraction {valid}");
    }
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("synth.json")).unwrap()).unwrap();
    assert_eq!(doc["format"], "liploc.synth/1");

    // Gaps as real drives have them: missing scans and missing images drop their frames,
    // counted, end to end through the preprocessor.
    let gaps = tempfile::tempdir().unwrap();
    let mut cg = c360.clone();
    cg.out = gaps.path().to_path_buf();
    (cg.scan_dropout, cg.image_dropout, cg.frames) = (0.2, 0.2, 16);
    generate(&cg, &|| {}).unwrap();
    let seq = open_sequence(DatasetKind::Kitti360, gaps.path(), "2").unwrap();
    let (ns, ni) = (
        seq.unpaired.scans_without_image.len(),
        seq.unpaired.images_without_scan.len(),
    );
    assert!(
        ns > 0 && ni > 0,
        "{ns} scans without image, {ni} images without scan"
    );
    assert_eq!(seq.frames.len() + ns + ni, 16);
    let out = gaps.path().join("gaps.mcap");
    let outcome =
        liploc_preprocess::run(&seq, &Default::default(), &Default::default(), &out, |_| {})
            .unwrap();
    assert_eq!(outcome.meta.frame_count as usize, 16 - ns - ni);
    assert_eq!(outcome.meta.stats["scans_without_image"], ns as u64);
    assert_eq!(outcome.meta.stats["images_without_scan"], ni as u64);
    assert_eq!(doc["sequences"]["00"]["town"]["seed"], 1);
}

fn mean_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn far_apart_places_differ_more_than_neighbours_in_both_modalities() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::small(dir.path().to_path_buf());
    config.frames = 70;
    config.image_scale = 0.2;
    config.lidar.azimuth_steps = 900;
    config.town.blocks = 4;
    generate(&config, &|| {}).unwrap();
    let seq = open_sequence(DatasetKind::Kitti, dir.path(), "00").unwrap();
    let params = liploc_preprocess::PreprocessParams {
        camera_width: 64,
        camera_height: 32,
        ..Default::default()
    };
    let setup = liploc_preprocess::CameraSetup::new(&seq, &seq.frames[0], params.camera).unwrap();
    let frames: Vec<_> = seq
        .frames
        .iter()
        .map(|f| {
            liploc_preprocess::process_frame(f, &params, &setup)
                .unwrap()
                .0
        })
        .collect();
    let range = |i: usize| frames[i].range.range_m.clone();
    let grey = |i: usize| {
        frames[i]
            .camera
            .data
            .iter()
            .map(|&v| v as f32)
            .collect::<Vec<f32>>()
    };
    let (mut near_r, mut far_r, mut near_c, mut far_c) = (0.0, 0.0, 0.0, 0.0);
    let pairs = 30;
    for i in 0..pairs {
        near_r += mean_abs_diff(&range(i), &range(i + 1));
        far_r += mean_abs_diff(&range(i), &range(i + 40));
        near_c += mean_abs_diff(&grey(i), &grey(i + 1));
        far_c += mean_abs_diff(&grey(i), &grey(i + 40));
    }
    assert!(
        far_r > 1.5 * near_r,
        "range images: far {far_r:.1} vs near {near_r:.1}"
    );
    assert!(
        far_c > 1.5 * near_c,
        "camera images: far {far_c:.1} vs near {near_c:.1}"
    );
}

#[test]
fn fisheye_cameras_need_the_kitti360_layout_and_a_sane_scale() {
    let mut config = SynthConfig::small("unused".into());
    config.fisheye_scale = Some(0.2);
    let e = config.validate().unwrap_err().to_string();
    assert!(e.contains("--layout kitti360"), "{e}");
    config.layout = Layout::Kitti360;
    assert!(config.validate().is_ok());
    config.fisheye_scale = Some(1.5);
    let e = config.validate().unwrap_err().to_string();
    assert!(e.contains("--fisheye-scale 1.5"), "{e}");
}

#[test]
fn a_sequence_is_named_by_one_rule_in_the_writer_and_the_reader() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("kitti");
    let config = SynthConfig {
        sequences: vec!["0".into()],
        frames: 2,
        ..SynthConfig::small(root.clone())
    };
    generate(&config, &|| {}).unwrap();
    // `--sequences 0` writes KITTI's two digits, and the reader takes `0` or `00`.
    assert!(root.join("sequences/00/velodyne").is_dir() && root.join("poses/00.txt").is_file());
    assert!(!root.join("sequences/0").exists());
    for name in ["0", "00"] {
        let seq = open_sequence(DatasetKind::Kitti, &root, name).unwrap();
        assert_eq!(seq.frames.len(), 2, "--sequence {name}");
    }
    // A layout that kept the given name (`sequences/0`) is read under that name.
    std::fs::rename(root.join("sequences/00"), root.join("sequences/0")).unwrap();
    std::fs::rename(root.join("poses/00.txt"), root.join("poses/0.txt")).unwrap();
    assert_eq!(
        open_sequence(DatasetKind::Kitti, &root, "0")
            .unwrap()
            .frames
            .len(),
        2
    );
    let err = open_sequence(DatasetKind::Kitti, &root, "7")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("unknown sequence '07'") && err.contains("found: 0"),
        "{err}"
    );
}
