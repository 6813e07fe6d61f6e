//! Listing numbered data files and pairing scans with images.

use liploc_core::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub(crate) fn require_dir(
    root: &Path,
    layout: &str,
    dir: &Path,
    hint: Option<String>,
) -> Result<()> {
    if dir.is_dir() {
        return Ok(());
    }
    let missing = dir.strip_prefix(root).unwrap_or(dir).display().to_string();
    Err(Error::Layout {
        root: root.to_path_buf(),
        layout: layout.into(),
        missing: format!("{missing}/"),
        hint,
    })
}

/// Files `NNNN.<ext>` in `dir`, by frame number.
pub(crate) fn numbered_files(dir: &Path, ext: &str) -> Result<BTreeMap<u64, PathBuf>> {
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if path.extension().and_then(|e| e.to_str()) != Some(ext) {
            continue;
        }
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        match stem.parse::<u64>() {
            Ok(n) => {
                out.insert(n, path);
            }
            Err(_) => {
                return Err(Error::invalid(
                    &path,
                    "file name is not a frame number (expected e.g. 000042.".to_string()
                        + ext
                        + ")",
                ))
            }
        }
    }
    Ok(out)
}

/// Pair scans and images by frame number; a scan without its image (or the reverse) is
/// an error naming the file.
pub(crate) fn pair(
    scans: BTreeMap<u64, PathBuf>,
    images: BTreeMap<u64, PathBuf>,
    image_dir: &Path,
    scan_dir: &Path,
) -> Result<Vec<(u64, PathBuf, PathBuf)>> {
    if let Some((n, p)) = scans.iter().find(|(n, _)| !images.contains_key(n)) {
        return Err(Error::invalid_frame(
            p,
            *n,
            format!("scan has no camera image in {}", image_dir.display()),
        ));
    }
    if let Some((n, p)) = images.iter().find(|(n, _)| !scans.contains_key(n)) {
        return Err(Error::invalid_frame(
            p,
            *n,
            format!("camera image has no scan in {}", scan_dir.display()),
        ));
    }
    let mut images = images;
    Ok(scans
        .into_iter()
        .map(|(n, s)| {
            let i = images.remove(&n).expect("checked above");
            (n, s, i)
        })
        .collect())
}

/// Subdirectories of `dir` (for hints that list what is there).
pub(crate) fn list_dirs(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}
