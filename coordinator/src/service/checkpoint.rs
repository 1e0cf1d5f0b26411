//! Checkpoints: the whole run state after a generation, written atomically (temp file, fsync,
//! rename, fsync of the folder), so a crash leaves either the old checkpoint or the new one.
//! The format is postcard (binary serde): f64s are stored as their exact bits.

use crate::cmaes::CmaEs;
use crate::service::config::RunConfig;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::fs::{self, File};
use std::io::Write;
use std::path::Path;

const MAGIC: &str = "cma-coordinator-checkpoint";
/// 3: the optimiser keeps its blind-walk length (`CmaEs::drift`). 4: the run may search a
/// subspace (`RunConfig::subspace`). 5: the optimiser keeps its long fitness history and C's
/// diagonal updates (`tol_stagnation`, `tol_flat_fitness`, `tol_up_sigma`), and the checkpoint
/// names the run's bundle.
const FORMAT_VERSION: u32 = 5;

/// The first two fields of every format, read alone so that a checkpoint of another format is
/// named as such rather than failing to parse.
#[derive(Deserialize)]
struct Header {
    magic: String,
    format_version: u32,
}

/// Everything a resumed run needs to continue exactly where the checkpoint was taken.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Checkpoint {
    pub magic: String,
    pub format_version: u32,
    pub run: RunConfig,
    /// The optimiser, after its last tell().
    pub es: CmaEs,
    /// Best fitness of each completed generation, for status and plots after a resume.
    pub best_per_generation: Vec<f64>,
    /// The model bundle the run's workers evaluate with (empty: none); a resume must serve it.
    pub bundle_sha256: String,
}

impl Checkpoint {
    pub fn new(
        run: RunConfig,
        es: CmaEs,
        best_per_generation: Vec<f64>,
        bundle_sha256: &str,
    ) -> Checkpoint {
        Checkpoint {
            magic: MAGIC.into(),
            format_version: FORMAT_VERSION,
            run,
            es,
            best_per_generation,
            bundle_sha256: bundle_sha256.to_string(),
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        postcard::to_stdvec(self).context("serialising checkpoint")
    }

    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Checkpoint> {
        let unreadable = || {
            format!(
                "{} is not a readable coordinator checkpoint",
                origin.display()
            )
        };
        let (header, _) = postcard::take_from_bytes::<Header>(bytes).with_context(unreadable)?;
        if header.magic != MAGIC || header.format_version != FORMAT_VERSION {
            bail!(
                "{}: not a coordinator checkpoint of format {FORMAT_VERSION} (found {:?} v{}); \
                 a run checkpointed by another version of the coordinator resumes with that version",
                origin.display(),
                header.magic,
                header.format_version
            );
        }
        postcard::from_bytes(bytes).with_context(unreadable)
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes =
            fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
        Checkpoint::from_bytes(&bytes, path)
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    let mut file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    file.write_all(bytes)
        .and_then(|_| file.sync_all())
        .with_context(|| format!("writing {}", tmp.display()))?;
    drop(file);
    fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    // The rename itself is durable only once the folder is synced.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes checkpoints on a thread of its own, so a large one (20 MiB at n = 1155) does not hold
/// up the next generation. Only the newest pending checkpoint is written: if generations finish
/// faster than the disk, intermediate ones are skipped, never reordered. `flush` waits until the
/// newest one is on disk.
/// A checkpoint this writer put on disk.
#[derive(Clone, Debug, PartialEq)]
pub struct Written {
    pub path: std::path::PathBuf,
    pub generation: u64,
    pub at: std::time::SystemTime,
    pub bytes: u64,
}

pub struct CheckpointWriter {
    shared: std::sync::Arc<(std::sync::Mutex<WriterState>, std::sync::Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct WriterState {
    pending: Option<(std::path::PathBuf, Checkpoint)>,
    busy: bool,
    /// The generation of the newest checkpoint known to be on disk.
    written: u64,
    last: Option<Written>,
    error: Option<String>,
    closed: bool,
}

impl CheckpointWriter {
    /// A writer whose file already holds generation `written` (0 for a fresh run).
    pub fn new(written: u64) -> CheckpointWriter {
        let shared = std::sync::Arc::new((
            std::sync::Mutex::new(WriterState {
                written,
                ..WriterState::default()
            }),
            std::sync::Condvar::new(),
        ));
        let inner = shared.clone();
        let thread = std::thread::Builder::new()
            .name("checkpoint-writer".into())
            .spawn(move || writer_loop(&inner))
            .expect("spawning the checkpoint writer thread");
        CheckpointWriter {
            shared,
            thread: Some(thread),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, WriterState> {
        self.shared.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues `checkpoint` for `path`; reports an earlier write's failure.
    pub fn submit(&self, path: &Path, checkpoint: Checkpoint) -> Result<()> {
        let mut state = self.state();
        if let Some(e) = state.error.take() {
            bail!(e);
        }
        state.pending = Some((path.to_path_buf(), checkpoint));
        self.shared.1.notify_all();
        Ok(())
    }

    /// The generation of the newest checkpoint on disk.
    pub fn written(&self) -> u64 {
        self.state().written
    }

    /// The newest checkpoint this writer wrote (none yet after a start or a resume).
    pub fn last_written(&self) -> Option<Written> {
        self.state().last.clone()
    }

    /// Waits until every submitted checkpoint is written (or failed).
    pub fn flush(&self) -> Result<()> {
        let mut state = self.state();
        while state.pending.is_some() || state.busy {
            state = self.shared.1.wait(state).unwrap_or_else(|e| e.into_inner());
        }
        match state.error.take() {
            Some(e) => bail!(e),
            None => Ok(()),
        }
    }
}

fn writer_loop(shared: &(std::sync::Mutex<WriterState>, std::sync::Condvar)) {
    let (lock, cond) = shared;
    let mut state = lock.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        if let Some((path, cp)) = state.pending.take() {
            state.busy = true;
            drop(state);
            let generation = cp.es.generation();
            let written = cp
                .to_bytes()
                .and_then(|bytes| write_atomic(&path, &bytes).map(|()| bytes.len() as u64))
                .with_context(|| format!("writing checkpoint {}", path.display()));
            state = lock.lock().unwrap_or_else(|e| e.into_inner());
            state.busy = false;
            match written {
                Ok(bytes) => {
                    state.written = generation;
                    state.last = Some(Written {
                        path,
                        generation,
                        at: std::time::SystemTime::now(),
                        bytes,
                    });
                }
                Err(e) => state.error = Some(format!("{e:#}")),
            }
            cond.notify_all();
        } else if state.closed {
            return;
        } else {
            state = cond.wait(state).unwrap_or_else(|e| e.into_inner());
        }
    }
}

impl Drop for CheckpointWriter {
    fn drop(&mut self) {
        self.state().closed = true;
        self.shared.1.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_of_another_format_is_named_as_such() {
        // postcard writes a struct's fields in order, as it writes a tuple's.
        let old = postcard::to_stdvec(&(MAGIC, 2u32, "the rest of a format-2 state")).unwrap();
        let err = Checkpoint::from_bytes(&old, Path::new("old.ckpt")).unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains(&format!(
                "old.ckpt: not a coordinator checkpoint of format {FORMAT_VERSION}"
            )),
            "{msg}"
        );
        assert!(msg.contains("v2"), "{msg}");
        let err = Checkpoint::from_bytes(b"\x01", Path::new("junk")).unwrap_err();
        assert!(format!("{err:#}").contains("junk is not a readable coordinator checkpoint"));
    }

    #[test]
    fn runs_with_and_without_a_subspace_read_back_as_written() {
        // postcard is not self-describing: an optional field must be written even when empty.
        let run = RunConfig::sphere(2);
        let within = RunConfig {
            subspace: Some(
                crate::subspace::Subspace::new(vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0]])
                    .unwrap(),
            ),
            ..run.clone()
        };
        for run in [run, within] {
            let es = CmaEs::new(run.x0.clone(), run.sigma0, run.cma.clone()).unwrap();
            let c = Checkpoint::new(run, es, vec![1.0], "");
            let back = Checkpoint::from_bytes(&c.to_bytes().unwrap(), Path::new("c")).unwrap();
            assert_eq!(back, c);
        }
    }

    #[test]
    fn the_writer_reports_the_generation_on_disk_once_written() {
        let dir = std::env::temp_dir().join(format!("ckpt-writer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.ckpt");
        let run = RunConfig::sphere(3);
        let mut es = CmaEs::new(run.x0.clone(), run.sigma0, run.cma.clone()).unwrap();
        for _ in 0..2 {
            let xs = es.ask().unwrap();
            let f: Vec<f64> = xs.iter().map(|x| x.iter().map(|v| v * v).sum()).collect();
            es.tell(&f).unwrap();
        }
        let writer = CheckpointWriter::new(1);
        assert_eq!(
            writer.written(),
            1,
            "a resumed file holds its own generation"
        );
        writer
            .submit(&path, Checkpoint::new(run, es, vec![2.0, 1.0], ""))
            .unwrap();
        writer.flush().unwrap();
        assert_eq!(writer.written(), 2);
        assert_eq!(Checkpoint::load(&path).unwrap().es.generation(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
