//! Long searches, where rounding has time to add up: C's kept diagonal must stay C's, C must
//! stay symmetric, and a step size that creeps up while C shrinks must stop the run.

use super::*;

/// BBOB's f19 (Griewank-Rosenbrock) without its rotation: multimodal, with a funnel whose
/// floor CMA-ES narrows for thousands of generations.
fn griewank_rosenbrock(x: &[f64]) -> f64 {
    let n = x.len() as f64;
    let s = (n.sqrt() / 8.0).max(1.0);
    let z: Vec<f64> = x.iter().map(|v| s * v + 0.5).collect();
    let sum: f64 = z
        .windows(2)
        .map(|w| {
            let si = 100.0 * (w[0] * w[0] - w[1]).powi(2) + (w[0] - 1.0).powi(2);
            si / 4000.0 - si.cos()
        })
        .sum();
    10.0 / (n - 1.0) * sum + 10.0
}

fn full_c(es: &CmaEs) -> (DMatrix<f64>, DVector<f64>) {
    let Covariance::Full { c, diag, .. } = &es.cov else {
        panic!("a full covariance was asked for")
    };
    (c.get().clone(), diag.clone())
}

fn asymmetry(c: &DMatrix<f64>) -> f64 {
    let n = c.nrows();
    (0..n)
        .flat_map(|i| (0..i).map(move |j| (i, j)))
        .map(|(i, j)| (c[(i, j)] - c[(j, i)]).abs())
        .fold(0.0, f64::max)
}

#[test]
fn ten_thousand_generations_keep_the_diagonal_and_the_symmetry_of_c() {
    let options = Options {
        stop: StopCriteria {
            max_generations: Some(10_000),
            ..StopCriteria::budget_only()
        },
        ..Options::default()
    };
    let mut es = CmaEs::new(vec![0.3; 10], 1.0, options).unwrap();
    assert_eq!(
        es.optimize(griewank_rosenbrock).unwrap(),
        Termination::MaxGenerations
    );
    let (c, diag) = full_c(&es);
    // Before: the kept copy read from -2.9e-15 to 2e-15 while C's diagonal was 1e-45, and
    // the upper triangle differed from the lower one by 6.6.
    assert_eq!(diag, c.diagonal(), "the kept diagonal is C's own");
    assert_eq!(asymmetry(&c), 0.0);
    let sd = es.standard_deviations();
    assert!(
        sd.iter().all(|s| s.is_finite() && *s > 0.0),
        "standard deviations {sd:?}"
    );
}

#[test]
fn a_runaway_step_size_stops_the_run_by_name() {
    // A slope without a floor: sigma grows without end, and pycma's tol_up_sigma (1e20 times
    // sigma0 over the largest axis of C) stops the run rather than the budget.
    let options = Options {
        stop: StopCriteria {
            max_generations: Some(100_000),
            tol_up_sigma: 1e20,
            ..StopCriteria::budget_only()
        },
        ..Options::default()
    };
    let mut es = CmaEs::new(vec![0.3; 10], 1.0, options).unwrap();
    assert_eq!(es.optimize(|x| x[0]).unwrap(), Termination::TolUpSigma);
    assert!(es.generation() < 100_000);
    assert!(es.sigma() / es.max_d() > 1e20);
}

#[test]
fn above_the_background_size_the_diagonal_is_reset_to_cs_at_each_swap() {
    let n = eigen::BACKGROUND_MIN_N;
    for background_threads in [false, true] {
        let options = Options {
            background_threads,
            stop: StopCriteria {
                max_generations: Some(200),
                ..StopCriteria::budget_only()
            },
            ..Options::default()
        };
        let mut es = CmaEs::new(vec![1.0; n], 0.5, options).unwrap();
        let ellipsoid = |x: &[f64]| -> f64 {
            x.iter()
                .enumerate()
                .map(|(i, v)| 1e3f64.powf(i as f64 / (n - 1) as f64) * v * v)
                .sum()
        };
        let mut swaps = 0;
        let mut last_from = 0;
        while es.stopped().is_none() {
            let fit: Vec<f64> = es.ask().unwrap().iter().map(|x| ellipsoid(x)).collect();
            es.tell(&fit).unwrap();
            let from = es.factors_from().unwrap();
            if from != last_from {
                swaps += 1;
                last_from = from;
            }
            let (c, diag) = full_c(&es);
            assert_eq!(asymmetry(&c), 0.0);
            let worst = diag
                .iter()
                .zip(c.diagonal().iter())
                .map(|(a, b)| ((a - b) / b).abs())
                .fold(0.0, f64::max);
            assert!(worst < 1e-12, "generation {}: {worst:e}", es.generation());
        }
        assert!(swaps >= 3, "only {swaps} decompositions were swapped in");
    }
}

#[test]
fn active_cma_keeps_c_positive_definite_at_a_large_population_in_two_dimensions() {
    // Rastrigin in 2-D with lambda = 48: with B and D refreshed every other generation, the
    // negative update (scaled by n / |z|^2 from stale factors) drove C indefinite on 2 of 5
    // seeds, and condition_number ended those runs after 24 and 36 generations.
    for seed in 1..=5 {
        let options = Options {
            population: Some(48),
            seed,
            ..Options::default()
        };
        let mut es = CmaEs::new(vec![0.0; 2], 2.0, options).unwrap();
        let end = es
            .optimize(|x| crate::Objective::Rastrigin.evaluate(x))
            .unwrap();
        assert_ne!(end, Termination::ConditionNumber, "seed {seed}");
        let (c, _) = full_c(&es);
        assert!(c.diagonal().iter().all(|v| *v > 0.0), "seed {seed}: {c}");
    }
}
