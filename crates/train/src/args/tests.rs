//! The flags' parsing and the configs they build.

use super::*;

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
