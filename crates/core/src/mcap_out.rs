//! How liploc writes an MCAP file, for every stage that writes one: zstd chunks with
//! CRCs, Foxglove protobuf schemas (each added once), one channel per topic, messages
//! stamped with their time, and a metadata record naming the format and version.

use crate::format::FormatTag;
use crate::foxglove::Schema;
use liploc_io::error::{Error, Result};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

pub struct McapOut<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    path: PathBuf,
    schemas: BTreeMap<Schema, u16>,
}

impl<W: Write + Seek> McapOut<W> {
    /// Start an MCAP on `sink`; `path` names it in errors, `library` in its header.
    pub fn new(path: &Path, sink: W, library: &str) -> Result<Self> {
        let mcap = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(library)
            .create(sink)
            .map_err(|e| mcap_error(path, e))?;
        Ok(Self {
            mcap,
            path: path.to_path_buf(),
            schemas: BTreeMap::new(),
        })
    }

    /// A protobuf channel on `topic` of Foxglove type `schema`.
    pub fn channel(&mut self, topic: &str, schema: Schema) -> Result<u16> {
        let id = match self.schemas.get(&schema) {
            Some(&id) => id,
            None => {
                let id = self
                    .mcap
                    .add_schema(schema.name(), "protobuf", &schema.descriptor())
                    .map_err(|e| mcap_error(&self.path, e))?;
                self.schemas.insert(schema, id);
                id
            }
        };
        self.mcap
            .add_channel(id, topic, "protobuf", &BTreeMap::new())
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// A JSON channel on `topic`, its messages described by the JSON Schema `schema`
    /// (named `name`): for small records a plot panel reads by field.
    pub fn json_channel(&mut self, topic: &str, name: &str, schema: &str) -> Result<u16> {
        let id = self
            .mcap
            .add_schema(name, "jsonschema", schema.as_bytes())
            .map_err(|e| mcap_error(&self.path, e))?;
        self.mcap
            .add_channel(id, topic, "json", &BTreeMap::new())
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// One message on `channel`, logged and published at `ts` (ns).
    pub fn put(&mut self, channel: u16, sequence: u32, ts: u64, bytes: &[u8]) -> Result<()> {
        self.mcap
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time: ts,
                    publish_time: ts,
                },
                bytes,
            )
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// Attach a file (calibration, say) under its name.
    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<()> {
        self.mcap
            .attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.to_string(),
                media_type: media_type.to_string(),
                data: Cow::Borrowed(data),
            })
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// The metadata record `format.name` holding `format` and `version` (the reader's
    /// check) and the entries of `fields`.
    pub fn metadata(
        &mut self,
        format: FormatTag,
        version: u32,
        fields: BTreeMap<String, String>,
    ) -> Result<()> {
        let mut metadata = fields;
        metadata.insert("format".to_string(), format.name.to_string());
        metadata.insert("version".to_string(), version.to_string());
        self.mcap
            .write_metadata(&mcap::records::Metadata {
                name: format.name.to_string(),
                metadata,
            })
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// Write the summary section and hand back the sink (to flush or commit).
    pub fn finish(mut self) -> Result<W> {
        self.mcap.finish().map_err(|e| mcap_error(&self.path, e))?;
        Ok(self.mcap.into_inner())
    }
}

/// An MCAP error naming `path`; an I/O error stays one (a full disk says so).
pub fn mcap_error(path: &Path, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io(path, io),
        e => Error::invalid(path, format!("MCAP: {e}")),
    }
}
