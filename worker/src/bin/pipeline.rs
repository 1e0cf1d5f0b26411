//! `pipeline`: the whole paper in one command, on the embedded defaults.

use anyhow::Result;
use clap::Parser;
use std::path::PathBuf;
use worker::fitness::Routes;
use worker::pipeline::{self, ControllerInputs, Preset};

#[derive(Parser)]
#[command(
    name = "pipeline",
    about = "Runs the paper end to end: collect expert driving, train V and M, evolve C with an in-process coordinator and local workers, evaluate on CoRL2017 and print the table.",
    after_help = "Presets: quick (64x64, z 32, LSTM 64, 30 min of data, separable CMA-ES, lambda 32; about 8 to 13 minutes on 2 quiet cores) and paper (128x128, z 128, LSTM 256, 5 h of data, 1155 controller parameters).\nRerunning with the same --dir continues where the last run stopped."
)]
struct Cli {
    #[arg(long, default_value = "quick")]
    preset: String,
    /// The run directory (default: runs/<preset>).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Local workers during evolution (default: the preset's).
    #[arg(long)]
    workers: Option<usize>,
    /// Generations of CMA-ES (default: the preset's).
    #[arg(long)]
    generations: Option<u64>,
    /// CMA-ES population lambda (default: the preset's).
    #[arg(long)]
    population: Option<usize>,
    /// Initial CMA-ES step size (default: the preset's).
    #[arg(long, value_parser = positive)]
    sigma0: Option<f64>,
    /// Episodes per candidate and generation (default: the preset's).
    #[arg(long, value_parser = at_least_one)]
    episodes: Option<usize>,
    /// Separable CMA-ES (diagonal covariance) instead of the full one.
    #[arg(long)]
    separable: bool,
    /// Evolve C K times on the same bundle (member k with seed + 1000 k) and evaluate the
    /// average of their controllers (default: the preset's).
    #[arg(long, value_name = "K", value_parser = at_least_one)]
    ensemble: Option<usize>,
    /// With --ensemble: average only the N members that drove restyled copies of Town01 (a
    /// validation town no training run drives in) best, never looking at the benchmark
    /// (default: all of them).
    #[arg(long, value_name = "N", value_parser = at_least_one)]
    select_members: Option<usize>,
    /// With --select-members: also drive N copies of the validation town, each in a weather
    /// that neither training nor the benchmark uses, and rank the members on both kinds of
    /// copy alike (default: the preset's).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(0..=64))]
    validation_other_weather_copies: Option<u32>,
    /// Simulated hours of expert driving to collect (default: the preset's).
    #[arg(long, value_parser = positive)]
    data_hours: Option<f64>,
    /// V's colour jitter J in [0, 1): training frames' channels scaled by random gains in
    /// [1 - J, 1 + J] (default: the preset's).
    #[arg(long)]
    vae_colour_jitter: Option<f32>,
    /// What V's decoder learns to draw: `frame` (the paper's VAE), `segmentation` (the
    /// frame's classes; the encoder still sees only the camera), `road` (the segmentation
    /// with buildings and sky drawn as background) or `surface` (the road segmentation with
    /// lane markings drawn as road) (default: the preset's).
    #[arg(long)]
    vae_target: Option<model::train_vae::VaeTarget>,
    /// How V sets each frame's brightness: `fixed` (the bytes as recorded, the paper's V) or
    /// `auto` (one gain per frame brings the ground ahead to a set mean brightness, as a
    /// camera's auto-exposure) (default: the preset's).
    #[arg(long)]
    vae_exposure: Option<model::Exposure>,
    /// Epochs of V training (default: the preset's).
    #[arg(long, value_parser = at_least_one)]
    vae_epochs: Option<usize>,
    /// Epochs of M training (default: the preset's). M takes a step per 32 windows of
    /// `memory_seq` steps, so a scaled-down data set also scales down M's training.
    #[arg(long, value_parser = at_least_one)]
    memory_epochs: Option<usize>,
    /// Caps each training episode at this many steps (default: the preset's; the benchmark
    /// never caps).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    max_steps: Option<u32>,
    /// What C sees while it evolves: z's `mean`, or a `sample` from V's posterior (the paper's
    /// eq. 2); the benchmark always gives it the mean (default: the preset's).
    #[arg(long, value_parser = z_draw)]
    z: Option<bool>,
    /// The fitness's lane term: each second at l metres from the route's centreline costs
    /// K x l, on top of eq. 1 (default: the preset's; 0 is eq. 1 alone).
    #[arg(long, value_name = "K", value_parser = non_negative)]
    lane_penalty: Option<f32>,
    /// The fitness's speed limit: each second at v km/h above L costs v - L, on top of eq. 1,
    /// more than the distance term pays for the km/h, so the best speed is L; the benchmark
    /// knows no limit (default: the preset's, none).
    #[arg(long, value_name = "L", value_parser = worker::cli::kmh)]
    speed_limit: Option<f32>,
    /// A speed governor between C and the car: C's throttle is cut at L km/h and above, in
    /// the evolution, the validation and the evaluation alike, so the agent is C with the
    /// governor (default: the preset's, none).
    #[arg(long, value_name = "L", value_parser = worker::cli::kmh)]
    speed_governor: Option<f32>,
    /// The fitness's weight decay: each episode's return is lowered by K |theta|^2, C's
    /// parameters' squared norm (default: the preset's; 0 is eq. 1 alone).
    #[arg(long, value_name = "K", value_parser = non_negative)]
    weight_decay: Option<f32>,
    /// Where the training episodes start: `benchmark` (the task's 25 poses, which the
    /// benchmark's training condition tests), `all` (every route of Town01 that fits the
    /// task) or `corners` (half the episodes on the 25 poses, half on routes that follow the
    /// road round one of Town01's corners) (default: the preset's).
    #[arg(long)]
    routes: Option<Routes>,
    /// What C reads: `zh` (the paper's [z, h]: V's latent and M's state) or `z` (V's latent
    /// alone, the World Models ablation's "V model only": 3 x latent + 3 parameters)
    /// (default: the preset's).
    #[arg(long, value_name = "INPUTS")]
    controller_inputs: Option<ControllerInputs>,
    /// Evolve C only in the span of the K principal directions its inputs [z, h] vary most
    /// along while the expert drives Town01 (per output: 3 K + 3 numbers), leaving the
    /// directions Town01 does not vary along at zero instead of to the evolution's drift
    /// (default: the preset's, the whole space).
    #[arg(long, value_name = "K")]
    controller_subspace: Option<usize>,
    /// With --controller-subspace: leave out of the subspace the directions along which C's
    /// mean input differs between the training data's weathers, so that every controller
    /// searched gives the same output for each training weather's mean input.
    #[arg(long)]
    subspace_weather_blind: bool,
    /// Each episode of the training data and the evolution puts the camera at its height
    /// times a factor in [1 - J, 1 + J], so that lanes and pavements look narrower and wider
    /// than Town01's; the benchmark keeps the camera where it is (default: the preset's; 0: off).
    #[arg(long, value_name = "J", value_parser = fraction)]
    camera_height_jitter: Option<f32>,
    /// Each episode of the training data draws every surface (asphalt, pavement, kerb, verge,
    /// markings, walls) with its colour scaled by its own gains in [1 - J, 1 + J] per channel,
    /// so that V learns the road by its shape (default: the preset's; 0: off).
    #[arg(long, value_name = "J", value_parser = fraction)]
    material_jitter: Option<f32>,
    /// Each episode of the training data paints each kind of lane marking (centre line, edge
    /// lines) yellow with probability P, so that V learns lines in white and in yellow
    /// (default: the preset's; 0: off).
    #[arg(long, value_name = "P", value_parser = probability)]
    yellow_markings: Option<f32>,
    /// Each episode of the training data draws the pavement's colour a share in [0, B] of the
    /// way towards the asphalt's (the kerb stone left as it is), so that V finds the kerb
    /// where it is barely brighter than the road (default: the preset's; 0: off).
    #[arg(long, value_name = "B", value_parser = probability)]
    pavement_blend: Option<f32>,
    /// The training data also drives in N restyled copies of Town01 (other lane, pavement and
    /// kerb widths, buildings and markings, at most 32), each episode in one of them, so that V
    /// learns what a road is rather than how wide Town01's are (default: the preset's; 0: off).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(0..=32))]
    town_variants: Option<u32>,
    /// The evolution's episodes also drive in N restyled copies of Town01, each on the copy's
    /// spawn points where Town01's would be, so that C learns to keep lanes of other widths
    /// and markings; the benchmark keeps the towns as they are (default: the preset's; 0: off).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(0..=32))]
    evolve_town_variants: Option<u32>,
    /// Each episode of the evolution draws the surfaces' colours the same way, so that C learns
    /// to drive on what V makes of them; the benchmark keeps the towns' own (default: the
    /// preset's; 0: off).
    #[arg(long, value_name = "J", value_parser = fraction)]
    evolve_material_jitter: Option<f32>,
    /// Each episode of the evolution draws the pavement's colour a share in [0, B] of the way
    /// towards the asphalt's, as `--pavement-blend` does for the data, so that C is chosen on
    /// what V makes of faint kerbs; the benchmark keeps the towns' own (default: the preset's;
    /// 0: off).
    #[arg(long, value_name = "B", value_parser = probability)]
    evolve_pavement_blend: Option<f32>,
    /// Each episode of the evolution adds to C's steering a slowly varying disturbance of
    /// standard deviation S (a share of full lock, correlation time 1 s), so that C learns to
    /// bring the car back to its lane; the benchmark never disturbs it (default: the preset's;
    /// 0: off).
    #[arg(long, value_name = "S", value_parser = share_of_lock)]
    evolve_steer_noise: Option<f32>,
    /// The seed of every random draw of the run: data, training, evolution (default: the
    /// preset's).
    #[arg(long)]
    seed: Option<u64>,
    /// Print the `coordinator serve` command that runs this run's evolution as a service for
    /// separate `worker` processes (after the bundle stage), and exit.
    #[arg(long)]
    serve_command: bool,
}

fn main() {
    model::malloc::keep_large_blocks();
    model::cli::init_logging("warn,model=info");
    model::cli::exit_on_error(run(Cli::parse()));
}

fn positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("'{s}' is not a positive number")),
    }
}

fn non_negative(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("'{s}' is not a non-negative number")),
    }
}

fn fraction(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..1.0).contains(&v) => Ok(v),
        _ => Err(format!("'{s}' is not a number in [0, 1)")),
    }
}

fn probability(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("'{s}' is not a probability in [0, 1]")),
    }
}

fn share_of_lock(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!(
            "'{s}' is not a number in [0, 1] (a share of full lock)"
        )),
    }
}

fn at_least_one(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(v) if v >= 1 => Ok(v),
        _ => Err(format!("'{s}' is not a whole number of at least 1")),
    }
}

/// `sample` -> true, `mean` -> false.
fn z_draw(s: &str) -> Result<bool, String> {
    match s {
        "sample" => Ok(true),
        "mean" => Ok(false),
        _ => Err(format!("'{s}' is neither 'mean' nor 'sample'")),
    }
}

/// A flag that was given replaces the preset's value.
fn set<T>(field: &mut T, flag: Option<T>) {
    if let Some(v) = flag {
        *field = v;
    }
}

fn run(cli: Cli) -> Result<()> {
    let mut preset = Preset::named(&cli.preset)?;
    set(&mut preset.workers, cli.workers);
    set(&mut preset.generations, cli.generations);
    set(&mut preset.population, cli.population);
    set(&mut preset.episodes_per_candidate, cli.episodes);
    set(&mut preset.ensemble, cli.ensemble);
    set(&mut preset.vae_epochs, cli.vae_epochs);
    set(&mut preset.memory_epochs, cli.memory_epochs);
    set(&mut preset.vae_colour_jitter, cli.vae_colour_jitter);
    set(&mut preset.vae_target, cli.vae_target);
    set(&mut preset.vae_exposure, cli.vae_exposure);
    set(&mut preset.seed, cli.seed);
    set(&mut preset.sigma0, cli.sigma0);
    set(&mut preset.data_hours, cli.data_hours);
    set(&mut preset.sample_z, cli.z);
    set(&mut preset.lane_penalty, cli.lane_penalty);
    if cli.speed_limit.is_some() {
        preset.speed_limit_kmh = cli.speed_limit;
    }
    if cli.speed_governor.is_some() {
        preset.speed_governor_kmh = cli.speed_governor;
    }
    set(&mut preset.weight_decay, cli.weight_decay);
    set(&mut preset.routes, cli.routes);
    set(&mut preset.controller_inputs, cli.controller_inputs);
    if cli.select_members.is_some() {
        preset.select_members = cli.select_members;
    }
    set(
        &mut preset.validation_other_weather_copies,
        cli.validation_other_weather_copies,
    );
    if cli.controller_subspace.is_some() {
        preset.controller_subspace = cli.controller_subspace;
    }
    preset.subspace_weather_blind |= cli.subspace_weather_blind;
    set(&mut preset.camera_height_jitter, cli.camera_height_jitter);
    set(&mut preset.material_jitter, cli.material_jitter);
    set(&mut preset.yellow_markings, cli.yellow_markings);
    set(&mut preset.pavement_blend, cli.pavement_blend);
    set(&mut preset.town_variants, cli.town_variants);
    set(&mut preset.evolve_town_variants, cli.evolve_town_variants);
    set(
        &mut preset.evolve_material_jitter,
        cli.evolve_material_jitter,
    );
    set(&mut preset.evolve_pavement_blend, cli.evolve_pavement_blend);
    set(&mut preset.evolve_steer_noise, cli.evolve_steer_noise);
    if cli.max_steps.is_some() {
        preset.max_steps = cli.max_steps;
    }
    preset.separable |= cli.separable;
    let dir = cli
        .dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&preset.name));
    if cli.serve_command {
        println!("{}", pipeline::serve_command(&dir, &preset)?);
        return Ok(());
    }
    let report = pipeline::run(&dir, &preset, |line| eprintln!("{line}"))?;
    println!("\nSuccess rate (%), Straight task, CoRL2017 benchmark in the embedded simulator:\n");
    println!("{}", report.paper_table);
    if let Some(table) = &report.members_table {
        println!("Each member alone, their mean and their average (%, Straight):\n");
        println!("{table}");
    }
    if let Some(table) = &report.weathers_table {
        println!("Their successes per weather (Straight):\n");
        println!("{table}");
    }
    println!("bundle {}", report.bundle_hash);
    if report.evolutions.len() > 1 {
        println!(
            "controller: the average of {} evolutions' (ensemble.json)",
            report.evolutions.len()
        );
    }
    for m in &report.evolutions {
        println!(
            "  {}: best training return {:.1} after {} generations",
            m.source, m.fitness, m.generations
        );
    }
    let width = report
        .timings
        .iter()
        .map(|(s, _)| s.len())
        .max()
        .unwrap_or(0);
    for (stage, secs) in &report.timings {
        println!("  {stage:<width$} {secs:>8.1} s");
    }
    println!("run directory: {}", dir.display());
    Ok(())
}
