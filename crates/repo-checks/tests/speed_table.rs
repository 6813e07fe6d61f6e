//! `scripts/torch-parity/speed_table.py`, the table `make bench-vs-torch` prints, does
//! its arithmetic right: the fastest round per side, the rounds paired in order, each
//! side's share of the sgemm peak read before that config, the FLOP check, inference.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Two rounds of two configs, in the formats of the train-step bench (`liploc`) and of
/// `bench_step.py` (`pytorch`).
const LIPLOC: &str = "\
cpu: AMD EPYC (family 25)
sgemm peak: 180.0 GFLOP/s on 2 threads
peak  vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 200.0 GFLOP/s
counted vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 90.00 GFLOP/step
skipped vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 10.00 GFLOP/step
cpu   vit_nano                 camera [64, 160] lidar [32, 160] batch 16:   1.000 s/step,    16.0 pairs/s
burn  vit_nano                 camera [64, 160] lidar [32, 160] batch 16:   3.000 s/step,     5.3 pairs/s
peak  resnet_nano              camera [64, 160] lidar [32, 160] batch 16: 100.0 GFLOP/s
counted resnet_nano              camera [64, 160] lidar [32, 160] batch 16: 50.00 GFLOP/step
cpu   resnet_nano              camera [64, 160] lidar [32, 160] batch 16:   2.000 s/step,     8.0 pairs/s
infer resnet_nano              camera [64, 160] lidar [32, 160] batch 32:   0.500 s/batch,    64.0 frames/s
peak  vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 250.0 GFLOP/s
counted vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 90.00 GFLOP/step
skipped vit_nano                 camera [64, 160] lidar [32, 160] batch 16: 10.00 GFLOP/step
cpu   vit_nano                 camera [64, 160] lidar [32, 160] batch 16:   0.800 s/step,    20.0 pairs/s
peak  resnet_nano              camera [64, 160] lidar [32, 160] batch 16: 80.0 GFLOP/s
counted resnet_nano              camera [64, 160] lidar [32, 160] batch 16: 50.00 GFLOP/step
cpu   resnet_nano              camera [64, 160] lidar [32, 160] batch 16:   2.500 s/step,     6.4 pairs/s
infer resnet_nano              camera [64, 160] lidar [32, 160] batch 32:   0.400 s/batch,    80.0 frames/s
";

const PYTORCH: &str = "\
flops vit_nano               camera [64, 160] lidar [32, 160] batch 16: 110.00 GFLOP/step, 10.00 of them recomputing attention scores
pytorch vit_nano               camera [64, 160] lidar [32, 160] batch 16: 1.000 s/step, 16.0 pairs/s
flops resnet_nano            camera [64, 160] lidar [32, 160] batch 16: 60.00 GFLOP/step, 0.00 of them recomputing attention scores
pytorch resnet_nano            camera [64, 160] lidar [32, 160] batch 16: 2.400 s/step, 6.7 pairs/s
pytorch-infer resnet_nano            camera [64, 160] lidar [32, 160] batch 32: 1.000 s/batch, 32.0 frames/s
flops vit_nano               camera [64, 160] lidar [32, 160] batch 16: 110.00 GFLOP/step, 10.00 of them recomputing attention scores
pytorch vit_nano               camera [64, 160] lidar [32, 160] batch 16: 1.200 s/step, 13.3 pairs/s
flops resnet_nano            camera [64, 160] lidar [32, 160] batch 16: 60.00 GFLOP/step, 0.00 of them recomputing attention scores
pytorch resnet_nano            camera [64, 160] lidar [32, 160] batch 16: 5.000 s/step, 3.2 pairs/s
pytorch-infer resnet_nano            camera [64, 160] lidar [32, 160] batch 32: 0.800 s/batch, 40.0 frames/s
torch 2.16.0, 2 threads
";

/// The table's row whose first cell starts with `config`, cell by cell.
fn row<'a>(table: &'a str, config: &str) -> Vec<&'a str> {
    let line = table
        .lines()
        .find(|l| l.starts_with(&format!("| {config}")))
        .unwrap_or_else(|| panic!("no row for {config} in\n{table}"));
    line.trim_matches('|').split(" | ").map(str::trim).collect()
}

#[test]
fn the_speed_table_takes_fastest_rounds_pairs_rounds_and_checks_the_flops() {
    let dir = std::env::temp_dir().join(format!("liploc-speed-table-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (ours, theirs) = (dir.join("liploc.txt"), dir.join("pytorch.txt"));
    std::fs::write(&ours, LIPLOC).unwrap();
    std::fs::write(&theirs, PYTORCH).unwrap();
    let o = Command::new("python3")
        .arg(repo().join("scripts/torch-parity/speed_table.py"))
        .args([&ours, &theirs])
        .output()
        .unwrap_or_else(|e| panic!("python3 is needed for this check (README: Install): {e}"));
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8(o.stdout).unwrap();

    // vit_nano: fastest rounds 0.8 s and 1.0 s; the rounds in order 1.0/1.0 and 0.8/1.2,
    // whose median is their mean, 0.83; the model's work 90 + 10 GFLOP over 0.8 s against
    // the better of the two peaks read before it (250 GFLOP/s): 50 %, PyTorch's 1.0 s 40 %.
    let vit = row(&table, "vit_nano, 160x64 + 160x32, batch 16");
    assert_eq!(vit[1..5], ["0.800", "1.000", "0.80", "3.000"], "{table}");
    assert_eq!(
        vit[5..10],
        ["90.00 + 10.00", "100.00 (+ 10.00)", "250", "50", "40"]
    );
    assert_eq!(vit[10], "1.00, 0.67 (median 0.83)");
    // resnet_nano: 2.0 against 2.4 s, per round 2.0/2.4 and 2.5/5.0; 50 GFLOP / 2 s / 100
    // and 50 / 2.4 / 100; no unfused figure.
    let resnet = row(&table, "resnet_nano, 160x64 + 160x32, batch 16");
    assert_eq!(resnet[1..5], ["2.000", "2.400", "0.83", "-"], "{table}");
    assert_eq!(
        resnet[5..10],
        ["50.00", "60.00 (+ 0.00)", "100", "25", "21"]
    );
    assert_eq!(resnet[10], "0.83, 0.50 (median 0.67)");
    // 50 against 60 GFLOP is more than 2 % apart; 100 against 110 - 10 is not.
    assert!(
        table.contains("FLOP counts apart by more than 2 %: resnet_nano: 50.00 against 60.00"),
        "{table}"
    );
    assert!(!table.contains("vit_nano: 100.00 against"), "{table}");
    // Inference: 32 frames in the fastest 0.4 s and 0.8 s.
    assert!(
        table.contains("| resnet_nano, 160x64 + 160x32, batch 32 | 80.0 | 40.0 | 0.50 |"),
        "{table}"
    );
    assert!(table.contains("cpu: AMD EPYC (family 25)"), "{table}");
    assert!(table.contains("rounds: 2"), "{table}");
    // The worst fastest-round ratio is resnet_nano's, the worst median vit_nano's.
    let last: Vec<&str> = table.lines().rev().take(2).collect();
    assert_eq!(
        last,
        [
            "worst liploc/PyTorch ratio: 0.83",
            "worst median of the per-round ratios: 0.83"
        ]
    );
}
