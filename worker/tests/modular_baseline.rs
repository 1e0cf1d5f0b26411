//! The modular pipeline (MP with perfect perception) driven by the same benchmark harness as
//! C: its episodes are the ones a pilot drives on its own, however they are batched and
//! whether here or over workers, and it reaches the goals of Town01's Straight poses.
mod common;

use modular::{Pilot, PilotSettings};
use sim::benchmark::{self, Condition, Task};
use sim::{Env, EnvConfig};
use worker::driving::agent::{Agent, MP_PERFECT};
use worker::evaluate::distributed::evaluate_over_workers;
use worker::evaluate::{self, Evaluation, EvaluationOptions};

fn summaries(e: &Evaluation) -> Vec<String> {
    e.episodes
        .iter()
        .map(|x| serde_json::to_string(&x.summary).unwrap())
        .collect()
}

#[test]
fn the_modular_pipeline_drives_town01_through_the_harness_as_it_drives_alone() {
    let agent = Agent::Modular(PilotSettings::default());
    let opts = EvaluationOptions {
        tasks: vec![Task::Straight],
        conditions: vec![Condition::Training],
        batch: 25,
        threads: 2,
        ..EvaluationOptions::default()
    };
    let eval = evaluate::evaluate(&agent, &opts, |_, _| {}).unwrap();
    assert_eq!(eval.approach, MP_PERFECT);
    let r = &eval.results[0];
    assert_eq!(r.all.episodes, 100);
    assert!(
        r.all.successes >= 95,
        "MP reaches {} of 100 Straight goals in Town01",
        r.all.successes
    );

    // Batched otherwise, the same episodes.
    let rebatched = EvaluationOptions {
        batch: 7,
        threads: 1,
        ..opts.clone()
    };
    let again = evaluate::evaluate(&agent, &rebatched, |_, _| {}).unwrap();
    assert_eq!(summaries(&again), summaries(&eval));

    // And one of them driven by a pilot of its own, outside the harness.
    let ep = &benchmark::episodes(Task::Straight, Condition::Training)[30];
    let (camera, segmentation) = agent.camera();
    let mut env = Env::new(EnvConfig {
        town: ep.condition.town(),
        weather: ep.weather,
        camera: Some(camera.clone()),
        segmentation,
        end_on_collision: false,
        ..EnvConfig::default()
    })
    .unwrap();
    env.reset(ep.spec, ep.seed).unwrap();
    let mut pilot = Pilot::new(PilotSettings::default(), &camera);
    while !env.done() {
        let a = pilot.act(env.segmentation().unwrap(), env.measurements().unwrap());
        env.step(a).unwrap();
    }
    let alone = serde_json::to_string(&env.summary().unwrap()).unwrap();
    let record = eval
        .episodes
        .iter()
        .find(|e| e.episode.weather == ep.weather && e.episode.pose == ep.pose)
        .unwrap();
    assert_eq!(serde_json::to_string(&record.summary).unwrap(), alone);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_modular_pipeline_over_workers_that_hold_no_bundle_drives_as_here() {
    let agent = Agent::Modular(PilotSettings::default());
    let opts = EvaluationOptions {
        tasks: vec![Task::OneTurn],
        conditions: vec![Condition::NewWeather],
        batch: 5,
        threads: 2,
        ..EvaluationOptions::default()
    };
    let here = evaluate::evaluate(&agent, &opts, |_, _| {}).unwrap();
    let service = coordinator::ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        ..coordinator::ServiceConfig::default()
    };
    let spread = evaluate_over_workers(&agent, &opts, service, 2, |_, _| {})
        .await
        .unwrap();
    let json = |e: &Evaluation| serde_json::to_string(e).unwrap();
    assert!(
        json(&spread) == json(&here),
        "the workers drove other episodes"
    );
    assert_eq!(spread.approach, MP_PERFECT);
    let paths =
        |e: &Evaluation| -> Vec<_> { e.episodes.iter().map(|r| r.trajectory.clone()).collect() };
    assert_eq!(paths(&spread), paths(&here));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_without_a_bundle_refuses_a_controllers_run_and_says_why() {
    use coordinator::client::{ConnectOptions, WorkerOptions, fetch_bundle, run_worker};
    let dir = common::temp("mp-no-bundle");
    let bundle = common::tiny_bundle(&dir.join("bundle"), 1);
    let params = vec![0.0; bundle.controller_params()];
    let agent = Agent::Controller { bundle, params };
    let opts = EvaluationOptions {
        tasks: vec![Task::Straight],
        conditions: vec![Condition::NewWeather],
        ..EvaluationOptions::default()
    };
    // Served without its bundle: a worker finds none to fetch, and refuses the run.
    let batch = evaluate::distributed::batch("no-bundle", &agent, &opts).unwrap();
    let service = coordinator::ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        ..coordinator::ServiceConfig::default()
    };
    let coord = coordinator::Coordinator::start_batch(batch, service)
        .await
        .unwrap();
    let connect = ConnectOptions::new(coord.url());
    assert_eq!(
        fetch_bundle(&connect, &dir.join("cache")).await.unwrap(),
        None
    );
    let mut w = WorkerOptions::new(connect, "bare");
    w.max_attempts = Some(1);
    let evaluator = std::sync::Arc::new(worker::DrivingEvaluator::without_bundle());
    let e = run_worker(w, evaluator).await.unwrap_err();
    assert!(format!("{e:#}").contains("holds none"), "{e:#}");
    let _ = coord.shutdown("done").await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_modular_pipeline_on_vs_drawing_is_named_mp_and_drives_the_same_however_batched() {
    use model::Vae;
    use model::train_vae::VaeTarget;
    use std::sync::Arc;
    let agent = Agent::ModularOnV {
        vae: Arc::new(Vae::new(&common::TINY_VAE, 3).unwrap()),
        target: VaeTarget::Road,
        settings: PilotSettings::default(),
    };
    assert_eq!(agent.camera().0.width, 64);
    let opts = EvaluationOptions {
        tasks: vec![Task::Straight],
        conditions: vec![Condition::NewWeather],
        batch: 25,
        threads: 2,
        ..EvaluationOptions::default()
    };
    let eval = evaluate::evaluate(&agent, &opts, |_, _| {}).unwrap();
    assert_eq!(eval.approach, worker::driving::agent::MP);
    let rebatched = EvaluationOptions {
        batch: 6,
        threads: 1,
        ..opts.clone()
    };
    let again = evaluate::evaluate(&agent, &rebatched, |_, _| {}).unwrap();
    assert_eq!(summaries(&again), summaries(&eval));
}
