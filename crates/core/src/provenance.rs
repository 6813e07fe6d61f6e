//! Provenance: how an artifact was made. Tool name and version, the resolved
//! parameters, and a content hash (blake3) of every input.

use liploc_io::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputHash {
    /// Path as given on the command line (informational; the hash is what identifies it).
    pub path: String,
    pub blake3: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub tool: String,
    pub tool_version: String,
    /// Every parameter that shaped the artifact, resolved (defaults filled in).
    pub parameters: serde_json::Value,
    pub inputs: Vec<InputHash>,
}

impl Provenance {
    pub fn new(tool: &str, tool_version: &str, parameters: serde_json::Value) -> Self {
        Self {
            tool: tool.to_string(),
            tool_version: tool_version.to_string(),
            parameters,
            inputs: Vec::new(),
        }
    }

    pub fn add_input_file(&mut self, path: &Path) -> Result<()> {
        self.inputs.push(InputHash {
            path: path.display().to_string(),
            blake3: hash_file(path)?,
        });
        Ok(())
    }
}

/// blake3 of a byte slice, hex.
pub fn hash_bytes(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex().to_string()
}

/// blake3 of a file's content, hex: read in blocks of 16 MiB, each hashed on all cores (a
/// map of a million entries is a gigabyte). Read, not memory-mapped, so that the pages do
/// not count as the process's own resident memory.
pub fn hash_file(path: &Path) -> Result<String> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = blake3::Hasher::new();
    let mut buf = vec![0u8; 16 << 20];
    loop {
        let mut filled = 0;
        while filled < buf.len() {
            match file.read(&mut buf[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::io(path, e)),
            }
        }
        if filled == 0 {
            break;
        }
        hasher.update_rayon(&buf[..filled]);
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// A hash over many files in order (used for a dataset sequence's inputs, where
/// listing thousands of per-file hashes would bloat the metadata).
#[derive(Default)]
pub struct CombinedHash(blake3::Hasher);

impl CombinedHash {
    pub fn add(&mut self, name: &str, content_hash: &str) {
        self.0.update(name.as_bytes());
        self.0.update(&[0]);
        self.0.update(content_hash.as_bytes());
        self.0.update(&[0]);
    }
    pub fn finish(&self) -> String {
        self.0.finalize().to_hex().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_hash_equals_bytes_hash_and_detects_change() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a");
        std::fs::write(&p, b"hello").unwrap();
        assert_eq!(hash_file(&p).unwrap(), hash_bytes(b"hello"));
        assert_ne!(hash_bytes(b"hello"), hash_bytes(b"hellp"));
        let mut a = CombinedHash::default();
        a.add("x", "1");
        let mut b = CombinedHash::default();
        b.add("x", "2");
        assert_ne!(a.finish(), b.finish());
    }
}
