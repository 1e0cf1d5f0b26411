//! End-to-end tests of the driving system: coordinator and driving workers over real gRPC on
//! 127.0.0.1, in one process and across processes, on tiny models.
mod common;

use common::{temp, tiny_bundle};
use coordinator::client::{ConnectOptions, WorkerOptions, run_worker};
use coordinator::{Coordinator, Direction, Options, RunConfig, ServiceConfig, StopCriteria};
use model::Bundle;
use sim::benchmark::{self, Condition, Task};
use sim::{Action, Env, EnvConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use worker::driving::agent::Agent;
use worker::driving::fitness::Routes;
use worker::driving::rollout::{self, DriveOptions, EpisodePlan};
use worker::evaluate::{self, EvaluationOptions};
use worker::{DrivingConfig, DrivingEvaluator};

fn run_config(dimension: usize, generations: u64) -> RunConfig {
    let driving = DrivingConfig {
        max_steps: Some(200),
        ..DrivingConfig::default()
    };
    run_config_of(&driving, dimension, generations)
}

fn run_config_of(driving: &DrivingConfig, dimension: usize, generations: u64) -> RunConfig {
    RunConfig {
        run_id: "e2e-driving".into(),
        objective: driving.objective(),
        episodes_per_candidate: 2,
        episode_seed: 5,
        x0: vec![0.0; dimension],
        sigma0: 1.0,
        cma: Options {
            population: Some(8),
            direction: Direction::Maximize,
            seed: 3,
            stop: StopCriteria {
                max_generations: Some(generations),
                ..StopCriteria::default()
            },
            ..Options::default()
        },
        subspace: None,
    }
}

fn service(bundle_dir: &Path, dir: &Path) -> ServiceConfig {
    std::fs::create_dir_all(dir).unwrap();
    ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        bundle: Some(bundle_dir.to_path_buf()),
        history: Some(dir.join("history.jsonl")),
        ..ServiceConfig::default()
    }
}

/// Runs an evolution with `workers` in-process driving workers; returns the final CMA-ES state
/// (serialised) and the best fitness of each generation.
async fn evolve(
    bundle_dir: &Path,
    bundle: Arc<Bundle>,
    dir: &Path,
    workers: usize,
    config: RunConfig,
) -> (Vec<u8>, Vec<f64>) {
    let coord = Coordinator::start(config, service(bundle_dir, dir))
        .await
        .unwrap();
    let sha = coordinator::service::bundle::hash_path(bundle_dir).unwrap();
    let handles: Vec<_> = (0..workers)
        .map(|i| {
            let mut w = WorkerOptions::new(ConnectOptions::new(coord.url()), format!("w{i}"));
            w.bundle_sha256 = sha.clone();
            tokio::spawn(run_worker(
                w,
                Arc::new(DrivingEvaluator::new(bundle.clone())),
            ))
        })
        .collect();
    let summary = coord.wait().await.unwrap();
    for h in handles {
        h.await.unwrap().unwrap();
    }
    let history = std::fs::read_to_string(dir.join("history.jsonl")).unwrap();
    let best: Vec<f64> = history
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["best"]
                .as_f64()
                .expect("history lines carry the generation's best")
        })
        .collect();
    (serde_json::to_vec(&summary.state).unwrap(), best)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn evolution_over_grpc_improves_on_the_first_generation_and_ignores_the_worker_count() {
    let dir = temp("evolve");
    let bundle = tiny_bundle(&dir.join("bundle"), 1);
    let config = run_config(bundle.controller_params(), 8);
    let (state_two, best) = evolve(
        &dir.join("bundle"),
        bundle.clone(),
        &dir.join("two"),
        2,
        config.clone(),
    )
    .await;
    assert_eq!(best.len(), 8);
    let later = best[1..].iter().copied().fold(f64::MIN, f64::max);
    assert!(later > best[0], "best returns per generation: {best:?}");
    let (state_one, _) = evolve(&dir.join("bundle"), bundle, &dir.join("one"), 1, config).await;
    assert!(
        state_one == state_two,
        "one worker and two workers must end in the same CMA-ES state"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_all_tasks_evolution_of_a_conditional_c_over_grpc_improves_on_its_first_generation() {
    let dir = temp("all-tasks");
    let bundle = tiny_bundle(&dir.join("bundle"), 1);
    let driving = DrivingConfig {
        tasks: Task::ALL.to_vec(),
        routes: Routes::Pool,
        max_steps: Some(200),
        ..DrivingConfig::default()
    };
    let dimension = model::controller::BRANCHES * bundle.controller_params();
    let (_, best) = evolve(
        &dir.join("bundle"),
        bundle,
        &dir.join("run"),
        2,
        run_config_of(&driving, dimension, 8),
    )
    .await;
    assert_eq!(best.len(), 8);
    let later = best[1..].iter().copied().fold(f64::MIN, f64::max);
    assert!(later > best[0], "best returns per generation: {best:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_conditional_c_with_zero_branches_drives_as_the_papers_c_and_its_branches_reach_the_car() {
    let dir = temp("branches");
    let bundle = tiny_bundle(&dir.join("bundle"), 2);
    let head = steering_controller(bundle.controller_params());
    let mut branched = head.clone();
    branched.resize(model::controller::BRANCHES * head.len(), 0.0);
    // Straight's benchmark routes, which cross junctions going straight.
    let plans: Vec<EpisodePlan> = benchmark::episodes(Task::Straight, Condition::Training)[..6]
        .iter()
        .map(EpisodePlan::benchmark)
        .collect();
    let opts = DriveOptions {
        max_steps: Some(250),
        ..DriveOptions::benchmark()
    };
    let drive = |params: &[f32]| {
        let per = vec![params; plans.len()];
        rollout::drive(&bundle, &per, &plans, opts, &[]).unwrap()
    };
    let (one, four) = (drive(&head), drive(&branched));
    for (a, b) in one.iter().zip(&four) {
        assert_eq!(a.summary, b.summary);
        assert_eq!(a.trajectory, b.trajectory);
    }
    // A "go straight" branch that steers hard left changes the episodes that reach a junction.
    let n = head.len();
    let mut steering = branched.clone();
    steering[3 * n + n - 3] = 4.0;
    let swerved = drive(&steering);
    let changed = one
        .iter()
        .zip(&swerved)
        .filter(|(a, b)| a.trajectory != b.trajectory)
        .count();
    assert!(changed >= 1, "no episode heard 'go straight'");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_with_another_bundle_is_refused() {
    let dir = temp("refuse");
    let bundle = tiny_bundle(&dir.join("bundle"), 1);
    let other = tiny_bundle(&dir.join("other"), 2);
    let coord = Coordinator::start(
        run_config(bundle.controller_params(), 2),
        service(&dir.join("bundle"), &dir),
    )
    .await
    .unwrap();
    let mut w = WorkerOptions::new(ConnectOptions::new(coord.url()), "stranger");
    w.bundle_sha256 = coordinator::service::bundle::hash_path(&dir.join("other")).unwrap();
    let err = run_worker(w, Arc::new(DrivingEvaluator::new(other)))
        .await
        .unwrap_err();
    assert!(format!("{err:#}").contains("bundle"), "{err:#}");
    // The run itself still completes with a worker that holds the right bundle.
    let mut good = WorkerOptions::new(ConnectOptions::new(coord.url()), "good");
    good.bundle_sha256 = coordinator::service::bundle::hash_path(&dir.join("bundle")).unwrap();
    run_worker(good, Arc::new(DrivingEvaluator::new(bundle)))
        .await
        .unwrap();
    assert_eq!(coord.wait().await.unwrap().generations, 2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn one_process_and_separate_worker_processes_end_in_the_same_state() {
    let dir = temp("processes");
    let bundle = tiny_bundle(&dir.join("bundle"), 1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (in_process, _) = rt.block_on(evolve(
        &dir.join("bundle"),
        bundle.clone(),
        &dir.join("local"),
        2,
        run_config(bundle.controller_params(), 3),
    ));
    let across = rt.block_on(async {
        let coord = Coordinator::start(
            run_config(bundle.controller_params(), 3),
            service(&dir.join("bundle"), &dir.join("remote")),
        )
        .await
        .unwrap();
        // Two real `worker` processes that fetch the bundle from the coordinator.
        let children: Vec<_> = (0..2)
            .map(|i| {
                std::process::Command::new(env!("CARGO_BIN_EXE_worker"))
                    .args(["run", "--connect", &coord.url(), "--bundle-cache"])
                    .arg(dir.join(format!("cache{i}")))
                    .args(["--worker-id", &format!("proc{i}"), "--threads", "1"])
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .unwrap()
            })
            .collect();
        let summary = coord.wait().await.unwrap();
        for mut c in children {
            assert!(c.wait().unwrap().success(), "a worker process failed");
        }
        serde_json::to_vec(&summary.state).unwrap()
    });
    assert!(
        in_process == across,
        "the multi-process run must end in the same CMA-ES state"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A controller of `n` parameters that drives on and steers by what it sees: what moves z has
/// to move the wheel.
fn steering_controller(n: usize) -> Vec<f32> {
    let mut params: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.2).collect();
    params[n - 2] = 1.0; // throttle
    params[n - 1] = -3.0; // brake
    params
}

/// Drives three training episodes of `cfg` twice, and once as [`plain_episodes`]: the same seeds
/// must give the same trajectories, and what `cfg` changes must change every episode.
fn assert_named_by_seeds_and_felt(name: &str, cfg: DrivingConfig) {
    let off = plain_episodes();
    let dir = temp(name);
    let bundle = tiny_bundle(&dir.join("bundle"), 2);
    let params = steering_controller(bundle.controller_params());
    let plans: Vec<_> = (0..3).map(|s| cfg.episode(s)).collect();
    assert_eq!(plans, (0..3).map(|s| off.episode(s)).collect::<Vec<_>>());
    let refs = vec![params.as_slice(); plans.len()];
    let drive = |opts| {
        let driven = worker::driving::rollout::drive(&bundle, &refs, &plans, opts, &[]).unwrap();
        driven.into_iter().map(|d| d.trajectory).collect::<Vec<_>>()
    };
    let on = drive(cfg.drive_options());
    assert_eq!(on, drive(cfg.drive_options()), "same seeds, same episodes");
    let plain = drive(off.drive_options());
    assert!(
        on.iter().zip(&plain).all(|(a, b)| a != b),
        "{name}: some episode drove as without it"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The training episodes the options of the tests below are felt against: 80 steps, nothing else.
fn plain_episodes() -> DrivingConfig {
    DrivingConfig {
        max_steps: Some(80),
        ..DrivingConfig::default()
    }
}

#[test]
fn training_episodes_with_sampled_z_are_named_by_their_seeds() {
    let cfg = DrivingConfig {
        sample_z: true,
        ..plain_episodes()
    };
    assert_named_by_seeds_and_felt("sampled", cfg);
}

/// What a coordinator tells a worker of a run: its objective and the length of its vectors.
fn welcome(run_id: &str, objective: &str, dimension: usize) -> proto::Welcome {
    proto::Welcome {
        run_id: run_id.into(),
        objective: objective.into(),
        dimension: dimension as u32,
        ..proto::Welcome::default()
    }
}

/// One task of `parameters` on episodes 4 and 5, through the worker's own prepare and evaluate.
fn evaluate_task(
    evaluator: &DrivingEvaluator,
    objective: &str,
    parameters: Vec<f64>,
) -> Vec<proto::EpisodeStats> {
    use coordinator::client::Evaluator;
    let run = welcome("direct", objective, parameters.len());
    evaluator.prepare(&run).unwrap();
    let task = proto::Task {
        task_id: 1,
        run_id: run.run_id.clone(),
        parameters,
        episode_seeds: vec![4, 5],
        ..proto::Task::default()
    };
    evaluator.evaluate(&run, &task).unwrap()
}

#[test]
fn the_weight_decay_lowers_each_return_by_the_parameters_squared_norm() {
    let dir = temp("decay");
    let bundle = tiny_bundle(&dir.join("bundle"), 3);
    let evaluator = DrivingEvaluator::new(bundle.clone());
    let parameters: Vec<f64> = (0..bundle.controller_params())
        .map(|i| ((i * 13 % 7) as f64 - 3.0) * 0.1)
        .collect();
    let norm2: f64 = parameters.iter().map(|v| v * v).sum();
    let returns = |weight_decay: f32| {
        let objective = DrivingConfig {
            max_steps: Some(40),
            weight_decay,
            ..DrivingConfig::default()
        }
        .objective();
        evaluate_task(&evaluator, &objective, parameters.clone())
    };
    let (plain, decayed) = (returns(0.0), returns(0.5));
    for (p, d) in plain.iter().zip(&decayed) {
        assert!((p.episode_return - 0.5 * norm2 - d.episode_return).abs() < 1e-9);
        assert_eq!(d.metrics["weight_penalty"], 0.5 * norm2);
        assert!(!p.metrics.contains_key("weight_penalty"));
        assert_eq!(p.steps, d.steps, "the penalty changed the driving");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_controller_on_z_alone_drives_as_the_full_one_with_zero_h_columns() {
    use coordinator::client::Evaluator;
    let dir = temp("z-alone");
    let bundle = tiny_bundle(&dir.join("bundle"), 3);
    let (latent, hidden) = (bundle.manifest.memory.latent, bundle.manifest.memory.hidden);
    let evaluator = DrivingEvaluator::new(bundle.clone());
    let objective = DrivingConfig {
        max_steps: Some(60),
        ..DrivingConfig::default()
    }
    .objective();
    let drive = |parameters: Vec<f64>| {
        evaluate_task(&evaluator, &objective, parameters)
            .iter()
            .map(|s| (s.steps, s.episode_return))
            .collect::<Vec<_>>()
    };
    // Steer by z, throttle by its bias: W_z rows, then b.
    let z_only: Vec<f64> = (0..3 * latent)
        .map(|i| {
            if i < latent {
                ((i % 5) as f64 - 2.0) * 0.3
            } else {
                0.0
            }
        })
        .chain([0.0, 1.5, -3.0])
        .collect();
    assert_eq!(z_only.len(), bundle.z_only_controller_params());
    let mut full = vec![0.0; bundle.controller_params()];
    for r in 0..3 {
        let at = r * (latent + hidden);
        full[at..at + latent].copy_from_slice(&z_only[r * latent..(r + 1) * latent]);
    }
    full[3 * (latent + hidden)..].copy_from_slice(&z_only[3 * latent..]);
    let on_z = drive(z_only);
    assert_eq!(on_z, drive(full.clone()));
    // The same controller reading M's state as well drives otherwise.
    for r in 0..3 {
        let at = r * (latent + hidden) + latent;
        full[at..at + hidden].fill(0.5);
    }
    assert_ne!(drive(full), on_z);
    // Any other length is refused, with both lengths named.
    let run = welcome("z-alone", &objective, bundle.z_only_controller_params() + 1);
    let e = evaluator.prepare(&run).unwrap_err().to_string();
    assert!(e.contains("on z alone"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn evaluation_tables_are_computed_from_the_episodes() {
    // A scripted controller: W = 0 and a bias for gentle throttle, straight wheels. Its action
    // is the same every step, so the benchmark's outcomes can be driven independently.
    let dir = temp("evaluate");
    let bundle = tiny_bundle(&dir.join("bundle"), 1);
    let mut params = vec![0.0f32; bundle.controller_params()];
    let n = params.len();
    params[n - 2] = 0.0; // throttle = sigmoid(0) = 0.5
    params[n - 1] = -3.0; // brake = sigmoid(-3) = 0.047
    let action = model::controller::squash([params[n - 3], params[n - 2], params[n - 1]]);
    let opts = EvaluationOptions {
        tasks: vec![Task::Straight],
        conditions: vec![Condition::NewTown],
        batch: 25,
        threads: 2,
        ..EvaluationOptions::default()
    };
    let agent = Agent::Controller {
        bundle: bundle.clone(),
        params: params.clone(),
    };
    let eval = evaluate::evaluate(&agent, &opts, |_, _| {}).unwrap();
    let mut env = Env::new(EnvConfig {
        town: Condition::NewTown.town(),
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    let mut successes = 0;
    for ep in benchmark::episodes(Task::Straight, Condition::NewTown) {
        env.set_weather(ep.weather);
        env.reset(ep.spec, ep.seed).unwrap();
        while !env.done() {
            env.step(Action::new(action.steer, action.throttle_brake))
                .unwrap();
        }
        successes += env.summary().unwrap().success as usize;
    }
    let r = &eval.results[0];
    assert_eq!(r.all.episodes, 100);
    assert_eq!(
        r.all.successes, successes,
        "the table must count the episodes as driven"
    );
    assert_eq!(
        eval.episodes.iter().filter(|e| e.summary.success).count(),
        successes
    );
    assert!(eval.paper_table().contains(&format!(
        "| new-town | 92 | 97 | 74 | 98 | {} ({successes}/100) |",
        successes
    )));
    eval.write(&dir.join("report")).unwrap();
    assert!(
        dir.join("report/results.md").exists()
            && dir.join("report/birdseye_straight_new-town.png").exists()
    );
    // A stress test changes only what the camera sees: this controller ignores it, so every
    // episode ends as before.
    let stressed = EvaluationOptions {
        camera_height_jitter: 0.2,
        material_jitter: 0.5,
        ..opts.clone()
    };
    assert!(stressed.stressed() && !opts.stressed());
    let again = evaluate::evaluate(&agent, &stressed, |_, _| {}).unwrap();
    let summaries = |e: &evaluate::Evaluation| -> Vec<String> {
        e.episodes
            .iter()
            .map(|x| serde_json::to_string(&x.summary).unwrap())
            .collect()
    };
    assert_eq!(summaries(&again), summaries(&eval));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A spread evaluation's parts: a tiny bundle, Straight in the new weathers (50 episodes) in
/// tasks of 5, and a service on a free port serving that bundle.
fn spread_case(name: &str) -> (PathBuf, Arc<Bundle>, EvaluationOptions, ServiceConfig) {
    let dir = temp(name);
    let bundle_dir = dir.join("bundle");
    let bundle = tiny_bundle(&bundle_dir, 2);
    let opts = EvaluationOptions {
        tasks: vec![Task::Straight],
        conditions: vec![Condition::NewWeather],
        batch: 5,
        threads: 2,
        ..EvaluationOptions::default()
    };
    let service = ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        bundle: Some(bundle_dir),
        ..ServiceConfig::default()
    };
    (dir, bundle, opts, service)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn evaluation_spread_over_workers_matches_the_local_one() {
    spread_matches_local("spread", None).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_governed_evaluation_spread_over_workers_matches_the_local_one() {
    spread_matches_local("spread-governed", Some(10.0)).await;
}

/// Drives the same episodes here and over two workers in this process, with `governor_kmh`.
async fn spread_matches_local(name: &str, governor_kmh: Option<f32>) {
    let (dir, bundle, opts, mut service) = spread_case(name);
    let opts = EvaluationOptions {
        governor_kmh,
        ..opts
    };
    // A controller that reads the latent and the LSTM state, so batching across episodes counts.
    let n = bundle.controller_params();
    let mut params: Vec<f32> = (0..n).map(|i| 0.3 * (i as f32 * 0.37).sin()).collect();
    params[n - 2] = 0.5;
    params[n - 1] = -3.0;
    let agent = Agent::Controller {
        bundle: bundle.clone(),
        params: params.clone(),
    };
    let here = evaluate::evaluate(&agent, &opts, |_, _| {}).unwrap();
    // With a token, which the workers in this process must carry too.
    service.token = Some("evaluation-secret".into());
    let mut seen = Vec::new();
    let spread =
        evaluate::distributed::evaluate_over_workers(&agent, &opts, service, 2, |d, all| {
            seen.push((d, all))
        })
        .await
        .unwrap();
    assert_eq!(seen.last(), Some(&(50, 50)));
    let json = |e: &evaluate::Evaluation| serde_json::to_string(e).unwrap();
    assert!(
        json(&spread) == json(&here),
        "the workers' tables must be the ones driven here"
    );
    let paths = |e: &evaluate::Evaluation| -> Vec<_> {
        e.episodes.iter().map(|r| r.trajectory.clone()).collect()
    };
    assert_eq!(paths(&spread), paths(&here));
    assert!(here.episodes.iter().any(|r| r.trajectory.len() > 10));
    assert_eq!(spread.governor_kmh, governor_kmh);
    if let Some(limit) = governor_kmh {
        // The workers drove the governed agent: no episode went faster than the limit allows.
        let top = here
            .episodes
            .iter()
            .map(|r| top_speed_kmh(&r.trajectory))
            .fold(0.0, f32::max);
        assert!(
            top > limit - 3.0 && top < limit + 2.0,
            "top speed {top} km/h"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_spread_evaluation_whose_local_workers_fail_says_why_instead_of_waiting() {
    let (dir, bundle, opts, service) = spread_case("spread-fails");
    // A controller for another bundle: the workers refuse the run's dimension.
    let params = vec![0.0f32; bundle.controller_params() + 1];
    let agent = Agent::Controller { bundle, params };
    let e = evaluate::distributed::evaluate_over_workers(&agent, &opts, service, 1, |_, _| {})
        .await
        .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("local evaluation worker") && msg.contains("controllers of"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_traced_episode_is_the_one_evaluated_and_its_twin_is_only_seen() {
    use sim::Weather;
    use worker::lab::trace::{TraceOptions, select_episodes, summary_table, trace};
    let dir = temp("trace");
    let bundle = tiny_bundle(&dir.join("bundle"), 2);
    let params = steering_controller(bundle.controller_params());
    let episodes = select_episodes(
        Task::Straight,
        Condition::NewTown,
        Some(Weather::CLEAR_SUNSET),
        &[3, 13],
    )
    .unwrap();
    assert_eq!(episodes.iter().map(|e| e.pose).collect::<Vec<_>>(), [3, 13]);
    let plans: Vec<worker::EpisodePlan> = episodes
        .iter()
        .map(|e| worker::EpisodePlan {
            town: e.condition.town(),
            weather: e.weather,
            spec: e.spec,
            seed: e.seed,
            town_variant: 0,
        })
        .collect();
    let refs = vec![params.as_slice(); plans.len()];
    let evaluated = worker::driving::rollout::drive(
        &bundle,
        &refs,
        &plans,
        worker::driving::rollout::DriveOptions::benchmark(),
        &[],
    )
    .unwrap();
    let vae = model::Vae::load(&bundle.dir).unwrap();
    let target = model::train_vae::VaeTarget::Segmentation;
    let seen_at_noon = TraceOptions {
        twin: Some(Weather::CLEAR_NOON),
        drawing: Some((&vae, target)),
        picture_every: 25,
        governor_kmh: None,
    };
    for (e, driven) in episodes.iter().zip(&evaluated) {
        let t = trace(&bundle, &params, e, &seen_at_noon).unwrap();
        // Drawing, scoring and the twin view change nothing of the episode.
        assert_eq!(t.summary, driven.summary, "pose {}", e.pose);
        assert_eq!(t.steps.len() as u32, t.summary.steps);
        let positions: Vec<(f32, f32)> = t.steps.iter().map(|s| (s.x, s.y)).collect();
        let driven_positions: Vec<(f32, f32)> = driven.trajectory[..positions.len()]
            .iter()
            .map(|p| (p.x, p.y))
            .collect();
        assert_eq!(positions, driven_positions);
        // The noon light moves z and, through it, C's steer somewhere along the way.
        assert!(t.steps.iter().all(|s| s.twin_z_rms.unwrap() >= 0.0));
        assert!(t.steps.iter().any(|s| s.twin_z_rms.unwrap() > 0.0));
        assert!(t.steps.iter().any(|s| s.twin_steer.unwrap() != s.steer));
        for s in &t.steps {
            for share in [
                s.road_iou,
                s.twin_road_iou,
                s.marking_iou,
                s.twin_marking_iou,
            ]
            .into_iter()
            .map(Option::unwrap)
            .chain(s.pavement_as_road)
            .chain(s.twin_pavement_as_road)
            {
                assert!((0.0..=1.0).contains(&share), "a score of {share}");
            }
            assert_eq!(
                s.pavement_as_road.is_some(),
                s.twin_pavement_as_road.is_some()
            );
        }
        // Seen in its own light, the twin is the frame: the same z, the same steer.
        let own = TraceOptions {
            twin: Some(Weather::CLEAR_SUNSET),
            drawing: None,
            picture_every: 0,
            governor_kmh: None,
        };
        let same = trace(&bundle, &params, e, &own).unwrap();
        assert!(
            same.steps
                .iter()
                .all(|s| s.twin_steer == Some(s.steer) && s.twin_z_rms == Some(0.0))
        );
        // Files: a CSV row per step, the stretches, and a strip of 5 rows of 64 px tiles.
        let out = dir.join(t.dir_name());
        t.write(&out, 20).unwrap();
        let csv = std::fs::read_to_string(out.join("trace.csv")).unwrap();
        assert_eq!(csv.lines().count(), t.steps.len() + 1);
        let strip = image_size(&out.join("strip.png"));
        let columns = t.steps.len().div_ceil(25) as u32;
        assert_eq!(strip, (columns * 66 + 2, 5 * 66 + 2));
        let table = summary_table(std::slice::from_ref(&t));
        assert!(table.contains(&t.dir_name()), "{table}");
    }
    let bad_weather = select_episodes(
        Task::Straight,
        Condition::NewWeather,
        Some(Weather::CLEAR_NOON),
        &[],
    )
    .unwrap_err()
    .to_string();
    assert!(
        bad_weather.contains("is driven in WetCloudyNoon, SoftRainSunset"),
        "{bad_weather}"
    );
    let bad_pose = select_episodes(Task::Straight, Condition::NewTown, None, &[25])
        .unwrap_err()
        .to_string();
    assert!(bad_pose.contains("pose 25 is not one of"), "{bad_pose}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Width and height of a PNG, from its header.
fn image_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    let be = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    assert_eq!(&bytes[1..4], b"PNG");
    (be(16), be(20))
}

/// The fastest the car went between two points of a trajectory, km/h.
fn top_speed_kmh(trajectory: &[sim::geom::Vec2]) -> f32 {
    trajectory
        .windows(2)
        .map(|w| w[0].distance(w[1]) / sim::vehicle::DT * 3.6)
        .fold(0.0, f32::max)
}

#[test]
fn a_governor_holds_the_car_at_its_limit_in_a_rollout_and_in_a_trace() {
    use worker::lab::trace::{TraceOptions, select_episodes, trace};
    let limit = 12.0;
    let free = DrivingConfig {
        max_steps: Some(150),
        ..DrivingConfig::default()
    };
    let dir = temp("governor");
    let bundle = tiny_bundle(&dir.join("bundle"), 2);
    let params = steering_controller(bundle.controller_params());
    let plans: Vec<_> = (0..3).map(|s| free.episode(s)).collect();
    let refs = vec![params.as_slice(); plans.len()];
    let tops = |governor_kmh| {
        let opts = worker::driving::rollout::DriveOptions {
            governor_kmh,
            ..free.drive_options()
        };
        worker::driving::rollout::drive(&bundle, &refs, &plans, opts, &[])
            .unwrap()
            .iter()
            .map(|d| top_speed_kmh(&d.trajectory))
            .collect::<Vec<_>>()
    };
    let (without, with) = (tops(None), tops(Some(limit)));
    // One step of full throttle adds about 1 km/h at 10 Hz.
    assert!(
        without.iter().all(|&v| v > limit + 3.0),
        "ungoverned top speeds {without:?}"
    );
    assert!(
        with.iter().all(|&v| v > limit - 3.0 && v < limit + 2.0),
        "governed top speeds {with:?} against {limit} km/h"
    );
    // A trace drives the agent as the benchmark does: with the governor, under it.
    let episode = select_episodes(Task::Straight, Condition::Training, None, &[0]).unwrap()[0];
    let opts = TraceOptions {
        twin: None,
        drawing: None,
        picture_every: 0,
        governor_kmh: Some(limit),
    };
    let traced_top = |opts: &TraceOptions| {
        let t = trace(&bundle, &params, &episode, opts).unwrap();
        t.steps.iter().map(|s| s.speed_kmh).fold(0.0, f32::max)
    };
    let (with, without) = (
        traced_top(&opts),
        traced_top(&TraceOptions {
            governor_kmh: None,
            ..opts
        }),
    );
    assert!(
        without > limit + 3.0 && with > limit - 3.0 && with < limit + 2.0,
        "traced top speeds {with} governed, {without} free, against {limit} km/h"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
