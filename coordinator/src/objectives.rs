//! Textbook test functions (to be minimised) that built-in workers evaluate: they let an operator
//! smoke-test a cluster and let tests run fast without any simulator.

use serde::{Deserialize, Serialize};
use std::str::FromStr;

/// A built-in objective, any dimension.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Objective {
    /// sum x_i^2
    Sphere,
    /// sum 1e6^(i/(n-1)) x_i^2 (condition number 1e6)
    Ellipsoid,
    /// sum 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2
    Rosenbrock,
    /// 10 n + sum x_i^2 - 10 cos(2 pi x_i)
    Rastrigin,
}

impl Objective {
    pub const ALL: [Objective; 4] = [
        Objective::Sphere,
        Objective::Ellipsoid,
        Objective::Rosenbrock,
        Objective::Rastrigin,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Objective::Sphere => "sphere",
            Objective::Ellipsoid => "ellipsoid",
            Objective::Rosenbrock => "rosenbrock",
            Objective::Rastrigin => "rastrigin",
        }
    }

    pub fn evaluate(self, x: &[f64]) -> f64 {
        match self {
            Objective::Sphere => x.iter().map(|v| v * v).sum(),
            Objective::Ellipsoid => {
                let n = x.len();
                if n == 1 {
                    return x[0] * x[0];
                }
                x.iter()
                    .enumerate()
                    .map(|(i, v)| 1e6f64.powf(i as f64 / (n - 1) as f64) * v * v)
                    .sum()
            }
            Objective::Rosenbrock => x
                .windows(2)
                .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
                .sum(),
            Objective::Rastrigin => {
                10.0 * x.len() as f64
                    + x.iter()
                        .map(|v| v * v - 10.0 * (2.0 * std::f64::consts::PI * v).cos())
                        .sum::<f64>()
            }
        }
    }
}

impl FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Objective::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                format!("unknown objective {s:?}; built-in ones are sphere, ellipsoid, rosenbrock, rastrigin")
            })
    }
}

impl std::fmt::Display for Objective {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
