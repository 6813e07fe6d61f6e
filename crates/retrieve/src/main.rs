//! `liploc-retrieve`: top-K database rows for every query embedding.

use anyhow::{bail, Context};
use clap::Parser;
use liploc_cli::{one_of, usage, Index, IvfArgs, QuietArg, SequenceArgs, ThreadsArg};
use liploc_core::embeddings::EMBEDDINGS_FORMAT;
use liploc_core::embeddings::{Embeddings, TopK};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_file, Provenance};
use liploc_core::tensorfile::TensorFile;
use liploc_search::{open_index, Database, Probe, Rows, SearchParams, Similarity};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-retrieve",
    version,
    about = "Nearest-neighbour retrieval, exact or through an approximate index that measures its own agreement: query embeddings against a database of embeddings",
    after_help = "Example (2D->3D: camera queries in a LiDAR map):\n  \
liploc-retrieve --query emb/08.camera.emb.safetensors --database emb/08.lidar.emb.safetensors \\\n      \
--k 25 --out topk/08.2d3d.topk.safetensors\n\n\
Database frames without a pose are never returned (they cannot be scored).\n\n\
Memory: the query and database vectors once (4 bytes a dimension a frame, decoded from the files' \
pages, which are handed back), and per thread one block of 256 queries x 1024 database frames of \
scores (1 MiB) with each query's running top K. --index ivf: the database vectors once more, in cell order (2 bytes a dimension with --half), or memory-mapped from --index-file.

Approximate search (--index ivf) cuts the database into --nlist cells by k-means and scans the --nprobe cells nearest each query. What is not given (--reduce, --rerank, --nprobe) is chosen when the index is built: 1 000 of the queries choose the cheapest setting whose top-1 agreement with the exact search meets --target-agreement, 1 000 others measure it, and the summary reports the estimate (a warning when below the target; docs/results/scale.md). --index auto (the default) searches exactly unless building and searching the index costs less, or --index-file holds an index of this database. With --index-file the index is saved there and read back, not rebuilt, while the database and the parameters are the same."
)]
struct Args {
    /// Query embeddings (liploc.embeddings/1).
    #[arg(long, value_name = "FILE")]
    query: PathBuf,
    /// Database embeddings (the map); frames without a pose are never returned.
    #[arg(long, value_name = "FILE")]
    database: PathBuf,
    /// Retrievals kept per query.
    #[arg(long, default_value_t = 25)]
    k: usize,
    /// Output top-K file (liploc.topk/1 safetensors); written atomically.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// cosine (normalise, then dot) or dot (raw dot product, the release's).
    #[arg(long, default_value = "cosine", value_parser = one_of::<Similarity>())]
    similarity: Similarity,
    /// Search method.
    #[arg(long, default_value = "auto", value_parser = one_of::<Index>())]
    index: Index,
    #[command(flatten)]
    ivf: IvfArgs,
    #[command(flatten)]
    sequence: SequenceArgs,
    /// Skip the database row with the query's own frame number (same-modality search).
    #[arg(long)]
    exclude_self: bool,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

fn run(a: &Args) -> anyhow::Result<String> {
    a.threads.apply()?;
    let started = Instant::now();
    // Each input's errors name the flag that gave it (the error itself names the file).
    let q = Embeddings::read(&a.query).context("--query")?;
    let mut d = Embeddings::read(&a.database).context("--database")?;
    if q.dim != d.dim {
        bail!(
            "{} has {}-d embeddings but {} has {}-d",
            a.query.display(),
            q.dim,
            a.database.display(),
            d.dim
        );
    }
    if q.checkpoint_hash != d.checkpoint_hash {
        bail!(
            "{} and {} come from different checkpoints ({} vs {}); embed both with the same one",
            a.query.display(),
            a.database.display(),
            q.checkpoint_hash,
            d.checkpoint_hash
        );
    }
    let length = a.sequence.sequence_length as usize;
    let speeds = &a.sequence.sequence_speeds;
    let params = SearchParams {
        k: a.k,
        sequence_length: length,
        sequence_speeds: speeds.clone(),
        nprobe: a.ivf.nprobe,
    };
    let spec = a.ivf.spec(a.index, a.similarity, None, || {
        Ok(TensorFile::open(&a.database, EMBEDDINGS_FORMAT)?.identity())
    })?;
    spec.check(&params)?;
    let allowed: Vec<bool> = d
        .positions
        .iter()
        .map(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    let usable = allowed.iter().filter(|&&b| b).count();
    if usable == 0 {
        bail!(
            "{}: the database has no frame with a pose ({} frames)",
            a.database.display(),
            d.len()
        );
    }
    let limit = usable - usize::from(a.exclude_self);
    if a.k > limit {
        // A request that does not fit the data: a usage error (exit 2), as elsewhere.
        return Err(usage(format!(
            "--k {} is larger than the database ({} frames with a pose{})",
            a.k,
            usable,
            if a.exclude_self {
                ", one excluded per query"
            } else {
                ""
            }
        )));
    }
    if q.is_empty() {
        bail!("{}: no query embeddings", a.query.display());
    }
    let exclude: Option<Vec<Option<usize>>> = a.exclude_self.then(|| {
        let row_of: std::collections::HashMap<i64, usize> =
            d.frames.iter().enumerate().map(|(i, &f)| (f, i)).collect();
        q.frames.iter().map(|f| row_of.get(f).copied()).collect()
    });
    let qr = Rows {
        data: &q.vectors,
        dim: q.dim,
    };
    if length > 1 {
        for (e, path) in [(&q, &a.query), (&d, &a.database)] {
            if e.frames.windows(2).any(|w| w[0] >= w[1]) {
                bail!(
                    "{}: frames are not in increasing order; sequence fusion needs one drive in frame order",
                    path.display()
                );
            }
        }
    }
    let database = Database {
        dim: d.dim,
        allowed: Some(allowed),
        drive_of: None,
    };
    let log = |line: &str| {
        if !a.quiet.quiet {
            eprintln!("{line}");
        }
    };
    let (spec, why) = spec.resolve(&params, usable, d.dim, q.len());
    if let Some(why) = &why {
        log(&format!("--index auto: {} ({why})", spec.kind.name()));
    }
    // An index built here chooses its settings on a sample of these queries.
    let probe = Probe {
        k: a.k,
        queries: Some((qr, exclude.as_deref())),
    };
    // The index takes the database's vectors over: held once.
    let index = open_index(
        &spec,
        database,
        probe,
        || Ok(std::mem::take(&mut d.vectors)),
        log,
    )
    .context("--index-file")?;
    if let Some(m) = index.measured() {
        log(&m.summary());
        // Seen even with --quiet: the results are not what the target asked for.
        if let Some(w) = m.warning() {
            eprintln!("{w}");
        }
    }
    let result = index.search(qr, &params, exclude.as_deref());
    let mut provenance = Provenance::new(
        "liploc-retrieve",
        env!("CARGO_PKG_VERSION"),
        serde_json::json!({"k": a.k, "similarity": a.similarity.name(), "exclude_self": a.exclude_self, "index": a.index.name(), "method": spec.kind.name(), "index_choice": why, "nlist": a.ivf.nlist, "nprobe": a.ivf.nprobe, "reduce": a.ivf.reduce, "rerank": a.ivf.rerank, "target_agreement": a.ivf.target_agreement, "half": a.ivf.half, "measured": index.measured(), "sequence_length": length, "sequence_speeds": speeds}),
    );
    provenance.add_input_file(&a.query)?;
    provenance.add_input_file(&a.database)?;
    let topk = TopK {
        queries: q.len(),
        k: a.k,
        index: result.index,
        score: result.score,
        query_hash: hash_file(&a.query)?,
        database_hash: hash_file(&a.database)?,
        similarity: a.similarity.name().into(),
        method: index.method(&params),
        exclude_self: a.exclude_self,
        provenance,
    };
    topk.write(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    let secs = started.elapsed().as_secs_f64();
    Ok(format!(
        "wrote {}: {} {} queries x {} {} database frames ({} without pose skipped), k = {}, {}, {:.2} s ({:.0} queries/s)",
        a.out.display(), q.len(), q.modality.name(), usable, d.modality.name(), d.len() - usable, a.k, index.method(&params), secs, q.len() as f64 / secs
    ))
}

liploc_cli::stage_main!("liploc-retrieve", Args, |a: Args| {
    let line = run(&a)?;
    if !a.quiet.quiet {
        eprintln!("{line}");
    }
    Ok(())
});

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_sets_are_refused_by_the_parser() {
        let base = [
            "liploc-retrieve",
            "--query",
            "q",
            "--database",
            "d",
            "--out",
            "o",
        ];
        for bad in [["--index", "annoy"], ["--similarity", "l2"]] {
            let e = Args::try_parse_from(base.iter().chain(&bad)).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{bad:?}");
        }
        let ok = Args::try_parse_from(base.iter().chain(&["--index", "ivf"])).unwrap();
        assert_eq!(ok.index, Index::Ivf);
    }
}
