//! The ask/tell API's contracts: exact checkpoints, both directions, the variants, clear errors.

use coordinator::{CmaError, CmaEs, Direction, Objective, Options, Selection, Termination};

fn options(seed: u64) -> Options {
    Options {
        seed,
        ..Options::default()
    }
}

fn step(es: &mut CmaEs, f: Objective) {
    let xs = es.ask().unwrap();
    let fit: Vec<f64> = xs.iter().map(|x| f.evaluate(x)).collect();
    es.tell(&fit).unwrap();
}

#[test]
fn serde_state_resumes_bit_identically() {
    let mut a = CmaEs::new(vec![1.0; 12], 0.5, options(7)).unwrap();
    for _ in 0..15 {
        step(&mut a, Objective::Ellipsoid);
    }
    let saved = postcard::to_stdvec(&a).unwrap();
    let json = serde_json::to_string(&a).unwrap();
    let mut b: CmaEs = postcard::from_bytes(&saved).unwrap();
    let mut c: CmaEs = serde_json::from_str(&json).unwrap();
    for _ in 0..15 {
        step(&mut a, Objective::Ellipsoid);
        step(&mut b, Objective::Ellipsoid);
        step(&mut c, Objective::Ellipsoid);
    }
    let bytes = postcard::to_stdvec(&a).unwrap();
    assert_eq!(bytes, postcard::to_stdvec(&b).unwrap());
    assert_eq!(bytes, postcard::to_stdvec(&c).unwrap());
}

#[test]
fn same_seed_same_run_other_seed_other_run() {
    let run = |seed| {
        let mut es = CmaEs::new(vec![2.0; 6], 1.0, options(seed)).unwrap();
        for _ in 0..5 {
            step(&mut es, Objective::Sphere);
        }
        es.mean().to_vec()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}

#[test]
fn maximising_is_minimising_the_negation() {
    let mut opt = options(5);
    opt.direction = Direction::Maximize;
    opt.stop.target_fitness = Some(-1e-8);
    let mut es = CmaEs::new(vec![3.0; 5], 2.0, opt).unwrap();
    let end = es.optimize(|x| -Objective::Sphere.evaluate(x)).unwrap();
    assert_eq!(end, Termination::TargetFitness);
    assert!(es.best().unwrap().1 >= -1e-8);
}

#[test]
fn separable_variant_solves_the_ellipsoid() {
    let mut opt = options(2);
    opt.separable = true;
    opt.stop.target_fitness = Some(1e-8);
    opt.stop.max_evaluations = Some(100_000);
    let mut es = CmaEs::new(vec![3.0; 20], 2.0, opt).unwrap();
    let end = es.optimize(|x| Objective::Ellipsoid.evaluate(x)).unwrap();
    assert_eq!(
        end,
        Termination::TargetFitness,
        "after {} evaluations",
        es.evaluations()
    );
}

#[test]
fn paper_selection_solves_the_sphere() {
    for selection in [
        Selection::PAPER,
        Selection::BestFraction {
            fraction: 0.2,
            equal_weights: false,
        },
    ] {
        let mut opt = options(9);
        opt.selection = selection;
        opt.population = Some(20);
        opt.stop.target_fitness = Some(1e-8);
        opt.stop.max_evaluations = Some(100_000);
        let mut es = CmaEs::new(vec![3.0; 10], 2.0, opt).unwrap();
        assert_eq!(es.params().mu, 4);
        let end = es.optimize(|x| Objective::Sphere.evaluate(x)).unwrap();
        assert_eq!(end, Termination::TargetFitness, "{selection:?}");
    }
}

#[test]
fn ipop_restarts_with_a_larger_population() {
    let mut opt = options(4);
    opt.restarts = 3;
    opt.stop.target_fitness = Some(1e-8);
    opt.stop.max_evaluations = Some(200_000);
    opt.stop.tol_fun = 1e-6;
    let mut es = CmaEs::new(vec![3.0; 5], 2.0, opt).unwrap();
    let lambda0 = es.population_size();
    let end = es.optimize(|x| Objective::Rastrigin.evaluate(x)).unwrap();
    assert!(
        es.restarts() >= 1,
        "Rastrigin from x0 = 3 should need a restart ({end})"
    );
    assert!(es.population_size() >= 2 * lambda0);
    assert!(es.restart_reasons().iter().all(Termination::is_local));
}

#[test]
fn criteria_fire_by_name() {
    let mut opt = options(1);
    opt.stop.max_generations = Some(3);
    let mut es = CmaEs::new(vec![0.0; 3], 1.0, opt).unwrap();
    assert_eq!(es.optimize(|x| x[0]).unwrap().name(), "max_generations");
    assert!(matches!(es.ask(), Err(CmaError::Stopped(_))));

    let mut es = CmaEs::new(vec![1.0; 4], 1.0, options(1)).unwrap();
    let end = es.optimize(|x| Objective::Sphere.evaluate(x)).unwrap();
    assert!(
        matches!(end, Termination::TolFun | Termination::TolX),
        "{end}"
    );
}

#[test]
fn misuse_gives_clear_errors() {
    assert!(CmaEs::new(vec![], 1.0, options(1)).is_err());
    assert!(CmaEs::new(vec![f64::NAN], 1.0, options(1)).is_err());
    assert!(CmaEs::new(vec![0.0], -1.0, options(1)).is_err());
    let mut es = CmaEs::new(vec![0.0; 4], 1.0, options(1)).unwrap();
    assert_eq!(es.tell(&[1.0]), Err(CmaError::NoPendingAsk));
    let xs = es.ask().unwrap();
    assert_eq!(
        es.ask().unwrap(),
        xs,
        "a second ask() before tell() repeats the candidates"
    );
    let err = es.tell(&[1.0]).unwrap_err();
    assert!(err.to_string().contains("1 fitness values"), "{err}");
    let mut fit = vec![1.0; xs.len()];
    fit[2] = f64::NAN;
    assert!(matches!(
        es.tell(&fit),
        Err(CmaError::NotFinite { index: 2, .. })
    ));
    // The failed tell() keeps the pending candidates: a corrected tell() succeeds.
    fit[2] = 0.5;
    es.tell(&fit).unwrap();
}

#[test]
fn background_eigendecomposition_is_deterministic_and_checkpointable() {
    // n = 300 samples, updates C and decomposes on threads (every ~59 generations here, each
    // decomposition swapped in a quarter gap later); a copy saved while one is pending
    // continues bit for bit, through the swap, as does the uninterrupted run.
    let n = 300;
    let mut a = CmaEs::new(vec![1.0; n], 0.5, options(3)).unwrap();
    let gap = a.params().eigen_gap;
    assert!(gap > 1 && gap < 80, "gap {gap}");
    for _ in 0..gap {
        step(&mut a, Objective::Ellipsoid);
    }
    let saved = postcard::to_stdvec(&a).unwrap();
    let mut b: CmaEs = postcard::from_bytes(&saved).unwrap();
    let mut fresh = CmaEs::new(vec![1.0; n], 0.5, options(3)).unwrap();
    for _ in 0..gap {
        step(&mut fresh, Objective::Ellipsoid);
    }
    for _ in 0..gap / 4 + 3 {
        step(&mut a, Objective::Ellipsoid);
        step(&mut b, Objective::Ellipsoid);
        step(&mut fresh, Objective::Ellipsoid);
    }
    // The same run with every computation inline, on this thread.
    let mut inline = CmaEs::new(
        vec![1.0; n],
        0.5,
        Options {
            background_threads: false,
            ..options(3)
        },
    )
    .unwrap();
    for _ in 0..gap + gap / 4 + 3 {
        step(&mut inline, Objective::Ellipsoid);
    }
    assert_eq!(inline.mean(), a.mean());
    assert_eq!(inline.sigma(), a.sigma());
    assert_eq!(inline.standard_deviations(), a.standard_deviations());
    let bytes = postcard::to_stdvec(&a).unwrap();
    assert_eq!(bytes, postcard::to_stdvec(&b).unwrap());
    assert_eq!(bytes, postcard::to_stdvec(&fresh).unwrap());
    assert!(
        saved.len() > 3 * n * n * 8,
        "the pending snapshot is part of the state"
    );
}

#[test]
fn flat_fitness_stagnation_and_runaway_steps_are_named() {
    // A plateau: every candidate scores the same. pycma's tolflatfitness of 1 tolerates one
    // flat generation and stops at the second.
    let mut es = CmaEs::new(vec![0.0; 4], 1.0, options(1)).unwrap();
    assert_eq!(es.optimize(|_| 3.0).unwrap(), Termination::TolFlatFitness);
    assert_eq!(es.generation(), 2);

    // Pure noise: nothing improves, the spread never falls below tol_fun, so only the
    // stagnation test can end it (after its warm-up of 100 recorded generations, 505 here).
    let mut opt = options(2);
    opt.stop.max_generations = Some(5_000);
    let mut es = CmaEs::new(vec![0.0; 2], 1.0, opt).unwrap();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let end = es
        .optimize(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        })
        .unwrap();
    assert_eq!(end, Termination::TolStagnation);
    assert!(
        (505..5_000).contains(&es.generation()),
        "{}",
        es.generation()
    );

    // A step size that overflows the candidates is an error that says so, not a candidate.
    let mut es = CmaEs::new(vec![0.0; 10], 1e308, options(3)).unwrap();
    let e = es.ask().unwrap_err().to_string();
    assert!(e.contains("is not finite") || e.contains("inf"), "{e}");
    assert!(e.contains("sigma0"), "{e}");
}

#[test]
fn sizes_that_cannot_be_allocated_are_refused_before_allocating() {
    for (n, separable, population) in [
        (usize::MAX, true, None),
        (1_000_000_000_000, true, None),
        (30_000, false, None),
        (10, false, Some(usize::MAX)),
        (1_000_000, true, Some(10_000)),
    ] {
        // The check comes before x0's length matters, so a one-element x0 stands in.
        let o = Options {
            separable,
            population,
            ..options(1)
        };
        let e = coordinator::cmaes::check_size(n, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("too large"), "n {n}: {e}");
    }
}

#[test]
fn restarts_from_the_box_and_bipop_solve_rastrigin_from_a_poor_start() {
    use coordinator::RestartStrategy;
    // Rastrigin in 10 dimensions from x0 = (3, ..., 3), a poor basin, 200,000 evaluations.
    let run = |seed: u64, strategy, restart_box, restarts| {
        let mut o = options(seed);
        o.restarts = restarts;
        o.restart_strategy = strategy;
        o.restart_box = restart_box;
        o.stop.target_fitness = Some(1e-8);
        o.stop.max_evaluations = Some(200_000);
        let mut es = CmaEs::new(vec![3.0; 10], 2.0, o).unwrap();
        let mut populations = vec![es.population_size()];
        while es.stopped().is_none() {
            let fit: Vec<f64> = es
                .ask()
                .unwrap()
                .iter()
                .map(|x| Objective::Rastrigin.evaluate(x))
                .collect();
            es.tell(&fit).unwrap();
            if es.population_size() != *populations.last().unwrap() {
                populations.push(es.population_size());
            }
        }
        (
            es.stopped() == Some(&Termination::TargetFitness),
            populations,
        )
    };
    let solved = |strategy, restart_box, restarts| {
        (1..=6)
            .filter(|&seed| run(seed, strategy, restart_box, restarts).0)
            .count()
    };
    // Measured: 5 of 6 from x0 every time, 6 of 6 from points drawn in [-5, 5]^10.
    let from_x0 = solved(RestartStrategy::Ipop, None, 9);
    let from_box = solved(RestartStrategy::Ipop, Some([-5.0, 5.0]), 9);
    assert!(
        from_box == 6 && from_x0 <= from_box,
        "x0 {from_x0}, box {from_box}"
    );
    // BIPOP (6 of 6 with the box and 40 restarts): large runs double lambda from the first
    // restart on; small runs in between draw lambda in [default, large / 2].
    let (ok, populations) = run(2, RestartStrategy::Bipop, Some([-5.0, 5.0]), 40);
    assert!(ok, "{populations:?}");
    let default = populations[0];
    let mut large = default;
    let mut small_runs = 0;
    for &p in &populations[1..] {
        if p == 2 * large {
            large = p;
        } else {
            assert!(p >= default && p <= large / 2, "{p} in {populations:?}");
            small_runs += 1;
        }
    }
    assert!(small_runs >= 1 && large >= 4 * default, "{populations:?}");
    assert_eq!(
        run(2, RestartStrategy::Bipop, Some([-5.0, 5.0]), 40).1,
        populations
    );
}
