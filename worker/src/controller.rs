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
use coordinator::BestFile;
use model::Bundle;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The average of several evolutions' controllers (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ensemble {
    /// The members' final means, averaged number by number.
    pub parameters: Vec<f64>,
    /// The SHA-256 of the bundle the members were evolved on
    /// ([`coordinator::service::bundle::hash_path`]); empty when none of them named it.
    pub bundle_sha256: String,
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
    pub fn average(members: &[(String, BestFile)]) -> Result<Ensemble> {
        let (first_source, first) = members
            .first()
            .context("an ensemble needs at least one controller")?;
        let dimension = first.parameters.len();
        let mut bundle_sha256 = String::new();
        let mut sum = vec![0.0; dimension];
        for (source, c) in members {
            ensure!(
                c.parameters.len() == dimension,
                "{source} has {} controller parameters and {first_source} has {dimension}: they were evolved for different models",
                c.parameters.len()
            );
            if !c.bundle_sha256.is_empty() {
                ensure!(
                    bundle_sha256.is_empty() || bundle_sha256 == c.bundle_sha256,
                    "{source} was evolved on bundle {} and another member on {bundle_sha256}: only controllers of one bundle can be averaged",
                    c.bundle_sha256
                );
                bundle_sha256.clone_from(&c.bundle_sha256);
            }
            for (s, v) in sum.iter_mut().zip(&c.parameters) {
                *s += v;
            }
        }
        let k = members.len() as f64;
        Ok(Ensemble {
            parameters: sum.into_iter().map(|s| s / k).collect(),
            bundle_sha256,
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

/// What evaluating a controller needs from its file, whichever kind it is (a [`BestFile`] or
/// an [`Ensemble`]).
#[derive(Deserialize)]
struct ControllerFile {
    parameters: Vec<f64>,
    #[serde(default)]
    bundle_sha256: String,
    /// The model's own hash, which files written before `bundle_sha256` named it by.
    #[serde(default)]
    bundle_hash: String,
    /// Which approach made it, for a controller not evolved here (`model imitate`'s files).
    #[serde(default)]
    approach: Option<String>,
}

/// Reads the parameters of a `best.json` or an ensemble's file, refusing one that names a
/// bundle other than `bundle` (loaded from `bundle_dir`).
pub fn read_parameters(path: &Path, bundle: &Bundle, bundle_dir: &Path) -> Result<Vec<f32>> {
    Ok(read_controller(path, bundle, bundle_dir)?.0)
}

/// [`read_parameters`], with the approach the file names ("IL on z", ...), or
/// [`crate::evaluate::OURS`] for an evolution's `best.json` or an ensemble's average, which
/// name none.
pub fn read_controller(
    path: &Path,
    bundle: &Bundle,
    bundle_dir: &Path,
) -> Result<(Vec<f32>, String)> {
    let file: ControllerFile = support::read_json(path)?;
    if !file.bundle_sha256.is_empty() {
        let sha = coordinator::service::bundle::hash_path(bundle_dir)?;
        ensure!(
            file.bundle_sha256 == sha,
            "{} was evolved on the bundle of SHA-256 {}, not on {} ({sha})",
            path.display(),
            file.bundle_sha256,
            bundle_dir.display()
        );
    }
    ensure!(
        file.bundle_hash.is_empty() || file.bundle_hash == bundle.hash(),
        "{} was evolved on the model {}, not on {} ({})",
        path.display(),
        file.bundle_hash,
        bundle_dir.display(),
        bundle.hash()
    );
    let approach = file
        .approach
        .unwrap_or_else(|| crate::evaluate::OURS.to_string());
    Ok((
        file.parameters.iter().map(|&v| v as f32).collect(),
        approach,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn member(parameters: Vec<f64>, bundle_sha256: &str) -> BestFile {
        BestFile {
            parameters,
            fitness: 1.0,
            best_sample: Vec::new(),
            generations: 3,
            bundle_sha256: bundle_sha256.into(),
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
        assert_eq!(e.bundle_sha256, "h");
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
}
