//! Retrieval throughput (queries/s) at d = 256: blocked exact search on all cores next to
//! the naive single-threaded loop (every score, full sort) in the same run.
//! 4,000 x 4,000 in full; for 100,000 x 100,000 the rates are measured on a slice of the
//! queries against the whole database (the rate per query does not depend on Q).

use liploc_search::{search, search_naive, Rows, Similarity};
use std::time::Instant;

fn random(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n * dim)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn main() {
    let dim = 256;
    for (nq, nd, fast_q, naive_q) in [(4_000, 4_000, 4_000, 400), (100_000, 100_000, 2_000, 50)] {
        let db = random(nd, dim, 2);
        let q = random(fast_q.max(naive_q), dim, 1);
        let t = Instant::now();
        let r = search(
            Rows {
                data: &q[..fast_q * dim],
                dim,
            },
            Rows { data: &db, dim },
            25,
            Similarity::Cosine,
            None,
            None,
        );
        let fast = fast_q as f64 / t.elapsed().as_secs_f64();
        std::hint::black_box(r);
        let t = Instant::now();
        let r = search_naive(
            Rows {
                data: &q[..naive_q * dim],
                dim,
            },
            Rows { data: &db, dim },
            25,
            Similarity::Cosine,
        );
        let naive = naive_q as f64 / t.elapsed().as_secs_f64();
        std::hint::black_box(r);
        println!(
            "{nq:>7} x {nd:>7}, d = {dim}: blocked {fast:>10.0} queries/s, naive 1-thread {naive:>8.0} queries/s, ratio {:.1}x (full run ~{:.1} s)",
            fast / naive,
            nq as f64 / fast
        );
    }
}
