//! The Rust half of the PyTorch parity check (`scripts/torch-parity/check.py`, run by
//! `make torch-parity` where torch and timm are installed). Tensors travel as raw
//! little-endian f32 files, NCHW for images.
//!
//!   torch_parity backbone ARCH HxW CKPT IN OUT
//!       load a timm checkpoint (.pth or .safetensors) into the camera encoder's backbone
//!       and write its features for the images in IN
//!   torch_parity full ARCH CAM_HxW LIDAR_HxW CKPT CAM_IN LIDAR_IN CAM_OUT LIDAR_OUT
//!       load a whole release-style checkpoint and write both modalities' embeddings
//!       (unnormalised, as the release's model returns them)
//!   torch_parity export ARCH CAM_HxW LIDAR_HxW DIR
//!       write a randomly initialised model as DIR/release.{safetensors,pth} (release keys),
//!       inputs DIR/{camera,lidar}.in.bin and our embeddings DIR/{camera,lidar}.out.bin

use std::collections::HashMap;
use std::path::Path;

use burn::tensor::{Tensor, TensorData};
use liploc_model::weights::{load_from, to_pth, to_safetensors, TensorSource, NOT_IN_RELEASE};
use liploc_model::{CpuBackend as B, LipLoc, ModelConfig};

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
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect())
}

fn write_f32(path: &Path, v: &[f32]) -> Res<()> {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, b).map_err(|e| format!("{}: {e}", path.display()))
}

fn images(data: Vec<f32>, [h, w]: [usize; 2]) -> Res<Tensor<B, 4>> {
    let per = 3 * h * w;
    if data.is_empty() || !data.len().is_multiple_of(per) {
        return Err(format!(
            "{} values are not whole 3x{h}x{w} images",
            data.len()
        ));
    }
    let n = data.len() / per;
    Ok(Tensor::from_data(
        TensorData::new(data, [n, 3, h, w]),
        &Default::default(),
    ))
}

fn values<const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data().to_vec().expect("f32")
}

fn config(arch: &str, camera: [usize; 2], lidar: [usize; 2]) -> Res<ModelConfig> {
    let mut cfg = ModelConfig::release(arch).ok_or(format!("unknown arch {arch}"))?;
    cfg.camera_input = camera;
    cfg.lidar_input = lidar;
    cfg.validate()?;
    Ok(cfg)
}

fn source(path: &str) -> Res<TensorSource> {
    let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    TensorSource::from_bytes(&bytes).map_err(|e| format!("{path}: {e}"))
}

fn run(args: &[String]) -> Res<()> {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    match a.as_slice() {
        ["backbone", arch, size, ckpt, input, out] => {
            let size = hw(size)?;
            let cfg = config(arch, size, size)?;
            let model = LipLoc::<B>::new(&cfg, &Default::default());
            let (model, report) = load_from(model, &source(ckpt)?, "encoder_camera.model.", "");
            if !report.is_complete() {
                return Err(report.problems());
            }
            let x = images(read_f32(input)?, size)?;
            let enc = &model.encoder_camera;
            let features = match (&enc.model_vit, &enc.model_resnet) {
                (Some(v), _) => v.forward(x),
                (_, Some(r)) => r.forward(x),
                _ => unreachable!(),
            };
            eprintln!(
                "loaded {} tensors, unused: {:?}",
                report.loaded, report.unused
            );
            write_f32(Path::new(out), &values(features))
        }
        ["full", arch, cam, lid, ckpt, cam_in, lid_in, cam_out, lid_out] => {
            let (cam, lid) = (hw(cam)?, hw(lid)?);
            let cfg = config(arch, cam, lid)?;
            let model = LipLoc::<B>::new(&cfg, &Default::default());
            let (model, report) = load_from(model, &source(ckpt)?, "", "");
            if !report.fits_release() || !report.unused.is_empty() {
                return Err(format!(
                    "{} / unused {:?}",
                    report.problems(),
                    report.unused
                ));
            }
            let c = model.embed_camera(images(read_f32(cam_in)?, cam)?, false);
            let l = model.embed_lidar(images(read_f32(lid_in)?, lid)?, false);
            write_f32(Path::new(cam_out), &values(c))?;
            write_f32(Path::new(lid_out), &values(l))
        }
        ["export", arch, cam, lid, dir] => {
            let (cam, lid) = (hw(cam)?, hw(lid)?);
            let cfg = config(arch, cam, lid)?;
            <B as burn::tensor::backend::Backend>::seed(&Default::default(), 7);
            let model = LipLoc::<B>::new(&cfg, &Default::default());
            let dir = Path::new(dir);
            let bytes = to_safetensors::<B, _>(&model, &NOT_IN_RELEASE, HashMap::new());
            std::fs::write(dir.join("release.safetensors"), bytes).map_err(|e| e.to_string())?;
            let pth = to_pth::<B, _>(&model, &NOT_IN_RELEASE, "release", "{}");
            std::fs::write(dir.join("release.pth"), pth).map_err(|e| e.to_string())?;
            for (name, [h, w]) in [("camera", cam), ("lidar", lid)] {
                let n = 2 * 3 * h * w;
                let x: Vec<f32> = (0..n)
                    .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
                    .collect();
                write_f32(&dir.join(format!("{name}.in.bin")), &x)?;
                let t = images(x, [h, w])?;
                let e = if name == "camera" {
                    model.embed_camera(t, false)
                } else {
                    model.embed_lidar(t, false)
                };
                write_f32(&dir.join(format!("{name}.out.bin")), &values(e))?;
            }
            Ok(())
        }
        _ => Err("usage: see the comment at the top of examples/torch_parity.rs".into()),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let Err(e) = run(&args) {
        eprintln!("torch_parity: {e}");
        std::process::exit(1);
    }
}
