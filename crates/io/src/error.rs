//! One error type for all liploc libraries. Every variant that concerns a file names it,
//! and a frame where one is involved, so a user can go straight to the culprit.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The reason is part of the message and not a `source`, so that a printer of error
    /// chains (`{:#}`) says it once.
    #[error("{path}: {reason}{}", space_hint(.reason))]
    Io {
        path: PathBuf,
        reason: std::io::Error,
    },
    /// The file exists but its content is wrong (truncated, corrupt, inconsistent).
    #[error("{path}{}: {message}", frame_suffix(*.frame))]
    Invalid {
        path: PathBuf,
        frame: Option<u64>,
        message: String,
    },
    /// A dataset root does not have the layout that was asked for.
    #[error("{root}: not a {layout} layout: missing {missing}{}", hint_suffix(.hint))]
    Layout {
        root: PathBuf,
        layout: String,
        missing: String,
        hint: Option<String>,
    },
    /// An artifact of another format or a version this build cannot read.
    #[error("{path}: expected format {expected}, found {found}")]
    Format {
        path: PathBuf,
        expected: String,
        found: String,
    },
    /// A request that does not fit the data (unknown sequence, frame out of range, ...).
    #[error("{0}")]
    Usage(String),
    /// Another process is writing this output (its lock file names it).
    #[error("{path} is being written by {holder}; wait for it to finish, or write elsewhere")]
    Busy { path: PathBuf, holder: String },
    /// Stopped by a signal at a point the work can resume from (the message says how).
    #[error("{0}")]
    Stopped(String),
    /// The work failed while it ran, through no file and no flag (a loss that diverged, a
    /// worker or replica that stopped): exit 1, not a usage error.
    #[error("{0}")]
    Failed(String),
}

/// A full disk (or quota, or file-size limit) says what to do about it.
fn space_hint(e: &std::io::Error) -> &'static str {
    use std::io::ErrorKind::{FileTooLarge, QuotaExceeded, StorageFull};
    match e.kind() {
        StorageFull | QuotaExceeded | FileTooLarge => {
            " (no space for the output: free some, or write elsewhere; the previous output is kept)"
        }
        _ => "",
    }
}

fn frame_suffix(frame: Option<u64>) -> String {
    frame.map(|f| format!(" (frame {f})")).unwrap_or_default()
}

fn hint_suffix(hint: &Option<String>) -> String {
    hint.as_ref().map(|h| format!(" ({h})")).unwrap_or_default()
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            reason: source,
        }
    }

    pub fn invalid(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.as_ref().to_path_buf(),
            frame: None,
            message: message.into(),
        }
    }

    pub fn invalid_frame(path: impl AsRef<Path>, frame: u64, message: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.as_ref().to_path_buf(),
            frame: Some(frame),
            message: message.into(),
        }
    }

    /// Attach a frame number to an error that lacks one.
    pub fn with_frame(self, frame: u64) -> Self {
        match self {
            Error::Invalid {
                path,
                frame: None,
                message,
            } => Error::Invalid {
                path,
                frame: Some(frame),
                message,
            },
            Error::Io { path, reason } => Error::Invalid {
                path,
                frame: Some(frame),
                message: format!("{reason}{}", space_hint(&reason)),
            },
            other => other,
        }
    }
}

/// `std::fs::read` with the path in the error.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// `std::fs::read_to_string` with the path in the error.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_io_error_names_the_file_and_its_reason_once_in_a_chain() {
        let e = read_file(Path::new("/no/such/dir/frames.mcap")).unwrap_err();
        // What `{:#}` of an error chain prints: each link's message.
        let mut chain = e.to_string();
        let mut link: Option<&dyn std::error::Error> = std::error::Error::source(&e);
        while let Some(l) = link {
            chain += &format!(": {l}");
            link = l.source();
        }
        assert!(chain.starts_with("/no/such/dir/frames.mcap: "), "{chain}");
        assert_eq!(chain.matches("os error 2").count(), 1, "{chain}");
        assert!(!chain.contains("no space"), "{chain}");
    }

    #[test]
    fn a_full_disk_says_no_space() {
        for code in [28 /* ENOSPC */, 27 /* EFBIG */] {
            let e = Error::io("out/a.emb", std::io::Error::from_raw_os_error(code));
            let msg = e.to_string();
            assert!(
                msg.starts_with("out/a.emb: ") && msg.contains("no space"),
                "{msg}"
            );
        }
    }
}
