//! The modular pipeline (MP with perfect perception) driven by the same benchmark harness as
//! C: its episodes are the ones a pilot drives on its own, however they are batched, and it
//! reaches the goals of Town01's Straight poses.

use modular::{Pilot, PilotSettings};
use sim::benchmark::{self, Condition, Task};
use sim::{Env, EnvConfig};
use worker::driving::agent::{Agent, MP_PERFECT};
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
