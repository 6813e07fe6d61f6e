//! SIGTERM and SIGINT, as a scheduler sends them (Slurm: SIGTERM, then SIGKILL after a
//! grace period). By default a stage stops at once and cleanly: it removes the temporary
//! files it has open (its outputs keep their previous content or stay absent) and exits
//! 128 + the signal's number, as the default action would. A stage that can stop at a
//! better moment (training: after the current step, its resumable state on disk) calls
//! [`stop_between_steps`] and polls [`requested`]; a second signal still stops it at once.

use signal_hook::consts::{SIGINT, SIGTERM};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};

/// The exit code of a run that stopped on a signal at a point it can be resumed from
/// (`EX_TEMPFAIL`: try again).
pub const PREEMPTED_EXIT: i32 = 75;

/// Set by the first signal when the stage stops between steps.
static REQUESTED: AtomicBool = AtomicBool::new(false);
/// 0: stop at once; 1: stop between steps.
static MODE: AtomicU8 = AtomicU8::new(0);

/// Handle SIGTERM and SIGINT on a thread of their own (every stage's `main` calls this).
pub fn install() {
    let mut signals = match signal_hook::iterator::Signals::new([SIGTERM, SIGINT]) {
        Ok(s) => s,
        // Without handlers the default action stays: the stage dies as with SIGKILL, which
        // every stage survives (stale temporaries are removed by the next run).
        Err(_) => return,
    };
    std::thread::spawn(move || {
        for signal in signals.forever() {
            let between_steps = MODE.load(Ordering::SeqCst) == 1;
            if between_steps && !REQUESTED.swap(true, Ordering::SeqCst) {
                continue;
            }
            liploc_io::atomic::exit_removing_temporaries(128 + signal);
        }
    });
}

/// From now on the first signal only sets [`requested`]; the caller stops at its next
/// safe point and exits [`PREEMPTED_EXIT`].
pub fn stop_between_steps() {
    MODE.store(1, Ordering::SeqCst);
}

/// Whether a signal asked this process to stop.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}
