//! Batches from frames files: triplet negatives, the validation split, mirrored pairs and
//! cross-drive partners, each as the batch builder makes them.

use liploc_batches::{make_batch, BatchSpec, FrameSet};
use liploc_testkit::{frames_file, frames_file_at, frames_file_of, tiny_config};
use std::path::PathBuf;

/// A drive that comes back: frame i and frame i + 20 are the same place. Triplet negatives
/// are always more than 20 m from their anchor, never the same place seen again.
#[test]
fn triplet_negatives_are_far_from_the_anchor_on_a_loop() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("loop.mcap");
    let positions: Vec<[f64; 3]> = (0..40)
        .map(|i| {
            let a = (i % 20) as f64 / 20.0 * std::f64::consts::TAU;
            [60.0 * a.cos(), 0.0, 60.0 * a.sin()]
        })
        .collect();
    frames_file_at(&path, &positions, 3, true);
    let set = FrameSet::open(&[path], 64).unwrap();
    let ground = |p: [f64; 3], q: [f64; 3]| ((p[0] - q[0]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
    for i in 0..40 {
        for key in 0..20u64 {
            let j = liploc_batches::negative_for(&set, i, &[key, 1, 2]);
            let d = ground(positions[i], positions[j]);
            assert!(d > 20.0, "anchor {i} negative {j} at {d:.1} m");
        }
    }
}

/// The validation split shares the decoded frames of one opening: each half holds its
/// own samples, and their frames are those of the file.
#[test]
fn split_divides_one_decoded_set() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.mcap");
    frames_file(&path, 12, 4, true);
    let set = FrameSet::open(std::slice::from_ref(&path), 64).unwrap();
    let (a, b) = set.split(&[0, 2, 4, 6, 8, 10], &[1, 3, 5]).unwrap();
    assert_eq!(
        a.samples.iter().map(|s| s.frame).collect::<Vec<_>>(),
        vec![0, 2, 4, 6, 8, 10]
    );
    assert_eq!(
        b.samples.iter().map(|s| s.frame).collect::<Vec<_>>(),
        vec![1, 3, 5]
    );
    let direct = liploc_core::frames::FramesReader::open(&path).unwrap();
    assert_eq!(b.frame(2).unwrap().camera, direct.frame(5).unwrap().camera);
    // Without a cache the frames come from the file through the reopened reader.
    let uncached = FrameSet::open(std::slice::from_ref(&path), 0).unwrap();
    let (_, v) = uncached.split(&[0], &[7]).unwrap();
    assert_eq!(v.frame(0).unwrap().range, direct.frame(7).unwrap().range);
}

#[test]
fn mirroring_flips_both_inputs_of_a_pair_together() {
    use liploc_model::transforms::{mirror_rows, CameraAugment, CoarseDropout, LidarAugment};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.mcap");
    frames_file(&path, 16, 3, true);
    let set = FrameSet::open(&[path], 64).unwrap();
    let mut input = tiny_config().input;
    input.camera_augment = CameraAugment::NONE;
    input.coarse_dropout = CoarseDropout::NONE;
    input.lidar_augment = LidarAugment::NONE;
    let (cs, ls) = ([16, 32], [8, 40]);
    let spec = |input, augment| BatchSpec {
        camera_size: cs,
        lidar_size: ls,
        input,
        augment,
        negatives: false,
        positive_radius_m: None,
        cross_drive_share: 0.0,
        seed: 5,
        epoch: 1,
    };
    let members: Vec<usize> = (0..16).collect();
    let plain = make_batch(&set, &members, &spec(input, false), 0).unwrap();
    input.mirror = 0.5;
    let some = make_batch(&set, &members, &spec(input, true), 0).unwrap();
    let (cn, ln) = (3 * cs[0] * cs[1], 3 * ls[0] * ls[1]);
    let mut mirrored = 0;
    for k in 0..16 {
        let slot = |x: &[f32], n: usize| x[k * n..(k + 1) * n].to_vec();
        let (c, l) = (slot(&plain.camera, cn), slot(&plain.lidar, ln));
        let (mut cm, mut lm) = (c.clone(), l.clone());
        mirror_rows(&mut cm, cs[1]);
        mirror_rows(&mut lm, ls[1]);
        assert_ne!(c, cm, "slot {k}: a test frame must not be symmetric");
        let (got_c, got_l) = (slot(&some.camera, cn), slot(&some.lidar, ln));
        if got_c == cm {
            assert_eq!(got_l, lm, "slot {k}: camera mirrored, LiDAR not");
            mirrored += 1;
        } else {
            assert_eq!((got_c, got_l), (c, l), "slot {k}: neither input mirrored");
        }
    }
    assert!(
        (3..=13).contains(&mirrored),
        "{mirrored} of 16 mirrored at p = 0.5"
    );
}

/// The LiDAR input of a batch (N x [3, h, w]) averaged over cells of channel 0, by hand.

#[test]
fn cross_drive_pairs_take_the_other_drives_scan_of_the_same_place() {
    use liploc_checkpoint::CrossDrive;
    use liploc_model::transforms::{CameraAugment, CoarseDropout, LidarAugment};
    let dir = tempfile::tempdir().unwrap();
    // Two drives of one street, 1.5 m apart side to side, frames 10 m apart along it,
    // and a third drive of another world at the same coordinates.
    let along = |x: f64| {
        (0..8)
            .map(|i| [x, 0.0, 10.0 * i as f64])
            .collect::<Vec<_>>()
    };
    let files: Vec<PathBuf> = ["10", "20", "30"]
        .iter()
        .map(|s| dir.path().join(format!("{s}.mcap")))
        .collect();
    frames_file_of(&files[0], "10", &along(0.0), 1, true);
    frames_file_of(&files[1], "20", &along(1.5), 2, true);
    frames_file_of(&files[2], "30", &along(0.0), 3, true);
    let mut set = FrameSet::open(&files, 64).unwrap();
    let cross = CrossDrive {
        share: 1.0,
        worlds: vec![vec!["10".into(), "20".into()]],
        radius_m: 3.0,
        max_heading_deg: 30.0,
    };
    assert_eq!(set.pair_across_drives(&cross).unwrap(), 16);
    for i in 0..8 {
        assert_eq!(set.partners[i], vec![i + 8]);
        assert_eq!(set.partners[i + 8], vec![i]);
        assert!(set.partners[i + 16].is_empty());
    }
    let mut input = tiny_config().input;
    input.camera_augment = CameraAugment::NONE;
    input.coarse_dropout = CoarseDropout::NONE;
    input.lidar_augment = LidarAugment::NONE;
    let (cs, ls) = ([16, 32], [8, 40]);
    let spec = |augment, share| BatchSpec {
        camera_size: cs,
        lidar_size: ls,
        input,
        augment,
        negatives: false,
        positive_radius_m: None,
        cross_drive_share: share,
        seed: 5,
        epoch: 1,
    };
    let members: Vec<usize> = (0..24).collect();
    let plain = make_batch(&set, &members, &spec(false, 0.0), 0).unwrap();
    let (cn, ln) = (3 * cs[0] * cs[1], 3 * ls[0] * ls[1]);
    let slot = |x: &[f32], k: usize, n: usize| x[k * n..(k + 1) * n].to_vec();
    // Every pair with a partner takes the partner's scan, with its own camera image.
    let all = make_batch(&set, &members, &spec(true, 1.0), 0).unwrap();
    for k in 0..24 {
        let scan_of = if k < 16 { (k + 8) % 16 } else { k };
        assert_eq!(
            slot(&all.camera, k, cn),
            slot(&plain.camera, k, cn),
            "slot {k}"
        );
        assert_eq!(
            slot(&all.lidar, k, ln),
            slot(&plain.lidar, scan_of, ln),
            "slot {k}"
        );
        assert_ne!(
            slot(&plain.lidar, k, ln),
            slot(&plain.lidar, (k + 8) % 16, ln)
        );
    }
    // At a share of one half, some of each; without augmentation (validation), none.
    let half = make_batch(&set, &members, &spec(true, 0.5), 0).unwrap();
    let crossed = (0..16)
        .filter(|&k| slot(&half.lidar, k, ln) == slot(&plain.lidar, (k + 8) % 16, ln))
        .count();
    assert!(
        (3..=13).contains(&crossed),
        "{crossed} of 16 crossed at 0.5"
    );
    let validation = make_batch(&set, &members, &spec(false, 1.0), 0).unwrap();
    assert_eq!(validation.lidar, plain.lidar);
    // A sequence that no file holds is named.
    let unknown = CrossDrive {
        worlds: vec![vec!["10".into(), "99".into()]],
        ..cross
    };
    let err = set.pair_across_drives(&unknown).unwrap_err().to_string();
    assert!(err.contains("sequence 99"), "{err}");
}
