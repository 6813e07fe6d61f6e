//! `liploc-faults`: the fault-injection run (`make faults`).

use anyhow::Result;
use clap::Parser;
use liploc_faults::{bad_inputs, kills, report, Pipeline};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-faults",
    version,
    about = "Kill every stage binary at random moments and feed each bad inputs; write the reliability report",
    after_help = "Example:\n  liploc-faults --bin target/release --work /tmp/faults --kills 20 --report docs/results/reliability.md"
)]
struct Args {
    /// Folder with the stage binaries.
    #[arg(long, value_name = "DIR", default_value = "target/release")]
    bin: PathBuf,
    /// Scratch folder (the small pipeline and the broken inputs).
    #[arg(long, value_name = "DIR")]
    work: PathBuf,
    /// Kills per stage run and signal (SIGKILL, then SIGTERM).
    #[arg(long, default_value_t = 20)]
    kills: usize,
    /// Seed of the kill moments.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Markdown report to write.
    #[arg(long, value_name = "FILE")]
    report: Option<PathBuf>,
    /// The machine, in words, for the report.
    #[arg(long, default_value = "this machine")]
    machine: String,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let p = Pipeline::new(&a.bin, &a.work)?;
    let mut outcomes = Vec::new();
    for signal in [kills::Signal::Kill, kills::Signal::Term] {
        for s in p.stages() {
            eprintln!(
                "liploc-faults: {} {} of {} ({})",
                a.kills,
                signal.name(),
                s.stage,
                s.output.display()
            );
            let o = kills::kill_stage(&p, &s, a.kills, a.seed, signal)?;
            eprintln!("  {} of {} survived", o.survived, o.tried);
            outcomes.push(o);
        }
    }
    eprintln!("liploc-faults: bad inputs");
    let cases = bad_inputs::run_all(&p, &a.work.join("bad"))?;
    let command = format!(
        "liploc-faults --bin {} --work $WORK --kills {} --seed {}",
        a.bin.display(),
        a.kills,
        a.seed
    );
    // Paths of the scratch folder read as $WORK in the report.
    let md = report::markdown(&outcomes, &cases, &command, &a.machine)
        .replace(&a.work.display().to_string(), "$WORK");
    match &a.report {
        Some(path) => liploc_io::atomic::write_atomic(path, md.as_bytes())?,
        None => print!("{md}"),
    }
    if !report::all_clean(&outcomes, &cases) {
        eprintln!(
            "liploc-faults: some kills or bad inputs were not handled cleanly (see the report)"
        );
        std::process::exit(1);
    }
    Ok(())
}
