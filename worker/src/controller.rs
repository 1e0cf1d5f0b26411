//! The controller files an evolution leaves: one evolution's `best.json`, and an ensemble's
//! average of several evolutions' controllers.
//!
//! # Why an average is an ensemble
//!
//! C is linear in its parameters on features every member shares: the same frozen V and M
//! give the same `[z_t, h_{t-1}]`. The mean of K controllers' `(W, b)` is therefore the
//! controller whose pre-activations `o = W [z, h] + b` are the mean of the K members'
//! pre-activations, step by step: averaging parameters averages the members' decisions before
//! the squashing, as an ensemble averaging logits does. Evolutions from different seeds end
//! with controllers that steer alike in Town01 and differently elsewhere; the average keeps
//! what they agree on.

use anyhow::{Context, Result, ensure};
use coordinator::cmaes::Drift;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The evolved controller: the search distribution's final mean, which averages out the luck
/// of single samples (the best sample ever drawn was scored on only a few episodes). The best
/// sample is kept beside it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BestController {
    pub parameters: Vec<f64>,
    /// The best sample's mean return over its episodes (the training fitness).
    pub fitness: f64,
    pub best_sample: Vec<f64>,
    pub generations: u64,
    /// The model's hash; empty in a file written by `coordinator serve --best`, which knows
    /// the bundle only by the SHA-256 of its files.
    #[serde(default)]
    pub bundle_hash: String,
    /// How much of the final mean is drift rather than selection; absent in files written
    /// before it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<Drift>,
}

/// The average of several evolutions' controllers (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ensemble {
    /// The members' final means, averaged number by number.
    pub parameters: Vec<f64>,
    /// The model the members were evolved on; empty when none of them named it.
    pub bundle_hash: String,
    pub members: Vec<EnsembleMember>,
}

/// Where one member came from and how it scored in its own evolution.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnsembleMember {
    /// The member's `best.json`, as it was given.
    pub source: String,
    /// Its evolution's best training return.
    pub fitness: f64,
    pub generations: u64,
}

/// The evolution seed of ensemble member `k` of a run seeded `seed`: member 0 is the run's
/// own evolution, so a one-member ensemble is exactly the single evolution.
pub fn member_seed(seed: u64, k: usize) -> u64 {
    seed.wrapping_add(1000 * k as u64)
}

impl Ensemble {
    /// Averages `members` (source name, controller). They must have the same number of
    /// parameters and, where they name one, the same bundle.
    pub fn average(members: &[(String, BestController)]) -> Result<Ensemble> {
        let (first_source, first) = members
            .first()
            .context("an ensemble needs at least one controller")?;
        let dimension = first.parameters.len();
        let mut bundle_hash = String::new();
        let mut sum = vec![0.0; dimension];
        for (source, c) in members {
            ensure!(
                c.parameters.len() == dimension,
                "{source} has {} controller parameters and {first_source} has {dimension}: they were evolved for different models",
                c.parameters.len()
            );
            if !c.bundle_hash.is_empty() {
                ensure!(
                    bundle_hash.is_empty() || bundle_hash == c.bundle_hash,
                    "{source} was evolved on bundle {} and another member on {bundle_hash}: only controllers of one bundle can be averaged",
                    c.bundle_hash
                );
                bundle_hash.clone_from(&c.bundle_hash);
            }
            for (s, v) in sum.iter_mut().zip(&c.parameters) {
                *s += v;
            }
        }
        let k = members.len() as f64;
        Ok(Ensemble {
            parameters: sum.into_iter().map(|s| s / k).collect(),
            bundle_hash,
            members: members
                .iter()
                .map(|(source, c)| EnsembleMember {
                    source: source.clone(),
                    fitness: c.fitness,
                    generations: c.generations,
                })
                .collect(),
        })
    }
}

/// What evaluating a controller needs from its file, whichever kind it is.
#[derive(Deserialize)]
struct ControllerFile {
    parameters: Vec<f64>,
    #[serde(default)]
    bundle_hash: String,
}

/// Reads the parameters of a `best.json` or an ensemble's file, refusing one that names a
/// bundle other than `bundle_hash`.
pub fn read_parameters(path: &Path, bundle_hash: &str) -> Result<Vec<f32>> {
    let file: ControllerFile = model::read_json(path)?;
    ensure!(
        file.bundle_hash.is_empty() || file.bundle_hash == bundle_hash,
        "{} was evolved on bundle {}, not on the bundle given ({bundle_hash})",
        path.display(),
        file.bundle_hash
    );
    Ok(file.parameters.iter().map(|&v| v as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn member(parameters: Vec<f64>, bundle_hash: &str) -> BestController {
        BestController {
            parameters,
            fitness: 1.0,
            best_sample: Vec::new(),
            generations: 3,
            bundle_hash: bundle_hash.into(),
            drift: None,
        }
    }

    #[test]
    fn the_average_is_taken_number_by_number_and_names_its_members() {
        let e = Ensemble::average(&[
            ("a".into(), member(vec![1.0, -2.0, 4.0], "h")),
            ("b".into(), member(vec![3.0, 2.0, 0.0], "")),
        ])
        .unwrap();
        assert_eq!(e.parameters, vec![2.0, 0.0, 2.0]);
        assert_eq!(e.bundle_hash, "h");
        assert_eq!(e.members.len(), 2);
        assert_eq!(e.members[1].source, "b");
    }

    #[test]
    fn members_of_other_models_are_refused() {
        let err = Ensemble::average(&[
            ("a".into(), member(vec![1.0, 2.0], "h")),
            ("b".into(), member(vec![1.0], "h")),
        ])
        .unwrap_err();
        assert!(
            err.to_string().contains("b has 1 controller parameters"),
            "{err}"
        );
        let err = Ensemble::average(&[
            ("a".into(), member(vec![1.0], "h1")),
            ("b".into(), member(vec![1.0], "h2")),
        ])
        .unwrap_err();
        assert!(err.to_string().contains("bundle h2"), "{err}");
        assert!(Ensemble::average(&[]).is_err());
    }

    #[test]
    fn a_one_member_ensemble_is_its_member_and_its_own_evolution() {
        let e = Ensemble::average(&[("a".into(), member(vec![0.5, 0.25], ""))]).unwrap();
        assert_eq!(e.parameters, vec![0.5, 0.25]);
        assert_eq!(member_seed(7, 0), 7);
        assert_ne!(member_seed(7, 1), member_seed(7, 2));
    }

    #[test]
    fn a_controller_file_for_another_bundle_is_refused() {
        let dir = std::env::temp_dir().join(format!("controller-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("best.json");
        model::write_json(&path, &member(vec![1.5], "h1")).unwrap();
        assert_eq!(read_parameters(&path, "h1").unwrap(), vec![1.5f32]);
        let err = read_parameters(&path, "h2").unwrap_err();
        assert!(err.to_string().contains("not on the bundle given"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
