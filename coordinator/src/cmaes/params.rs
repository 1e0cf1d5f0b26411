//! Strategy parameters derived from n, lambda and the selection rule: Hansen's tutorial
//! ("The CMA Evolution Strategy: A Tutorial", table 1, with negative weights), which pycma follows.

use super::options::{Options, Selection};
use serde::{Deserialize, Serialize};

/// The derived constants of one (re)start; recomputed when IPOP changes lambda.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Params {
    pub lambda: usize,
    pub mu: usize,
    /// One weight per rank, lambda of them; positive ones sum to 1, negative ones (active CMA) after.
    pub weights: Vec<f64>,
    pub mueff: f64,
    pub cc: f64,
    pub cs: f64,
    pub c1: f64,
    pub cmu: f64,
    pub damps: f64,
    /// E||N(0, I)||.
    pub chi_n: f64,
    /// Generations between two eigendecompositions (lazy update).
    pub eigen_gap: u64,
}

/// Default population size for dimension n.
pub fn default_lambda(n: usize) -> usize {
    4 + (3.0 * (n as f64).ln()).floor() as usize
}

impl Params {
    pub fn new(n: usize, lambda: usize, options: &Options) -> Params {
        let nf = n as f64;
        let lf = lambda as f64;
        let (mu, mut raw): (usize, Vec<f64>) = match options.selection {
            Selection::Standard => {
                let mu = lambda / 2;
                // w'_i = ln((lambda+1)/2) - ln i for every rank; the tail is negative.
                let raw = (1..=lambda)
                    .map(|i| ((lf + 1.0) / 2.0).ln() - (i as f64).ln())
                    .collect();
                (mu, raw)
            }
            Selection::BestFraction {
                fraction,
                equal_weights,
            } => {
                let mu = ((fraction * lf).round() as usize).clamp(1, lambda);
                let raw = (1..=lambda)
                    .map(|i| {
                        if i > mu {
                            0.0
                        } else if equal_weights {
                            1.0
                        } else {
                            (mu as f64 + 0.5).ln() - (i as f64).ln()
                        }
                    })
                    .collect();
                (mu, raw)
            }
        };
        let pos_sum: f64 = raw[..mu].iter().sum();
        let pos_sq: f64 = raw[..mu].iter().map(|w| w * w).sum();
        let mueff = pos_sum * pos_sum / pos_sq;

        let sep = if options.separable {
            // Ros & Hansen 2008: a diagonal matrix learns (n + 2) / 3 times faster.
            (nf + 2.0) / 3.0
        } else {
            1.0
        };
        let alpha_cov = 2.0;
        let cc = (4.0 + mueff / nf) / (nf + 4.0 + 2.0 * mueff / nf);
        let cs = (mueff + 2.0) / (nf + mueff + 5.0);
        let c1 = (sep * alpha_cov / ((nf + 1.3).powi(2) + mueff)).min(1.0);
        let cmu = (1.0 - c1).min(
            sep * alpha_cov * (0.25 + mueff + 1.0 / mueff - 2.0)
                / ((nf + 2.0).powi(2) + alpha_cov * mueff / 2.0),
        );
        let damps = 1.0 + 2.0 * (((mueff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0) + cs;
        let chi_n = nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf));

        // Normalise: positive weights sum to 1; negative ones (active CMA) are scaled by the
        // tutorial's three bounds so that C stays positive definite.
        let active = options.active && matches!(options.selection, Selection::Standard);
        let neg_sum: f64 = raw[mu..].iter().map(|w| w.abs()).sum();
        let neg_sq: f64 = raw[mu..].iter().map(|w| w * w).sum();
        let neg_scale = if active && neg_sum > 0.0 {
            let mueff_neg = neg_sum * neg_sum / neg_sq;
            let alpha_mu = 1.0 + c1 / cmu;
            let alpha_mueff = 1.0 + 2.0 * mueff_neg / (mueff + 2.0);
            let alpha_posdef = (1.0 - c1 - cmu) / (nf * cmu);
            alpha_mu.min(alpha_mueff).min(alpha_posdef) / neg_sum
        } else {
            0.0
        };
        for (i, w) in raw.iter_mut().enumerate() {
            *w = if i < mu { *w / pos_sum } else { *w * neg_scale };
        }
        // With negative weights below the background size, pycma's lazy gap, 0.5 / ((c1 + cmu)
        // n) generations: there C moves fast, and the negative update keeps C positive definite
        // only with factors close to C's (with the gap below, C turned indefinite at lambda = 48
        // in 2-D). Otherwise (no negative update, or large n, where C moves slowly) the gap that
        // lets decompositions run in the background.
        let negative = neg_scale > 0.0;
        let eigen_gap = if negative && n < super::eigen::BACKGROUND_MIN_N {
            (0.5 / ((c1 + cmu) * nf)).floor() as u64
        } else {
            (lf / ((c1 + cmu) * nf * 10.0)).floor() as u64
        }
        .max(1);
        Params {
            lambda,
            mu,
            weights: raw,
            mueff,
            cc,
            cs,
            c1,
            cmu,
            damps,
            chi_n,
            eigen_gap,
        }
    }
}
