//! The flags' parsing and the configs they build.

use super::request::build_config;
use super::*;
use liploc_model::transforms::CoarseDropout;

#[test]
fn choices_are_named_once() {
    liploc_core::names::assert_names_round_trip::<Recipe>();
    liploc_core::names::assert_names_round_trip::<PoolingArg>();
    liploc_core::names::assert_names_round_trip::<Augment>();
    liploc_core::names::assert_names_round_trip::<LossKind>();
    liploc_core::names::assert_names_round_trip::<CameraNormalise>();
}

#[test]
fn old_height_first_sizes_still_mean_the_same() {
    let parse = |args: &[&str]| {
        let a = Args::try_parse_from(["liploc-train"].iter().chain(args)).unwrap();
        build_config(&a).unwrap().model.camera_input
    };
    assert_eq!(parse(&["--camera-input-size", "160x64"]), [64, 160]);
    assert_eq!(parse(&["--camera-input", "64x160"]), [64, 160]);
    let both = [
        "liploc-train",
        "--camera-input",
        "64x160",
        "--camera-input-size",
        "160x64",
    ];
    assert!(Args::try_parse_from(both).is_err());
}

#[test]
fn bad_values_are_usage_errors() {
    for args in [
        ["--val-fraction", "1.5"],
        ["--val-fraction", "0"],
        ["--temperature", "0"],
        ["--temperature", "-1"],
        ["--augment", "heavy"],
        ["--model", "vit_huge"],
        ["--device", "tpu"],
    ] {
        let e = Args::try_parse_from(["liploc-train"].iter().chain(&args)).unwrap_err();
        assert_eq!(e.exit_code(), 2, "{args:?}");
    }
    for args in [
        ["--lidar-augment", "8,0.01"],
        ["--camera-augment", "0.5,0.05,1.5,0.2,0.08"],
        ["--camera-augment", "0.5,0.7,1.5,0.2,0.08,0.06"],
        ["--camera-augment", "0.5,0.05,0.5,0.2,0.08,0.06"],
    ] {
        let a = Args::try_parse_from(["liploc-train"].iter().chain(&args)).unwrap();
        let e = build_config(&a).unwrap_err();
        assert_eq!(liploc_cli::exit_code(&e), 2, "{args:?}");
    }
    // Six numbers set the camera set whatever --augment says about it.
    let args = [
        "liploc-train",
        "--augment",
        "none",
        "--camera-augment",
        "0.1,0.5,1,0.5,0,0",
    ];
    let a = build_config(&Args::try_parse_from(args).unwrap()).unwrap();
    let want = CameraAugment {
        jitter: 0.1,
        hue: 0.5,
        gamma: 1.0,
        greyscale_p: 0.5,
        scale: 0.0,
        shift: 0.0,
    };
    assert_eq!(a.input.camera_augment, want);
}

#[test]
fn the_unseen_recipe_derives_averaging_and_cross_drive_pairs() {
    let cfg = |args: &[&str]| {
        let argv = ["liploc-train", "--recipe", "unseen"];
        let epochs = if args.contains(&"--epochs") {
            &[][..]
        } else {
            &["--epochs", "20"][..]
        };
        build_config(&Args::try_parse_from(argv.iter().chain(epochs).chain(args)).unwrap())
    };
    let liploc = build_config(&Args::try_parse_from(["liploc-train"]).unwrap()).unwrap();
    let plain = cfg(&[]).unwrap();
    assert_eq!(plain.input.camera_augment, CameraAugment::NONE);
    assert_ne!(liploc.input.camera_augment, CameraAugment::NONE);
    assert_eq!(plain.input.coarse_dropout, CoarseDropout::NONE);
    // liploc's loss and model otherwise.
    assert_eq!(plain.model, liploc.model);
    assert_eq!(
        plain.average_from,
        Some(15),
        "the last quarter of 20 epochs"
    );
    assert_eq!(
        plain.cross_drive, None,
        "no worlds given: no cross-drive pairs"
    );
    assert_eq!(cfg(&["--epochs", "8"]).unwrap().average_from, Some(6));
    assert_eq!(cfg(&["--epochs", "1"]).unwrap().average_from, Some(1));
    let worlds = cfg(&["--shared-world", "10,20", "--shared-world", "11, 21"]).unwrap();
    let cross = worlds.cross_drive.unwrap();
    assert_eq!(cross.share, 0.25);
    assert_eq!(cross.worlds, [["10", "20"], ["11", "21"]]);
    // A flag wins over what the recipe derives.
    let own = cfg(&[
        "--average-from",
        "3",
        "--cross-drive",
        "0.5",
        "--shared-world",
        "10,20",
    ])
    .unwrap();
    assert_eq!(own.average_from, Some(3));
    assert_eq!(own.cross_drive.unwrap().share, 0.5);
    // Worlds without cross-drive pairs mean nothing to another recipe.
    let a = Args::try_parse_from(["liploc-train", "--shared-world", "10,20"]).unwrap();
    let e = build_config(&a).unwrap_err();
    assert_eq!(liploc_cli::exit_code(&e), 2);
    assert!(e.to_string().contains("--cross-drive"), "{e}");
}

#[test]
fn devices_are_one_kind_and_named_once() {
    let devices = |args: &[&str]| {
        let a = Args::try_parse_from(["liploc-train"].iter().chain(args)).unwrap();
        a.replicas.devices(a.device)
    };
    assert_eq!(devices(&[]).unwrap(), vec![Device::Cpu]);
    assert_eq!(
        devices(&["--devices", "cpu,cpu"]).unwrap(),
        vec![Device::Cpu; 2]
    );
    assert_eq!(
        devices(&["--devices", "cuda:1,cuda:0"]).unwrap(),
        vec![Device::Cuda(1), Device::Cuda(0)]
    );
    assert!(devices(&["--devices", "cpu,cuda:0"]).is_err());
    assert!(
        devices(&["--devices", "cuda:0,cuda"]).is_err(),
        "cuda is cuda:0"
    );
    assert!(Args::try_parse_from(["liploc-train", "--device", "cpu", "--devices", "cpu"]).is_err());
}

#[test]
fn nodes_come_from_flags_or_from_slurm() {
    let layout = |args: &[&str], env: &[(&str, &str)]| {
        let a = Args::try_parse_from(["liploc-train"].iter().chain(args)).unwrap();
        let env: std::collections::HashMap<String, String> = env
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        a.replicas.layout(2, &|name| env.get(name).cloned())
    };
    let slurm = [
        ("SLURM_NNODES", "4"),
        ("SLURM_NODEID", "3"),
        ("SLURMD_NODENAME", "gpu07"),
        ("LIPLOC_COORDINATOR", "gpu01:29500"),
    ];
    // One node: no network at all, whatever the environment says without --slurm.
    let one = layout(&[], &slurm).unwrap();
    assert_eq!((one.local, one.world()), (2, 2));
    assert!(one.nodes.is_none());
    let flags = [
        "--nodes",
        "2",
        "--node-rank",
        "1",
        "--coordinator",
        "gpu01:29500",
        "--node-address",
        "gpu02",
    ];
    let l = layout(&flags, &[]).unwrap();
    let n = l.nodes.clone().unwrap();
    assert_eq!(
        (n.count, n.rank, n.host.as_str(), n.port),
        (2, 1, "gpu02", 29502)
    );
    assert_eq!((l.world(), l.rank(0), l.rank(1)), (4, 2, 3));
    let l = layout(&["--slurm"], &slurm).unwrap();
    let n = l.nodes.unwrap();
    assert_eq!((n.count, n.rank, n.host.as_str()), (4, 3, "gpu07"));
    assert_eq!((n.coordinator.as_str(), n.port), ("gpu01:29500", 29504));
    // Flags win over Slurm's variables.
    let l = layout(
        &["--slurm", "--node-rank", "0", "--node-port", "4000"],
        &slurm,
    )
    .unwrap();
    let n = l.nodes.unwrap();
    assert_eq!((n.rank, n.port), (0, 4000));
    for (args, env, says) in [
        (
            &["--nodes", "2", "--coordinator", "h:1"][..],
            &[][..],
            "--node-rank",
        ),
        (
            &["--nodes", "2", "--node-rank", "2", "--coordinator", "h:1"],
            &[],
            "0 to 1",
        ),
        (&["--nodes", "2", "--node-rank", "0"], &[], "--coordinator"),
        (
            &["--nodes", "2", "--node-rank", "0", "--coordinator", "h"],
            &[],
            "HOST:PORT",
        ),
        (&["--slurm"], &[("SLURM_NNODES", "two")], "SLURM_NNODES=two"),
    ] {
        let err = layout(args, env).unwrap_err().to_string();
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

#[test]
fn from_a_run_takes_its_model_and_a_short_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("map.mcap");
    liploc_testkit::frames_file(&frames, 12, 1, true);
    let mut base_cfg = liploc_testkit::tiny_config();
    base_cfg.epochs = 40;
    let base = dir.path().join("base");
    liploc_testkit::untrained_run(&base_cfg, std::slice::from_ref(&frames), &base);
    let out = dir.path().join("adapted");
    let argv = |extra: &[&str]| {
        let mut v = vec!["liploc-train", "--from", base.to_str().unwrap()];
        v.extend([
            "--frames",
            frames.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        v.extend(extra);
        Args::try_parse_from(v)
    };
    let r = request(&argv(&[]).unwrap()).unwrap();
    assert_eq!(r.cfg.model, base_cfg.model);
    assert_eq!(r.cfg.input, base_cfg.input);
    assert_eq!(r.cfg.epochs, 30);
    assert_eq!(r.cfg.average_from, Some(20), "the last third of 30 epochs");
    assert_eq!(r.cfg.lr_camera, base_cfg.lr_camera * 0.01);
    assert_eq!(r.cfg.lr_lidar, base_cfg.lr_lidar);
    assert_eq!(r.cfg.lr_head, base_cfg.lr_head);
    assert_eq!(r.init.run.as_deref(), Some(base.as_path()));
    // Flags that do not change the model still win, and the average follows --epochs.
    let r = request(&argv(&["--epochs", "9", "--lr-head", "1e-5"]).unwrap()).unwrap();
    assert_eq!(
        (r.cfg.epochs, r.cfg.lr_head, r.cfg.average_from),
        (9, 1e-5, Some(6))
    );
    let r = request(&argv(&["--average-from", "2"]).unwrap()).unwrap();
    assert_eq!(r.cfg.average_from, Some(2));
    // Those that would change it are refused, naming the flag.
    let e = request(&argv(&["--camera-input-size", "64x32"]).unwrap())
        .err()
        .expect("refused");
    assert_eq!(liploc_cli::exit_code(&e), 2);
    assert!(
        e.to_string()
            .contains("--camera-input-size cannot be given with --from"),
        "{e}"
    );
    assert!(argv(&["--model", "resnet_nano"]).is_err());
    // A directory that is not a run says so.
    let e = request(
        &Args::try_parse_from(
            ["liploc-train", "--from", dir.path().to_str().unwrap()]
                .into_iter()
                .chain([
                    "--frames",
                    frames.to_str().unwrap(),
                    "--out",
                    out.to_str().unwrap(),
                ]),
        )
        .unwrap(),
    )
    .err()
    .expect("refused");
    assert!(format!("{e:#}").contains("config.json"), "{e:#}");
}
