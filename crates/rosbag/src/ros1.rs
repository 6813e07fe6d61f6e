//! ROS 1 bags (format 2.0) through the `rosbag` crate: topics from the index section,
//! messages chunk by chunk (each chunk decompressed on its own, bz2 or lz4).

use crate::wire::{normalise_type, Encoding};
use crate::wire::{RawMessage, Topic};
use liploc_core::{Error, Result};
use rosbag::{ChunkRecord, IndexRecord, MessageRecord, RosBag};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

fn bag_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::invalid(path, format!("ROS 1 bag: {e}"))
}

/// The `index_pos` of the bag header record: where the chunk section ends. The reader
/// crate trusts it, so it is checked against the file first: a bag whose recorder was
/// killed has 0 there (never indexed), and a truncated one an offset past its end.
fn check_index(path: &Path, data: &[u8]) -> Result<()> {
    const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
    if !data.starts_with(MAGIC) {
        return Err(Error::invalid(
            path,
            if data.starts_with(b"#ROSBAG V") {
                "a ROS bag of another format version; liploc reads version 2.0 (rosbag reindex / rosbag fix converts older ones)"
            } else {
                "not a ROS 1 bag (no #ROSBAG V2.0 line)"
            },
        ));
    }
    let rest = &data[MAGIC.len()..];
    let u32_at = |b: &[u8], i: usize| {
        b.get(i..i + 4)
            .map(|x| u32::from_le_bytes(x.try_into().expect("4 bytes")) as usize)
    };
    let header_len =
        u32_at(rest, 0).ok_or_else(|| bag_error(path, "the file ends inside its header"))?;
    let header = rest
        .get(4..4 + header_len)
        .ok_or_else(|| bag_error(path, "the file ends inside its header"))?;
    let mut i = 0;
    while let Some(n) = u32_at(header, i) {
        let field = header.get(i + 4..i + 4 + n).unwrap_or(&[]);
        if let Some(v) = field.strip_prefix(b"index_pos=") {
            let pos = v.try_into().map(u64::from_le_bytes).unwrap_or(0);
            if pos == 0 || pos > data.len() as u64 {
                return Err(Error::invalid(
                    path,
                    format!(
                        "the bag is not indexed (index at {pos}, file {} bytes): its recorder did not close it, or it is truncated; `rosbag reindex` repairs it",
                        data.len()
                    ),
                ));
            }
            return Ok(());
        }
        i += 4 + n;
    }
    Err(bag_error(path, "the bag header has no index_pos"))
}

fn open(path: &Path) -> Result<RosBag> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: read-only map; a bag changed while read shows as a decode error at worst.
    let data = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    check_index(path, &data)?;
    RosBag::new(path).map_err(|e| bag_error(path, e))
}

pub(crate) fn topics(path: &Path, topics: &mut BTreeMap<String, Topic>) -> Result<()> {
    let bag = open(path)?;
    let mut by_conn: HashMap<u32, String> = HashMap::new();
    for record in bag.index_records() {
        match record.map_err(|e| bag_error(path, e))? {
            IndexRecord::Connection(c) => {
                by_conn.insert(c.id, c.topic.to_string());
                topics.entry(c.topic.to_string()).or_insert_with(|| Topic {
                    name: c.topic.to_string(),
                    msg_type: normalise_type(c.tp),
                    count: 0,
                    encoding: Some(Encoding::Ros1),
                    encoding_name: "ros1".into(),
                });
            }
            IndexRecord::ChunkInfo(info) => {
                for entry in info.entries() {
                    if let Some(t) = by_conn.get(&entry.conn_id).and_then(|n| topics.get_mut(n)) {
                        t.count += u64::from(entry.count);
                    }
                }
            }
            IndexRecord::IndexData(_) => {}
        }
    }
    Ok(())
}

pub(crate) fn for_each(
    path: &Path,
    known: &BTreeMap<String, Topic>,
    wanted: &[&str],
    mut f: impl FnMut(RawMessage<'_>) -> Result<()>,
) -> Result<()> {
    let bag = open(path)?;
    let mut by_conn: HashMap<u32, String> = HashMap::new();
    for record in bag.chunk_records() {
        let ChunkRecord::Chunk(chunk) = record.map_err(|e| bag_error(path, e))? else {
            continue;
        };
        for m in chunk.messages() {
            match m.map_err(|e| bag_error(path, e))? {
                MessageRecord::Connection(c) => {
                    by_conn.insert(c.id, c.topic.to_string());
                }
                MessageRecord::MessageData(d) => {
                    let topic = by_conn.get(&d.conn_id).ok_or_else(|| {
                        bag_error(
                            path,
                            format!(
                                "a message of connection {} before its connection record",
                                d.conn_id
                            ),
                        )
                    })?;
                    if !wanted.contains(&topic.as_str()) {
                        continue;
                    }
                    let t = &known[topic];
                    f(RawMessage {
                        topic,
                        msg_type: &t.msg_type,
                        encoding: Encoding::Ros1,
                        log_time_ns: d.time,
                        data: d.data,
                        file: path,
                    })?;
                }
            }
        }
    }
    Ok(())
}
