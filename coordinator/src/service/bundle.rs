//! The frozen model bundle: one file, or a flat folder of files, named by a SHA-256 that both
//! sides compute the same way, and served to workers in chunks.
//!
//! The hash of a bundle is SHA-256 over its manifest: for each file, sorted by name,
//! the line `<name>\t<size>\t<sha256 of contents>\n`. A single file is a one-entry manifest.

use anyhow::{Context, Result, bail};
use sha2::{Digest, Sha256};
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};

/// One file of a bundle.
#[derive(Clone, Debug)]
pub struct BundleFile {
    pub name: String,
    pub path: PathBuf,
    pub bytes: u64,
    pub sha256: String,
}

/// A bundle, hashed once at start-up.
#[derive(Clone, Debug)]
pub struct Bundle {
    pub files: Vec<BundleFile>,
    pub sha256: String,
    pub total_bytes: u64,
}

fn file_sha256(path: &Path) -> Result<String> {
    let mut f = fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}

/// The hash of a manifest of (name, size, sha256) entries, sorted by name.
pub fn manifest_sha256(entries: &[(String, u64, String)]) -> String {
    let mut sorted = entries.to_vec();
    sorted.sort();
    let mut hasher = Sha256::new();
    for (name, bytes, sha) in sorted {
        hasher.update(format!("{name}\t{bytes}\t{sha}\n"));
    }
    hex::encode(hasher.finalize())
}

impl Bundle {
    /// Reads and hashes a bundle at `path` (a file, or a folder of regular files).
    pub fn open(path: &Path) -> Result<Bundle> {
        let meta = fs::metadata(path).with_context(|| format!("bundle {}", path.display()))?;
        let mut paths = Vec::new();
        if meta.is_dir() {
            for entry in
                fs::read_dir(path).with_context(|| format!("listing bundle {}", path.display()))?
            {
                let entry = entry?;
                let p = entry.path();
                if p.is_file() {
                    paths.push(p);
                } else {
                    bail!(
                        "bundle folder {} may only hold regular files; {} is not one",
                        path.display(),
                        p.display()
                    );
                }
            }
        } else {
            paths.push(path.to_path_buf());
        }
        let mut files = Vec::new();
        for p in paths {
            let name = p
                .file_name()
                .and_then(|n| n.to_str())
                .with_context(|| format!("bundle file {} has no UTF-8 name", p.display()))?
                .to_string();
            let bytes = fs::metadata(&p)?.len();
            let sha256 = file_sha256(&p)?;
            files.push(BundleFile {
                name,
                path: p,
                bytes,
                sha256,
            });
        }
        files.sort_by(|a, b| a.name.cmp(&b.name));
        let entries: Vec<_> = files
            .iter()
            .map(|f| (f.name.clone(), f.bytes, f.sha256.clone()))
            .collect();
        Ok(Bundle {
            sha256: manifest_sha256(&entries),
            total_bytes: files.iter().map(|f| f.bytes).sum(),
            files,
        })
    }
}

/// The hash a worker should announce for the bundle it holds at `path` (same rule as the
/// coordinator's).
pub fn hash_path(path: &Path) -> Result<String> {
    Ok(Bundle::open(path)?.sha256)
}

/// File names coming from the network must stay inside the destination folder.
pub fn safe_name(name: &str) -> Result<&str> {
    if name.is_empty()
        || name.contains('/')
        || name.contains('\\')
        || name == "."
        || name == ".."
        || name.starts_with('.')
    {
        bail!("refusing bundle file name {name:?}");
    }
    Ok(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_from_the_network_stay_in_the_folder() {
        for bad in ["", ".", "..", "../x", "a/b", "a\\b", ".hidden"] {
            assert!(safe_name(bad).is_err(), "{bad:?}");
        }
        assert_eq!(safe_name("vae.safetensors").unwrap(), "vae.safetensors");
    }

    #[test]
    fn the_hash_depends_on_names_sizes_and_contents_not_order() {
        let a = ("a".to_string(), 1, "x".to_string());
        let b = ("b".to_string(), 2, "y".to_string());
        assert_eq!(
            manifest_sha256(&[a.clone(), b.clone()]),
            manifest_sha256(&[b.clone(), a.clone()])
        );
        let b2 = ("b".to_string(), 2, "z".to_string());
        assert_ne!(manifest_sha256(&[a.clone(), b]), manifest_sha256(&[a, b2]));
    }
}
