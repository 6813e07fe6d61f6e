//! liploc-io: how a liploc process touches the file system, whatever the format.
//!
//! - [`error`]: the one error type, which names the file and frame.
//! - [`atomic`]: write-to-temporary-then-rename, so no stage leaves half a file, and the
//!   register of this process's temporaries that a stop removes.
//! - [`lock`]: one writer per output (an advisory lock file the kernel releases on exit).
//!
//! The artifact formats built on these are in `liploc-core`; the signals and exit codes
//! in `liploc-cli`. This crate never prints or exits.

pub mod atomic;
pub mod error;
pub mod lock;

pub use error::{Error, Result};
