//! `sim`: look at the simulator: render frames, draw maps, drive the expert, run the benchmark.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use sim::benchmark::{self, ConditionResult};
use sim::{
    CameraConfig, Condition, Env, EnvConfig, Expert, Frame, NoiseConfig, Renderer, SegFrame, Task,
    Town, TownId, Weather, picture,
};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "sim",
    about = "The embedded driving simulator: render frames, draw maps, drive the expert, run the CoRL2017 benchmark.",
    after_help = "Weathers are CARLA preset ids (0-14) or names: training 1 ClearNoon, 3 WetNoon, 6 HardRainNoon, 8 ClearSunset; test 4 WetCloudyNoon, 14 SoftRainSunset.\nTasks: straight, one-turn, navigation, navigation-dynamic. Conditions: training, new-weather, new-town, new-town-weather."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render the front camera at a spawn point to a PNG.
    Render {
        #[arg(long, default_value = "Town01")]
        town: TownId,
        #[arg(long, default_value = "ClearNoon")]
        weather: Weather,
        #[arg(long, default_value_t = 0)]
        spawn: usize,
        /// Draw restyled copy K of the town (other widths and markings; 0: the town itself).
        #[arg(long, value_name = "K", default_value_t = 0)]
        copy: u32,
        #[arg(long, default_value_t = 128)]
        width: usize,
        #[arg(long, default_value_t = 128)]
        height: usize,
        /// Write the semantic-segmentation camera instead (CARLA-like palette).
        #[arg(long)]
        segmentation: bool,
        #[arg(long, short, default_value = "frame.png")]
        out: PathBuf,
    },
    /// Draw a bird's-eye map of a town with its spawn points.
    Map {
        #[arg(long, default_value = "Town01")]
        town: TownId,
        /// Metres per pixel.
        #[arg(long, default_value_t = 0.5)]
        scale: f32,
        /// Draw restyled copy K of the town (other widths and markings; 0: the town itself).
        #[arg(long, value_name = "K", default_value_t = 0)]
        copy: u32,
        #[arg(long, short, default_value = "map.png")]
        out: PathBuf,
    },
    /// Drive the expert on one benchmark episode; write a GIF of the camera and a bird's-eye PNG.
    Drive {
        #[arg(long, default_value = "straight")]
        task: Task,
        #[arg(long, default_value = "training")]
        condition: Condition,
        /// Weather (default: the condition's first).
        #[arg(long)]
        weather: Option<Weather>,
        /// Pose index within the task, 0-24.
        #[arg(long, default_value_t = 0)]
        pose: usize,
        /// Inject the data-collection steering noise.
        #[arg(long)]
        noise: bool,
        #[arg(long, default_value_t = 128)]
        size: usize,
        /// Keep every n-th frame in the GIF (it plays at 10 / n frames per second of driving).
        #[arg(long, default_value_t = 2)]
        frame_stride: usize,
        /// Upscale the GIF's frames by this factor.
        #[arg(long, default_value_t = 2)]
        gif_scale: u32,
        #[arg(long, default_value = "episode.gif")]
        gif: PathBuf,
        #[arg(long, default_value = "episode_map.png")]
        birdseye: PathBuf,
    },
    /// Run the expert over a whole benchmark condition and print CARLA's results table.
    Benchmark {
        #[arg(long, default_value = "straight")]
        task: Task,
        /// One condition, or all four when left out.
        #[arg(long)]
        condition: Option<Condition>,
        /// Render the camera too (slower; the expert does not look at it).
        #[arg(long)]
        camera: bool,
        /// Write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Render {
            town,
            weather,
            spawn,
            copy,
            width,
            height,
            segmentation,
            out,
        } => {
            let town = Town::variant(town, copy);
            let pose = town.spawn_point(spawn)?.pose;
            let mut renderer = Renderer::new(&CameraConfig::sized(width, height))?;
            let mut frame = Frame::new(width, height);
            let mut seg = SegFrame::new(width, height);
            renderer.render(
                &town,
                &weather.look(),
                pose,
                &[],
                0,
                &mut frame,
                Some(&mut seg),
            );
            let img = if segmentation { seg.to_rgb() } else { frame };
            picture::save_png(&img, &out)?;
            println!("wrote {}", out.display());
        }
        Command::Map {
            town,
            scale,
            copy,
            out,
        } => {
            let town = Town::variant(town, copy);
            let mut map = picture::BirdsEye::new(&town, scale);
            for sp in town.spawn_points() {
                map.dot(sp.pose.position, [255, 40, 40], 3);
            }
            map.save(&out).context("drawing the map")?;
            println!(
                "wrote {} ({} spawn points)",
                out.display(),
                town.spawn_points().len()
            );
        }
        Command::Drive {
            task,
            condition,
            weather,
            pose,
            noise,
            size,
            frame_stride,
            gif_scale,
            gif,
            birdseye,
        } => {
            let count = benchmark::POSES_PER_TASK;
            let ep = benchmark::episodes(task, condition)
                .into_iter()
                .find(|e| e.pose == pose && weather.is_none_or(|w| w == e.weather))
                .ok_or(sim::SimError::PoseOutOfRange { index: pose, count })?;
            let weather = weather.unwrap_or(ep.weather);
            let mut env = Env::new(EnvConfig {
                town: condition.town(),
                weather,
                camera: Some(CameraConfig::sized(size, size)),
                ..EnvConfig::default()
            })?;
            env.reset(ep.spec, ep.seed)?;
            let mut expert = Expert::new(
                if noise {
                    NoiseConfig::DATA
                } else {
                    NoiseConfig::OFF
                },
                ep.seed,
            );
            let stride = frame_stride.max(1);
            let mut frames = vec![env.frame().clone()];
            while !env.done() {
                let a = expert.act(&env).applied;
                let step = env.step(a)?;
                if (step.measurements.step as usize).is_multiple_of(stride) {
                    frames.push(env.frame().clone());
                }
            }
            let summary = env.summary().expect("episode ran");
            picture::save_gif(&frames, (10 / stride as u32).max(1), gif_scale, &gif)?;
            let mut map = picture::BirdsEye::new(env.town(), 0.5);
            map.polyline(&env.route().expect("route").path.points, [60, 120, 255], 3);
            map.polyline(env.trajectory(), [255, 60, 40], 1);
            let (start, goal) = (
                env.trajectory()[0],
                env.town().spawn_point(ep.spec.goal)?.pose.position,
            );
            map.dot(start, [40, 220, 40], 7);
            map.dot(goal, [255, 220, 0], 7);
            map.save(&birdseye)?;
            println!(
                "{} {} {} pose {pose}: {:?} after {} steps, return {:.1}, route {:.3} km, driven {:.3} km",
                task.name(),
                condition.name(),
                weather,
                summary.outcome,
                summary.steps,
                summary.return_,
                summary.route_km,
                summary.km_driven
            );
            println!("wrote {} and {}", gif.display(), birdseye.display());
        }
        Command::Benchmark {
            task,
            condition,
            camera,
            json,
        } => {
            let conditions = condition.map_or(Condition::ALL.to_vec(), |c| vec![c]);
            let mut results = Vec::new();
            for c in conditions {
                let r = run_expert(task, c, camera)?;
                println!("{}", r.table());
                results.push(r);
            }
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&results)?)
                    .with_context(|| format!("writing {}", path.display()))?;
                println!("wrote {}", path.display());
            }
        }
    }
    Ok(())
}

fn run_expert(task: Task, condition: Condition, camera: bool) -> Result<ConditionResult> {
    let camera = camera.then(CameraConfig::default);
    let mut env = Env::new(EnvConfig {
        town: condition.town(),
        camera,
        ..EnvConfig::default()
    })?;
    let mut done = Vec::new();
    for ep in benchmark::episodes(task, condition) {
        env.set_weather(ep.weather);
        env.reset(ep.spec, ep.seed)?;
        let mut expert = Expert::new(NoiseConfig::OFF, ep.seed);
        while !env.done() {
            let a = expert.act(&env).applied;
            env.step(a)?;
        }
        done.push((ep, env.summary().expect("episode ran")));
    }
    Ok(ConditionResult::from_episodes(task, condition, &done))
}
