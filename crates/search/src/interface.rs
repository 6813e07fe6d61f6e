//! One search interface for every kind of index, as faiss's `Index`: [`Index`] is what a
//! caller searches, [`open_index`] the one place that opens one, from a saved file or from
//! the database's vectors. liploc-retrieve and liploc-localize call these two and do not
//! know which kind they hold.

use crate::{ExactIndex, IvfIndex, IvfParams, Neighbours, Rows, SearchParams, Similarity};
use liploc_core::{Error, Result};
use std::path::PathBuf;

/// The kinds of index (`--index`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IndexKind {
    Exact,
    Ivf,
}

liploc_core::named!(
    IndexKind,
    "index",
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
        format!("ivf (nprobe {})", params.nprobe)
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
        if self.kind == IndexKind::Ivf {
            if self.similarity != Similarity::Cosine {
                return refuse(
                    "--index ivf searches by cosine only; use --similarity cosine or --index exact",
                );
            }
            if params.sequence_length > 1 {
                return refuse("--sequence-length above 1 needs --index exact");
            }
            if params.nprobe == 0 {
                return refuse("--nprobe must be at least 1");
            }
        }
        Ok(())
    }
}

/// Where an IVF index is saved, and the identity of the database file it must index.
#[derive(Debug, Clone)]
pub struct SavedIndex {
    pub path: PathBuf,
    pub identity: String,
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
/// `spec.saved` says where). `log` hears what happened to a saved index.
pub fn open_index(
    spec: &IndexSpec,
    database: Database,
    vectors: impl FnOnce() -> Result<Vec<f32>>,
    log: impl Fn(&str),
) -> Result<Box<dyn Index>> {
    match spec.kind {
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
                    reduce: 0,
                    ..IvfParams::default()
                },
                saved: None,
            };
            let database = Database {
                dim,
                allowed: Some(allowed.clone()),
                drive_of: None,
            };
            open_index(&spec, database, || Ok(db.clone()), |_| {}).unwrap()
        };
        let params = SearchParams {
            nprobe: 4,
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
        let opened = open_index(&dot, database, || panic!("vectors read"), |_| {});
        assert!(matches!(opened, Err(Error::Usage(_))));
    }
}
