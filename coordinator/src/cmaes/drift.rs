//! How much of a finished search's move is selection and how much is drift.
//!
//! Each generation moves the mean by `sigma * y_w`, the weighted average of the mu selected
//! steps. In a direction the fitness does not care about, selection is blind there and `y_w`
//! is an average of mu_eff independent `N(0, C)` draws, so it adds `sigma^2 tr(C) / mu_eff` to
//! the squared distance from the start, whatever the returns were. Over G generations that is
//! a random walk of length
//!
//! ```text
//! blind = sqrt(sum_g sigma_g^2 tr(C_g) / mu_eff)     (= sigma sqrt(n G / mu_eff) while C = I)
//! ```
//!
//! For a problem with many more parameters than the fitness constrains (a driving controller
//! with a thousand weights scored on a few episodes) this walk can be most of the final mean.
//! The move the fitness chose is roughly orthogonal to it, so `sqrt(moved^2 - blind^2)` gives
//! its size. When `moved` is close to `blind`, the mean is mostly noise that was never
//! selected: more samples per generation (a larger mu_eff) or an average of independent
//! searches (whose walks cancel) shrink it.

use serde::{Deserialize, Serialize};

/// The distance a search's mean travelled from its start, beside the distance a blind random
/// walk with the same step sizes would travel ([`super::CmaEs::drift`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Drift {
    /// `|mean - x0|`.
    pub moved: f64,
    /// The expected `|mean - x0|` had selection been blind: `sqrt(sum sigma_g^2 tr C_g / mu_eff)`.
    pub blind: f64,
}

impl Drift {
    /// The size of the part of the move that selection chose, assuming it is orthogonal to
    /// the blind walk (0 when the move is no longer than the walk).
    pub fn selected(&self) -> f64 {
        (self.moved * self.moved - self.blind * self.blind)
            .max(0.0)
            .sqrt()
    }

    /// `moved / blind`: about 1 when the mean is mostly drift.
    pub fn ratio(&self) -> f64 {
        self.moved / self.blind
    }

    /// The drift of the average of K searches from one start with independent seeds: their
    /// blind walks are independent, so the average's has `sqrt(sum blind_k^2) / K`. `moved` is
    /// the average's own distance from the start.
    pub fn of_average(members: &[Drift], moved: f64) -> Drift {
        let k = members.len().max(1) as f64;
        let sum_sq: f64 = members.iter().map(|d| d.blind * d.blind).sum();
        Drift {
            moved,
            blind: sum_sq.sqrt() / k,
        }
    }
}

impl std::fmt::Display for Drift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the mean moved {:.2} from its start; a blind selection would have moved it {:.2} \
             (ratio {:.2}; the selected part is about {:.2})",
            self.moved,
            self.blind,
            self.ratio(),
            self.selected()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CmaEs, Direction, Options, Selection, StopCriteria};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Runs a search with the paper's selection for `generations` on `fitness`.
    fn search(
        separable: bool,
        n: usize,
        generations: u64,
        seed: u64,
        mut fitness: impl FnMut(&[f64]) -> f64,
    ) -> (Drift, Vec<f64>) {
        let options = Options {
            population: Some(16),
            selection: Selection::PAPER,
            direction: Direction::Maximize,
            separable,
            seed,
            stop: StopCriteria {
                max_generations: Some(generations),
                ..StopCriteria::default()
            },
            ..Options::default()
        };
        let mut es = CmaEs::new(vec![0.0; n], 0.1, options).unwrap();
        es.optimize(|x| fitness(x)).unwrap();
        (es.drift(), es.mean().to_vec())
    }

    #[test]
    fn a_blind_search_moves_as_far_as_the_random_walk() {
        // Fitness drawn independently of the candidate: every step is drift. The full variant
        // adapts C meanwhile, which tr(C) accounts for.
        for (separable, n, seed) in [
            (true, 400, 1),
            (true, 400, 2),
            (false, 60, 3),
            (false, 60, 4),
        ] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            let (d, _) = search(separable, n, 40, seed, |_| rng.random::<f64>());
            assert!(
                (0.9..1.1).contains(&d.ratio()),
                "separable {separable}, seed {seed}: moved {:.2}, blind walk {:.2}",
                d.moved,
                d.blind
            );
        }
    }

    #[test]
    fn the_selected_part_is_the_move_the_fitness_asked_for() {
        // Only the first coordinate matters: the search climbs it and drifts in the other 399.
        let (d, mean) = search(true, 400, 40, 7, |x| x[0]);
        assert!(
            d.ratio() > 1.1,
            "moved {:.2}, blind {:.2}",
            d.moved,
            d.blind
        );
        let climb = mean[0];
        let rel = (d.selected() - climb).abs() / climb;
        assert!(
            rel < 0.15,
            "selected part {:.2}, climb along x[0] {climb:.2}",
            d.selected()
        );
    }

    #[test]
    fn averaging_independent_blind_searches_shrinks_the_walk_by_root_k() {
        let runs: Vec<(Drift, Vec<f64>)> = (0..4)
            .map(|seed| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed + 200);
                search(true, 400, 20, seed + 10, |_| rng.random::<f64>())
            })
            .collect();
        let mut average = vec![0.0; 400];
        for (_, mean) in &runs {
            for (a, m) in average.iter_mut().zip(mean) {
                *a += m / runs.len() as f64;
            }
        }
        let moved = average.iter().map(|a| a * a).sum::<f64>().sqrt();
        let drifts: Vec<Drift> = runs.iter().map(|(d, _)| *d).collect();
        let d = Drift::of_average(&drifts, moved);
        assert!((0.9..1.1).contains(&d.ratio()), "{d}");
        assert!(d.blind < 0.6 * drifts[0].blind, "{d}");
    }
}
