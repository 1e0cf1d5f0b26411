//! Worker throughput: environment steps per second with the frozen V + M and a controller, at
//! the quick preset's sizes and the paper's: one episode (`_b1`), 8 in lockstep (`_b8`), and one
//! lockstep batch per core (no suffix: the worker's figure); the share of a step spent in
//! rendering, physics, V alone and the whole policy (V + M + C); and the time of one generation
//! with 1 and 2 local workers. The encoder spreads a batch over rayon's pool, so even `_b8` uses
//! every core. `_navigation_quick` drives Navigation routes with CoRL2017's traffic and a
//! conditional C that hears the planner's command, and `worker_generation_s_all_tasks_quick_w2`
//! times a generation of the all-tasks evolution. Prints one `name value` line per figure.

use coordinator::client::{ConnectOptions, WorkerOptions, run_worker};
use coordinator::{Coordinator, Direction, Options, RunConfig, ServiceConfig, StopCriteria};
use model::controller::BRANCHES;
use model::{BatchedPolicy, Bundle, MemoryConfig, VaeConfig};
use sim::Task;
use sim::{CameraConfig, Env, EnvConfig, Frame};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use worker::driving::fitness::Routes;
use worker::{DrivingConfig, DrivingEvaluator};

struct Sizes {
    name: &'static str,
    vae: VaeConfig,
    hidden: usize,
}

fn bundle(dir: &Path, s: &Sizes) -> Arc<Bundle> {
    let memory = MemoryConfig {
        latent: s.vae.latent,
        action: 2,
        hidden: s.hidden,
    };
    Bundle::write_untrained(dir, &s.vae, &memory, 1).unwrap();
    Arc::new(Bundle::load(dir).unwrap())
}

/// Small random controllers, so that the cars move and steer.
fn controllers(n: usize, k: usize) -> Vec<Vec<f32>> {
    (0..k)
        .map(|j| {
            (0..n)
                .map(|i| (((i * 7 + j * 13) % 11) as f32 - 5.0) * 0.02)
                .collect()
        })
        .collect()
}

/// Steps `k` episodes in lockstep for `steps` steps; returns steps per second and the seconds
/// spent in env.step (render + physics), V encoding, and the whole policy step. With `profile`,
/// V is also run alone each step to time it (so the rate of that run is not reported).
fn lockstep(b: &Arc<Bundle>, k: usize, steps: usize, profile: bool) -> (f64, f64, f64, f64) {
    lockstep_on(b, &DrivingConfig::default(), 1, k, steps, profile)
}

/// [`lockstep`] on `cfg`'s training episodes, with controllers of `heads` heads that hear
/// their episode's command each step.
fn lockstep_on(
    b: &Arc<Bundle>,
    cfg: &DrivingConfig,
    heads: usize,
    k: usize,
    steps: usize,
    profile: bool,
) -> (f64, f64, f64, f64) {
    let side = b.image_size();
    let params = controllers(heads * b.controller_params(), k);
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut policy = BatchedPolicy::new(b.clone(), &refs).unwrap();
    let mut envs: Vec<Env> = (0..k)
        .map(|i| {
            let plan = cfg.episode(i as u64);
            let mut e = Env::new(EnvConfig {
                weather: plan.weather,
                camera: Some(CameraConfig::sized(side, side)),
                ..EnvConfig::default()
            })
            .unwrap();
            e.reset(plan.spec, plan.seed).unwrap();
            e
        })
        .collect();
    let (mut t_env, mut t_v, mut t_policy) = (0.0, 0.0, 0.0);
    let start = Instant::now();
    for step in 0..steps {
        for (i, e) in envs.iter().enumerate() {
            policy.set_command(
                i,
                e.measurements()
                    .map_or_else(Default::default, |m| m.command),
            );
        }
        let frames: Vec<Option<&Frame>> = envs.iter().map(|e| Some(e.frame())).collect();
        if profile {
            let t = Instant::now();
            let rgb: Vec<&[u8]> = frames.iter().map(|f| f.unwrap().rgb.as_slice()).collect();
            let _ = b.encoder.encode_mean(&rgb).unwrap();
            t_v += t.elapsed().as_secs_f64();
        }
        let t = Instant::now();
        let actions = policy.step_frames(&frames).unwrap();
        t_policy += t.elapsed().as_secs_f64();
        let t = Instant::now();
        for (i, a) in actions.into_iter().enumerate() {
            if envs[i].done() {
                let plan = cfg.episode((step * k + i) as u64 + 1000);
                envs[i].reset(plan.spec, plan.seed).unwrap();
                policy.reset(i);
            } else {
                envs[i].step(a.unwrap().into()).unwrap();
            }
        }
        t_env += t.elapsed().as_secs_f64();
    }
    (
        (steps * k) as f64 / start.elapsed().as_secs_f64(),
        t_env,
        t_v,
        t_policy,
    )
}

/// Physics alone: the same episodes without a camera.
fn physics_seconds(k: usize, steps: usize) -> f64 {
    let cfg = DrivingConfig::default();
    let mut envs: Vec<Env> = (0..k)
        .map(|i| {
            let plan = cfg.episode(i as u64);
            let mut e = Env::new(EnvConfig {
                camera: None,
                ..EnvConfig::default()
            })
            .unwrap();
            e.reset(plan.spec, plan.seed).unwrap();
            e
        })
        .collect();
    let t = Instant::now();
    for step in 0..steps {
        for (i, e) in envs.iter_mut().enumerate() {
            if e.done() {
                let plan = cfg.episode((step * k + i) as u64 + 1000);
                e.reset(plan.spec, plan.seed).unwrap();
            } else {
                e.step(sim::Action::new(0.0, 0.3)).unwrap();
            }
        }
    }
    t.elapsed().as_secs_f64()
}

/// Seconds per generation of an evolution with `workers` local driving workers.
fn generation_seconds(b: Arc<Bundle>, dir: &Path, workers: usize) -> f64 {
    let driving = DrivingConfig {
        max_steps: Some(200),
        ..DrivingConfig::default()
    };
    generation_seconds_of(b, dir, workers, &driving, 1, 16, 4)
}

/// [`generation_seconds`] of `driving`'s evolution of a C of `heads` heads, `population`
/// candidates of `episodes` episodes each.
fn generation_seconds_of(
    b: Arc<Bundle>,
    dir: &Path,
    workers: usize,
    driving: &DrivingConfig,
    heads: usize,
    population: usize,
    episodes: usize,
) -> f64 {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let run = RunConfig {
            run_id: "bench".into(),
            objective: driving.objective(),
            episodes_per_candidate: episodes,
            episode_seed: 1,
            x0: vec![0.0; heads * b.controller_params()],
            sigma0: 0.5,
            cma: Options {
                population: Some(population),
                direction: Direction::Maximize,
                stop: StopCriteria {
                    max_generations: Some(3),
                    ..StopCriteria::default()
                },
                ..Options::default()
            },
            subspace: None,
        };
        let service = ServiceConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            bundle: Some(dir.to_path_buf()),
            ..ServiceConfig::default()
        };
        let coord = Coordinator::start(run, service).await.unwrap();
        let sha = coordinator::service::bundle::hash_path(dir).unwrap();
        let t = Instant::now();
        for i in 0..workers {
            let mut w = WorkerOptions::new(ConnectOptions::new(coord.url()), format!("bench-{i}"));
            w.bundle_sha256 = sha.clone();
            tokio::spawn(run_worker(w, Arc::new(DrivingEvaluator::new(b.clone()))));
        }
        let s = coord.wait().await.unwrap();
        t.elapsed().as_secs_f64() / s.generations as f64
    })
}

fn main() {
    support::malloc::keep_large_blocks();
    let steps: usize = std::env::var("WORKER_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let root = std::env::temp_dir().join(format!("worker-bench-{}", std::process::id()));
    let sizes = [
        Sizes {
            name: "quick",
            vae: VaeConfig {
                image_size: 64,
                latent: 32,
                channels: [16, 32, 64, 128],
            },
            hidden: 64,
        },
        Sizes {
            name: "paper",
            vae: VaeConfig {
                image_size: 128,
                latent: 128,
                channels: [32, 64, 128, 256],
            },
            hidden: 256,
        },
    ];
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for s in &sizes {
        let b = bundle(&root.join(s.name), s);
        let (single, ..) = lockstep(&b, 1, steps, false);
        println!("worker_env_steps_per_s_{}_b1 {single:.0}", s.name);
        let (batched, ..) = lockstep(&b, 8, steps, false);
        println!(
            "worker_env_steps_per_s_{}_b8_one_thread {batched:.0}",
            s.name
        );
        // All cores: one lockstep batch per core, as a worker with --concurrency = cores runs.
        let t = Instant::now();
        std::thread::scope(|sc| {
            for _ in 0..cores {
                sc.spawn(|| lockstep(&b, 8, steps, false));
            }
        });
        let all = (cores * 8 * steps) as f64 / t.elapsed().as_secs_f64();
        println!("worker_env_steps_per_s_{} {all:.0}", s.name);
        let (_, t_env, t_v, t_policy) = lockstep(&b, 8, steps, true);
        let physics = physics_seconds(8, steps);
        let total = t_env + t_policy;
        let render = (t_env - physics).max(0.0);
        println!(
            "worker_share_render_pct_{} {:.1}",
            s.name,
            100.0 * render / total
        );
        println!(
            "worker_share_physics_pct_{} {:.1}",
            s.name,
            100.0 * physics.min(t_env) / total
        );
        println!(
            "worker_share_v_pct_{} {:.1}",
            s.name,
            100.0 * t_v.min(t_policy) / total
        );
        println!(
            "worker_share_policy_pct_{} {:.1}",
            s.name,
            100.0 * t_policy / total
        );
    }
    // Navigation with CoRL2017's traffic (Town01's routes of every length), a conditional C.
    let b = bundle(&root.join("navigation"), &sizes[0]);
    let navigation = DrivingConfig {
        tasks: vec![Task::NavigationDynamic],
        routes: Routes::Pool,
        ..DrivingConfig::default()
    };
    let t = Instant::now();
    std::thread::scope(|sc| {
        for _ in 0..cores {
            sc.spawn(|| lockstep_on(&b, &navigation, BRANCHES, 8, steps, false));
        }
    });
    let all = (cores * 8 * steps) as f64 / t.elapsed().as_secs_f64();
    println!("worker_env_steps_per_s_navigation_quick {all:.0}");
    let b = bundle(&root.join("gen"), &sizes[0]);
    for w in [1, 2] {
        let secs = generation_seconds(b.clone(), &root.join("gen"), w);
        println!("worker_generation_s_quick_w{w} {secs:.2}");
    }
    // The all-tasks evolution's own generation: experiments/corl2017.toml's population,
    // episodes and cap.
    let all_tasks = DrivingConfig {
        tasks: Task::ALL.to_vec(),
        routes: Routes::Pool,
        max_steps: Some(300),
        ..DrivingConfig::default()
    };
    let secs = generation_seconds_of(b.clone(), &root.join("gen"), 2, &all_tasks, BRANCHES, 32, 8);
    println!("worker_generation_s_all_tasks_quick_w2 {secs:.2}");
    let _ = std::fs::remove_dir_all(&root);
}
