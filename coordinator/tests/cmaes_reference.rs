//! CMA-ES against pycma 4.6's reference medians (default settings, x0 = 3 except Rosenbrock x0 = 0,
//! sigma0 = 2, target f < 1e-8). The issue asks for medians within 15%; over the few seeds a test can
//! afford the median is noisier, so the bound here is 35% (the benchmark prints the 10-seed table).

use coordinator::{CmaEs, Objective, Options, Termination};

/// (objective, n, pycma's median evaluations over 10 seeds).
const REFERENCE: [(Objective, usize, f64); 6] = [
    (Objective::Sphere, 10, 1445.0),
    (Objective::Ellipsoid, 10, 4275.0),
    (Objective::Rosenbrock, 10, 5190.0),
    (Objective::Sphere, 40, 5302.0),
    (Objective::Ellipsoid, 40, 48555.0),
    (Objective::Rosenbrock, 40, 62430.0),
];

fn evaluations_to_target(objective: Objective, n: usize, seed: u64) -> Option<u64> {
    let x0 = if objective == Objective::Rosenbrock {
        0.0
    } else {
        3.0
    };
    let mut options = Options {
        seed,
        ..Options::default()
    };
    options.stop.target_fitness = Some(1e-8);
    options.stop.max_evaluations = Some(500_000);
    let mut es = CmaEs::new(vec![x0; n], 2.0, options).unwrap();
    let end = es.optimize(|x| objective.evaluate(x)).unwrap();
    (end == Termination::TargetFitness).then(|| es.evaluations())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn medians_are_near_pycma() {
    let mut failures = Vec::new();
    for (objective, n, reference) in REFERENCE {
        // Rosenbrock occasionally ends in its local minimum, as in pycma; count such runs as misses.
        let runs: Vec<f64> = (1..=5)
            .map(|seed| {
                evaluations_to_target(objective, n, seed).map_or(f64::INFINITY, |e| e as f64)
            })
            .collect();
        let m = median(runs.clone());
        let ratio = m / reference;
        println!(
            "{objective} n={n}: median {m} evaluations, pycma {reference}, ratio {ratio:.3} ({runs:?})"
        );
        if !(0.65..=1.35).contains(&ratio) {
            failures.push(format!(
                "{objective} n={n}: median {m} vs pycma {reference}"
            ));
        }
    }
    assert!(failures.is_empty(), "medians off: {failures:?}");
}
