//! One search interface for every kind of index, as faiss's `Index`: [`Index`] is what a
//! caller searches, [`open_index`] the one place that opens one, from a saved file or from
//! the database's vectors. liploc-retrieve and liploc-localize call these two and do not
//! know which kind they hold.

use crate::{
    ExactIndex, IvfIndex, IvfParams, Measured, Neighbours, Probe, Rows, SearchParams, Similarity,
};
use liploc_core::{Error, Result};
use std::path::PathBuf;

/// The kinds of index (`--index`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IndexKind {
    Auto,
    Exact,
    Ivf,
}

liploc_core::named!(
    IndexKind,
    "index",
    Auto => "auto": "exact unless an IVF index is saved or pays for its build (the choice and why in the summary)",
    Exact => "exact": "blocked exact matrix product",
    Ivf => "ivf": "approximate (inverted file of k-means cells), cosine only, for very large maps",
);

/// What every index answers.
pub trait Index: Send + Sync {
    fn kind(&self) -> IndexKind;
    /// Dimension of the vectors.
    fn dim(&self) -> usize;
    /// Vectors it holds (an IVF index: the returnable rows alone).
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The top `params.k` rows of each query (queries in frame order of one drive when
    /// fusing a sequence); `exclude` names one row per query never to return (a
    /// self-match). Rows the database marked as not returnable never are; missing
    /// candidates are padded with -1 / -inf. `params` has passed [`IndexSpec::check`].
    fn search(
        &self,
        queries: Rows,
        params: &SearchParams,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours;
    /// How a search with `params` runs, in words for records (`exact, sequence of 5`).
    fn method(&self, params: &SearchParams) -> String;
    /// What an approximate index measured of its agreement with exact search.
    fn measured(&self) -> Option<&Measured> {
        None
    }
}

impl Index for ExactIndex {
    fn kind(&self) -> IndexKind {
        IndexKind::Exact
    }
    fn dim(&self) -> usize {
        ExactIndex::dim(self)
    }
    fn len(&self) -> usize {
        ExactIndex::len(self)
    }
    fn search(
        &self,
        queries: Rows,
        params: &SearchParams,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours {
        ExactIndex::search(self, queries, params, exclude)
    }
    fn method(&self, params: &SearchParams) -> String {
        match params.sequence_length {
            1 => "exact".into(),
            l => format!("exact, sequence of {l}"),
        }
    }
}

impl Index for IvfIndex {
    fn kind(&self) -> IndexKind {
        IndexKind::Ivf
    }
    fn dim(&self) -> usize {
        IvfIndex::dim(self)
    }
    fn len(&self) -> usize {
        IvfIndex::len(self)
    }
    fn search(
        &self,
        queries: Rows,
        params: &SearchParams,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours {
        assert_eq!(params.sequence_length, 1, "an IVF index fuses no sequences");
        IvfIndex::search(self, queries, params.k, params.nprobe, exclude)
    }
    fn method(&self, params: &SearchParams) -> String {
        format!("ivf (nprobe {})", params.nprobe.unwrap_or(self.nprobe()))
    }
    fn measured(&self) -> Option<&Measured> {
        IvfIndex::measured(self)
    }
}

/// Which index to open: its kind, the similarity, and for an IVF index its parameters and
/// where it is saved.
#[derive(Debug, Clone)]
pub struct IndexSpec {
    pub kind: IndexKind,
    pub similarity: Similarity,
    pub ivf: IvfParams,
    /// An IVF index saved here is read back while it indexes the same database with the
    /// same parameters, and (re)built and saved otherwise.
    pub saved: Option<SavedIndex>,
}

impl IndexSpec {
    /// An exact index by `similarity`.
    pub fn exact(similarity: Similarity) -> Self {
        IndexSpec {
            kind: IndexKind::Exact,
            similarity,
            ivf: IvfParams::default(),
            saved: None,
        }
    }

    /// Whether this index can serve searches with `params`, as a usage error naming the
    /// flag when not (before anything is built or read).
    pub fn check(&self, params: &SearchParams) -> Result<()> {
        let refuse = |m: &str| Err(Error::Usage(m.into()));
        if params.k == 0 {
            return refuse("--k must be at least 1");
        }
        if params.nprobe == Some(0) {
            return refuse("--nprobe must be at least 1");
        }
        if self.kind == IndexKind::Ivf {
            if self.similarity != Similarity::Cosine {
                return refuse(
                    "--index ivf searches by cosine only; use --similarity cosine or --index exact",
                );
            }
            if params.sequence_length > 1 {
                return refuse("--sequence-length above 1 needs --index exact");
            }
        }
        Ok(())
    }

    /// `--index auto` made definite for a search of `queries` queries with `params` over
    /// `entries` entries of `dim`: the IVF index when one is saved for this map, or when
    /// building and searching it costs under half the exact search (a model of the
    /// multiply-adds of both, docs/results/scale.md); the exact search otherwise. Returns
    /// why, for the summary (None: the kind was given).
    pub fn resolve(
        mut self,
        params: &SearchParams,
        entries: usize,
        dim: usize,
        queries: usize,
    ) -> (IndexSpec, Option<String>) {
        if self.kind != IndexKind::Auto {
            return (self, None);
        }
        let ivf = IndexSpec {
            kind: IndexKind::Ivf,
            ..self.clone()
        };
        let (kind, why) = if ivf.check(params).is_err() {
            let why = "the IVF index searches single frames by cosine only".to_string();
            (IndexKind::Exact, why)
        } else if let Some(s) = self.saved.as_ref().filter(|s| s.matches(&self.ivf)) {
            let why = format!("the saved index {} indexes this map", s.path.display());
            (IndexKind::Ivf, why)
        } else {
            let exact = exact_cost(entries, dim, queries);
            let approximate = ivf_cost(&self.ivf, entries, dim, queries);
            // The build's cost varies about twofold with the map (a low-dimensional one has
            // more widths to choose from), so the index is taken at under half.
            let kind = if 2.0 * approximate < exact {
                IndexKind::Ivf
            } else {
                IndexKind::Exact
            };
            let why = format!(
                "{queries} queries over {entries} entries: about {:.1e} multiply-adds exact, {:.1e} to build and search an IVF index",
                exact, approximate
            );
            (kind, why)
        };
        self.kind = kind;
        if kind == IndexKind::Exact {
            self.saved = None;
        }
        (self, Some(why))
    }
}

/// Multiply-adds of the exact search.
fn exact_cost(entries: usize, dim: usize, queries: usize) -> f64 {
    queries as f64 * entries as f64 * dim as f64
}

/// Multiply-adds of building and searching an IVF index, fitted to the build times of the
/// scale benchmark's maps (docs/results/scale.md): k-means (its seeding, and about three
/// passes over every centre: two full passes, which keep each point's 16 nearest, and the
/// cheap iterations between), every entry assigned to its cell, the exact answers of the
/// measurement's 2 000 queries, the searches that choose the setting (about one exact pass
/// of 1 000 queries), and each query's coarse search and probed cells (a sixteenth of the
/// map at full width is typical of the chosen settings).
fn ivf_cost(params: &IvfParams, entries: usize, dim: usize, queries: usize) -> f64 {
    const SCANNED: f64 = 1.0 / 16.0;
    let (n, d) = (entries as f64, dim as f64);
    let nlist = params.lists_for(entries) as f64;
    let sample = (params.train_per_list as f64 * nlist).min(n);
    let seeding = (4.0 * nlist).max(2048.0).min(sample) * nlist * d;
    let kmeans = seeding + 3.0 * sample * nlist * d;
    let build = kmeans + n * nlist * d + 2000.0 * n * d + 1000.0 * n * d;
    build + queries as f64 * (nlist * d + SCANNED * n * d)
}

/// Where an IVF index is saved, and the identity of the database file it must index.
#[derive(Debug, Clone)]
pub struct SavedIndex {
    pub path: PathBuf,
    pub identity: String,
}

impl SavedIndex {
    /// Whether the file holds an index of this database built with `params`.
    pub fn matches(&self, params: &IvfParams) -> bool {
        self.path.exists()
            && IvfIndex::open(&self.path).is_ok_and(|saved| {
                let get = |k: &str| saved.metadata.get(k).map(String::as_str);
                get("indexes") == Some(&self.identity)
                    && get("built_with") == Some(&params.describe())
            })
    }
}

/// The database an index is opened over (its vectors are asked for separately: a saved
/// index needs none).
pub struct Database<'a> {
    pub dim: usize,
    /// The rows a search may return (e.g. frames with a pose); None: all.
    pub allowed: Option<Vec<bool>>,
    /// The mapping drive of each row (rows of a drive together, in frame order), so that
    /// sequence fusion follows each drive; None: one drive.
    pub drive_of: Option<&'a [usize]>,
}

/// Opens the index `spec` names over `database`: an exact index from `vectors()`, or an
/// IVF index read from its saved file, else built from `vectors()` (and saved when
/// `spec.saved` says where), its open parameters chosen and its agreement measured on
/// `probe`. `log` hears what happened to a saved index. `--index auto` must have been
/// resolved ([`IndexSpec::resolve`]).
pub fn open_index(
    spec: &IndexSpec,
    database: Database,
    probe: Probe,
    vectors: impl FnOnce() -> Result<Vec<f32>>,
    log: impl Fn(&str),
) -> Result<Box<dyn Index>> {
    match spec.kind {
        IndexKind::Auto => Err(Error::Usage(
            "--index auto is resolved before an index is opened".into(),
        )),
        IndexKind::Exact => {
            let index = ExactIndex::from_vectors(
                vectors()?,
                database.dim,
                spec.similarity,
                database.allowed,
            );
            Ok(Box::new(match database.drive_of {
                Some(drives) => index.with_drives(drives),
                None => index,
            }))
        }
        IndexKind::Ivf => {
            spec.check(&SearchParams::top(1))?;
            let build = || -> Result<IvfIndex> {
                let v = vectors()?;
                let rows = Rows {
                    data: &v,
                    dim: database.dim,
                };
                Ok(IvfIndex::build(
                    rows,
                    database.allowed.as_deref(),
                    &spec.ivf,
                    &probe,
                ))
            };
            let index = match &spec.saved {
                Some(s) => IvfIndex::open_or_build(&s.path, &s.identity, &spec.ivf, build, log)?,
                None => build()?,
            };
            if index.dim() != database.dim {
                return Err(Error::Usage(format!(
                    "the index holds {}-d vectors, the database {}-d",
                    index.dim(),
                    database.dim
                )));
            }
            Ok(Box::new(index))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::random;

    #[test]
    fn kinds_are_named_once() {
        liploc_core::names::assert_names_round_trip::<IndexKind>();
    }

    #[test]
    fn both_kinds_answer_through_the_one_interface() {
        let (n, dim) = (300, 16);
        let db = random(n, dim, 5);
        let queries = random(7, dim, 6);
        let allowed: Vec<bool> = (0..n).map(|r| r % 5 != 0).collect();
        let open = |kind: IndexKind| {
            let spec = IndexSpec {
                kind,
                similarity: Similarity::Cosine,
                // Every cell probed and the full vectors scanned: the IVF index is exact.
                ivf: IvfParams {
                    nlist: 4,
                    reduce: Some(0),
                    ..IvfParams::default()
                },
                saved: None,
            };
            let database = Database {
                dim,
                allowed: Some(allowed.clone()),
                drive_of: None,
            };
            open_index(
                &spec,
                database,
                Probe::entries(5),
                || Ok(db.clone()),
                |_| {},
            )
            .unwrap()
        };
        let params = SearchParams {
            nprobe: Some(4),
            ..SearchParams::top(5)
        };
        let rows = Rows {
            data: &queries,
            dim,
        };
        let (exact, ivf) = (open(IndexKind::Exact), open(IndexKind::Ivf));
        assert_eq!(
            (exact.kind(), ivf.kind()),
            (IndexKind::Exact, IndexKind::Ivf)
        );
        assert_eq!(
            (exact.len(), ivf.len()),
            (n, allowed.iter().filter(|&&a| a).count())
        );
        let (a, b) = (
            exact.search(rows, &params, None),
            ivf.search(rows, &params, None),
        );
        assert_eq!(a.index, b.index);
        assert!(a.index.iter().all(|&r| allowed[r as usize]));
        assert_eq!(ivf.method(&params), "ivf (nprobe 4)");
        assert_eq!(exact.method(&params), "exact");
    }

    #[test]
    fn auto_takes_the_index_only_where_it_pays_or_is_saved() {
        let auto = IndexSpec {
            kind: IndexKind::Auto,
            ..IndexSpec::exact(Similarity::Cosine)
        };
        let top = SearchParams::top(20);
        let kind = |spec: &IndexSpec, p: &SearchParams, n: usize, q: usize| {
            let (resolved, why) = spec.clone().resolve(p, n, 256, q);
            (resolved.kind, why.expect("auto says why"))
        };
        // A demo-sized map, or 1 000 queries in 200 000 entries: the exact search costs
        // less than building the index. Many more queries in a large map: the index pays.
        assert_eq!(kind(&auto, &top, 700, 700).0, IndexKind::Exact);
        assert_eq!(kind(&auto, &top, 200_000, 1_000).0, IndexKind::Exact);
        let (large, why) = kind(&auto, &top, 1_000_000, 1_000_000);
        assert_eq!(large, IndexKind::Ivf, "{why}");
        assert!(why.contains("multiply-adds"), "{why}");
        // What the index cannot serve is searched exactly, however large.
        let fused = SearchParams {
            sequence_length: 5,
            ..top.clone()
        };
        let (k, why) = kind(&auto, &fused, 1_000_000, 1_000_000);
        assert_eq!(k, IndexKind::Exact);
        assert!(why.contains("single frames"), "{why}");
        // A saved index of this database with these parameters is opened, however small
        // the search; another database's is not.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.ivf");
        let (dim, n) = (256, 300);
        let db = random(n, dim, 5);
        let saved = |identity: &str| IndexSpec {
            saved: Some(SavedIndex {
                path: path.clone(),
                identity: identity.into(),
            }),
            ..auto.clone()
        };
        let ivf = IndexSpec {
            kind: IndexKind::Ivf,
            ..saved("map A")
        };
        let database = Database {
            dim,
            allowed: None,
            drive_of: None,
        };
        open_index(&ivf, database, Probe::entries(3), || Ok(db.clone()), |_| {}).unwrap();
        let (k, why) = kind(&saved("map A"), &top, n, 1);
        assert_eq!(k, IndexKind::Ivf);
        assert!(why.contains("m.ivf"), "{why}");
        assert_eq!(kind(&saved("map B"), &top, n, 1).0, IndexKind::Exact);
        // A definite kind is left as it is.
        assert!(IndexSpec::exact(Similarity::Cosine)
            .resolve(&top, n, dim, 1)
            .1
            .is_none());
    }

    #[test]
    fn a_spec_refuses_what_its_kind_cannot_serve() {
        let ivf = IndexSpec {
            kind: IndexKind::Ivf,
            ..IndexSpec::exact(Similarity::Cosine)
        };
        let fused = SearchParams {
            sequence_length: 5,
            ..SearchParams::top(3)
        };
        assert!(IndexSpec::exact(Similarity::Dot).check(&fused).is_ok());
        let refused = |spec: &IndexSpec, p: &SearchParams| match spec.check(p) {
            Err(Error::Usage(m)) => m,
            other => panic!("not a usage error: {other:?}"),
        };
        assert!(refused(&ivf, &fused).contains("--index exact"));
        let dot = IndexSpec {
            similarity: Similarity::Dot,
            ..ivf.clone()
        };
        assert!(refused(&dot, &SearchParams::top(3)).contains("cosine only"));
        assert!(refused(&ivf, &SearchParams::top(0)).contains("--k"));
        // Refused before the vectors are asked for.
        let database = Database {
            dim: 4,
            allowed: None,
            drive_of: None,
        };
        let opened = open_index(
            &dot,
            database,
            Probe::entries(3),
            || panic!("vectors read"),
            |_| {},
        );
        assert!(matches!(opened, Err(Error::Usage(_))));
    }
}
