use super::*;
use crate::tests::random;
use crate::{search, Similarity};
use liploc_core::tensorfile::{write_tensor_file, TensorData};

/// `n` unit-ish vectors around `clusters` centres (places seen several times).
fn clustered(n: usize, dim: usize, clusters: usize, spread: f32, seed: u64) -> Vec<f32> {
    let centres = random(clusters, dim, seed);
    let noise = random(n, dim, seed + 1);
    (0..n)
        .flat_map(|i| {
            let c = &centres[(i % clusters) * dim..(i % clusters + 1) * dim];
            c.iter()
                .zip(&noise[i * dim..(i + 1) * dim])
                .map(|(a, b)| a + spread * b)
                .collect::<Vec<_>>()
        })
        .collect()
}

fn top1_agreement(a: &Neighbours, b: &Neighbours) -> f64 {
    let same = a
        .index
        .chunks(a.k)
        .zip(b.index.chunks(b.k))
        .filter(|(x, y)| x[0] == y[0])
        .count();
    same as f64 / (a.index.len() / a.k) as f64
}

#[test]
fn probing_every_cell_is_the_exact_search() {
    let (dim, nq, nd, k) = (24, 130, 3000, 10);
    let (q, d) = (random(nq, dim, 1), random(nd, dim, 2));
    let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
    let allowed: Vec<bool> = (0..nd).map(|r| r % 5 != 1).collect();
    let exclude: Vec<Option<usize>> = (0..nq).map(|i| Some(i * 7)).collect();
    let params = IvfParams {
        nlist: 20,
        ..IvfParams::default()
    };
    let index = IvfIndex::build(dr, Some(&allowed), &params, &Probe::entries(5));
    assert_eq!(
        (index.nlist(), index.len()),
        (20, allowed.iter().filter(|&&a| a).count())
    );
    let got = index.search(qr, k, Some(20), Some(&exclude));
    let want = search(
        qr,
        dr,
        k,
        Similarity::Cosine,
        Some(&allowed),
        Some(&exclude),
    );
    assert_eq!(got.index, want.index);
    for (a, b) in got.score.iter().zip(&want.score) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn kmeans_finds_well_separated_clusters() {
    // Eight clusters far apart: eight cells, each holding exactly one cluster.
    let (dim, n) = (16, 800);
    let d = clustered(n, dim, 8, 0.02, 5);
    let index = IvfIndex::build(
        Rows { data: &d, dim },
        None,
        &IvfParams {
            nlist: 8,
            ..IvfParams::default()
        },
        &Probe::entries(5),
    );
    for c in 0..8 {
        let rows = &index.rows[index.offsets[c]..index.offsets[c + 1]];
        assert_eq!(rows.len(), 100, "cell {c}");
        assert!(
            rows.iter().all(|&r| r % 8 == rows[0] % 8),
            "cell {c} mixes clusters"
        );
    }
}

#[test]
fn more_probes_agree_more_with_exact_search() {
    let (dim, nd, nq) = (32, 6000, 400);
    let d = clustered(nd, dim, 600, 0.35, 7);
    let q = clustered(nq, dim, 600, 0.35, 9);
    let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
    let exact = search(qr, dr, 5, Similarity::Cosine, None, None);
    let index = IvfIndex::build(dr, None, &IvfParams::default(), &Probe::entries(5));
    let agreement: Vec<f64> = [1, 4, 16, 64]
        .iter()
        .map(|&p| top1_agreement(&index.search(qr, 5, Some(p), None), &exact))
        .collect();
    let shown: Vec<String> = agreement.iter().map(|a| format!("{a:.3}")).collect();
    eprintln!(
        "IVF top-1 agreement at nprobe 1, 4, 16, 64: {}",
        shown.join(", ")
    );
    assert!(agreement.windows(2).all(|w| w[1] >= w[0]), "{agreement:?}");
    assert!(agreement[0] < 0.99 && agreement[3] > 0.97, "{agreement:?}");
}

#[test]
fn a_written_index_reads_back_mapped_and_searches_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let (dim, nd, nq) = (20, 2500, 90);
    let d = clustered(nd, dim, 100, 0.3, 11);
    let q = clustered(nq, dim, 100, 0.3, 12);
    let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
    let exact = search(qr, dr, 3, Similarity::Cosine, None, None);
    for half in [false, true] {
        let index = IvfIndex::build(
            dr,
            None,
            &IvfParams {
                half,
                ..IvfParams::default()
            },
            &Probe::entries(5),
        );
        let p = dir.path().join(format!("m{half}.ivf"));
        let meta = HashMap::from([("map".to_string(), "abc".to_string())]);
        index.write(&p, meta).unwrap();
        let back = IvfIndex::open(&p).unwrap();
        assert_eq!(back.metadata["map"], "abc");
        assert_eq!(back.is_half(), half);
        assert_eq!(back.bytes(), index.bytes());
        let (a, b) = (
            index.search(qr, 3, Some(8), None),
            back.search(qr, 3, Some(8), None),
        );
        assert_eq!(a, b, "half {half}");
        // Every cell probed: the exact rows, and scores within half-float rounding.
        let all = back.search(qr, 3, Some(back.nlist()), None);
        let tol = if half { 2e-3 } else { 1e-5 };
        assert!(top1_agreement(&all, &exact) > 0.98);
        for (qi, row) in all.index.chunks(3).enumerate() {
            let r = row[0] as usize;
            let cos = crate::l2_normalized(&q[qi * dim..(qi + 1) * dim], dim)
                .iter()
                .zip(crate::l2_normalized(&d[r * dim..(r + 1) * dim], dim))
                .map(|(a, b)| a * b)
                .sum::<f32>();
            assert!((all.score[qi * 3] - cos).abs() < tol, "half {half}");
        }
        // Rewritten from the mapped copy: the same bytes.
        let again = dir.path().join("again.ivf");
        back.write(
            &again,
            HashMap::from([("map".to_string(), "abc".to_string())]),
        )
        .unwrap();
        assert_eq!(std::fs::read(&again).unwrap(), std::fs::read(&p).unwrap());
    }
}

#[test]
fn a_damaged_index_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (dim, nd) = (8, 300);
    let d = random(nd, dim, 3);
    let index = IvfIndex::build(
        Rows { data: &d, dim },
        None,
        &IvfParams::default(),
        &Probe::entries(5),
    );
    let p = dir.path().join("m.ivf");
    index
        .write(&p, HashMap::from([("map".to_string(), "abc".to_string())]))
        .unwrap();
    // Offsets that do not add up.
    let mut meta = HashMap::new();
    meta.insert("database_rows".to_string(), "4".to_string());
    meta.insert("vector_type".to_string(), "f32".to_string());
    meta.insert("reduced_dim".to_string(), "0".to_string());
    let bad = dir.path().join("bad.ivf");
    write_tensor_file(
        &bad,
        IVF_FORMAT,
        vec![
            ("centroids", vec![1, 2], TensorData::F32(&[1.0, 0.0])),
            ("offsets", vec![2], TensorData::I64(&[0, 5])),
            ("rows", vec![2], TensorData::I64(&[0, 1])),
            ("blocks", vec![2, 2], TensorData::F32(&[1.0, 0.0, 0.0, 1.0])),
        ],
        meta,
    )
    .unwrap();
    let err = IvfIndex::open(&bad).err().unwrap().to_string();
    assert!(
        err.contains("bad.ivf") && err.contains("inconsistent"),
        "{err}"
    );
    std::fs::write(&bad, b"not a tensor file").unwrap();
    assert!(IvfIndex::open(&bad).is_err());
}

#[test]
fn a_saved_index_is_reused_only_for_its_database_and_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.ivf");
    let (dim, nd) = (8, 400);
    let d = random(nd, dim, 3);
    let builds = std::cell::Cell::new(0);
    let open = |identity: &str, params: &IvfParams| {
        let log = std::cell::RefCell::new(String::new());
        let index = IvfIndex::open_or_build(
            &p,
            identity,
            params,
            || {
                builds.set(builds.get() + 1);
                Ok(IvfIndex::build(
                    Rows { data: &d, dim },
                    None,
                    params,
                    &Probe::entries(5),
                ))
            },
            |line| log.borrow_mut().push_str(line),
        )
        .unwrap();
        (index, log.into_inner())
    };
    let params = IvfParams::default();
    let (first, log) = open("map A", &params);
    assert!(
        log.contains("built an index") && log.contains("m.ivf"),
        "{log}"
    );
    let (again, log) = open("map A", &params);
    assert!(log.contains("read the saved index"), "{log}");
    assert_eq!(builds.get(), 1);
    let q = random(20, dim, 9);
    let qr = Rows { data: &q, dim };
    assert_eq!(
        first.search(qr, 3, Some(4), None),
        again.search(qr, 3, Some(4), None)
    );
    // Another map, or other parameters: rebuilt (and saved over the old one).
    let (_, log) = open("map B", &params);
    assert!(log.contains("rebuilding"), "{log}");
    let half = IvfParams {
        half: true,
        ..params
    };
    let (h, _) = open("map B", &half);
    assert!(h.is_half());
    assert_eq!(builds.get(), 3);
    assert!(open("map B", &half).1.contains("read the saved index"));
    // A damaged file is an error naming it, not silently replaced.
    std::fs::write(&p, b"garbage").unwrap();
    let err = IvfIndex::open_or_build(&p, "map B", &half, || unreachable!(), |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("m.ivf") && err.contains("delete it"), "{err}");
}

/// Vectors of `dim` near a `rank`-dimensional subspace (plus a little noise in all).
fn low_rank(n: usize, dim: usize, rank: usize, seed: u64) -> Vec<f32> {
    let basis = random(rank, dim, 99);
    let coef = random(n, rank, seed);
    let noise = random(n, dim, seed + 1);
    (0..n)
        .flat_map(|i| {
            (0..dim)
                .map(|d| {
                    let s: f32 = (0..rank)
                        .map(|j| coef[i * rank + j] * basis[j * dim + d])
                        .sum();
                    s + 0.02 * noise[i * dim + d]
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn a_reduced_scan_reranked_by_the_full_vectors_keeps_the_exact_neighbours() {
    let dir = tempfile::tempdir().unwrap();
    let (dim, rank, nd, nq, k) = (96, 12, 3000, 200, 5);
    let d = low_rank(nd, dim, rank, 3);
    let q = low_rank(nq, dim, rank, 5);
    let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
    let exact = search(qr, dr, k, Similarity::Cosine, None, None);
    for half in [false, true] {
        let params = IvfParams {
            nlist: 16,
            reduce: Some(16),
            half,
            ..IvfParams::default()
        };
        let index = IvfIndex::build(dr, None, &params, &Probe::entries(5));
        assert_eq!(index.scan_dim(), 16);
        let got = index.search(qr, k, Some(16), None);
        // Every cell probed: the scan in 16 of 96 dimensions loses almost nothing once
        // its best candidates are ranked again by the full vectors.
        let agree = top1_agreement(&got, &exact);
        assert!(agree >= 0.98, "half {half}: {agree}");
        // The scores are the full cosines of the rows returned.
        let tol = if half { 2e-3 } else { 1e-5 };
        for (qi, (rows, scores)) in got.index.chunks(k).zip(got.score.chunks(k)).enumerate() {
            for (&r, &s) in rows.iter().zip(scores) {
                let cos: f32 = crate::l2_normalized(&q[qi * dim..(qi + 1) * dim], dim)
                    .iter()
                    .zip(crate::l2_normalized(
                        &d[r as usize * dim..(r as usize + 1) * dim],
                        dim,
                    ))
                    .map(|(a, b)| a * b)
                    .sum();
                assert!((s - cos).abs() < tol, "{s} vs {cos}");
            }
        }
        // Written and read back mapped: the same results.
        let p = dir.path().join(format!("r{half}.ivf"));
        index.write(&p, HashMap::new()).unwrap();
        let back = IvfIndex::open(&p).unwrap();
        assert_eq!(
            back.search(qr, k, Some(4), None),
            index.search(qr, k, Some(4), None)
        );
        assert_eq!(back.bytes(), index.bytes());
    }
}

/// Mean cosine of the points to their nearest centre (what spherical k-means raises).
fn cohesion(points: &[f32], centroids: &[f32], dim: usize) -> f64 {
    let nn = search(
        Rows { data: points, dim },
        Rows {
            data: centroids,
            dim,
        },
        1,
        Similarity::Dot,
        None,
        None,
    );
    nn.score.iter().map(|&s| s as f64).sum::<f64>() / nn.score.len() as f64
}

#[test]
fn kmeans_between_full_passes_ends_where_lloyds_iterations_end() {
    let (dim, n) = (24, 3000);
    let d = crate::l2_normalized(&clustered(n, dim, 40, 0.4, 21), dim);
    // With no more cells than candidates, every iteration is Lloyd's.
    for iterations in [1, 3, 10] {
        let ours = train::spherical_kmeans(&d, dim, 12, iterations, &mut Rng::new(5));
        let lloyd = train::spherical_kmeans_lloyd(&d, dim, 12, iterations, &mut Rng::new(5));
        let worst = ours
            .iter()
            .zip(&lloyd)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst < 1e-5,
            "{iterations} iterations: centres differ by {worst}"
        );
    }
    // With many more, the cells are as tight as Lloyd's (within a thousandth of cosine).
    let ours = train::spherical_kmeans(&d, dim, 120, 10, &mut Rng::new(5));
    let lloyd = train::spherical_kmeans_lloyd(&d, dim, 120, 10, &mut Rng::new(5));
    let (a, b) = (cohesion(&d, &ours, dim), cohesion(&d, &lloyd, dim));
    eprintln!("cohesion: {a:.5} between full passes, {b:.5} Lloyd's");
    assert!(a > b - 1e-3, "{a} vs {b}");
}

/// Unit vectors spread over all `dim` dimensions, each drive a random walk (a map of high
/// intrinsic dimension), and queries near its entries.
fn high_dimensional(drives: usize, per: usize, dim: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let starts = random(drives, dim, seed);
    let steps = random(drives * per, dim, seed + 1);
    let mut map = Vec::with_capacity(drives * per * dim);
    for d in 0..drives {
        let mut at = starts[d * dim..(d + 1) * dim].to_vec();
        for f in 0..per {
            let step = &steps[(d * per + f) * dim..(d * per + f + 1) * dim];
            at.iter_mut().zip(step).for_each(|(a, s)| *a += 0.15 * s);
            map.extend(crate::l2_normalized(&at, dim));
        }
    }
    let noise = random(drives * per, dim, seed + 2);
    let queries: Vec<f32> = map
        .iter()
        .zip(&noise)
        .map(|(m, e)| m + 0.8 * e)
        .step_by(1)
        .collect();
    let queries = queries[..(drives * per / 4) * dim].to_vec();
    (map, queries)
}

#[test]
fn an_index_tuned_to_a_target_meets_it_and_says_how_close_it_came() {
    let (dim, k) = (64, 10);
    let (map, queries) = high_dimensional(400, 10, dim, 31);
    let (qr, dr) = (
        Rows {
            data: &queries,
            dim,
        },
        Rows { data: &map, dim },
    );
    let exact = search(qr, dr, k, Similarity::Cosine, None, None);
    let probe = Probe {
        k,
        queries: Some((qr, None)),
    };
    let index = IvfIndex::build(dr, None, &IvfParams::default(), &probe);
    let m = index
        .measured()
        .expect("a built index measures itself")
        .clone();
    assert_eq!((m.source.as_str(), m.k, m.queries), ("queries", k, 500));
    // The map holds its variance in all 64 dimensions: no reduction to 16 or 32 holds the
    // 80 % a second ranking needs, so the full vectors are scanned (and none ranked again).
    assert_eq!(m.reduce, 0, "{m:?}");
    assert_eq!(m.chosen, ["reduce", "nprobe"].map(String::from));
    assert!(m.variance_held == 1.0 && m.nprobe < index.nlist(), "{m:?}");
    // On every query (the sample's two halves and the rest) the agreement meets the
    // target, and the estimate is within sampling error of it.
    let measured = top1_agreement(&index.search(qr, k, None, None), &exact);
    assert!(measured >= 0.98, "{measured} ({m:?})");
    assert!(
        (m.top1_agreement - measured).abs() <= 0.02,
        "{m:?} vs {measured}"
    );
    assert!(m.met() && m.warning().is_none());
    // Fewer probes given than the target needs: the estimate says so, and so does the
    // warning, naming the flag.
    let given = IvfParams {
        nprobe: Some(1),
        ..IvfParams::default()
    };
    let few = IvfIndex::build(dr, None, &given, &probe);
    let m1 = few.measured().unwrap();
    let at_one = top1_agreement(&few.search(qr, k, None, None), &exact);
    assert!(
        at_one < 0.9 && (m1.top1_agreement - at_one).abs() <= 0.05,
        "{m1:?} vs {at_one}"
    );
    let warning = m1.warning().expect("below the target");
    assert!(
        warning.contains("--nprobe") && warning.contains("0.99"),
        "{warning}"
    );
}

#[test]
fn a_low_rank_map_is_scanned_reduced_and_the_choice_survives_a_save() {
    let dir = tempfile::tempdir().unwrap();
    let (dim, rank, nd, k) = (96, 6, 4000, 5);
    let d = low_rank(nd, dim, rank, 3);
    let dr = Rows { data: &d, dim };
    let index = IvfIndex::build(dr, None, &IvfParams::default(), &Probe::entries(k));
    let m = index.measured().unwrap().clone();
    // Six directions hold nearly all of it: the scan runs in the fewest tried.
    assert_eq!((m.reduce, m.source.as_str()), (16, "map entries"), "{m:?}");
    assert!(m.variance_held > 0.99 && m.met(), "{m:?}");
    let p = dir.path().join("m.ivf");
    index.write(&p, HashMap::new()).unwrap();
    let back = IvfIndex::open(&p).unwrap();
    // The record survives the file bit for bit.
    assert_eq!(back.measured(), Some(&m));
    assert_eq!((back.nprobe(), back.rerank), (index.nprobe(), index.rerank));
    let q = low_rank(50, dim, rank, 8);
    let qr = Rows { data: &q, dim };
    assert_eq!(
        back.search(qr, k, None, None),
        index.search(qr, k, None, None)
    );
}

#[test]
fn duplicate_entries_count_as_agreeing_and_all_equal_vectors_do_not_break_the_build() {
    let dim = 8;
    let one = random(1, dim, 4);
    let same: Vec<f32> = one.iter().cycle().take(300 * dim).copied().collect();
    let index = IvfIndex::build(
        Rows { data: &same, dim },
        None,
        &IvfParams::default(),
        &Probe::entries(3),
    );
    let m = index.measured().unwrap();
    // Every entry ties with every other: whichever the index returns is a nearest one.
    assert_eq!(m.top1_agreement, 1.0, "{m:?}");
    assert_eq!(index.len(), 300);
}

#[test]
fn a_map_of_a_few_entries_is_measured_without_failing() {
    let dim = 4;
    for n in [1, 2, 3] {
        let d = random(n, dim, 40 + n as u64);
        let index = IvfIndex::build(
            Rows { data: &d, dim },
            None,
            &IvfParams::default(),
            &Probe::entries(5),
        );
        let m = index.measured().expect("measured");
        // k no larger than the map, one cell an entry; the top-1 target met (with one
        // entry there is nothing to find without itself: nothing missed).
        assert_eq!((m.k, index.nlist()), (n, n), "{m:?}");
        assert_eq!(m.top1_agreement, 1.0, "{m:?}");
        assert!((0.0..=1.0).contains(&m.recall_at_k) && (n > 1 || m.recall_at_k == 1.0));
        let q = random(2, dim, 9);
        let got = index.search(Rows { data: &q, dim }, n, Some(n), None);
        let mut rows: Vec<i64> = got.index[..n].to_vec();
        rows.sort();
        assert_eq!(rows, (0..n as i64).collect::<Vec<_>>());
    }
}
