//! Files made in shards (`--shard I/N`) merged back into one: the embeddings of a sequence
//! and the map of several drives share this one mechanism.

use liploc_io::{Error, Result};
use std::path::PathBuf;

/// A file whose rows were computed in shards.
pub(crate) trait Sharded: Sized {
    /// What orders the merged rows; no two rows of the shards may share it.
    type Key: Ord;
    fn rows(&self) -> usize;
    /// How this shard differs from the first one, if it may not join it (in words, for
    /// the message that names both files).
    fn mismatch(&self, first: &Self) -> Option<String>;
    /// This shard's rows appended to `self`'s.
    fn append(&mut self, shard: Self);
    fn key(&self, row: usize) -> Self::Key;
    /// A row that two shards hold, in words (`frame 12 of drive 00`).
    fn describe(&self, row: usize) -> String;
    /// The rows put in `order` (a permutation of all of them).
    fn reorder(&mut self, order: &[usize]);
}

/// The shards as one file, rows in key order, checked to belong together and not to
/// overlap.
pub(crate) fn merge<T: Sharded>(parts: Vec<(PathBuf, T)>) -> Result<T> {
    let mut iter = parts.into_iter();
    let (first_path, mut out) = iter
        .next()
        .ok_or_else(|| Error::Usage("nothing to merge".into()))?;
    for (path, shard) in iter {
        if let Some(why) = shard.mismatch(&out) {
            let with = first_path.display();
            return Err(Error::invalid(
                &path,
                format!("cannot merge with {with}: {why}"),
            ));
        }
        out.append(shard);
    }
    let mut order: Vec<usize> = (0..out.rows()).collect();
    order.sort_by_key(|&i| out.key(i));
    if let Some(w) = order.windows(2).find(|w| out.key(w[0]) == out.key(w[1])) {
        let row = out.describe(w[0]);
        return Err(Error::Usage(format!("shards overlap: {row} appears twice")));
    }
    out.reorder(&order);
    Ok(out)
}

/// The `width`-wide rows of `rows` in the order `order`.
pub(crate) fn gather_rows<T: Copy>(rows: &[T], width: usize, order: &[usize]) -> Vec<T> {
    order
        .iter()
        .flat_map(|&i| &rows[i * width..(i + 1) * width])
        .copied()
        .collect()
}
