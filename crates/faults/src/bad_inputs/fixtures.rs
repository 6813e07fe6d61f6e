//! What the cases are built from: tiny synthetic worlds, copies of the pipeline's files,
//! and small edits of files (truncation, safetensors rewrites, PNGs).

use anyhow::Result;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

/// The drive of the tiny KITTI-360 world.
pub const DRIVE: &str = "2013_05_28_drive_0000_sync";

/// A tiny world in `layout` under `root` (made once; 4 frames, small images). The
/// KITTI-360 world has its two fisheye cameras too (small: 140 x 140).
pub fn tiny_world(synth: &Path, root: &Path, layout: &str, sequence: &str) -> Result<()> {
    if root.join("synth.json").exists() {
        return Ok(());
    }
    let fisheye: &[&str] = if layout == "kitti360" {
        &["--fisheye", "--fisheye-scale", "0.1"]
    } else {
        &[]
    };
    let o = Command::new(synth)
        .args([
            "--layout",
            layout,
            "--sequences",
            sequence,
            "--frame-count",
            "4",
        ])
        .args(fisheye)
        .args([
            "--image-scale",
            "0.2",
            "--azimuth-steps",
            "600",
            "--blocks",
            "3",
            "-q",
        ])
        .arg("--out")
        .arg(root)
        .output()?;
    anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    Ok(())
}

pub fn copy_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_tree(&e.path(), &target)?;
        } else {
            std::fs::copy(e.path(), &target)?;
        }
    }
    Ok(())
}

/// Keep the first `keep` bytes of the file at `p`.
pub fn truncate(p: impl AsRef<Path>, keep: usize) -> Result<()> {
    let b = std::fs::read(p.as_ref())?;
    std::fs::write(p.as_ref(), &b[..keep.min(b.len())])?;
    Ok(())
}

/// Rewrite a safetensors file tensor by tensor (`edit` returns the new dtype, shape and
/// bytes, or `None` to drop the tensor), keeping the header metadata.
pub fn rewrite_safetensors(
    from: &Path,
    to: &Path,
    edit: impl Fn(
        &str,
        safetensors::Dtype,
        &[usize],
        &[u8],
    ) -> Option<(safetensors::Dtype, Vec<usize>, Vec<u8>)>,
) -> Result<()> {
    let bytes = std::fs::read(from)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let mut owned = Vec::new();
    for (name, view) in st.tensors() {
        if let Some((dtype, shape, data)) = edit(&name, view.dtype(), view.shape(), view.data()) {
            owned.push((name, dtype, shape, data));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b)?,
            ))
        })
        .collect::<Result<_>>()?;
    let metadata: Option<HashMap<String, String>> = meta.metadata().clone();
    std::fs::write(to, safetensors::serialize(views, metadata)?)?;
    Ok(())
}

pub fn f64_bytes(v: impl Iterator<Item = f64>) -> Vec<u8> {
    v.flat_map(|x| x.to_le_bytes()).collect()
}

/// A small 8-bit RGB PNG (a pattern, so that it is not all one colour).
pub fn png_rgb8(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, (x ^ y) as u8]));
    encode_png(&image::DynamicImage::ImageRgb8(img))
}

/// A small 16-bit RGB PNG.
pub fn png_rgb16(w: u32, h: u32) -> Vec<u8> {
    let img = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        image::Rgb([(x * 1000) as u16, (y * 1000) as u16, 7])
    });
    encode_png(&image::DynamicImage::ImageRgb16(img))
}

fn encode_png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .expect("a PNG encodes into memory");
    out.into_inner()
}
