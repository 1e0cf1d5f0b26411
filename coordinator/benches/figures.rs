//! The coordinator's headline figures, one `name value` line each (`cargo bench -p coordinator`).
//! Set FIGURES=cmaes,quality,service to choose groups (default: all).

use coordinator::{CmaEs, Objective, Options};
use std::time::Instant;

fn wanted(group: &str) -> bool {
    std::env::var("FIGURES").map_or(true, |v| v.split(',').any(|g| g == group))
}

/// Mean and median ms of one ask + tell at n = 1155, lambda = 64 (as pycma_overhead.sh measures),
/// the lazy eigendecompositions included in the mean.
fn cmaes_generation() {
    let n = 1155;
    let generations = 300;
    let options = Options {
        population: Some(64),
        ..Options::default()
    };
    let mut es = CmaEs::new(vec![0.0; n], 0.1, options).unwrap();
    let mut times = Vec::with_capacity(generations);
    for _ in 0..generations {
        let t = Instant::now();
        let xs = es.ask().unwrap();
        let fit: Vec<f64> = xs.iter().map(|x| Objective::Sphere.evaluate(x)).collect();
        es.tell(&fit).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let max = sorted[sorted.len() - 1];
    println!("cmaes_ms_per_generation_n1155_l64 {mean:.2}");
    println!(
        "cmaes_ms_per_generation_n1155_l64_median {:.2}",
        sorted[generations / 2]
    );
    println!("cmaes_ms_slowest_generation_n1155_l64 {max:.2}");
    println!(
        "cmaes_eigen_gap_generations_n1155_l64 {}",
        es.params().eigen_gap
    );
}

fn main() {
    if wanted("cmaes") {
        cmaes_generation();
    }
}
