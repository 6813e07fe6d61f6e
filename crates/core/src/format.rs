//! Format tags: every artifact names its format and version as `name/version`
//! (`liploc.frames/1`). Readers accept their own version and older ones they know,
//! and refuse newer ones with a message that says what was found and what is expected.

use liploc_io::error::{Error, Result};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FormatTag {
    pub name: &'static str,
    pub version: u32,
}

impl FormatTag {
    pub const fn new(name: &'static str, version: u32) -> Self {
        Self { name, version }
    }

    /// Check a `(name, version)` found in a file against this tag (same name,
    /// version not newer than ours).
    pub fn check(&self, path: &Path, found_name: &str, found_version: &str) -> Result<u32> {
        let expected = format!("{}/{}", self.name, self.version);
        let found = format!("{found_name}/{found_version}");
        if found_name != self.name {
            return Err(Error::Format {
                path: path.to_path_buf(),
                expected,
                found,
            });
        }
        match found_version.parse::<u32>() {
            Ok(v) if v >= 1 && v <= self.version => Ok(v),
            Ok(v) if v > self.version => Err(Error::Format {
                path: path.to_path_buf(),
                expected: format!("{expected} or older"),
                found: format!("{found} (written by a newer liploc; upgrade to read it)"),
            }),
            _ => Err(Error::Format {
                path: path.to_path_buf(),
                expected,
                found,
            }),
        }
    }
}

impl std::fmt::Display for FormatTag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.name, self.version)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_same_refuses_newer_and_other_names() {
        let tag = FormatTag::new("liploc.frames", 1);
        let p = Path::new("x.mcap");
        assert_eq!(tag.check(p, "liploc.frames", "1").unwrap(), 1);
        let newer = tag.check(p, "liploc.frames", "2").unwrap_err().to_string();
        assert!(
            newer.contains("x.mcap") && newer.contains("newer"),
            "{newer}"
        );
        assert!(tag.check(p, "liploc.embeddings", "1").is_err());
        assert!(tag.check(p, "liploc.frames", "abc").is_err());
        assert!(tag.check(p, "liploc.frames", "0").is_err());
    }
}
