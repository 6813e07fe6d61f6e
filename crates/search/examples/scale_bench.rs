//! The liploc side of `make bench-scale`: exact search, the IVF index (f32 and f16) at
//! several probe counts, over the map and queries
//! `scale_world` wrote. One JSON line per index and setting: build seconds, bytes held,
//! queries/s on one thread and on all, top-1 agreement with exact search, recall@1 at
//! 20 m, and for an index that chose its own setting the agreement it estimated of itself.
//! Writes the exact top-1 rows as `exact_top1.npy` for the faiss side.

use liploc_core::names::Named;
use liploc_search::{
    search, IndexKind, IndexSpec, IvfIndex, IvfParams, Neighbours, Probe, Rows, SearchParams,
    Similarity,
};
use std::path::Path;
use std::time::Instant;

const K: usize = 20;

/// A little-endian `.npy` of 4- or 8-byte elements: its shape and raw bytes.
fn read_npy(path: &Path) -> (Vec<usize>, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{}: not .npy", path.display());
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + len]).expect("ascii header");
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .expect("shape");
    let shape = shape
        .split(',')
        .filter_map(|d| d.trim().parse().ok())
        .collect();
    (shape, bytes[10 + len..].to_vec())
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

struct Truth {
    /// The map's kind (`low`, `high`): its directory's name up to a `-`.
    map: String,
    exact_top1: Vec<i64>,
    db_xy: Vec<f64>,
    q_xy: Vec<f64>,
}

impl Truth {
    fn agreement(&self, n: &Neighbours) -> f64 {
        let hits = n
            .index
            .chunks(n.k)
            .zip(&self.exact_top1)
            .filter(|(row, want)| row[0] == **want)
            .count();
        hits as f64 / self.exact_top1.len() as f64
    }
    fn recall_at_1(&self, n: &Neighbours) -> f64 {
        let hits = n
            .index
            .chunks(n.k)
            .enumerate()
            .filter(|(q, row)| {
                let r = row[0];
                r >= 0 && {
                    let (d, p) = (&self.db_xy[r as usize * 2..], &self.q_xy[q * 2..]);
                    (d[0] - p[0]).hypot(d[1] - p[1]) <= 20.0
                }
            })
            .count();
        hits as f64 / self.q_xy.len() as f64 * 2.0
    }
}

/// Queries per second of `run` over `queries` (rows of `dim`), on `threads` threads.
fn rate(
    threads: usize,
    queries: &[f32],
    dim: usize,
    run: impl Fn(Rows) -> Neighbours + Sync,
) -> (f64, Neighbours) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let t = Instant::now();
        let n = run(Rows { data: queries, dim });
        (
            queries.len() as f64 / dim as f64 / t.elapsed().as_secs_f64(),
            n,
        )
    })
}

#[allow(clippy::too_many_arguments)]
fn report(
    index: &str,
    params: &str,
    build_s: f64,
    bytes: usize,
    qps1: f64,
    qps: f64,
    n: &Neighbours,
    t: &Truth,
    estimated: Option<f64>,
) {
    println!(
        "{}",
        serde_json::json!({
            "side": "liploc", "map": t.map, "entries": t.db_xy.len() / 2, "queries": t.q_xy.len() / 2, "index": index, "params": params, "build_s": build_s,
            "memory_mib": bytes as f64 / (1 << 20) as f64, "qps_1_thread": qps1,
            "qps_all_threads": qps, "top1_agreement": t.agreement(n), "recall1_20m": t.recall_at_1(n),
            "estimated_top1": estimated,
        })
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(
        args.get(1)
            .expect("usage: scale_bench DIR [--profile-ivf NPROBE [REDUCE]]"),
    );
    let threads = rayon::current_num_threads();
    let (dshape, db) = read_npy(&dir.join("database.npy"));
    let (qshape, q) = read_npy(&dir.join("queries.npy"));
    let (db, q) = (f32s(&db), f32s(&q));
    let dim = dshape[1];
    assert_eq!(qshape[1], dim);
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned());
    let mut truth = Truth {
        map: name
            .unwrap_or_default()
            .split('-')
            .next()
            .unwrap_or("")
            .to_string(),
        exact_top1: Vec::new(),
        db_xy: f64s(&read_npy(&dir.join("database_xy.npy")).1),
        q_xy: f64s(&read_npy(&dir.join("queries_xy.npy")).1),
    };
    let dr = Rows { data: &db, dim };
    // `--profile-ivf NPROBE [REDUCE]`: the build (measured on the queries, as
    // liploc-retrieve does) and the IVF search alone, searched ten times (for a profiler).
    if let Some(at) = args.iter().position(|a| a == "--profile-ivf") {
        let nprobe: usize = args[at + 1].parse().expect("a probe count");
        let t = Instant::now();
        let reduce = args
            .get(at + 2)
            .map_or(64, |r| r.parse().expect("a dimension"));
        let params = IvfParams {
            reduce: Some(reduce),
            rerank: Some(8),
            nprobe: Some(nprobe),
            ..IvfParams::default()
        };
        let qr = Rows { data: &q, dim };
        let index = IvfIndex::build(
            dr,
            None,
            &params,
            &Probe {
                k: K,
                queries: Some((qr, None)),
            },
        );
        println!("built in {:.1} s", t.elapsed().as_secs_f64());
        if let Some(m) = index.measured() {
            println!("{}", m.summary());
        }
        let t = Instant::now();
        for _ in 0..10 {
            std::hint::black_box(index.search(Rows { data: &q, dim }, K, None, None));
        }
        println!(
            "{:.0} queries/s",
            10.0 * q.len() as f64 / dim as f64 / t.elapsed().as_secs_f64()
        );
        return;
    }
    // Exact: all queries on all threads; one thread on a tenth of them (the rate per
    // query does not depend on how many there are).
    let exact = |qr: Rows| search(qr, dr, K, Similarity::Cosine, None, None);
    let (qps, all) = rate(threads, &q, dim, exact);
    let slice = &q[..(qshape[0] / 10).max(1) * dim];
    let (qps1, _) = rate(1, slice, dim, exact);
    truth.exact_top1 = all.index.chunks(K).map(|r| r[0]).collect();
    let top1: Vec<u8> = truth
        .exact_top1
        .iter()
        .flat_map(|r| r.to_le_bytes())
        .collect();
    write_npy_i64(&dir.join("exact_top1.npy"), &top1, truth.exact_top1.len());
    report(
        "exact",
        "",
        0.0,
        db.len() * 4,
        qps1,
        qps,
        &all,
        &truth,
        None,
    );
    // What `--index auto` would choose for this map and these queries.
    let spec = IndexSpec {
        kind: IndexKind::Auto,
        ..IndexSpec::exact(Similarity::Cosine)
    };
    let (chosen, why) = spec.resolve(&SearchParams::top(K), dr.len(), dim, qshape[0]);
    eprintln!(
        "--index auto: {} ({})",
        chosen.kind.name(),
        why.unwrap_or_default()
    );
    // The default: every setting chosen for the target, measured on the map's entries (an
    // index saved for queries to come) or on a sample of the queries (liploc-retrieve).
    let qr = Rows { data: &q, dim };
    for (name, probe) in [
        ("ivf, chosen on map entries", Probe::entries(K)),
        (
            "ivf, chosen on 2 000 queries",
            Probe {
                k: K,
                queries: Some((qr, None)),
            },
        ),
    ] {
        let t = Instant::now();
        let index = IvfIndex::build(dr, None, &IvfParams::default(), &probe);
        let build = t.elapsed().as_secs_f64();
        let m = index.measured().expect("measured").clone();
        eprintln!("{name}: {}", m.summary());
        let run = |qr: Rows| index.search(qr, K, None, None);
        let (qps, n) = rate(threads, &q, dim, run);
        let (qps1, _) = rate(1, &q, dim, run);
        let scan = match m.reduce {
            0 => "full vectors".to_string(),
            r => format!("reduce {r}, rerank k+{}", m.rerank),
        };
        let p = format!("nlist {}, nprobe {}, {scan}", index.nlist(), m.nprobe);
        let estimate = Some(m.top1_agreement);
        report(
            name,
            &p,
            build,
            index.bytes(),
            qps1,
            qps,
            &n,
            &truth,
            estimate,
        );
    }
    // Fixed settings: 64 principal directions and k + 8 ranked again (the defaults before
    // indexes chose their own), the full vectors, and the first in half floats.
    let settings: [(usize, bool, &[usize]); 3] = [
        (64, false, &[32, 128, 512]),
        (0, false, &[64, 128]),
        (64, true, &[128]),
    ];
    for (reduce, half, probes) in settings {
        let t = Instant::now();
        let params = IvfParams {
            reduce: Some(reduce),
            rerank: Some(8),
            nprobe: Some(probes[0]),
            half,
            ..IvfParams::default()
        };
        let index = IvfIndex::build(dr, None, &params, &Probe::entries(K));
        let build = t.elapsed().as_secs_f64();
        for &nprobe in probes {
            let run = |qr: Rows| index.search(qr, K, Some(nprobe), None);
            let (qps, n) = rate(threads, &q, dim, run);
            let (qps1, _) = rate(1, &q, dim, run);
            let kind = match (reduce, half) {
                (0, _) => "ivf, full vectors".to_string(),
                (r, false) => format!("ivf, reduce {r}"),
                (r, true) => format!("ivf, reduce {r}, f16"),
            };
            let p = format!("nlist {}, nprobe {nprobe}", index.nlist());
            report(&kind, &p, build, index.bytes(), qps1, qps, &n, &truth, None);
        }
    }
}

fn write_npy_i64(path: &Path, bytes: &[u8], n: usize) {
    let mut header = format!("{{'descr': '<i8', 'fortran_order': False, 'shape': ({n},), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(bytes);
    std::fs::write(path, out).expect("write exact_top1.npy");
}
