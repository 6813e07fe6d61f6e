//! The short fault-injection run of `make test`: two kills of every stage and the whole
//! bad-input catalogue, on the binaries `cargo test --workspace` builds beside this test.

use crate::binaries::{assert_fresh, bin_dir};
use liploc_faults::{bad_inputs, kills, report, Pipeline, STAGE_BINARIES};

#[test]
fn every_stage_survives_kills_and_answers_bad_inputs_cleanly() {
    let work = tempfile::tempdir().unwrap();
    let p = Pipeline::new(&bin_dir(), work.path()).unwrap();
    // Pipeline::new found every stage binary; they must also be up to date.
    assert_fresh(&STAGE_BINARIES);
    let mut outcomes = Vec::new();
    for signal in [kills::Signal::Kill, kills::Signal::Term] {
        for s in p.stages() {
            outcomes.push(kills::kill_stage(&p, &s, 2, 7, signal).unwrap());
        }
    }
    // SIGTERM landed on the trainer while it trained at least once: it stopped between
    // steps (exit 75, checked per kill) rather than being killed.
    let term_train = outcomes
        .iter()
        .find(|o| o.signal == kills::Signal::Term && o.stage == "train")
        .unwrap();
    assert!(term_train.landed > 0, "{term_train:?}");
    let cases = bad_inputs::run_all(&p, &work.path().join("bad")).unwrap();
    assert!(cases.len() >= 30, "{} cases", cases.len());
    for stage in ["train", "evaluate", "localize"] {
        let refused =
            |c: &&bad_inputs::CaseOutcome| c.stage == stage && c.name.starts_with("second");
        assert!(
            cases.iter().any(|c| refused(&c)),
            "no second-writer case of {stage}"
        );
    }
    let md = report::markdown(
        &outcomes,
        &cases,
        "cargo test -p liploc-faults",
        "the test machine",
    );
    assert!(report::all_clean(&outcomes, &cases), "{md}");
}
