//! One writer per output. A stage that writes an output takes [`OutputLock`] first: an
//! advisory lock file `<output>.lock` beside it, held through the operating system's file
//! lock (`flock`), so the kernel releases it when the process ends in any way, SIGKILL
//! included. A second writer into the same output is refused while the first runs; a lock
//! file left by a process that died is taken over, and the taker is told whose it was.
//!
//! The lock file names its holder (tool, process id, host, start time) for the refusal's
//! message; it is removed when the lock is dropped. Readers take no lock: every writer
//! replaces its files by rename, so a reader never sees half a file.

use crate::error::{Error, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// Held while a stage writes one output; released on drop (and by the kernel on exit).
#[derive(Debug)]
pub struct OutputLock {
    file: File,
    path: PathBuf,
    output: PathBuf,
    /// The holder named by a lock file whose process had died, when this lock took it over.
    pub took_over: Option<String>,
}

/// Where the lock of `output` lives: `<output>.lock`, beside it (the output itself may be
/// a directory that is replaced whole).
pub fn lock_path(output: &Path) -> PathBuf {
    let mut name = output
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| "output".into());
    name.push(".lock");
    output.with_file_name(name)
}

impl OutputLock {
    /// Take the lock of `output` for `tool`, or say who holds it.
    pub fn acquire(output: &Path, tool: &str) -> Result<OutputLock> {
        let path = lock_path(output);
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        loop {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| Error::io(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    return Err(Error::Busy {
                        path: output.to_path_buf(),
                        holder: holder_of(&mut file),
                    })
                }
                Err(TryLockError::Error(e)) => return Err(Error::io(&path, e)),
            }
            // The holder before us may have removed the file between our open and our
            // lock: then we hold a lock on a file nobody else can see. Start again.
            let ours = file.metadata().map_err(|e| Error::io(&path, e))?;
            match std::fs::metadata(&path) {
                Ok(now) if now.ino() == ours.ino() && now.dev() == ours.dev() => {}
                _ => continue,
            }
            let previous = holder_of(&mut file);
            let took_over = (!previous.is_empty()).then_some(previous);
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let me = format!(
                "{tool} (pid {}, host {}, started {})",
                std::process::id(),
                hostname(),
                utc_time(now)
            );
            file.set_len(0).map_err(|e| Error::io(&path, e))?;
            file.rewind().map_err(|e| Error::io(&path, e))?;
            file.write_all(me.as_bytes())
                .and_then(|()| file.flush())
                .map_err(|e| Error::io(&path, e))?;
            // A stage stopped by a signal removes it with its temporaries.
            crate::atomic::track(&path);
            return Ok(OutputLock {
                file,
                path,
                output: output.to_path_buf(),
                took_over,
            });
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What to warn of when this lock was taken over from a process that died.
    pub fn takeover_warning(&self) -> Option<String> {
        self.took_over.as_ref().map(|holder| {
            format!(
                "took over the lock of {} from {holder}, which is no longer running",
                self.output.display()
            )
        })
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Removed while still locked, so that no one locks the old file after us.
        let _ = std::fs::remove_file(&self.path);
        crate::atomic::untrack(&self.path);
        let _ = self.file.unlock();
    }
}

fn holder_of(file: &mut File) -> String {
    let mut text = String::new();
    let _ = file.rewind().and_then(|()| file.read_to_string(&mut text));
    text.trim().to_string()
}

/// Seconds since 1970 as `2026-12-24 03:31:07 UTC` (the proleptic Gregorian calendar:
/// days to a civil date as in Howard Hinnant's `civil_from_days`).
fn utc_time(unix_s: u64) -> String {
    let (days, secs) = ((unix_s / 86_400) as i64, unix_s % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "?".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_and_the_lock_goes_with_its_holder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("report");
        let first = OutputLock::acquire(&out, "liploc-evaluate").unwrap();
        assert_eq!(first.took_over, None);
        assert_eq!(first.path(), dir.path().join("report.lock"));
        let e = OutputLock::acquire(&out, "liploc-evaluate").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("report") && msg.contains("liploc-evaluate (pid "),
            "{msg}"
        );
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains(" UTC)") && !msg.contains("epoch"), "{msg}");
        drop(first);
        assert!(!dir.path().join("report.lock").exists());
        let again = OutputLock::acquire(&out, "liploc-evaluate").unwrap();
        assert_eq!(again.took_over, None);
    }

    #[test]
    fn start_times_read_as_dates() {
        // `date -u -d @N`: the epoch, a leap day, a century's end and this code's year.
        assert_eq!(utc_time(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(utc_time(951_782_400), "2000-02-29 00:00:00 UTC");
        assert_eq!(utc_time(4_102_444_799), "2099-12-31 23:59:59 UTC");
        assert_eq!(utc_time(1_798_083_067), "2026-12-24 03:31:07 UTC");
    }

    #[test]
    fn a_lock_file_of_a_dead_process_is_taken_over_and_named() {
        // What SIGKILL leaves: the file with its holder's line, and no OS lock.
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        std::fs::write(
            lock_path(&out),
            "liploc-train (pid 4242, host h, started 1 s)",
        )
        .unwrap();
        let lock = OutputLock::acquire(&out, "liploc-train").unwrap();
        assert_eq!(
            lock.took_over.as_deref(),
            Some("liploc-train (pid 4242, host h, started 1 s)")
        );
        let warning = lock.takeover_warning().unwrap();
        assert!(
            warning.contains("run from liploc-train (pid 4242"),
            "{warning}"
        );
        let text = std::fs::read_to_string(lock_path(&out)).unwrap();
        assert!(text.starts_with("liploc-train (pid "), "{text}");
        assert!(!text.contains("4242"), "{text}");
    }
}
