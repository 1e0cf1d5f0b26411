//! Drives the modular pipeline with perfect perception on one town's poses of one task, and
//! prints each episode's ending: `cargo run --release -p modular --example drive [TASK] [TOWN]`.
//! SIDE=64 sees through a 64x64 camera instead of 128x128; PILOT='{...}' overrides settings;
//! TRACE=k prints episode k step by step and VIEW=k:step its view from above at that step.

use modular::{Pilot, PilotSettings};
use sim::{CameraConfig, Env, EnvConfig, EpisodeSpec, Task, TownId, Weather};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = match args.get(1).map(String::as_str) {
        Some("one-turn") => Task::OneTurn,
        Some("navigation") => Task::Navigation,
        Some("dynamic") => Task::NavigationDynamic,
        _ => Task::Straight,
    };
    let town = match args.get(2).map(String::as_str) {
        Some("town02") => TownId::Town02,
        _ => TownId::Town01,
    };
    let side: usize = std::env::var("SIDE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(128);
    let cam = CameraConfig::sized(side, side);
    let mut ok = 0;
    let poses = sim::benchmark::poses(town, task);
    for (k, &(start, goal)) in poses.iter().enumerate() {
        let mut env = Env::new(EnvConfig {
            town,
            weather: Weather::TRAIN[k % 4],
            camera: Some(cam.clone()),
            segmentation: true,
            ..EnvConfig::default()
        })
        .unwrap();
        env.reset(
            EpisodeSpec {
                start,
                goal,
                traffic: task.traffic(town),
            },
            k as u64,
        )
        .unwrap();
        let settings: PilotSettings = std::env::var("PILOT")
            .map(|j| serde_json::from_str(&j).unwrap())
            .unwrap_or_default();
        let mut pilot = Pilot::new(settings, &cam);
        let mut offsets = Vec::new();
        while !env.done() {
            let m = *env.measurements().unwrap();
            offsets.push(m.lane_offset_m);
            if std::env::var("VIEW").ok() == Some(format!("{k}:{}", m.step)) {
                let view = modular::Projection::new(&cam).view(env.segmentation().unwrap());
                for i in (0..modular::BirdsEye::ROWS).rev().step_by(2) {
                    let row: String = view
                        .row(i)
                        .iter()
                        .step_by(2)
                        .map(|c| match c {
                            modular::birdseye::Cell::Unseen => ' ',
                            modular::birdseye::Cell::Road => '.',
                            modular::birdseye::Cell::Off => '#',
                            modular::birdseye::Cell::Obstacle => 'X',
                        })
                        .collect();
                    eprintln!("{:5.1} {row}", modular::BirdsEye::centre(i, 0).0);
                }
            }
            let a = pilot.act(env.segmentation().unwrap(), &m);
            if std::env::var("TRACE").ok() == Some(k.to_string()) {
                let l = pilot.lane();
                eprintln!(
                    "  {:4} {:12} off {:6.2} est {:6.2} {:?} rows {:2} w {:4.1} r {:?} l {:?} turn {} steer {:5.2} v {:4.1}",
                    m.step,
                    m.command.name(),
                    m.lane_offset_m,
                    l.map_or(f32::NAN, |l| l.offset_m()),
                    l.map(|l| l.coefficients),
                    l.map_or(0, |l| l.rows),
                    l.map_or(0.0, |l| l.road_width_m),
                    l.and_then(|l| l.right_opening).map(|o| (o.near, o.far)),
                    l.and_then(|l| l.left_opening).map(|o| (o.near, o.far)),
                    pilot.manoeuvring(),
                    a.steer,
                    m.speed_kmh
                );
            }
            env.step(a).unwrap();
        }
        let s = env.summary().unwrap();
        ok += s.success as usize;
        println!(
            "{k:2} {start:3}->{goal:3} {:?} steps {} km {:.2}/{:.2} offroad {} otherlane {} coll {} mean|off| {:.2}",
            s.outcome,
            s.steps,
            s.km_driven,
            s.route_km,
            s.offroad_infractions,
            s.otherlane_infractions,
            s.collisions(),
            s.mean_lane_offset_m
        );
    }
    println!("success {ok}/{}", poses.len());
}
