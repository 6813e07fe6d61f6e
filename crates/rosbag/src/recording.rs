//! A recording on disk: a ROS 2 bag in MCAP storage (one `.mcap` file, or a rosbag2
//! folder with `metadata.yaml` and its `.mcap` files), or a ROS 1 `.bag` (format 2.0).
//! Messages are streamed chunk by chunk (an MCAP file through a small read buffer, its
//! chunks decompressed a few at a time on all cores; a ROS 1 bag from a memory map), so
//! memory does not grow with the recording.

use crate::ros1;
use crate::wire::{normalise_type, Encoding};
pub use crate::wire::{RawMessage, Topic};
use liploc_core::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub struct Recording {
    pub path: PathBuf,
    /// The files, in recording order (several for a split rosbag2 folder).
    pub files: Vec<PathBuf>,
    pub storage: Storage,
    /// By topic name.
    pub topics: BTreeMap<String, Topic>,
}

/// How a recording is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// ROS 2's MCAP storage (or any MCAP of cdr or ros1 messages).
    Mcap,
    /// A ROS 1 bag, format 2.0.
    Ros1Bag,
}

/// The files of a recording and how they are stored, from the path's name.
fn files_of(path: &Path) -> Result<(Vec<PathBuf>, Storage)> {
    if path.extension().and_then(|e| e.to_str()) == Some("bag") && path.is_file() {
        return Ok((vec![path.to_path_buf()], Storage::Ros1Bag));
    }
    Ok((mcap_files(path)?, Storage::Mcap))
}

/// The `.mcap` files a path names.
fn mcap_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_dir() {
        let metadata = path.join("metadata.yaml");
        let entries = std::fs::read_dir(path).map_err(|e| Error::io(path, e))?;
        let mut files: Vec<PathBuf> = Vec::new();
        let mut db3 = false;
        for entry in entries {
            let p = entry.map_err(|e| Error::io(path, e))?.path();
            match p.extension().and_then(|e| e.to_str()) {
                Some("mcap") => files.push(p),
                Some("db3") => db3 = true,
                _ => {}
            }
        }
        if files.is_empty() {
            let what = if db3 {
                "a rosbag2 folder in sqlite3 storage (.db3); liploc reads MCAP storage: convert it with `ros2 bag convert` (storage_id: mcap)".to_string()
            } else if metadata.exists() {
                "a rosbag2 folder without .mcap files".to_string()
            } else {
                "no .mcap file in this folder (and no metadata.yaml)".to_string()
            };
            return Err(Error::invalid(path, what));
        }
        // rosbag2 numbers its split files `<name>_0.mcap`, `<name>_1.mcap`, ...: in
        // number order, not name order (`_10` after `_9`).
        files.sort_by_key(|p| {
            let stem = p
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("")
                .to_string();
            let n = stem
                .rsplit('_')
                .next()
                .and_then(|n| n.parse::<u64>().ok())
                .unwrap_or(0);
            (n, stem)
        });
        return Ok(files);
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok(vec![path.to_path_buf()]),
        Some("db3") => Err(Error::invalid(
            path,
            "rosbag2 sqlite3 storage; liploc reads MCAP storage: convert it with `ros2 bag convert` (storage_id: mcap)",
        )),
        _ if !path.exists() => Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        )),
        _ => Err(Error::invalid(
            path,
            "not a recording liploc reads: expected a .mcap file, a rosbag2 folder or a ROS 1 .bag",
        )),
    }
}

/// An MCAP record as the stream gives it.
enum Item<'a> {
    /// A channel: id, topic, message encoding, schema name (empty without a schema).
    Channel(u16, String, String, String),
    Message {
        channel: u16,
        log_time: u64,
        data: &'a [u8],
    },
}

/// A chunk's records, decompressed (zstd, lz4 or none).
fn decompress(path: &Path, header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<u8>> {
    use std::io::Read;
    let size = usize::try_from(header.uncompressed_size).unwrap_or(usize::MAX);
    let bad = |e: String| {
        Error::invalid(
            path,
            format!("MCAP chunk ({} compression): {e}", header.compression),
        )
    };
    let out = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size).map_err(|e| bad(e.to_string()))?,
        "lz4" => {
            let mut out = Vec::with_capacity(size);
            lz4::Decoder::new(data)
                .and_then(|mut d| d.read_to_end(&mut out))
                .map_err(|e| bad(e.to_string()))?;
            out
        }
        other => {
            return Err(bad(format!(
                "compression {other:?} is not one MCAP defines (zstd, lz4)"
            )))
        }
    };
    if out.len() != size {
        return Err(bad(format!(
            "{} bytes decompressed, the chunk says {size}: corrupt",
            out.len()
        )));
    }
    Ok(out)
}

/// The records of a decompressed chunk, in order: (opcode, body).
fn chunk_records<'a>(
    path: &'a Path,
    mut data: &'a [u8],
) -> impl Iterator<Item = Result<(u8, &'a [u8])>> + 'a {
    std::iter::from_fn(move || {
        if data.is_empty() {
            return None;
        }
        if data.len() < 9 {
            return Some(Err(Error::invalid(
                path,
                "MCAP chunk ends inside a record header: corrupt",
            )));
        }
        let opcode = data[0];
        let len = u64::from_le_bytes(data[1..9].try_into().expect("8 bytes"));
        let Some(body) = usize::try_from(len).ok().and_then(|l| data.get(9..9 + l)) else {
            return Some(Err(Error::invalid(
                path,
                "MCAP chunk ends inside a record: corrupt",
            )));
        };
        data = &data[9 + body.len()..];
        Some(Ok((opcode, body)))
    })
}

/// Read `path` front to back through a small buffer, calling `f` for each channel and
/// message. Chunks are gathered a few at a time and decompressed on all cores (zstd is
/// most of a bag's reading time), then read in order: memory holds those few chunks, not
/// the file. A file without a summary section reads the same.
fn stream_mcap(path: &Path, mut f: impl FnMut(Item<'_>) -> Result<()>) -> Result<()> {
    use mcap::records::{op, Record};
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use rayon::prelude::*;
    use std::io::Read;
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut magic = [0u8; 8];
    let n = file.read(&mut magic).map_err(|e| Error::io(path, e))?;
    if n < 8 || magic != mcap::MAGIC {
        return Err(Error::invalid(
            path,
            "not an MCAP file (no MCAP magic at the start)",
        ));
    }
    let mut file = std::io::Cursor::new(magic).chain(file);
    let mut reader =
        LinearReader::new_with_options(LinearReaderOptions::default().with_emit_chunks(true));
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut on_record = |opcode: u8, body: &[u8]| -> Result<()> {
        match mcap::parse_record(opcode, body).map_err(|e| mcap_error(path, e))? {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                f(Item::Channel(c.id, c.topic, c.message_encoding, schema))?;
            }
            Record::Message { header, data } => f(Item::Message {
                channel: header.channel_id,
                log_time: header.log_time,
                data: &data,
            })?,
            _ => {}
        }
        Ok(())
    };
    let batch = 2 * rayon::current_num_threads();
    let mut pending: Vec<(mcap::records::ChunkHeader, Vec<u8>)> = Vec::new();
    let flush = |pending: &mut Vec<(mcap::records::ChunkHeader, Vec<u8>)>,
                 on_record: &mut dyn FnMut(u8, &[u8]) -> Result<()>|
     -> Result<()> {
        let chunks: Vec<Result<Vec<u8>>> = pending
            .par_iter()
            .map(|(header, data)| decompress(path, header, data))
            .collect();
        pending.clear();
        for chunk in chunks {
            let chunk = chunk?;
            for record in chunk_records(path, &chunk) {
                let (opcode, body) = record?;
                on_record(opcode, body)?;
            }
        }
        Ok(())
    };
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| mcap_error(path, e))? {
            LinearReadEvent::ReadRequest(n) => {
                let read = file
                    .read(reader.insert(n))
                    .map_err(|e| Error::io(path, e))?;
                reader.notify_read(read);
            }
            LinearReadEvent::Record { data, opcode } if opcode == op::CHUNK => {
                match mcap::parse_record(opcode, data).map_err(|e| mcap_error(path, e))? {
                    Record::Chunk { header, data } => pending.push((header, data.into_owned())),
                    _ => unreachable!("a chunk's opcode parses as a chunk"),
                }
                if pending.len() == batch {
                    flush(&mut pending, &mut on_record)?;
                }
            }
            // Message indexes follow every chunk: nothing to read there, and no reason to
            // stop gathering chunks.
            LinearReadEvent::Record { opcode, .. } if opcode == op::MESSAGE_INDEX => {}
            LinearReadEvent::Record { data, opcode } => {
                // Records between chunks come after the chunks before them.
                flush(&mut pending, &mut on_record)?;
                on_record(opcode, data)?;
            }
        }
    }
    flush(&mut pending, &mut on_record)
}

/// The topics from the summary section (statistics included) without reading the data.
fn summary_topics(path: &Path, topics: &mut BTreeMap<String, Topic>) -> Result<bool> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: a read-only map for the summary section at the end of the file; only the
    // pages it reads become resident.
    let data = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    let Some(summary) = mcap::Summary::read(&data).ok().flatten() else {
        return Ok(false);
    };
    let Some(stats) = summary.stats.as_ref() else {
        return Ok(false);
    };
    for (id, ch) in &summary.channels {
        let schema = ch
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        let count = stats.channel_message_counts.get(id).copied().unwrap_or(0);
        add_topic(topics, &ch.topic, &ch.message_encoding, &schema, count);
    }
    Ok(true)
}

pub fn mcap_error(path: &Path, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io(path, io),
        mcap::McapError::UnexpectedEof | mcap::McapError::UnexpectedEoc => Error::invalid(
            path,
            "MCAP ends in the middle of a record: the recording is truncated (a recorder killed before it closed the file?)",
        ),
        e => Error::invalid(path, format!("MCAP: {e}")),
    }
}

impl Recording {
    /// Open a recording and list its topics: from the summary section where the file
    /// has one, else by reading it once.
    pub fn open(path: &Path) -> Result<Self> {
        let (files, storage) = files_of(path)?;
        let mut topics: BTreeMap<String, Topic> = BTreeMap::new();
        if storage == Storage::Ros1Bag {
            ros1::topics(&files[0], &mut topics)?;
        }
        for file in files.iter().filter(|_| storage == Storage::Mcap) {
            if summary_topics(file, &mut topics)? {
                continue;
            }
            // No summary (a recorder killed before it wrote one): count by reading.
            let mut channels: BTreeMap<u16, String> = BTreeMap::new();
            stream_mcap(file, |item| {
                match item {
                    Item::Channel(id, topic, encoding, schema) => {
                        add_topic(&mut topics, &topic, &encoding, &schema, 0);
                        channels.insert(id, topic);
                    }
                    Item::Message { channel, .. } => {
                        if let Some(t) = channels.get(&channel).and_then(|n| topics.get_mut(n)) {
                            t.count += 1;
                        }
                    }
                }
                Ok(())
            })?;
        }
        Ok(Self {
            path: path.to_path_buf(),
            files,
            storage,
            topics,
        })
    }

    /// Topics of one of `types`, by name.
    pub fn topics_of(&self, types: &[&str]) -> Vec<&Topic> {
        self.topics
            .values()
            .filter(|t| types.contains(&t.msg_type.as_str()))
            .collect()
    }

    /// Stream every message of `topics` in file order, calling `f` for each.
    pub fn for_each(
        &self,
        topics: &[&str],
        mut f: impl FnMut(RawMessage<'_>) -> Result<()>,
    ) -> Result<()> {
        if self.storage == Storage::Ros1Bag {
            return ros1::for_each(&self.files[0], &self.topics, topics, f);
        }
        for file in &self.files {
            let mut channels: BTreeMap<u16, String> = BTreeMap::new();
            stream_mcap(file, |item| {
                let (channel, log_time, data) = match item {
                    Item::Channel(id, topic, ..) => {
                        channels.insert(id, topic);
                        return Ok(());
                    }
                    Item::Message {
                        channel,
                        log_time,
                        data,
                    } => (channel, log_time, data),
                };
                let Some(topic) = channels.get(&channel).map(String::as_str) else {
                    return Err(Error::invalid(
                        file,
                        format!("a message of channel {channel} before its channel record"),
                    ));
                };
                if !topics.contains(&topic) {
                    return Ok(());
                }
                let t = &self.topics[topic];
                let encoding = t.encoding.ok_or_else(|| {
                    Error::invalid(
                        file,
                        format!(
                            "topic {topic} is encoded as {:?}; liploc decodes cdr (ROS 2) and ros1",
                            t.encoding_name
                        ),
                    )
                })?;
                f(RawMessage {
                    topic,
                    msg_type: &t.msg_type,
                    encoding,
                    log_time_ns: log_time,
                    data,
                    file,
                })
            })?;
        }
        Ok(())
    }

    /// The topics as a user reads them: one per line, with type and count.
    pub fn describe_topics(topics: &[&Topic]) -> String {
        topics
            .iter()
            .map(|t| {
                let s = if t.count == 1 { "" } else { "s" };
                format!("  {} ({}, {} message{s})", t.name, t.msg_type, t.count)
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

fn add_topic(
    topics: &mut BTreeMap<String, Topic>,
    topic: &str,
    encoding: &str,
    schema: &str,
    count: u64,
) {
    let entry = topics.entry(topic.to_string()).or_insert_with(|| Topic {
        name: topic.to_string(),
        msg_type: normalise_type(schema),
        count: 0,
        encoding: Encoding::of_mcap(encoding),
        encoding_name: encoding.to_string(),
    });
    entry.count += count;
}
