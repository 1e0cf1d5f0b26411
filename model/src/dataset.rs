//! The on-disk data set: a directory of `.npy` shards and a JSON manifest.
//!
//! ```text
//! data/
//!   manifest.json                 format, kind, arrays (dtype, per-row shape), shards, attrs
//!   shard-00000.frames.npy        uint8   [rows, side, side, 3]
//!   shard-00000.actions.npy       float32 [rows, 2]      steer, throttle_brake
//!   ...
//!   shard-00000.command.npy       uint8   [rows]         the planner's command (sim::Command index)
//!   shard-00000.clean_actions.npy float32 [rows, 2]      the expert's own action, before its noise
//! ```
//!
//! Every shard holds the same arrays, row-aligned. The manifest lists each file's size and
//! SHA-256; reading a shard checks both and the `.npy` header, so a truncated or corrupt shard is
//! an error that names the file. Shards are read one at a time: a data set never has to fit in
//! memory. NumPy reads the files directly (`np.load(path, mmap_mode="r")`): see README.md.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::bundle::hex;
use crate::npy::{self, Dtype};

pub const MANIFEST: &str = "manifest.json";
pub const FORMAT: &str = "world-models-driving-data";

/// Kind of data set: camera frames with actions, or pre-encoded latents.
pub const KIND_FRAMES: &str = "frames";
pub const KIND_LATENTS: &str = "latents";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArraySpec {
    pub name: String,
    pub dtype: Dtype,
    /// Shape of one row (the leading dimension is the shard's row count).
    pub row_shape: Vec<usize>,
}

impl ArraySpec {
    pub fn new(name: &str, dtype: Dtype, row_shape: &[usize]) -> Self {
        Self {
            name: name.to_string(),
            dtype,
            row_shape: row_shape.to_vec(),
        }
    }
    fn row_bytes(&self) -> usize {
        self.row_shape.iter().product::<usize>() * self.dtype.size()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardFile {
    pub file: String,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub name: String,
    pub rows: usize,
    /// Array name -> its file in this shard.
    pub files: BTreeMap<String, ShardFile>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub kind: String,
    pub arrays: Vec<ArraySpec>,
    pub shards: Vec<ShardEntry>,
    /// Free-form facts about the data (image size, weathers, column names...).
    pub attrs: serde_json::Value,
}

impl Manifest {
    pub fn rows(&self) -> usize {
        self.shards.iter().map(|s| s.rows).sum()
    }
}

/// The arrays of a frame data set (the output of `model collect`).
pub fn frame_arrays(side: usize) -> Vec<ArraySpec> {
    vec![
        ArraySpec::new("frames", Dtype::U8, &[side, side, 3]),
        ArraySpec::new("actions", Dtype::F32, &[2]),
        ArraySpec::new("measurements", Dtype::F32, &[MEASUREMENTS.len()]),
        ArraySpec::new("episode", Dtype::U32, &[]),
        ArraySpec::new("weather", Dtype::U8, &[]),
        ArraySpec::new("segmentation", Dtype::U8, &[side, side]),
        ArraySpec::new("command", Dtype::U8, &[]),
        ArraySpec::new("clean_actions", Dtype::F32, &[2]),
    ]
}

/// Columns of the `measurements` array.
pub const MEASUREMENTS: [&str; 5] = [
    "speed_kmh",
    "distance_to_goal_km",
    "offroad",
    "otherlane",
    "collision",
];

/// The arrays of a latent data set (the output of `model encode`).
pub fn latent_arrays(latent: usize) -> Vec<ArraySpec> {
    vec![
        ArraySpec::new("mu", Dtype::F32, &[latent]),
        ArraySpec::new("logvar", Dtype::F32, &[latent]),
        ArraySpec::new("actions", Dtype::F32, &[2]),
        ArraySpec::new("episode", Dtype::U32, &[]),
    ]
}

/// One value per array, in the order of the data set's arrays.
pub enum Value<'a> {
    U8(&'a [u8]),
    U32(&'a [u32]),
    F32(&'a [f32]),
}

/// Writes a data set shard by shard; the manifest is rewritten (atomically) after each shard, so
/// an interrupted writer leaves a valid data set of the shards finished so far.
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Manifest,
    shard_rows: usize,
    buffers: Vec<Vec<u8>>,
    rows: usize,
}

impl DatasetWriter {
    pub fn create(
        dir: &Path,
        kind: &str,
        arrays: Vec<ArraySpec>,
        shard_rows: usize,
        attrs: serde_json::Value,
    ) -> Result<Self> {
        ensure!(shard_rows > 0, "shard size must be positive");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        if dir.join(MANIFEST).exists() {
            bail!(
                "{} already holds a data set (remove it or choose another directory)",
                dir.display()
            );
        }
        let buffers = vec![Vec::new(); arrays.len()];
        let manifest = Manifest {
            format: FORMAT.to_string(),
            version: 1,
            kind: kind.to_string(),
            arrays,
            shards: Vec::new(),
            attrs,
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            shard_rows,
            buffers,
            rows: 0,
        })
    }

    pub fn push(&mut self, row: &[Value]) -> Result<()> {
        ensure!(
            row.len() == self.manifest.arrays.len(),
            "row has {} values, the data set {} arrays",
            row.len(),
            self.manifest.arrays.len()
        );
        for (i, (spec, v)) in self.manifest.arrays.iter().zip(row).enumerate() {
            let n: usize = spec.row_shape.iter().product();
            let (dtype, len) = match v {
                Value::U8(x) => (Dtype::U8, x.len()),
                Value::U32(x) => (Dtype::U32, x.len()),
                Value::F32(x) => (Dtype::F32, x.len()),
            };
            ensure!(
                dtype == spec.dtype && len == n,
                "value for `{}` is {dtype:?} x {len}, expected {:?} x {n}",
                spec.name,
                spec.dtype
            );
            let buf = &mut self.buffers[i];
            match v {
                Value::U8(x) => buf.extend_from_slice(x),
                Value::U32(x) => x
                    .iter()
                    .for_each(|v| buf.extend_from_slice(&v.to_le_bytes())),
                Value::F32(x) => x
                    .iter()
                    .for_each(|v| buf.extend_from_slice(&v.to_le_bytes())),
            }
        }
        self.rows += 1;
        if self.rows == self.shard_rows {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.rows == 0 {
            return Ok(());
        }
        let name = format!("shard-{:05}", self.manifest.shards.len());
        let mut files = BTreeMap::new();
        for (spec, buf) in self.manifest.arrays.iter().zip(&mut self.buffers) {
            let file = format!("{name}.{}.npy", spec.name);
            let mut shape = vec![self.rows];
            shape.extend(&spec.row_shape);
            let mut bytes = npy::header(spec.dtype, &shape);
            bytes.append(buf);
            let path = self.dir.join(&file);
            std::fs::write(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
            let sha256 = hex(&Sha256::digest(&bytes));
            files.insert(
                spec.name.clone(),
                ShardFile {
                    file,
                    bytes: bytes.len() as u64,
                    sha256,
                },
            );
        }
        self.manifest.shards.push(ShardEntry {
            name,
            rows: self.rows,
            files,
        });
        self.rows = 0;
        self.write_manifest()
    }

    fn write_manifest(&self) -> Result<()> {
        let tmp = self.dir.join(format!("{MANIFEST}.tmp"));
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        f.write_all(serde_json::to_string_pretty(&self.manifest)?.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, self.dir.join(MANIFEST))
            .with_context(|| format!("writing {}", self.dir.join(MANIFEST).display()))
    }

    /// Rows written so far, including the unfinished shard.
    pub fn rows(&self) -> usize {
        self.manifest.rows() + self.rows
    }

    /// Writes the last (partial) shard and the manifest.
    pub fn finish(mut self) -> Result<Manifest> {
        self.flush()?;
        self.write_manifest()?;
        Ok(self.manifest)
    }
}

/// An open data set: its manifest; shards are read on demand.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

/// One shard in memory: each array's raw little-endian bytes.
pub struct Shard {
    pub rows: usize,
    arrays: BTreeMap<String, (ArraySpec, Vec<u8>)>,
}

impl Shard {
    fn get(&self, name: &str, dtype: Dtype) -> Result<&(ArraySpec, Vec<u8>)> {
        let a = self
            .arrays
            .get(name)
            .with_context(|| format!("the data set has no array `{name}`"))?;
        ensure!(
            a.0.dtype == dtype,
            "array `{name}` is {:?}, not {dtype:?}",
            a.0.dtype
        );
        Ok(a)
    }

    /// Bytes of a u8 array, row-major.
    pub fn u8(&self, name: &str) -> Result<&[u8]> {
        Ok(&self.get(name, Dtype::U8)?.1)
    }

    pub fn f32(&self, name: &str) -> Result<Vec<f32>> {
        let b = &self.get(name, Dtype::F32)?.1;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    pub fn u32(&self, name: &str) -> Result<Vec<u32>> {
        let b = &self.get(name, Dtype::U32)?.1;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// Elements per row of an array.
    pub fn row_len(&self, name: &str) -> Result<usize> {
        let a = self
            .arrays
            .get(name)
            .with_context(|| format!("the data set has no array `{name}`"))?;
        Ok(a.0.row_shape.iter().product())
    }
}

impl Dataset {
    /// Opens a data set and checks that every shard file exists with the listed size.
    pub fn open(dir: &Path) -> Result<Self> {
        let manifest: Manifest = support::read_json(&dir.join(MANIFEST))?;
        ensure!(
            manifest.format == FORMAT && manifest.version == 1,
            "{}: format {:?} version {}, expected {FORMAT:?} version 1",
            dir.join(MANIFEST).display(),
            manifest.format,
            manifest.version
        );
        for s in &manifest.shards {
            for spec in &manifest.arrays {
                let f = s.files.get(&spec.name).with_context(|| {
                    format!(
                        "{}: shard {} lists no file for `{}`",
                        dir.join(MANIFEST).display(),
                        s.name,
                        spec.name
                    )
                })?;
                let path = dir.join(&f.file);
                let len = std::fs::metadata(&path)
                    .with_context(|| format!("shard file {} is missing", path.display()))?
                    .len();
                ensure!(
                    len == f.bytes,
                    "shard file {} has {len} bytes, the manifest says {} (truncated?)",
                    path.display(),
                    f.bytes
                );
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    pub fn shards(&self) -> usize {
        self.manifest.shards.len()
    }

    pub fn rows(&self) -> usize {
        self.manifest.rows()
    }

    pub fn array(&self, name: &str) -> Option<&ArraySpec> {
        self.manifest.arrays.iter().find(|a| a.name == name)
    }

    /// Reads shard `i` whole, checking each file's size, SHA-256 and `.npy` header.
    pub fn read_shard(&self, i: usize) -> Result<Shard> {
        let names: Vec<&str> = self
            .manifest
            .arrays
            .iter()
            .map(|a| a.name.as_str())
            .collect();
        self.read_shard_arrays(i, &names)
    }

    /// Reads only the named arrays of shard `i` (a frames data set's labels without its
    /// pictures), checked as [`Dataset::read_shard`] checks them.
    pub fn read_shard_arrays(&self, i: usize, names: &[&str]) -> Result<Shard> {
        let entry = self
            .manifest
            .shards
            .get(i)
            .with_context(|| format!("no shard {i} in {}", self.dir.display()))?;
        for name in names {
            ensure!(
                self.array(name).is_some(),
                "{} has no array `{name}`",
                self.dir.display()
            );
        }
        let mut arrays = BTreeMap::new();
        for spec in self
            .manifest
            .arrays
            .iter()
            .filter(|a| names.contains(&a.name.as_str()))
        {
            let f = &entry.files[&spec.name];
            let path = self.dir.join(&f.file);
            let bytes = std::fs::read(&path)
                .with_context(|| format!("reading shard file {}", path.display()))?;
            let data = check_file(&bytes, f, spec, entry.rows)
                .with_context(|| format!("shard file {}", path.display()))?;
            arrays.insert(spec.name.clone(), (spec.clone(), data));
        }
        Ok(Shard {
            rows: entry.rows,
            arrays,
        })
    }
}

fn check_file(bytes: &[u8], f: &ShardFile, spec: &ArraySpec, rows: usize) -> Result<Vec<u8>> {
    ensure!(
        bytes.len() as u64 == f.bytes,
        "has {} bytes, the manifest says {} (truncated?)",
        bytes.len(),
        f.bytes
    );
    let sha = hex(&Sha256::digest(bytes));
    ensure!(
        sha == f.sha256,
        "has SHA-256 {sha}, the manifest says {} (corrupt)",
        f.sha256
    );
    let (dtype, shape, offset) = npy::parse_header(bytes)?;
    let mut want = vec![rows];
    want.extend(&spec.row_shape);
    ensure!(
        dtype == spec.dtype && shape == want,
        "holds {dtype:?} {shape:?}, expected {:?} {want:?}",
        spec.dtype
    );
    let data = &bytes[offset..];
    ensure!(
        data.len() == rows * spec.row_bytes(),
        "has {} data bytes, expected {}",
        data.len(),
        rows * spec.row_bytes()
    );
    Ok(data.to_vec())
}

/// Splits shard indices into (training, validation): the last `fraction` of the shards (at least
/// one) hold out. Whole shards are held out so that neighbouring frames do not leak across.
pub fn split_shards(shards: usize, fraction: f64) -> Result<(Vec<usize>, Vec<usize>)> {
    ensure!(
        shards >= 2,
        "the data set has {shards} shard(s); a validation split needs at least 2 (use a smaller --shard-rows)"
    );
    let val = ((shards as f64 * fraction).round() as usize).clamp(1, shards - 1);
    Ok((
        (0..shards - val).collect(),
        (shards - val..shards).collect(),
    ))
}
