//! liploc-core: the artifact formats every liploc stage reads and writes, and the
//! vocabulary around them. How a process writes files (atomic renames, output locks, the
//! error type) is `liploc-io`; what is measured (recall@K, plots) is `liploc-metrics`.
//!
//! - [`frames`]: the frames MCAP (`liploc.frames/1`), writer and reader (random access
//!   by frame through the MCAP index, and a streaming iterator).
//! - [`images`]: the range image and the camera image of a frame.
//! - [`mcap_out`]: the one MCAP writer setup (zstd, Foxglove schemas, channels, metadata).
//! - [`foxglove`]: the Foxglove message types and schemas (a leaf: no liploc format).
//! - [`format`]: format tags (`name/version`) and the version check every reader runs.
//! - [`provenance`]: tool name/version, parameters and content hashes of inputs.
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

pub mod embeddings;
pub mod format;
pub mod foxglove;
pub mod frames;
pub mod images;
pub mod json;
pub mod map;
pub mod mcap_out;
pub mod names;
pub mod pose;
pub mod provenance;
pub mod rng;
mod shards;
pub mod tensorfile;

pub use liploc_io::{Error, Result};
pub use pose::Pose;
