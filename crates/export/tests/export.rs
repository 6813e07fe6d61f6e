//! liploc-export on a test-made run: the release's key set as .pth and .safetensors with
//! the run's values, both loading back (also as `liploc-train --init-release`).

use liploc_model::LipLoc;
use liploc_testkit::{frames_file, tiny_config, train_run};
use liploc_train::{train, InitWeights, Silent, TrainData};
use std::path::Path;

/// `liploc-export` writes the release's key set (no `logit_scale`) as .pth and
/// .safetensors with the run's values; both load back, including as `--init-release`.
#[test]
fn export_writes_the_release_key_set_and_reads_back_as_init() {
    use liploc_model::weights::{load_from, TensorSource, NOT_IN_RELEASE};
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 16, 6, true);
    let mut cfg = tiny_config();
    cfg.epochs = 1;
    let run_dir = dir.path().join("run");
    train_run(&cfg, std::slice::from_ref(&frames), &run_dir);

    let export = |out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_liploc-export"))
            .arg(&run_dir)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let (pth, st) = (
        dir.path().join("best.pth"),
        dir.path().join("best.safetensors"),
    );
    for out in [&pth, &st] {
        let o = export(out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |p: &Path| TensorSource::from_bytes(&std::fs::read(p).unwrap()).unwrap();
    let (from_pth, from_st) = (read(&pth), read(&st));
    let ours = read(&run_dir.join("model.safetensors"));
    let mut want: Vec<String> = ours
        .keys()
        .filter(|k| !NOT_IN_RELEASE.contains(&k.as_str()))
        .cloned()
        .collect();
    want.sort();
    for source in [&from_pth, &from_st] {
        let mut keys: Vec<String> = source.keys().cloned().collect();
        keys.sort();
        assert_eq!(keys, want);
    }
    let x = burn::tensor::Tensor::<liploc_model::CpuBackend, 4>::from_data(
        burn::tensor::TensorData::new(
            (0..3 * 16 * 32)
                .map(|i| (i % 17) as f32 / 17.0)
                .collect::<Vec<f32>>(),
            [1, 3, 16, 32],
        ),
        &Default::default(),
    );
    // The camera embedding of `x` by a run directory's best weights.
    let run_embedding = |run: &Path| -> Vec<f32> {
        let ckpt = liploc_checkpoint::load_checkpoint::<liploc_model::CpuBackend>(
            run,
            "model.safetensors",
            &Default::default(),
        )
        .unwrap();
        ckpt.model
            .embed_camera(x.clone(), true)
            .into_data()
            .to_vec()
            .unwrap()
    };
    let reference = run_embedding(&run_dir);
    for source in [&from_pth, &from_st] {
        let fresh = LipLoc::<liploc_model::CpuBackend>::new(&cfg.model, &Default::default());
        let (fresh, report) = load_from(fresh, source, "", "");
        assert!(
            report.fits_release() && !report.is_complete(),
            "{}",
            report.problems()
        );
        // Only logit_scale is missing; the embeddings do not depend on it.
        let e: Vec<f32> = fresh
            .embed_camera(x.clone(), true)
            .into_data()
            .to_vec()
            .unwrap();
        assert_eq!(e, reference);
    }

    // The .pth starts a run as the release's best.pth would: with every learning rate 0,
    // the run's weights are the .pth's, so its embeddings are the exported run's (a run
    // that ignored the init would have fresh random weights).
    let init = InitWeights {
        full: Some(pth.clone()),
        ..Default::default()
    };
    let data = TrainData {
        train_files: vec![frames],
        val_files: vec![],
    };
    let mut frozen = cfg.clone();
    (frozen.lr_camera, frozen.lr_lidar, frozen.lr_head) = (0.0, 0.0, 0.0);
    let again = dir.path().join("again");
    train::<liploc_model::CpuTrainBackend>(
        &frozen,
        &data,
        &again,
        &init,
        liploc_train::Start::New,
        &Default::default(),
        &mut Silent,
    )
    .unwrap();
    assert_eq!(
        run_embedding(&again),
        reference,
        "the run did not start from the exported weights"
    );

    // An unknown extension is refused before anything is written.
    let bad = dir.path().join("best.bin");
    let o = export(&bad);
    // A usage error: exit 2.
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains(".pth"));
    assert!(!bad.exists());
}
