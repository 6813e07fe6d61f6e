//! The Rust half of `make torch-parity`'s training-step check
//! (`scripts/torch-parity/check.py`): one full training step of liploc's recipe
//! (InfoNCE on normalised embeddings with the learnable logit scale, backward, AdamW on
//! the three groups) on the CPU training backend, from a release-layout checkpoint and a
//! batch written by PyTorch. Tensors travel as raw little-endian f32 files, NCHW.
//!
//!   step_parity ARCH CAM_HxW LIDAR_HxW CKPT CAM_IN LIDAR_IN LR_CAMERA LR_LIDAR LR_HEAD OUT_DIR
//!       writes OUT_DIR/loss.txt (the step's loss) and OUT_DIR/after.safetensors (every
//!       parameter after the update, release keys plus logit_scale)

use burn::module::AutodiffModule;
use liploc_checkpoint::TrainConfig;
use liploc_model::transforms::InputConfig;
use liploc_model::weights::{load_from, to_safetensors, TensorSource};
use liploc_model::{CpuBackend, CpuTrainBackend as B, LipLoc, ModelConfig};
use liploc_train::data::Batch;
use liploc_train::{optimizers, step, Peer};
use std::collections::HashMap;
use std::path::Path;

type Res<T> = Result<T, String>;

fn hw(s: &str) -> Res<[usize; 2]> {
    let (h, w) = s.split_once('x').ok_or(format!("bad size {s}"))?;
    Ok([
        h.parse().map_err(|_| "bad h")?,
        w.parse().map_err(|_| "bad w")?,
    ])
}

fn read_f32(path: &str) -> Res<Vec<f32>> {
    let b = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    Ok(b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect())
}

fn run(a: &[String]) -> Res<()> {
    let [arch, cam, lid, ckpt, cam_in, lid_in, lr_c, lr_l, lr_h, out] = a else {
        return Err("usage: see the comment at the top of examples/step_parity.rs".into());
    };
    let (cam, lid) = (hw(cam)?, hw(lid)?);
    let lr = |s: &str| {
        s.parse::<f64>()
            .map_err(|_| format!("bad learning rate {s}"))
    };
    let mut cfg = ModelConfig::new(arch).ok_or(format!("unknown arch {arch}"))?;
    (cfg.camera_input, cfg.lidar_input) = (cam, lid);
    // Dropout would draw different masks in the two frameworks.
    cfg.dropout = 0.0;
    cfg.validate()?;
    let mut tc = TrainConfig::new(cfg.clone(), InputConfig::liploc());
    (tc.lr_camera, tc.lr_lidar, tc.lr_head) = (lr(lr_c)?, lr(lr_l)?, lr(lr_h)?);
    let device = Default::default();
    let bytes = std::fs::read(ckpt).map_err(|e| format!("{ckpt}: {e}"))?;
    let source = TensorSource::from_bytes(&bytes).map_err(|e| format!("{ckpt}: {e}"))?;
    let (model, report) = load_from(LipLoc::<B>::new(&cfg, &device), &source, "", "");
    if !report.is_complete() || !report.unused.is_empty() {
        return Err(format!(
            "{} / unused {:?}",
            report.problems(),
            report.unused
        ));
    }
    let (camera, lidar) = (read_f32(cam_in)?, read_f32(lid_in)?);
    let n = camera.len() / (3 * cam[0] * cam[1]);
    let batch = Batch {
        n,
        camera,
        lidar,
        negative_camera: None,
        negative_lidar: None,
        positions: vec![None; n],
        positives: None,
    };
    let mut opt = optimizers::<B>(&tc);
    let lrs = [tc.lr_camera, tc.lr_lidar, tc.lr_head];
    let (model, loss) =
        step(model, &mut opt, &cfg, &batch, lrs, &device, &Peer::solo()).expect("one device");
    let out = Path::new(out);
    std::fs::write(out.join("loss.txt"), format!("{loss:.9}\n")).map_err(|e| e.to_string())?;
    let after = to_safetensors::<CpuBackend, _>(&model.valid(), &[], HashMap::new());
    std::fs::write(out.join("after.safetensors"), after).map_err(|e| e.to_string())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let Err(e) = run(&args) {
        eprintln!("step_parity: {e}");
        std::process::exit(1);
    }
}
