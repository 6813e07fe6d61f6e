//! The search as an index, the way faiss and hnswlib shape it: built once from the
//! database (vectors normalised once for cosine, the rows that may be returned, where each
//! mapping drive starts), then searched with [`SearchParams`] as often as needed.
//! liploc-retrieve builds one per run, liploc-localize one per map. The approximate index
//! is [`crate::IvfIndex`].

use crate::{l2_normalized, search_sequence, Neighbours, Rows, SequenceRule, Similarity};

/// How an index is searched: `k` results per query; with `sequence_length` above 1,
/// sequence fusion over that many query frames at each of `sequence_speeds` (see
/// [`crate::sequence`]; exact only); `nprobe` cells per query (IVF only).
#[derive(Debug, Clone, PartialEq)]
pub struct SearchParams {
    pub k: usize,
    pub sequence_length: usize,
    pub sequence_speeds: Vec<f32>,
    /// Cells an IVF index scans per query (None: the index's own choice; the exact index
    /// reads every row).
    pub nprobe: Option<usize>,
}

impl SearchParams {
    /// Single-frame search for the top `k`.
    pub fn top(k: usize) -> Self {
        SearchParams {
            k,
            sequence_length: 1,
            sequence_speeds: vec![1.0],
            nprobe: None,
        }
    }
}

/// Rows a search may return: all, or those marked true (e.g. frames with a pose).
fn rows_allowed(allowed: Option<Vec<bool>>, len: usize) -> Option<Vec<bool>> {
    if let Some(a) = &allowed {
        assert_eq!(a.len(), len, "one mask entry per database row");
    }
    allowed
}

/// Exact search over a database, with sequence fusion.
pub struct ExactIndex {
    dim: usize,
    similarity: Similarity,
    /// The database as searched: L2-normalised for cosine, as given for dot.
    vectors: Vec<f32>,
    allowed: Option<Vec<bool>>,
    drive_start: Option<Vec<usize>>,
}

impl ExactIndex {
    /// `allowed`: the rows that may be returned (None: all).
    pub fn new(database: Rows, similarity: Similarity, allowed: Option<Vec<bool>>) -> Self {
        Self::from_vectors(database.data.to_vec(), database.dim, similarity, allowed)
    }

    /// [`Self::new`] taking the database's vectors [n x dim] over (normalised in place for
    /// cosine): a large database is held once, not twice.
    pub fn from_vectors(
        mut vectors: Vec<f32>,
        dim: usize,
        similarity: Similarity,
        allowed: Option<Vec<bool>>,
    ) -> Self {
        assert!(
            dim > 0 && vectors.len().is_multiple_of(dim),
            "rows of {dim}"
        );
        if similarity == Similarity::Cosine {
            crate::l2_normalize(&mut vectors, dim);
        }
        ExactIndex {
            dim,
            similarity,
            allowed: rows_allowed(allowed, vectors.len() / dim),
            vectors,
            drive_start: None,
        }
    }

    /// The database holds several drives, row `r` from drive `drive_of[r]` (rows of a
    /// drive together, in frame order): sequence fusion follows each drive on its own.
    pub fn with_drives(mut self, drive_of: &[usize]) -> Self {
        assert_eq!(drive_of.len(), self.len(), "one drive per database row");
        self.drive_start = Some(crate::drive_starts(drive_of));
        self
    }

    pub fn len(&self) -> usize {
        self.vectors.len() / self.dim.max(1)
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The top `params.k` rows of each query (queries in frame order of one drive when
    /// fusing); `exclude` names one row per query never to return (a self-match).
    pub fn search(
        &self,
        queries: Rows,
        params: &SearchParams,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours {
        assert_eq!(queries.dim, self.dim, "dimensions differ");
        let normalised;
        let queries = match self.similarity {
            Similarity::Cosine => {
                normalised = l2_normalized(queries.data, self.dim);
                Rows {
                    data: &normalised,
                    dim: self.dim,
                }
            }
            Similarity::Dot => queries,
        };
        let rule = SequenceRule {
            length: params.sequence_length,
            speeds: &params.sequence_speeds,
            drive_start: self.drive_start.as_deref(),
        };
        // Both sides are prepared: for cosine the dot product of the normalised vectors.
        search_sequence(
            queries,
            Rows {
                data: &self.vectors,
                dim: self.dim,
            },
            params.k,
            Similarity::Dot,
            rule,
            self.allowed.as_deref(),
            exclude,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::search;
    use crate::tests::random;

    #[test]
    fn an_index_searches_as_the_functions_do() {
        let (dim, nq, nd) = (16, 40, 300);
        let (q, d) = (random(nq, dim, 3), random(nd, dim, 4));
        let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
        let allowed: Vec<bool> = (0..nd).map(|r| r % 7 != 0).collect();
        let exclude: Vec<Option<usize>> = (0..nq).map(|i| Some(i * 3)).collect();
        for sim in [Similarity::Cosine, Similarity::Dot] {
            let index = ExactIndex::new(dr, sim, Some(allowed.clone()));
            let got = index.search(qr, &SearchParams::top(10), Some(&exclude));
            let want = search(qr, dr, 10, sim, Some(&allowed), Some(&exclude));
            assert_eq!(got, want, "{sim:?}");
            // Fusion over two drives of 150 rows each.
            let drive_of: Vec<usize> = (0..nd).map(|r| r / 150).collect();
            let index = index.with_drives(&drive_of);
            let params = SearchParams {
                sequence_length: 4,
                sequence_speeds: vec![1.0, 1.5],
                ..SearchParams::top(5)
            };
            let starts = crate::drive_starts(&drive_of);
            let rule = SequenceRule {
                length: 4,
                speeds: &params.sequence_speeds,
                drive_start: Some(&starts),
            };
            let want = search_sequence(qr, dr, 5, sim, rule, Some(&allowed), None);
            assert_eq!(index.search(qr, &params, None), want, "{sim:?} fused");
        }
    }
}
