//! `docs/results/reliability.md` from the kill and bad-input outcomes.

use crate::bad_inputs::CaseOutcome;
use crate::kills::KillOutcome;

/// Did everything hold?
pub fn all_clean(kills: &[KillOutcome], cases: &[CaseOutcome]) -> bool {
    kills.iter().all(|k| k.failures.is_empty()) && cases.iter().all(|c| c.clean)
}

fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

pub fn markdown(
    kills: &[KillOutcome],
    cases: &[CaseOutcome],
    command: &str,
    machine: &str,
) -> String {
    let mut s = String::from(
        "# Reliability: kills and bad inputs\n\n\
         Memory against input size (every stage at 1 000, 10 000 and 50 000 frames) is in \
         [memory.md](memory.md) (`make memory`).\n\n",
    );
    s += &format!(
        "Made by `{command}` on {machine}. Every stage binary is killed with SIGKILL at \
         seeded random moments of its run (the trainer half of the time at the moment its \
         state directory is being written); after each kill the output path must hold \
         nothing or a whole, readable output, the rerun (the trainer: `--resume`, or \
         `--force` when no epoch had completed) must complete, and its output must equal an \
         uninterrupted run's: byte for byte, and for the trainer the per-epoch losses \
         (within 1e-5). Every other kill lets the stage overwrite an earlier output, which \
         must survive whole.\n\n"
    );
    s += "The same again with SIGTERM (a scheduler's preemption), which every stage handles: it \
          must also exit with its documented code (143, as the default action; the trainer 75 \
          after finishing its current step, its last complete epoch on disk) and leave no \
          temporary file; the last column gives the longest time from the signal to the exit.\n\n";
    s += "| signal | stage | output | uninterrupted run | kills tried | landed while running | survived, output identical | leftover temporary files | longest stop |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    for k in kills {
        let stop = match k.signal {
            crate::kills::Signal::Term => format!("{:.2} s", k.max_stop_seconds),
            crate::kills::Signal::Kill => "-".into(),
        };
        s += &format!(
            "| {} | {} | `{}` | {:.2} s | {} | {} | {} | {} | {stop} |\n",
            match k.signal {
                crate::kills::Signal::Kill => "SIGKILL",
                crate::kills::Signal::Term => "SIGTERM",
            },
            k.stage,
            k.output,
            k.reference_seconds,
            k.tried,
            k.landed,
            k.survived,
            k.leftover_temporaries
        );
    }
    let (tried, survived): (usize, usize) = kills
        .iter()
        .fold((0, 0), |(t, v), k| (t + k.tried, v + k.survived));
    s += &format!("\n{survived} of {tried} kills survived with identical output.\n");
    let failures: Vec<_> = kills
        .iter()
        .flat_map(|k| k.failures.iter().map(move |f| format!("{}: {f}", k.stage)))
        .collect();
    if !failures.is_empty() {
        s += "\nFailed kills:\n\n";
        for f in failures {
            s += &format!("- {}\n", cell(&f));
        }
    }
    s += "\nLeftover temporary files (`*.tmp-<pid>`, `.*.old-<pid>`) would be those of killed processes that no rerun removed: each stage removes the ones of dead processes beside its output when it writes (on Linux), and otherwise ignores them.\n\n";
    s += "## Bad inputs\n\nEach case breaks one file or argument and runs the stage that reads it. Clean: the expected exit code (1 bad data, 2 usage; 0 where the input is handled, as non-finite points are dropped and counted), a message that names the file (and frame), the output path as the case found it (nothing, or the previous output byte for byte) and no temporary file left. Second writers run while this harness holds the output's lock, as a first writer would; full disks run the stage under a file-size limit (`RLIMIT_FSIZE`, SIGXFSZ ignored) far below what it writes.\n\n";
    s += "| stage | case | exit (expected) | clean | first line of the message |\n| --- | --- | --- | --- | --- |\n";
    for c in cases {
        s += &format!(
            "| {} | {} | {} ({}) | {} | {} |\n",
            c.stage,
            cell(&c.name),
            c.code.map(|x| x.to_string()).unwrap_or("signal".into()),
            c.expected_code,
            if c.clean {
                "yes".to_string()
            } else {
                format!("**no**: {}", cell(&c.problems.join("; ")))
            },
            cell(&c.message.chars().take(220).collect::<String>())
        );
    }
    let clean = cases.iter().filter(|c| c.clean).count();
    s += &format!(
        "\n{clean} of {} bad inputs answered cleanly.\n",
        cases.len()
    );
    s
}
