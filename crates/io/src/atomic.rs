//! Atomic file writes: write `<name>.tmp-<pid>` beside the target, fsync, rename.
//! A crash or an error leaves either the old file or none, never half a file.

use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// This process's temporaries (files and directories) not yet renamed into place or
/// removed, and its lock files (`crate::lock`): what a stage stopped by a signal removes
/// before it exits.
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn pending() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    PENDING.lock().unwrap_or_else(|e| e.into_inner())
}

pub(crate) fn track(tmp: &Path) {
    pending().push(tmp.to_path_buf());
}

pub(crate) fn untrack(tmp: &Path) {
    pending().retain(|p| p != tmp);
}

/// Make a temporary with `make` and record it, under the registry's lock, so that the
/// clean-up of [`exit_removing_temporaries`] (which holds the lock until the process is
/// gone) finds every temporary that exists: none is made between its sweep and the exit.
fn create_tracked<T>(tmp: &Path, make: impl FnOnce() -> Result<T>) -> Result<T> {
    let mut pending = pending();
    let made = make()?;
    pending.push(tmp.to_path_buf());
    Ok(made)
}

/// Remove every temporary this process has open and exit with `code` (a stage stopped by
/// SIGTERM or SIGINT leaves no `.tmp-` files behind; the targets keep their previous
/// content). Other threads cannot make a new temporary once the sweep has begun.
pub fn exit_removing_temporaries(code: i32) -> ! {
    let pending = pending();
    for p in pending.iter() {
        remove_path(p);
    }
    std::process::exit(code)
}

fn remove_path(p: &Path) {
    let _ = if p.is_dir() {
        std::fs::remove_dir_all(p)
    } else {
        std::fs::remove_file(p)
    };
}

#[cfg(test)]
fn remove_pending_where(chosen: impl Fn(&Path) -> bool) {
    let mut pending = pending();
    for p in pending.iter().filter(|p| chosen(p)) {
        remove_path(p);
    }
    pending.retain(|p| !chosen(p));
}

/// A file being written; becomes visible under its final name only on [`AtomicFile::commit`].
/// Dropping it without committing removes the temporary file.
pub struct AtomicFile {
    target: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
}

impl AtomicFile {
    pub fn create(target: &Path) -> Result<Self> {
        let name = target
            .file_name()
            .ok_or_else(|| Error::Usage(format!("not a file path: {}", target.display())))?;
        let tmp = target.with_file_name(format!(
            "{}.tmp-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        remove_stale_temporaries(
            target.parent().unwrap_or(Path::new(".")),
            &format!("{}.tmp-", name.to_string_lossy()),
        );
        // The folder too is made under the registry's lock: made outside it, it could
        // bring back a temporary directory (a `write_dir`'s) that a signal's clean-up has
        // just removed, and the process would exit with it left behind.
        let parent = target.parent().filter(|d| !d.as_os_str().is_empty());
        let file = create_tracked(&tmp, || {
            if let Some(dir) = parent {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
            File::create(&tmp).map_err(|e| Error::io(&tmp, e))
        })?;
        Ok(Self {
            target: target.to_path_buf(),
            tmp,
            file: Some(BufWriter::with_capacity(1 << 20, file)),
        })
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    pub fn writer(&mut self) -> &mut BufWriter<File> {
        self.file.as_mut().expect("AtomicFile used after commit")
    }

    /// Flush, fsync and rename onto the target. On failure (a full disk shows here, at
    /// the last flush) the temporary is removed and the target keeps its old content.
    pub fn commit(mut self) -> Result<()> {
        let writer = self.file.take().expect("AtomicFile committed twice");
        let result = writer
            .into_inner()
            .map_err(|e| Error::io(&self.tmp, e.into_error()))
            .and_then(|file| file.sync_all().map_err(|e| Error::io(&self.tmp, e)))
            .and_then(|()| {
                std::fs::rename(&self.tmp, &self.target).map_err(|e| Error::io(&self.target, e))
            });
        if result.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        untrack(&self.tmp);
        result
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
            untrack(&self.tmp);
        }
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.writer().write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.writer().flush()
    }
}

impl std::io::Seek for AtomicFile {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.writer().seek(pos)
    }
}

/// Write `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut file = AtomicFile::create(path)?;
    file.write_all(bytes).map_err(|e| Error::io(path, e))?;
    file.commit()
}

/// Remove what killed processes left in `dir`: entries named `<prefix><pid>` whose
/// process no longer runs. Only where the system says which processes run (Linux
/// `/proc`); elsewhere they stay, and are ignored as before.
pub fn remove_stale_temporaries(dir: &Path, prefix: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix(prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let p = e.path();
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

/// A fresh, empty directory beside `dest` (`.<name>.tmp-<pid>`, in `dest`'s parent, which
/// is created) to build an output in before [`replace_dir`] moves it into place; what
/// killed runs left there before is removed first.
pub fn fresh_dir_beside(dest: &Path) -> Result<PathBuf> {
    let name = dest
        .file_name()
        .ok_or_else(|| Error::Usage(format!("not a directory path: {}", dest.display())))?
        .to_string_lossy()
        .into_owned();
    let parent = dest
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let prefix = format!(".{name}.tmp-");
    remove_stale_temporaries(parent, &prefix);
    let tmp = parent.join(format!("{prefix}{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    create_tracked(&tmp, || {
        std::fs::create_dir(&tmp).map_err(|e| Error::io(&tmp, e))
    })?;
    Ok(tmp)
}

/// Build a directory output whole: `build` fills a fresh directory beside `dest`
/// ([`fresh_dir_beside`]), which then replaces `dest` ([`replace_dir`]). On an error from
/// either, `dest` is as it was and the fresh directory is gone.
pub fn write_dir<T, E: From<Error>>(
    dest: &Path,
    build: impl FnOnce(&Path) -> std::result::Result<T, E>,
) -> std::result::Result<T, E> {
    let tmp = fresh_dir_beside(dest)?;
    let done = build(&tmp).and_then(|v| replace_dir(&tmp, dest).map(|_| v).map_err(E::from));
    if done.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
        untrack(&tmp);
    }
    done
}

/// Whether `dir` is a directory whose `record` (a JSON file) names a `format` of the
/// family `format_name` (`name/N`): a previous output of that stage, which it may replace.
pub fn holds_format(dir: &Path, record: &str, format_name: &str) -> bool {
    dir.is_dir()
        && std::fs::read_to_string(dir.join(record))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| {
                v["format"]
                    .as_str()
                    .map(|f| f.starts_with(&format!("{format_name}/")))
            })
            .unwrap_or(false)
}

/// Put the finished directory `new` at `dest`, replacing what is there: the old one is
/// renamed aside, the new one renamed in, then the old one removed, so that at every
/// instant `dest` is either the old complete directory or the new one (a crash between
/// the two renames leaves the old one beside it as `.<name>.old-<pid>`). The caller
/// decides whether `dest` may be replaced at all.
pub fn replace_dir(new: &Path, dest: &Path) -> Result<()> {
    let name = dest
        .file_name()
        .ok_or_else(|| Error::Usage(format!("not a directory path: {}", dest.display())))?;
    let aside = dest.with_file_name(format!(
        ".{}.old-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    if let Some(parent) = dest.parent() {
        remove_stale_temporaries(parent, &format!(".{}.old-", name.to_string_lossy()));
    }
    // Under the registry's lock: a signal's clean-up waits for the swap to finish rather
    // than exiting between the two renames, with `dest` set aside.
    let mut pending = pending();
    let had_old = dest.exists();
    if had_old {
        let _ = std::fs::remove_dir_all(&aside);
        std::fs::rename(dest, &aside).map_err(|e| Error::io(dest, e))?;
    }
    if let Err(e) = std::fs::rename(new, dest) {
        if had_old {
            let _ = std::fs::rename(&aside, dest);
        }
        return Err(Error::io(dest, e));
    }
    pending.retain(|p| p != new);
    if had_old {
        std::fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_waits_for_a_clean_up_before_it_makes_its_folder() {
        // A clean-up holds the registry's lock until the process has exited; the folder of
        // a file made meanwhile (a removed temporary directory) must not come back.
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join(".out.tmp-1");
        let (held, seen) = (std::sync::mpsc::channel(), std::sync::mpsc::channel());
        let watched = folder.clone();
        let cleanup = std::thread::spawn(move || {
            let _lock = pending();
            held.0.send(()).unwrap();
            std::thread::sleep(std::time::Duration::from_millis(300));
            seen.0.send(watched.exists()).unwrap();
        });
        held.1.recv().unwrap();
        let file = AtomicFile::create(&folder.join("report.json")).unwrap();
        cleanup.join().unwrap();
        assert!(
            !seen.1.recv().unwrap(),
            "the folder was made while the lock was held"
        );
        drop(file);
    }

    #[test]
    fn write_dir_replaces_whole_or_leaves_the_old_output() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("report");
        let put = |text: &'static str| {
            move |d: &Path| -> Result<usize> {
                std::fs::write(d.join("r.json"), text).map_err(|e| Error::io(d, e))?;
                Ok(text.len())
            }
        };
        assert_eq!(write_dir(&dest, put("first")).unwrap(), 5);
        assert_eq!(write_dir(&dest, put("second")).unwrap(), 6);
        // A build that fails half way: the old output stays, nothing else is left.
        let failed = write_dir(&dest, |d: &Path| -> Result<()> {
            std::fs::write(d.join("r.json"), "half").unwrap();
            Err(Error::Usage("stopped".into()))
        });
        assert!(failed.is_err());
        assert_eq!(
            std::fs::read_to_string(dest.join("r.json")).unwrap(),
            "second"
        );
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, ["report"]);
    }

    #[test]
    fn pending_temporaries_are_those_not_yet_in_place() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.bin"), dir.path().join("b.bin"));
        let mut open = AtomicFile::create(&a).unwrap();
        open.writer().write_all(b"half").unwrap();
        let mut done = AtomicFile::create(&b).unwrap();
        done.writer().write_all(b"whole").unwrap();
        done.commit().unwrap();
        let building = fresh_dir_beside(&dir.path().join("report")).unwrap();
        std::fs::write(building.join("r.json"), "{}").unwrap();
        let names = || {
            let mut n: Vec<String> = std::fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            n.sort();
            n
        };
        let pid = std::process::id();
        assert_eq!(
            names(),
            [
                format!(".report.tmp-{pid}"),
                format!("a.bin.tmp-{pid}"),
                "b.bin".to_string()
            ]
        );
        // What a stage stopped by a signal does: the committed file stays, the rest goes
        // (here only under this test's folder: tests of other files run beside it).
        remove_pending_where(|p| p.starts_with(dir.path()));
        assert_eq!(names(), ["b.bin"]);
        assert_eq!(std::fs::read(&b).unwrap(), b"whole");
        drop(open);
        assert_eq!(names(), ["b.bin"]);
    }

    #[test]
    fn fresh_dirs_sit_beside_their_destination_and_formats_are_recognised() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("sub/report");
        let tmp = fresh_dir_beside(&dest).unwrap();
        assert_eq!(tmp.parent(), dest.parent());
        assert!(tmp.is_dir() && std::fs::read_dir(&tmp).unwrap().next().is_none());
        let name = tmp.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(name, format!(".report.tmp-{}", std::process::id()));
        std::fs::write(tmp.join("r.json"), r#"{"format": "liploc.report/1"}"#).unwrap();
        assert!(holds_format(&tmp, "r.json", "liploc.report"));
        assert!(!holds_format(&tmp, "r.json", "liploc.rep"));
        assert!(!holds_format(&tmp, "missing.json", "liploc.report"));
        assert!(!holds_format(
            &tmp.join("r.json"),
            "r.json",
            "liploc.report"
        ));
    }

    #[test]
    fn commit_makes_file_visible_and_drop_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("sub/out.bin");
        {
            let mut f = AtomicFile::create(&target).unwrap();
            f.write_all(b"half").unwrap();
            assert!(!target.exists(), "target visible before commit");
        }
        assert!(!target.exists());
        let leftovers: Vec<_> = std::fs::read_dir(dir.path().join("sub")).unwrap().collect();
        assert!(leftovers.is_empty(), "temporary file left behind");

        write_atomic(&target, b"whole").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"whole");
    }

    #[test]
    fn replace_dir_swaps_whole_directories() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("report");
        let new = dir.path().join(".report.tmp");
        std::fs::create_dir_all(&new).unwrap();
        std::fs::write(new.join("a"), "1").unwrap();
        replace_dir(&new, &dest).unwrap();
        assert_eq!(std::fs::read_to_string(dest.join("a")).unwrap(), "1");
        std::fs::create_dir_all(&new).unwrap();
        std::fs::write(new.join("b"), "2").unwrap();
        replace_dir(&new, &dest).unwrap();
        // The old content is gone with the old directory; nothing is left aside.
        assert!(!dest.join("a").exists());
        assert_eq!(std::fs::read_to_string(dest.join("b")).unwrap(), "2");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("report")]);
    }

    #[test]
    fn temporaries_of_dead_processes_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        // A pid far above any running process (the kernel's limit is 2^22).
        let dead = dir.path().join("out.mcap.tmp-4999999");
        std::fs::write(&dead, "partial").unwrap();
        let mine = dir
            .path()
            .join(format!("out.mcap.tmp-{}", std::process::id()));
        std::fs::write(&mine, "in progress").unwrap();
        let other = dir.path().join("notes.tmp-4999999");
        std::fs::write(&other, "keep").unwrap();
        remove_stale_temporaries(dir.path(), "out.mcap.tmp-");
        if std::path::Path::new("/proc/self").exists() {
            assert!(!dead.exists());
        }
        assert!(mine.exists() && other.exists());
    }
}
