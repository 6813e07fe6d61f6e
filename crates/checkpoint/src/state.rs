//! `RUN/state/`: what `--resume` needs, one directory per completed epoch, renamed into
//! place whole; `state/latest` names the newest and older ones are removed.

use liploc_core::{Error, Result};
use liploc_io::atomic::{write_atomic, write_dir};
use std::path::{Path, PathBuf};

/// A state directory: named files (the trainer's model and optimiser records, its
/// `state.json`).
pub struct StateDir {
    pub dir: PathBuf,
}

impl StateDir {
    /// Write `files` as `RUN/state/epoch-NNNN/` (atomically, as a whole), point
    /// `state/latest` at it and drop the older ones.
    pub fn write(run_dir: &Path, epoch: usize, files: &[(&str, Vec<u8>)]) -> Result<StateDir> {
        let name = format!("epoch-{epoch:04}");
        let state_dir = run_dir.join("state");
        let final_dir = state_dir.join(&name);
        // The same mechanism as every directory output: built beside, renamed in whole.
        write_dir(&final_dir, |tmp| {
            files
                .iter()
                .try_for_each(|(file, bytes)| write_atomic(&tmp.join(file), bytes))
        })?;
        write_atomic(&state_dir.join("latest"), name.as_bytes())?;
        if let Ok(entries) = std::fs::read_dir(&state_dir) {
            for e in entries.flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if n.starts_with("epoch-") && n != name {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        Ok(StateDir { dir: final_dir })
    }

    /// The directory `RUN/state/latest` points to.
    pub fn latest(run_dir: &Path) -> Result<StateDir> {
        let latest = liploc_io::error::read_text(&run_dir.join("state/latest"))?;
        let dir = run_dir.join("state").join(latest.trim());
        if !dir.is_dir() {
            return Err(Error::invalid(
                run_dir.join("state/latest"),
                format!("points to {}, which does not exist", dir.display()),
            ));
        }
        Ok(StateDir { dir })
    }

    pub fn read(&self, file: &str) -> Result<Vec<u8>> {
        liploc_io::error::read_file(&self.dir.join(file))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_state_replaces_older_ones() {
        let run = tempfile::tempdir().unwrap();
        StateDir::write(
            run.path(),
            1,
            &[("a.bin", vec![1]), ("state.json", b"{}".to_vec())],
        )
        .unwrap();
        StateDir::write(run.path(), 2, &[("a.bin", vec![2])]).unwrap();
        let s = StateDir::latest(run.path()).unwrap();
        assert!(s.dir.ends_with("state/epoch-0002"));
        assert_eq!(s.read("a.bin").unwrap(), vec![2]);
        assert!(s.read("state.json").is_err());
        assert!(!run.path().join("state/epoch-0001").exists());
        std::fs::write(run.path().join("state/latest"), "epoch-0009").unwrap();
        let err = StateDir::latest(run.path()).err().unwrap().to_string();
        assert!(err.contains("epoch-0009"), "{err}");
    }

    #[test]
    fn a_failed_write_leaves_the_last_state_and_no_temporary() {
        let run = tempfile::tempdir().unwrap();
        StateDir::write(run.path(), 1, &[("a.bin", vec![1])]).unwrap();
        // A file below a file cannot be written.
        let failed = StateDir::write(
            run.path(),
            2,
            &[("a.bin", vec![2]), ("a.bin/b.bin", vec![])],
        );
        assert!(failed.is_err());
        let s = StateDir::latest(run.path()).unwrap();
        assert!(s.dir.ends_with("state/epoch-0001"));
        assert_eq!(s.read("a.bin").unwrap(), vec![1]);
        let names: Vec<String> = std::fs::read_dir(run.path().join("state"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        assert!(
            names.iter().all(|n| n == "latest" || n == "epoch-0001"),
            "{names:?}"
        );
    }
}
