//! `liploc.ivf/1`: an IVF index written, read back memory-mapped, and kept beside the
//! file it indexes (see docs/formats.md).

use super::{scan_space, train, IvfIndex, IvfParams, Store, IVF_FORMAT, LANES};
use liploc_core::tensorfile::{write_tensor_file, TensorData, TensorFile};
use liploc_io::error::{Error, Result};
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// A store's values as the file holds them (gathered back from a mapped store).
enum Owned<'a> {
    F32(std::borrow::Cow<'a, [f32]>),
    F16(std::borrow::Cow<'a, [u16]>),
}

fn owned(store: &Store) -> Owned<'_> {
    match store {
        Store::F32(v) => Owned::F32(v.into()),
        Store::F16(v) => Owned::F16(v.into()),
        Store::Mapped { file, span, half } => match half {
            true => Owned::F16(file.u16_at(span).to_vec().into()),
            false => Owned::F32(file.f32_at(span).to_vec().into()),
        },
    }
}

impl Owned<'_> {
    fn data(&self) -> TensorData<'_> {
        match self {
            Owned::F32(v) => TensorData::F32(v),
            Owned::F16(v) => TensorData::F16(v),
        }
    }
}

impl IvfIndex {
    /// Write as `liploc.ivf/1`; `metadata` names what it indexes (see [`Self::open`]).
    pub fn write(&self, path: &Path, mut metadata: HashMap<String, String>) -> Result<()> {
        let offsets: Vec<i64> = self.offsets.iter().map(|&o| o as i64).collect();
        let rows: Vec<i64> = self.rows.iter().map(|&r| r as i64).collect();
        let (n, dim, nlist) = (self.rows.len(), self.dim, self.nlist());
        let blocks = owned(&self.blocks);
        let full = self.full.as_ref().map(owned);
        metadata.insert("database_rows".into(), self.database_len.to_string());
        let reduced = if self.full.is_some() {
            self.scan_dim()
        } else {
            0
        };
        metadata.insert("reduced_dim".into(), reduced.to_string());
        metadata.insert("rerank".into(), self.rerank.to_string());
        metadata.insert("nprobe".into(), self.nprobe.to_string());
        if let Some(m) = &self.measured {
            metadata.insert(
                "measured".into(),
                serde_json::to_string(m).expect("serialises"),
            );
        }
        metadata.insert(
            "vector_type".into(),
            if self.is_half() { "f16" } else { "f32" }.into(),
        );
        let mut tensors = vec![
            (
                "centroids",
                vec![nlist, dim],
                TensorData::F32(&self.centroids),
            ),
            ("offsets", vec![nlist + 1], TensorData::I64(&offsets)),
            ("rows", vec![n], TensorData::I64(&rows)),
            (
                "blocks",
                vec![self.block_start[nlist], self.scan_dim(), LANES],
                blocks.data(),
            ),
        ];
        if let Some(full) = &full {
            let r = self.scan_dim();
            tensors.push((
                "directions",
                vec![r, dim],
                TensorData::F32(&self.directions),
            ));
            tensors.push(("full", vec![n, dim], full.data()));
        }
        write_tensor_file(path, IVF_FORMAT, tensors, metadata)
    }

    /// Read a `liploc.ivf/1` file, its vectors memory-mapped (only the pages searches
    /// touch become resident); the shapes and offsets are checked.
    pub fn open(path: &Path) -> Result<Self> {
        let file = Arc::new(TensorFile::open(path, IVF_FORMAT)?);
        let bad = |what: String| Error::invalid(path, what);
        let half = match file.meta("vector_type")? {
            "f16" => true,
            "f32" => false,
            other => return Err(bad(format!("vector_type {other}: expected f32 or f16"))),
        };
        let dtype = if half { Dtype::F16 } else { Dtype::F32 };
        let (cshape, centroids) = file.f32("centroids")?;
        let (oshape, offsets) = file.i64("offsets")?;
        let (rshape, rows) = file.i64("rows")?;
        let (bshape, blocks) = file.span("blocks", dtype)?;
        let reduced = file.meta("reduced_dim")? != "0";
        let (nlist, dim) = match cshape[..] {
            [l, d] if l > 0 && d > 0 => (l, d),
            _ => return Err(bad(format!("centroids of shape {cshape:?}"))),
        };
        let n = rshape.first().copied().unwrap_or(0);
        let database_len: usize = file
            .meta("database_rows")?
            .parse()
            .map_err(|_| bad("bad database_rows".into()))?;
        let inconsistent = |what: &str| bad(format!("inconsistent index: {what}"));
        let monotone = offsets.windows(2).all(|w| w[0] <= w[1]);
        if oshape != [nlist + 1]
            || offsets.first() != Some(&0)
            || offsets.last() != Some(&(n as i64))
            || !monotone
        {
            return Err(inconsistent(&format!(
                "offsets {oshape:?} for {n} entries in {nlist} cells"
            )));
        }
        if rows.iter().any(|&r| r < 0 || r as usize >= database_len) {
            return Err(inconsistent("a row beyond the database"));
        }
        // Files saved before indexes chose their own settings record none: the defaults of
        // then.
        let setting = |key: &str, default: usize| -> Result<usize> {
            match file.metadata.get(key) {
                None => Ok(default),
                Some(v) => v.parse().map_err(|_| bad(format!("bad {key} {v:?}"))),
            }
        };
        let rerank = setting("rerank", super::DEFAULT_RERANK)?;
        let nprobe = setting("nprobe", super::DEFAULT_NPROBE)?.clamp(1, nlist);
        let measured = match file.metadata.get("measured") {
            None => None,
            Some(m) => Some(
                serde_json::from_str(m).map_err(|e| bad(format!("bad measured record: {e}")))?,
            ),
        };
        let offsets: Vec<usize> = offsets.iter().map(|&o| o as usize).collect();
        let block_start = train::blocks_of(&offsets);
        let (directions, full) = if reduced {
            let (dshape, directions) = file.f32("directions")?;
            let (fshape, span) = file.span("full", dtype)?;
            if dshape.len() != 2 || dshape[1] != dim || fshape != [n, dim] {
                return Err(inconsistent(&format!(
                    "directions {dshape:?}, full {fshape:?}"
                )));
            }
            let full = Store::Mapped {
                file: file.clone(),
                span,
                half,
            };
            (directions, Some(full))
        } else {
            (Vec::new(), None)
        };
        let scan_dim = if directions.is_empty() {
            dim
        } else {
            directions.len() / dim
        };
        if bshape != [block_start[nlist], scan_dim, LANES] {
            return Err(inconsistent(&format!(
                "blocks {bshape:?} for cells of {n} entries in {scan_dim}-d"
            )));
        }
        Ok(IvfIndex {
            dim,
            scan_centroids: scan_space(&centroids, dim, &directions),
            centroids,
            directions,
            offsets,
            block_start,
            rows: rows.iter().map(|&r| r as u32).collect(),
            blocks: Store::Mapped {
                file: file.clone(),
                span: blocks,
                half,
            },
            full,
            database_len,
            rerank,
            nprobe,
            measured,
            metadata: file.metadata.clone(),
        })
    }

    /// The index saved at `path` if it was built from the database `identity` names
    /// ([`liploc_core::tensorfile::TensorFile::identity`]) with `params`; else one made by
    /// `build` and saved there (atomically) for the next run. Says which on `log`.
    pub fn open_or_build(
        path: &Path,
        identity: &str,
        params: &IvfParams,
        build: impl FnOnce() -> Result<IvfIndex>,
        log: impl Fn(&str),
    ) -> Result<Self> {
        let built_with = params.describe();
        if path.exists() {
            let saved = IvfIndex::open(path).map_err(|e| {
                Error::invalid(
                    path,
                    format!("unreadable saved index ({e}); delete it to rebuild"),
                )
            })?;
            let get = |k: &str| saved.metadata.get(k).map(String::as_str);
            if get("indexes") == Some(identity) && get("built_with") == Some(&built_with) {
                log(&format!("read the saved index {}", path.display()));
                return Ok(saved);
            }
            log(&format!(
                "{} indexes another map or other parameters: rebuilding it",
                path.display()
            ));
        }
        let started = std::time::Instant::now();
        let index = build()?;
        let provenance = liploc_core::provenance::Provenance::new(
            "liploc-search",
            env!("CARGO_PKG_VERSION"),
            serde_json::json!({ "built_with": built_with, "indexes": identity }),
        );
        let meta = HashMap::from([
            ("indexes".to_string(), identity.to_string()),
            ("built_with".to_string(), built_with),
            (
                "provenance".to_string(),
                serde_json::to_string(&provenance).expect("serialises"),
            ),
        ]);
        index.write(path, meta)?;
        log(&format!(
            "built an index of {} cells in {:.1} s, saved as {}",
            index.nlist(),
            started.elapsed().as_secs_f64(),
            path.display()
        ));
        Ok(index)
    }
}
