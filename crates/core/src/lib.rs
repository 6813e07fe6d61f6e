//! liploc-core: the artifact formats every liploc stage reads and writes, and the
//! shared pieces around them.
//!
//! - [`frames`]: the frames MCAP (`liploc.frames/1`), writer and reader (random access
//!   by frame through the MCAP index, and a streaming iterator).
//! - [`images`]: the range image and the camera image of a frame.
//! - [`mcap_out`]: the one MCAP writer setup (zstd, Foxglove schemas, channels, metadata).
//! - [`foxglove`]: the Foxglove message types and schemas (a leaf: no liploc format).
//! - [`format`]: format tags (`name/version`) and the version check every reader runs.
//! - [`provenance`]: tool name/version, parameters and content hashes of inputs.
//! - [`atomic`]: write-to-temporary-then-rename, so no stage leaves half a file.
//! - [`lock`]: one writer per output (an advisory lock file the kernel releases on exit).
//! - [`error`]: one error type that names the file and frame.
//! - [`recall`]: recall@K at a distance threshold (evaluation and training validation).
//! - [`json`]: which key two JSON configurations differ in.
//! - [`map`]: the LiDAR map new camera images are placed in (`liploc.map/1`).
//! - [`names`]: closed sets of named values (choices on the command line and in files).
//!
//! This crate never prints or exits; binaries own the terminal.
//!
//! ```no_run
//! use liploc_core::frames::FramesReader;
//! let reader = FramesReader::open("frames/kitti-08.mcap".as_ref()).unwrap();
//! for frame in reader.iter() {
//!     let frame = frame.unwrap();
//!     println!("{} {}x{}", frame.index, frame.range.width, frame.range.height);
//! }
//! ```

pub mod atomic;
pub mod embeddings;
pub mod error;
pub mod format;
pub mod foxglove;
pub mod frames;
pub mod images;
pub mod json;
pub mod lock;
pub mod map;
pub mod mcap_out;
pub mod names;
pub mod plot;
pub mod pose;
pub mod provenance;
pub mod recall;
pub mod rng;
pub mod tensorfile;

pub use error::{Error, Result};
pub use pose::Pose;
