//! Data collection (paper Algorithm 1, step 1): the simulator's expert driver, with its noise
//! injection, drives random routes in the training town under the training weathers. Every
//! step records the camera frame, the action applied after it, the measurements, the episode,
//! the frame's semantic segmentation (a target V can be trained to draw), the planner's command
//! and the expert's own action before its noise (what imitation learns from, as CIL's data).

use std::path::Path;

use anyhow::{Context, Result, ensure};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::traffic::TrafficConfig;
use sim::{Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig, TownId, Weather};

use crate::dataset::{DatasetWriter, KIND_FRAMES, MEASUREMENTS, Value, frame_arrays};

#[derive(Clone, Debug)]
pub struct CollectOptions {
    pub town: TownId,
    /// Weathers used in turn, one per episode.
    pub weathers: Vec<Weather>,
    /// Frames to record (10 per simulated second: 5 hours = 180,000).
    pub frames: usize,
    pub image_size: usize,
    pub shard_rows: usize,
    pub traffic: TrafficConfig,
    pub noise: NoiseConfig,
    /// Each episode's material colour gains ([`EnvConfig::material_jitter`]; 0: off).
    pub material_jitter: f32,
    /// How far, at most, each episode draws the pavement's colour towards the asphalt's
    /// ([`EnvConfig::pavement_blend`]; 0: off).
    pub pavement_blend: f32,
    pub seed: u64,
}

impl Default for CollectOptions {
    /// Town01, the four training weathers, the paper's 5 hours at 128x128, CoRL2017's dynamic
    /// traffic of Town01 (20 cars, 50 pedestrians), CARLA-style noise injection.
    fn default() -> Self {
        Self {
            town: TownId::Town01,
            weathers: Weather::TRAIN.to_vec(),
            frames: frames_for_hours(5.0),
            image_size: 128,
            shard_rows: 1000,
            traffic: TrafficConfig {
                vehicles: 20,
                pedestrians: 50,
            },
            noise: NoiseConfig::DATA,
            material_jitter: 0.0,
            pavement_blend: 0.0,
            seed: 0,
        }
    }
}

/// Frames in `hours` of simulated driving at the simulator's 10 Hz.
pub fn frames_for_hours(hours: f64) -> usize {
    (hours * 3600.0 / sim::vehicle::DT as f64).round() as usize
}

/// Summary of a collection run.
#[derive(Clone, Debug)]
pub struct CollectReport {
    pub frames: usize,
    pub episodes: usize,
    pub shards: usize,
}

/// Drives the expert until `opts.frames` frames are recorded into a frame data set at `out`.
pub fn collect(out: &Path, opts: &CollectOptions) -> Result<CollectReport> {
    ensure!(!opts.weathers.is_empty(), "no weather given");
    ensure!(opts.frames > 0, "nothing to collect: 0 frames asked for");
    let camera = sim::CameraConfig::sized(opts.image_size, opts.image_size);
    let env_config = EnvConfig {
        town: opts.town,
        weather: opts.weathers[0],
        camera: Some(camera),
        segmentation: true,
        material_jitter: opts.material_jitter,
        pavement_blend: opts.pavement_blend,
        ..Default::default()
    };
    // Started before anything is written, so that a bad option is reported first.
    let mut env = Env::new(env_config).context("starting the simulator")?;
    let mut attrs = serde_json::json!({
        "image_size": opts.image_size,
        "town": opts.town.to_string(),
        "weathers": opts.weathers.iter().map(|w| w.id()).collect::<Vec<_>>(),
        "hz": 1.0 / sim::vehicle::DT,
        "measurements": MEASUREMENTS,
        "actions": ["steer", "throttle_brake"],
        "commands": sim::Command::ALL.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "noise": opts.noise,
        "material_jitter": opts.material_jitter,
        "traffic": { "vehicles": opts.traffic.vehicles, "pedestrians": opts.traffic.pedestrians },
        "seed": opts.seed,
    });
    // Named only when on, so that the data sets of before it read as they did.
    if opts.pavement_blend > 0.0 {
        attrs["pavement_blend"] = opts.pavement_blend.into();
    }
    let mut writer = DatasetWriter::create(
        out,
        KIND_FRAMES,
        frame_arrays(opts.image_size),
        opts.shard_rows,
        attrs,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let pb = crate::progress::bar(opts.frames as u64, "collect", "frames");
    let mut episode = 0u32;
    while writer.rows() < opts.frames {
        let weather = opts.weathers[episode as usize % opts.weathers.len()];
        let ep_seed = rng.random::<u64>();
        env.set_weather(weather);
        let spawns = env.town().spawn_points().len();
        ensure!(spawns >= 2, "{} has fewer than 2 spawn points", opts.town);
        // Random start and goal; some pairs have no route, so draw again (bounded).
        let mut started = false;
        for _ in 0..100 {
            let (start, goal) = (rng.random_range(0..spawns), rng.random_range(0..spawns));
            if start != goal
                && env
                    .reset(
                        EpisodeSpec {
                            start,
                            goal,
                            traffic: opts.traffic,
                        },
                        ep_seed,
                    )
                    .is_ok()
            {
                started = true;
                break;
            }
        }
        ensure!(
            started,
            "found no drivable start/goal pair in {} after 100 draws",
            opts.town
        );
        let mut expert = Expert::new(opts.noise, ep_seed);
        while !env.done() && writer.rows() < opts.frames {
            let m = *env.measurements().context("episode not running")?;
            let act = expert.act(&env);
            let (action, clean) = (act.applied, act.clean);
            let collision = m.collision.map_or(0.0, |c| c.intensity);
            let meas = [
                m.speed_kmh,
                m.distance_to_goal_km,
                m.offroad,
                m.otherlane,
                collision,
            ];
            writer.push(&[
                Value::U8(&env.frame().rgb),
                Value::F32(&[action.steer, action.throttle_brake]),
                Value::F32(&meas),
                Value::U32(&[episode]),
                Value::U8(&[weather.id()]),
                Value::U8(
                    &env.segmentation()
                        .context("no segmentation camera")?
                        .classes,
                ),
                Value::U8(&[m.command.index() as u8]),
                Value::F32(&[clean.steer, clean.throttle_brake]),
            ])?;
            pb.inc(1);
            env.step(action).context("stepping the simulator")?;
        }
        episode += 1;
    }
    pb.finish_and_clear();
    let manifest = writer.finish()?;
    tracing::info!(
        "collected {} frames in {episode} episodes into {}",
        manifest.rows(),
        out.display()
    );
    Ok(CollectReport {
        frames: manifest.rows(),
        episodes: episode as usize,
        shards: manifest.shards.len(),
    })
}
