//! What a run optimises (RunConfig, saved in checkpoints) and how the service is exposed
//! (ServiceConfig, chosen per process).

use crate::cmaes::Options;
use crate::subspace::Subspace;
use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// The run: what is optimised, from where, with which CMA-ES options.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunConfig {
    /// Names the run in tasks, logs and checkpoints.
    pub run_id: String,
    /// Passed to workers as is (e.g. "sphere", or an objective a driving worker knows).
    pub objective: String,
    /// Episodes per candidate (k); the fitness is their mean return.
    pub episodes_per_candidate: usize,
    /// Seed of the episode seeds (common random numbers per generation).
    pub episode_seed: u64,
    /// Where CMA-ES starts: in the subspace's coordinates when there is one.
    pub x0: Vec<f64>,
    pub sigma0: f64,
    pub cma: Options,
    /// Search only `x = B theta` (see [`crate::subspace`]); workers still get full vectors.
    /// (Always written: checkpoints are postcard, which cannot skip a field.)
    #[serde(default)]
    pub subspace: Option<Subspace>,
}

impl RunConfig {
    /// The length of the vectors workers evaluate.
    pub fn dimension(&self) -> usize {
        self.subspace
            .as_ref()
            .map_or(self.x0.len(), Subspace::full_dimension)
    }

    /// The vector workers evaluate for CMA-ES's point `theta`.
    pub fn candidate(&self, theta: &[f64]) -> Vec<f64> {
        match &self.subspace {
            Some(s) => s.expand(theta),
            None => theta.to_vec(),
        }
    }

    /// Checks that x0 fits the subspace (a config from a file or a checkpoint may not).
    pub fn validate(&self) -> Result<()> {
        if let Some(s) = &self.subspace {
            s.validate()?;
            ensure!(
                self.x0.len() == s.search_dimension(),
                "run {}: x0 has {} numbers but the subspace searched has {} dimensions",
                self.run_id,
                self.x0.len(),
                s.search_dimension()
            );
        }
        Ok(())
    }
}

impl RunConfig {
    /// The first setting in which `other` differs from this run, as "field: ours vs theirs"
    /// (fields named as in a run-config file, e.g. `cma.stop.max_generations`).
    pub fn first_difference(&self, other: &RunConfig) -> Option<String> {
        let (a, b) = (
            serde_json::to_value(self).ok()?,
            serde_json::to_value(other).ok()?,
        );
        difference(&a, &b, "")
    }
}

fn difference(a: &serde_json::Value, b: &serde_json::Value, at: &str) -> Option<String> {
    use serde_json::Value;
    let name = |key: &str| {
        if at.is_empty() {
            key.to_string()
        } else {
            format!("{at}.{key}")
        }
    };
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => x
            .iter()
            .find_map(|(k, v)| difference(v, y.get(k).unwrap_or(&Value::Null), &name(k))),
        (Value::Array(x), Value::Array(y)) if x.len() != y.len() => {
            Some(format!("{at}: {} numbers vs {}", x.len(), y.len()))
        }
        _ if a != b => {
            let short = |v: &Value| {
                let t = v.to_string();
                if t.chars().count() > 60 {
                    format!("{}...", t.chars().take(57).collect::<String>())
                } else {
                    t
                }
            };
            Some(format!("{at}: {} vs {}", short(a), short(b)))
        }
        _ => None,
    }
}

#[cfg(test)]
impl RunConfig {
    /// A sphere run of one episode per candidate from the origin of `n` dimensions, for unit
    /// tests to adjust.
    pub(crate) fn sphere(n: usize) -> RunConfig {
        RunConfig {
            run_id: "t".into(),
            objective: "sphere".into(),
            episodes_per_candidate: 1,
            episode_seed: 1,
            x0: vec![0.0; n],
            sigma0: 0.5,
            cma: Options::default(),
            subspace: None,
        }
    }
}

/// Verification of untrusted workers. A token holder can forge a finite return and steer the
/// search; the rollouts are deterministic, so a second worker's result must equal the first's
/// bit for bit. A sample of the candidates (`fraction`, chosen by a keyed hash of `seed` that
/// workers do not know) and every generation's best when it is a new best ever are evaluated
/// by a second worker before CMA-ES is told. Two equal results settle a candidate; when they
/// differ a third worker decides, and a worker in the minority is dropped for the run and
/// named. All workers must run on one CPU type (vector kernels differ in the last bits).
#[derive(Clone, Debug, PartialEq)]
pub struct Verification {
    pub fraction: f64,
    pub seed: u64,
}

/// Server-side TLS material (PEM files).
#[derive(Clone, Debug)]
pub struct ServerTls {
    pub cert_pem: PathBuf,
    pub key_pem: PathBuf,
}

/// How the service runs: where it listens, who may call it, where it writes.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// 127.0.0.1 unless told otherwise; port 0 picks a free one.
    pub listen: SocketAddr,
    /// Shared secret; when set, every call except health checks must carry it.
    pub token: Option<String>,
    pub tls: Option<ServerTls>,
    /// A file or a flat folder of files served to workers (FetchBundle) and named by its hash.
    pub bundle: Option<PathBuf>,
    pub checkpoint: Option<PathBuf>,
    /// Write a checkpoint every this many generations (and always at the end and on shutdown).
    pub checkpoint_every: u64,
    /// Per-generation history, JSON lines, with a CSV of the same records beside it
    /// ([`crate::service::history::csv_path`]).
    pub history: Option<PathBuf>,
    /// PNG chart of the best, median and mean fitness per generation, redrawn every
    /// `plot_every` generations and at the end.
    pub plot: Option<PathBuf>,
    pub plot_every: u64,
    /// The operator's page (`/`), its JSON (`/api/status`) and Prometheus metrics (`/metrics`)
    /// over HTTP.
    pub http_listen: Option<SocketAddr>,
    pub lease: Duration,
    /// Leases of one unfinished candidate at once (duplicates of a generation's tail).
    pub max_copies: usize,
    pub max_workers: usize,
    pub max_message_bytes: usize,
    /// Check workers against each other (see [`Verification`]); None: trust every result.
    pub verify: Option<Verification>,
    /// How long a finished run waits for a worker that left without hearing that it finished
    /// (it is reconnecting): the longest reconnect backoff (10 s) plus a connect timeout (10 s).
    pub return_linger: Duration,
}

impl ServiceConfig {
    /// Creates the folders the checkpoint, history and plot go into. Called when the service
    /// starts, so that a folder that does not exist yet is made (and one that cannot be made
    /// fails the start) before any candidate is evaluated, not after the first generation.
    pub fn create_output_folders(&self) -> Result<()> {
        for path in [&self.checkpoint, &self.history, &self.plot]
            .into_iter()
            .flatten()
        {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).with_context(|| {
                    format!("creating folder {} for {}", dir.display(), path.display())
                })?;
            }
        }
        Ok(())
    }
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            token: None,
            tls: None,
            bundle: None,
            checkpoint: None,
            checkpoint_every: 1,
            history: None,
            plot: None,
            plot_every: 10,
            http_listen: None,
            lease: Duration::from_secs(120),
            max_copies: 2,
            max_workers: 1024,
            max_message_bytes: 16 * 1024 * 1024,
            return_linger: Duration::from_secs(21),
            verify: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmaes::StopCriteria;

    #[test]
    fn a_run_config_reads_back_from_json_whatever_its_stopping_rules() {
        // JSON has no infinity: a criterion turned off must stay a number (a run config
        // written with an infinite one read back as null and was refused).
        for stop in [StopCriteria::default(), StopCriteria::budget_only()] {
            let mut run = RunConfig::sphere(3);
            run.cma.stop = stop;
            let text = serde_json::to_string(&run).unwrap();
            let back: RunConfig = serde_json::from_str(&text).unwrap();
            assert_eq!(back, run, "{text}");
            assert_eq!(run.first_difference(&back), None);
        }
    }
}
