//! Simulator speed on one core: environment steps per second with the 128x128 camera (render +
//! physics + measurements), and frames per second of the renderer alone at three sizes.
//! Prints one `name value` line per figure.

use sim::{
    Action, CameraConfig, Env, EnvConfig, EpisodeSpec, Expert, Frame, NoiseConfig, Renderer, Task,
    Town, TownId, Weather,
};
use std::time::Instant;

/// Runs `f` repeatedly for about `secs` seconds (after a short warm-up); returns calls per second.
fn rate(secs: f64, mut f: impl FnMut()) -> f64 {
    for _ in 0..20 {
        f();
    }
    let t = Instant::now();
    let mut n = 0u64;
    while t.elapsed().as_secs_f64() < secs {
        for _ in 0..10 {
            f();
        }
        n += 10;
    }
    n as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let secs: f64 = std::env::var("SIM_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    let town = Town::get(TownId::Town01);
    let look = Weather::CLEAR_NOON.look();
    for size in [64, 128, 256] {
        let mut r = Renderer::new(&CameraConfig::sized(size, size)).unwrap();
        let mut frame = Frame::new(size, size);
        let sps = town.spawn_points();
        let mut k = 0;
        let fps = rate(secs, || {
            k = (k + 1) % sps.len();
            r.render(&town, &look, sps[k].pose, &[], k as u64, &mut frame, None);
        });
        println!("sim_render_fps_{size} {fps:.0}");
    }

    // Whole environment steps: the expert drives the Straight poses in a training weather.
    let mut env = Env::new(EnvConfig {
        weather: Weather::WET_NOON,
        ..EnvConfig::default()
    })
    .unwrap();
    let poses = sim::benchmark::poses(TownId::Town01, Task::Straight);
    let mut expert = Expert::new(NoiseConfig::OFF, 0);
    let mut next = 0;
    // Only `step` is timed (render + physics + measurements); the expert decides outside it.
    let start_episode = |env: &mut Env, next: &mut usize| {
        let (start, goal) = poses[*next % poses.len()];
        *next += 1;
        env.reset(
            EpisodeSpec {
                start,
                goal,
                traffic: Default::default(),
            },
            *next as u64,
        )
        .unwrap();
    };
    start_episode(&mut env, &mut next);
    let t = Instant::now();
    let (mut steps, mut inside) = (0u64, 0.0f64);
    while t.elapsed().as_secs_f64() < secs {
        if env.done() {
            start_episode(&mut env, &mut next);
        }
        let a: Action = expert.act(&env).applied;
        let s = Instant::now();
        env.step(a).unwrap();
        inside += s.elapsed().as_secs_f64();
        steps += 1;
    }
    println!("sim_env_steps_per_s_128 {:.0}", steps as f64 / inside);
}
