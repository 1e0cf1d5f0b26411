//! The frozen model bundle: V + M weights and configs in one directory, named by one hash.
//!
//! ```text
//! bundle/
//!   manifest.json        format, dimensions, each file's SHA-256 and size, the bundle hash
//!   vae.json             VaeConfig
//!   vae.safetensors      V's weights
//!   memory.json          MemoryConfig
//!   memory.safetensors   M's weights
//! ```
//!
//! The bundle hash is the SHA-256 of the `sha256sum`-style listing of the four files, sorted by
//! name, so it can be recomputed in a shell:
//! `cd bundle && sha256sum memory.json memory.safetensors vae.json vae.safetensors | sha256sum`.
//! Any change to any weight or config changes it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::{MemoryConfig, VaeConfig};
use crate::controller::Controller;
use crate::fast::{FastEncoder, FastMemory};
use crate::memory::{MEMORY_CONFIG, MEMORY_WEIGHTS, Memory};
use crate::vae::{VAE_CONFIG, VAE_WEIGHTS, Vae};

pub const MANIFEST: &str = "manifest.json";
pub const FORMAT: &str = "world-models-driving-bundle";
/// The files of a bundle besides the manifest, in hash order.
pub const FILES: [&str; 4] = [MEMORY_CONFIG, MEMORY_WEIGHTS, VAE_CONFIG, VAE_WEIGHTS];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub vae: VaeConfig,
    pub memory: MemoryConfig,
    /// Length of a controller's flat parameter vector for this bundle.
    pub controller_params: usize,
    pub files: Vec<FileEntry>,
    pub hash: String,
}

/// A loaded, verified bundle with V and M ready for fast inference.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub encoder: FastEncoder,
    pub memory: FastMemory,
}

/// Hex SHA-256 of a file's bytes.
pub fn sha256_file(path: &Path) -> Result<(String, u64)> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    let n = std::io::copy(&mut f, &mut h).with_context(|| format!("reading {}", path.display()))?;
    Ok((hex(&h.finalize()), n))
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The bundle hash from its file entries (see the module docs).
pub fn bundle_hash(files: &[FileEntry]) -> String {
    let mut sorted: Vec<_> = files.iter().collect();
    sorted.sort_by(|a, b| a.name.cmp(&b.name));
    let listing: String = sorted
        .iter()
        .map(|f| format!("{}  {}\n", f.sha256, f.name))
        .collect();
    hex(&Sha256::digest(listing.as_bytes()))
}

impl Bundle {
    /// Writes V and M into `dir` as a bundle and returns its hash.
    pub fn write(dir: &Path, vae: &Vae, memory: &Memory) -> Result<String> {
        if vae.config.latent != memory.config.latent {
            bail!(
                "VAE latent {} differs from the memory's latent {}",
                vae.config.latent,
                memory.config.latent
            );
        }
        vae.save(dir)?;
        memory.save(dir)?;
        let mut files = Vec::new();
        for name in FILES {
            let (sha256, bytes) = sha256_file(&dir.join(name))?;
            files.push(FileEntry {
                name: name.to_string(),
                sha256,
                bytes,
            });
        }
        let hash = bundle_hash(&files);
        let manifest = Manifest {
            format: FORMAT.to_string(),
            version: 1,
            vae: vae.config.clone(),
            memory: memory.config.clone(),
            controller_params: Controller::param_count(vae.config.latent, memory.config.hidden),
            files,
            hash: hash.clone(),
        };
        support::write_json(&dir.join(MANIFEST), &manifest)?;
        Ok(hash)
    }

    /// Reads the manifest and checks every file's size and SHA-256 and the bundle hash, without
    /// loading weights. Every mismatch is listed in the error.
    pub fn verify(dir: &Path) -> Result<Manifest> {
        let manifest: Manifest = support::read_json(&dir.join(MANIFEST))?;
        let mut problems = Vec::new();
        if manifest.format != FORMAT || manifest.version != 1 {
            problems.push(format!(
                "format is {:?} version {}, expected {FORMAT:?} version 1",
                manifest.format, manifest.version
            ));
        }
        for name in FILES {
            if !manifest.files.iter().any(|f| f.name == name) {
                problems.push(format!("manifest lists no `{name}`"));
            }
        }
        for f in &manifest.files {
            let path = dir.join(&f.name);
            match sha256_file(&path) {
                Err(e) => problems.push(format!("{e:#}")),
                Ok((_, bytes)) if bytes != f.bytes => problems.push(format!(
                    "{} has {bytes} bytes, the manifest says {}",
                    path.display(),
                    f.bytes
                )),
                Ok((sha, _)) if sha != f.sha256 => problems.push(format!(
                    "{} has SHA-256 {sha}, the manifest says {}",
                    path.display(),
                    f.sha256
                )),
                Ok(_) => {}
            }
        }
        let hash = bundle_hash(&manifest.files);
        if hash != manifest.hash {
            problems.push(format!(
                "file listing hashes to {hash}, the manifest says {}",
                manifest.hash
            ));
        }
        if manifest.vae.latent != manifest.memory.latent {
            problems.push(format!(
                "VAE latent {} differs from the memory's latent {}",
                manifest.vae.latent, manifest.memory.latent
            ));
        }
        let want = Controller::param_count(manifest.memory.latent, manifest.memory.hidden);
        if manifest.controller_params != want {
            problems.push(format!(
                "controller_params is {}, the dimensions give {want}",
                manifest.controller_params
            ));
        }
        if !problems.is_empty() {
            bail!(
                "bundle {} is not valid: {}",
                dir.display(),
                problems.join("; ")
            );
        }
        Ok(manifest)
    }

    /// Loads and verifies a bundle: hashes (see [`Bundle::verify`]), configs against the
    /// manifest's dimensions, and every tensor's name and shape.
    pub fn load(dir: &Path) -> Result<Self> {
        let manifest = Self::verify(dir)?;
        let vae_cfg: VaeConfig = support::read_json(&dir.join(VAE_CONFIG))?;
        let mem_cfg: MemoryConfig = support::read_json(&dir.join(MEMORY_CONFIG))?;
        let mut problems = Vec::new();
        if vae_cfg != manifest.vae {
            problems.push(format!(
                "{VAE_CONFIG} says {vae_cfg:?}, the manifest says {:?}",
                manifest.vae
            ));
        }
        if mem_cfg != manifest.memory {
            problems.push(format!(
                "{MEMORY_CONFIG} says {mem_cfg:?}, the manifest says {:?}",
                manifest.memory
            ));
        }
        if !problems.is_empty() {
            bail!(
                "bundle {} is not valid: {}",
                dir.display(),
                problems.join("; ")
            );
        }
        let vae = Vae::load(dir).with_context(|| format!("bundle {}", dir.display()))?;
        let memory = Memory::load(dir).with_context(|| format!("bundle {}", dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            encoder: FastEncoder::from_vae(&vae)?,
            memory: FastMemory::from_memory(&memory)?,
            manifest,
        })
    }

    /// Loads a bundle and checks that it is the one named `hash` (what a worker does with the
    /// coordinator's hash).
    pub fn load_expecting(dir: &Path, hash: &str) -> Result<Self> {
        let b = Self::load(dir)?;
        if b.hash() != hash {
            bail!(
                "bundle {} has hash {}, expected {hash}",
                dir.display(),
                b.hash()
            );
        }
        Ok(b)
    }

    /// Writes an untrained bundle (seeded random weights): for tests and smoke runs of the
    /// driving pipeline that need a bundle but not a good one.
    pub fn write_untrained(
        dir: &Path,
        vae: &VaeConfig,
        memory: &MemoryConfig,
        seed: u64,
    ) -> Result<String> {
        Self::write(
            dir,
            &Vae::new(vae, seed)?,
            &Memory::new(memory, seed.wrapping_add(1))?,
        )
    }

    /// The hash that names this bundle.
    pub fn hash(&self) -> &str {
        &self.manifest.hash
    }

    /// Length of the controller parameter vector this bundle takes (1155 at paper sizes).
    pub fn controller_params(&self) -> usize {
        self.manifest.controller_params
    }

    /// Length of the parameter vector of a controller on z alone for this bundle
    /// ([`Controller::z_only_param_count`]).
    pub fn z_only_controller_params(&self) -> usize {
        Controller::z_only_param_count(self.manifest.memory.latent)
    }

    /// Whether a vector of `n` numbers is a controller for this bundle, of either layout.
    pub fn accepts_controller_params(&self, n: usize) -> bool {
        Controller::accepts(n, self.manifest.memory.latent, self.manifest.memory.hidden)
    }

    /// A controller for this bundle from a flat parameter vector (either layout).
    pub fn controller(&self, params: &[f32]) -> Result<Controller> {
        Controller::from_flat(
            params,
            self.manifest.memory.latent,
            self.manifest.memory.hidden,
        )
    }

    /// Side of the square frames the bundle takes.
    pub fn image_size(&self) -> usize {
        self.manifest.vae.image_size
    }
}
