//! What a run's episode seeds name, as the coordinator passes it to the driving workers: the
//! training episodes of an evolution ([`DrivingConfig`]) or the benchmark's episodes of a
//! spread evaluation ([`BenchmarkDrive`]). Either is typed data, sent as JSON behind a prefix
//! (`driving:` or `benchmark:`) and read once per run.

use crate::driving::fitness::{DRIVING_OBJECTIVE, DrivingConfig};
use anyhow::{Context, Result, bail};
use modular::PilotSettings;
use serde::{Deserialize, Serialize};
use sim::EpisodeSummary;
use sim::benchmark::{self, BenchmarkEpisode, Condition, Task};
use sim::geom::Vec2;

/// What a benchmark objective starts with; the JSON of a [`BenchmarkDrive`] follows.
pub const BENCHMARK_OBJECTIVE: &str = "benchmark:";

/// How a spread evaluation's workers drive the benchmark's episodes: as the paper does
/// (eq. 1's reward, no cap but the time-out, z's mean), with the agent's governor if it has one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchmarkDrive {
    /// The speed governor between C and the car ([`crate::driving::rollout::DriveOptions::governor_kmh`]).
    pub governor_kmh: Option<f32>,
    /// The modular pipeline drives, with these rules, instead of the tasks' controllers (whose
    /// parameters are then empty, and no bundle is needed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modular: Option<PilotSettings>,
}

/// A run's objective, read.
#[derive(Clone, Debug, PartialEq)]
pub enum Objective {
    Training(DrivingConfig),
    Benchmark(BenchmarkDrive),
}

impl BenchmarkDrive {
    /// `benchmark:` and this value in JSON.
    pub fn objective(&self) -> String {
        let json = serde_json::to_string(self).expect("a benchmark drive is plain data");
        format!("{BENCHMARK_OBJECTIVE}{json}")
    }
}

impl Objective {
    /// Reads a driving or benchmark objective; anything else is an error that says what is
    /// expected.
    pub fn parse(objective: &str) -> Result<Objective> {
        if objective.starts_with(DRIVING_OBJECTIVE) {
            return DrivingConfig::from_objective(objective).map(Objective::Training);
        }
        let Some(json) = objective.strip_prefix(BENCHMARK_OBJECTIVE) else {
            bail!(
                "objective '{objective}' is neither a driving objective ('{DRIVING_OBJECTIVE}{{...}}') nor a benchmark one ('{BENCHMARK_OBJECTIVE}{{...}}')"
            );
        };
        let drive: BenchmarkDrive = serde_json::from_str(json)
            .with_context(|| format!("reading the benchmark objective '{objective}'"))?;
        if let Some(g) = drive.governor_kmh {
            anyhow::ensure!(
                g.is_finite() && g > 0.0,
                "the benchmark objective '{objective}': governor_kmh {g} is not a positive number of km/h"
            );
        }
        Ok(Objective::Benchmark(drive))
    }
}

/// Names a benchmark episode in one u64: its task, its condition and its index in
/// `benchmark::episodes(task, condition)`, 16 bits each.
pub fn episode_seed(task: Task, condition: Condition, index: usize) -> u64 {
    let t = Task::ALL.iter().position(|&x| x == task).expect("in ALL") as u64;
    let c = Condition::ALL
        .iter()
        .position(|&x| x == condition)
        .expect("in ALL") as u64;
    (t << 32) | (c << 16) | index as u64
}

/// The benchmark episode an [`episode_seed`] names; a seed that names none is an error.
pub fn episode_from_seed(seed: u64) -> Result<BenchmarkEpisode> {
    let (t, c, i) = (seed >> 32, (seed >> 16) & 0xffff, seed & 0xffff);
    let (Some(&task), Some(&condition)) =
        (Task::ALL.get(t as usize), Condition::ALL.get(c as usize))
    else {
        bail!("episode seed {seed:#x} names no benchmark task and condition");
    };
    let all = benchmark::episodes(task, condition);
    let n = all.len();
    all.into_iter().nth(i as usize).with_context(|| {
        format!(
            "episode seed {seed:#x} names episode {i} of {} / {}, which has {n}",
            task.name(),
            condition.name()
        )
    })
}

/// What a worker sends back of a benchmark episode, beyond the coordinator's numbers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeDetail {
    pub summary: EpisodeSummary,
    pub trajectory: Vec<Vec2>,
}

impl EpisodeDetail {
    pub fn to_bytes(&self) -> Vec<u8> {
        postcard::to_stdvec(self).expect("an episode detail always serialises")
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<EpisodeDetail> {
        postcard::from_bytes(bytes).context("decoding a benchmark episode's detail")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_benchmark_episode_has_a_seed_that_names_it_and_no_other() {
        for &t in &Task::ALL {
            for &c in &Condition::ALL {
                for (i, e) in benchmark::episodes(t, c).into_iter().enumerate() {
                    let back = episode_from_seed(episode_seed(t, c, i)).unwrap();
                    assert_eq!((back.task, back.condition, back.spec), (t, c, e.spec));
                    assert_eq!((back.seed, back.weather), (e.seed, e.weather));
                }
            }
        }
        let n = benchmark::episodes(Task::Straight, Condition::NewTown).len();
        let e = episode_from_seed(episode_seed(Task::Straight, Condition::NewTown, n)).unwrap_err();
        assert!(e.to_string().contains("which has"), "{e}");
        assert!(episode_from_seed(9 << 32).is_err());
    }

    #[test]
    fn objectives_are_typed_and_bad_ones_are_explained() {
        let plain = BenchmarkDrive::default().objective();
        assert_eq!(plain, "benchmark:{\"governor_kmh\":null}");
        let governed = BenchmarkDrive {
            governor_kmh: Some(30.0),
            modular: None,
        };
        let mp = BenchmarkDrive {
            governor_kmh: None,
            modular: Some(PilotSettings::default()),
        };
        for drive in [governed, mp] {
            assert_eq!(
                Objective::parse(&drive.objective()).unwrap(),
                Objective::Benchmark(drive)
            );
        }
        let training = DrivingConfig::default();
        assert_eq!(
            Objective::parse(&training.objective()).unwrap(),
            Objective::Training(training)
        );
        let e = Objective::parse("sphere").unwrap_err().to_string();
        assert!(e.contains("neither a driving objective"), "{e}");
        for (bad, says) in [
            ("benchmark:{\"governor_kmh\":-1}", "governor_kmh -1"),
            ("benchmark:{\"speed\":3}", "unknown field `speed`"),
        ] {
            let e = format!("{:#}", Objective::parse(bad).unwrap_err());
            assert!(e.contains(says), "{e}");
        }
    }
}
