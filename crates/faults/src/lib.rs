//! Fault injection against the stage binaries (`make faults`; a short variant runs in
//! `make test`):
//!
//! - [`kills`]: each stage is killed with SIGKILL at seeded random moments of its run (the
//!   trainer also the moment its state directory is being written); after each kill the
//!   final output is absent or complete and readable, the rerun (the trainer resumes)
//!   completes, and its output equals an uninterrupted run's (bytes; per-epoch losses for
//!   the trainer).
//! - [`bad_inputs`]: a catalogue of broken files and arguments, each run against the stage
//!   that reads it: the exit code must be 1 (2 for usage), the message must name the file,
//!   and nothing may appear at the output path.
//!
//! [`report`] turns both into `docs/results/reliability.md`.

pub mod bad_inputs;
pub mod kills;
pub mod pipeline;
pub mod report;

pub use pipeline::{Pipeline, STAGE_BINARIES};
