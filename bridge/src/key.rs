//! The run's key: what a host must know to join.
//!
//! One line, `sitecrew:<64 hex digits>` (256 random bits): the user and password a joiner
//! presents to Zenoh's user/password authentication, and at the same time the dictionary file
//! the learner's side checks them against (Zenoh's format, `<user>:<password>` per line). It is
//! written once per run with mode 0600, and a key file that others may read is refused.

use std::io::{Read, Write};
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::Path;

use crate::error::{BridgeError, Result};

/// The user name every host presents.
pub const USER: &str = "sitecrew";

/// A run's key.
#[derive(Clone, PartialEq, Eq)]
pub struct RunKey {
    password: String,
}

impl std::fmt::Debug for RunKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunKey(…)")
    }
}

impl RunKey {
    /// A new random key (from the kernel's random source).
    pub fn generate() -> Result<Self> {
        let mut bytes = [0u8; 32];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut bytes))
            .map_err(|e| BridgeError::Key { path: "/dev/urandom".into(), reason: e.to_string() })?;
        Ok(Self { password: bytes.iter().map(|b| format!("{b:02x}")).collect() })
    }

    /// The password part.
    pub fn password(&self) -> &str {
        &self.password
    }

    /// The file's one line.
    pub fn line(&self) -> String {
        format!("{USER}:{}", self.password)
    }

    /// Writes it to `path` (which must not exist) with mode 0600.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bad = |e: std::io::Error| BridgeError::Key { path: path.display().to_string(), reason: e.to_string() };
        let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path).map_err(bad)?;
        writeln!(f, "{}", self.line()).map_err(bad)?;
        f.sync_all().map_err(bad)
    }

    /// Reads the key at `path`: one line `sitecrew:<64 hex digits>`, a file only its owner may
    /// read or write.
    pub fn read(path: &Path) -> Result<Self> {
        let bad = |reason: String| BridgeError::Key { path: path.display().to_string(), reason };
        let meta = std::fs::metadata(path).map_err(|e| bad(e.to_string()))?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(bad(format!("its mode is {mode:04o}: others may read it; `chmod 600` it")));
        }
        if meta.len() > 4096 {
            return Err(bad(format!("it is {} bytes; a key file is one line", meta.len())));
        }
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        Self::parse(text.trim()).map_err(bad)
    }

    /// Parses the line `sitecrew:<64 hex digits>`.
    pub fn parse(line: &str) -> Result<Self, String> {
        let Some((user, password)) = line.split_once(':') else {
            return Err("expected one line `sitecrew:<64 hex digits>`, found no `:`".into());
        };
        if user != USER {
            return Err(format!("expected the user `{USER}`, found `{user}`"));
        }
        if password.len() != 64 || !password.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(format!("expected 64 hex digits after `{USER}:`, found {} characters", password.len()));
        }
        Ok(Self { password: password.to_ascii_lowercase() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_key_reads_back_and_is_owner_only() {
        let dir = std::env::temp_dir().join(format!("sitecrew-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.key");
        let _ = std::fs::remove_file(&path);
        let key = RunKey::generate().unwrap();
        key.write(&path).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        assert_eq!(RunKey::read(&path).unwrap(), key);
        assert_ne!(RunKey::generate().unwrap(), key);
        // Never overwritten.
        assert!(key.write(&path).is_err());
        // Readable by others: refused, naming the mode.
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = RunKey::read(&path).unwrap_err().to_string();
        assert!(e.contains("0644") && e.contains("run.key"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn malformed_keys_are_refused_with_the_reason() {
        let good = format!("sitecrew:{}", "ab".repeat(32));
        assert!(RunKey::parse(&good).is_ok());
        assert!(RunKey::parse("sitecrew").unwrap_err().contains("no `:`"));
        assert!(RunKey::parse(&format!("root:{}", "ab".repeat(32))).unwrap_err().contains("`root`"));
        assert!(RunKey::parse("sitecrew:abc").unwrap_err().contains("64 hex digits"));
        assert!(RunKey::parse(&format!("sitecrew:{}", "zz".repeat(32))).unwrap_err().contains("64 hex digits"));
    }
}
