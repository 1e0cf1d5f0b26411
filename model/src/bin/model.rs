//! The `model` command: train V and M, encode data sets, build the frozen bundle, draw
//! reconstructions. Run `model <command> --help` for each command's options.

use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use clap::{Args, Parser, Subcommand};
use model::dataset::Dataset;
use model::train_memory::MemoryTrainOptions;
use model::train_vae::VaeTrainOptions;
use model::{Bundle, Memory, MemoryConfig, Vae, VaeConfig};

#[derive(Parser)]
#[command(
    name = "model",
    about = "World Models' V and M for driving: training, encoding, bundles"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record expert driving from the simulator into a frame data set (Algorithm 1, step 1).
    Collect(CollectArgs),
    /// Train V, the VAE, on a frame data set (paper Algorithm 1, step 2).
    TrainVae(TrainVaeArgs),
    /// Encode a frame data set into latents (mean, log-variance) for M's training.
    Encode(EncodeArgs),
    /// Train M, the LSTM memory, on encoded latents (paper Algorithm 1, step 3).
    TrainMemory(TrainMemoryArgs),
    /// Put trained V and M into one hashed bundle directory; prints the bundle hash.
    Bundle(BundleArgs),
    /// Write an untrained bundle (seeded random weights) for tests and smoke runs; prints its hash.
    InitBundle(InitBundleArgs),
    /// Read every shard of a data set, checking sizes, SHA-256 and headers; print a summary.
    CheckData(CheckDataArgs),
    /// Verify a bundle (hashes, shapes) and print its hash and dimensions.
    Inspect(InspectArgs),
    /// Write a PNG of frames and their reconstructions: one pair of rows per --data set.
    Recon(ReconArgs),
    /// Score the segmentation V draws against the simulator's, per weather: pixel accuracy and
    /// the drivable surface's IoU and recall (e.g. on frames collected in Town02).
    ScoreVae(ScoreVaeArgs),
    /// Fit C's own form to the expert's clean actions on a bundle's z and h, with no evolution
    /// ("IL on z", the baselines' ablation); writes a controller file for `worker evaluate
    /// --controller`.
    Imitate(ImitateArgs),
}

#[derive(Args)]
struct ImitateArgs {
    /// The frozen V + M bundle whose z and h C reads.
    #[arg(long)]
    bundle: PathBuf,
    /// Frame data set with `clean_actions` and `command` (what `model collect` records), at the
    /// bundle's image size: usually the data V and M were trained on.
    #[arg(long)]
    data: PathBuf,
    /// The controller file to write (JSON).
    #[arg(long)]
    out: PathBuf,
    /// 1: the paper's C; 4: a branch per command.
    #[arg(long, default_value_t = 1)]
    heads: usize,
    /// C on z alone.
    #[arg(long)]
    z_only: bool,
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Adam's step size (with --epochs, chosen in Town01's validation copies: docs/experiments.md,
    /// "IL on z").
    #[arg(long, default_value_t = 0.003)]
    lr: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fraction of the shards held out (the last ones).
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
}

#[derive(Args)]
struct CollectArgs {
    /// Output directory (must not hold a data set yet).
    #[arg(long)]
    out: PathBuf,
    /// Simulated hours of driving to record (the paper used 5); 10 frames per second.
    #[arg(long, default_value_t = 5.0)]
    hours: f64,
    /// Frames to record instead of --hours.
    #[arg(long)]
    frames: Option<usize>,
    #[arg(long, default_value = "Town01")]
    town: String,
    /// CARLA weather ids (or names), used in turn one per episode.
    #[arg(long, value_delimiter = ',', default_values_t = ["1".to_string(), "3".to_string(), "6".to_string(), "8".to_string()])]
    weathers: Vec<String>,
    #[arg(long, default_value_t = 128)]
    image_size: usize,
    /// Frames per shard (1000 frames at 128x128 = 49 MB).
    #[arg(long, default_value_t = 1000)]
    shard_rows: usize,
    /// Drive with no other cars or pedestrians.
    #[arg(long)]
    no_traffic: bool,
    /// Turn the expert's noise injection off.
    #[arg(long)]
    no_noise: bool,
    /// Each episode draws every surface's colour with gains in [1 - J, 1 + J] per channel.
    #[arg(long, value_name = "J", default_value_t = 0.0)]
    material_jitter: f32,
    /// Each episode draws the pavement's colour a share in [0, B] of the way towards the
    /// asphalt's (the kerb stone left as it is), so that V finds the kerb in low contrast.
    #[arg(long, value_name = "B", default_value_t = 0.0)]
    pavement_blend: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct TrainVaeArgs {
    /// Frame data set directory (with manifest.json).
    #[arg(long)]
    data: PathBuf,
    /// Output directory: vae.json, vae.safetensors, train_state.json (rewritten every epoch).
    #[arg(long)]
    out: PathBuf,
    /// Frame side in pixels (64 or 128); must match the data set.
    #[arg(long, default_value_t = 128)]
    image_size: usize,
    #[arg(long, default_value_t = 128)]
    latent: usize,
    /// Filters of the four encoder convolutions (the decoder mirrors them).
    #[arg(long, value_delimiter = ',', default_values_t = [32, 64, 128, 256])]
    channels: Vec<usize>,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// Free bits per latent dimension (World Models' KL tolerance); 0 turns it off.
    #[arg(long, default_value_t = 0.5)]
    kl_tolerance: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fraction of shards held out for validation.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Shards held in memory at once and shuffled together.
    #[arg(long, default_value_t = 4)]
    shuffle_shards: usize,
    /// Scale each training frame's channels by random gains in [1 - J, 1 + J] (0: off).
    #[arg(long, default_value_t = 0.0)]
    colour_jitter: f32,
    /// What the decoder learns to draw: `frame` (the paper's VAE), `segmentation` (the
    /// frame's classes in colours; the data set must hold segmentations), or `road` (the
    /// segmentation with buildings and sky drawn as background).
    #[arg(long, default_value = "frame")]
    target: model::train_vae::VaeTarget,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    resume: bool,
}

#[derive(Args)]
struct EncodeArgs {
    /// Directory with vae.json and vae.safetensors (or a bundle).
    #[arg(long)]
    vae: PathBuf,
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 64)]
    batch: usize,
}

#[derive(Args)]
struct TrainMemoryArgs {
    /// Latent data set directory (the output of `model encode`).
    #[arg(long)]
    data: PathBuf,
    /// Output directory: memory.json, memory.safetensors, train_state.json.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 256)]
    hidden: usize,
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Steps per training window.
    #[arg(long, default_value_t = 32)]
    seq: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    #[arg(long)]
    resume: bool,
}

#[derive(Args)]
struct BundleArgs {
    #[arg(long)]
    vae: PathBuf,
    #[arg(long)]
    memory: PathBuf,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct InitBundleArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 128)]
    image_size: usize,
    #[arg(long, default_value_t = 128)]
    latent: usize,
    /// Filters of the four encoder convolutions.
    #[arg(long, value_delimiter = ',', default_values_t = [32, 64, 128, 256])]
    channels: Vec<usize>,
    #[arg(long, default_value_t = 256)]
    hidden: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct CheckDataArgs {
    data: PathBuf,
}

#[derive(Args)]
struct InspectArgs {
    bundle: PathBuf,
}

#[derive(Args)]
struct ReconArgs {
    #[arg(long)]
    vae: PathBuf,
    /// Frame data sets, e.g. training weathers then held-out weathers (repeatable).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Frames per row, spread evenly over each data set.
    #[arg(long, default_value_t = 8)]
    frames: usize,
    #[arg(long, default_value = "reconstructions.png")]
    out: PathBuf,
}

#[derive(Args)]
struct ScoreVaeArgs {
    /// Directory with vae.json and vae.safetensors (or a bundle).
    #[arg(long)]
    vae: PathBuf,
    /// Frame data set with segmentations (`model collect` records them).
    #[arg(long)]
    data: PathBuf,
    /// The segmentation target V was trained on: `segmentation`, `road` or `surface`.
    #[arg(long)]
    target: model::train_vae::VaeTarget,
    /// Write the scores as JSON here too.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn main() {
    support::malloc::keep_large_blocks();
    support::cli::init_logging("info");
    support::cli::exit_on_error(run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Collect(a) => collect(a),
        Command::TrainVae(a) => train_vae(a),
        Command::Encode(a) => encode(a),
        Command::TrainMemory(a) => train_memory(a),
        Command::Bundle(a) => bundle(a),
        Command::InitBundle(a) => init_bundle(a),
        Command::CheckData(a) => check_data(a),
        Command::Inspect(a) => inspect(a),
        Command::Recon(a) => recon(a),
        Command::ScoreVae(a) => score_vae(a),
        Command::Imitate(a) => imitate(a),
    }
}

fn imitate(a: ImitateArgs) -> Result<()> {
    let bundle = Bundle::load(&a.bundle)?;
    let opts = model::imitate::FitOptions {
        heads: a.heads,
        z_only: a.z_only,
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
    };
    let f = model::imitate::imitate(
        &bundle,
        &Dataset::open(&a.data)?,
        a.val_fraction,
        &opts,
        &a.out,
    )?;
    for (e, (t, h)) in f.train_loss.iter().zip(&f.held_out_loss).enumerate() {
        tracing::info!(
            "IL epoch {}: train loss {t:.5}, held-out loss {h:.5}",
            e + 1
        );
    }
    println!(
        "{}: held-out loss {:.5} (C at zero: {:.5}) on {} rows, {} imitated; controller in {}",
        f.approach,
        f.held_out_loss.last().copied().unwrap_or(f32::NAN),
        f.held_out_loss_at_zero,
        f.held_out_rows,
        f.rows,
        a.out.display()
    );
    Ok(())
}

fn collect(a: CollectArgs) -> Result<()> {
    use model::collect::{CollectOptions, frames_for_hours};
    ensure!(
        a.hours.is_finite() && a.hours > 0.0,
        "--hours must be positive"
    );
    let mut opts = CollectOptions {
        town: a
            .town
            .parse()
            .map_err(|e| anyhow::anyhow!("--town {}: {e}", a.town))?,
        frames: a.frames.unwrap_or_else(|| frames_for_hours(a.hours)),
        image_size: a.image_size,
        shard_rows: a.shard_rows,
        material_jitter: a.material_jitter,
        pavement_blend: a.pavement_blend,
        seed: a.seed,
        ..CollectOptions::default()
    };
    opts.weathers = a
        .weathers
        .iter()
        .map(|w| {
            w.parse()
                .map_err(|e| anyhow::anyhow!("--weathers {w}: {e}"))
        })
        .collect::<Result<_>>()?;
    if a.no_traffic {
        opts.traffic = Default::default();
    }
    if a.no_noise {
        opts.noise = sim::NoiseConfig::OFF;
    }
    let r = model::collect::collect(&a.out, &opts)?;
    println!(
        "collected {} frames in {} episodes, {} shards, into {}",
        r.frames,
        r.episodes,
        r.shards,
        a.out.display()
    );
    Ok(())
}

fn train_vae(a: TrainVaeArgs) -> Result<()> {
    let data = Dataset::open(&a.data)?;
    let config = VaeConfig {
        image_size: a.image_size,
        latent: a.latent,
        channels: four(&a.channels)?,
    };
    let opts = VaeTrainOptions {
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        weight_decay: a.weight_decay,
        kl_tolerance: a.kl_tolerance,
        seed: a.seed,
        val_fraction: a.val_fraction,
        shuffle_shards: a.shuffle_shards,
        colour_jitter: a.colour_jitter,
        target: a.target,
    };
    let h = model::train_vae::train_vae(&data, &a.out, &config, &opts, a.resume)?;
    if let Some(last) = h.last() {
        println!(
            "trained V: held-out loss {:.3}, weights in {}",
            last.val_loss,
            a.out.display()
        );
    }
    Ok(())
}

fn encode(a: EncodeArgs) -> Result<()> {
    let vae = Vae::load(&a.vae)?;
    let n = model::encode::encode_dataset(&vae, &Dataset::open(&a.data)?, &a.out, a.batch)?;
    println!("encoded {n} frames into {}", a.out.display());
    Ok(())
}

fn train_memory(a: TrainMemoryArgs) -> Result<()> {
    let data = Dataset::open(&a.data)?;
    let latent = data
        .array("mu")
        .and_then(|array| array.row_shape.first().copied())
        .with_context(|| {
            format!(
                "{} has no `mu` array: not a latent data set",
                data.dir.display()
            )
        })?;
    let config = MemoryConfig {
        latent,
        action: 2,
        hidden: a.hidden,
    };
    let opts = MemoryTrainOptions {
        epochs: a.epochs,
        batch: a.batch,
        seq: a.seq,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
        val_fraction: a.val_fraction,
    };
    let h = model::train_memory::train_memory(&data, &a.out, &config, &opts, a.resume)?;
    if let Some(last) = h.last() {
        println!(
            "trained M: held-out KL {:.4} (naive predictor {:.4}) after {} optimiser steps, weights in {}",
            last.val_kl,
            last.val_naive_kl,
            h.iter().map(|e| e.steps).sum::<usize>(),
            a.out.display()
        );
    }
    Ok(())
}

fn bundle(a: BundleArgs) -> Result<()> {
    let hash = Bundle::write(&a.out, &Vae::load(&a.vae)?, &Memory::load(&a.memory)?)?;
    Bundle::load(&a.out)?;
    println!("{hash}");
    Ok(())
}

fn init_bundle(a: InitBundleArgs) -> Result<()> {
    let vae = VaeConfig {
        image_size: a.image_size,
        latent: a.latent,
        channels: four(&a.channels)?,
    };
    let memory = MemoryConfig {
        latent: a.latent,
        action: 2,
        hidden: a.hidden,
    };
    println!(
        "{}",
        Bundle::write_untrained(&a.out, &vae, &memory, a.seed)?
    );
    Ok(())
}

fn check_data(a: CheckDataArgs) -> Result<()> {
    let d = Dataset::open(&a.data)?;
    let pb = model::progress::bar(d.shards() as u64, "check", "shards");
    for i in 0..d.shards() {
        d.read_shard(i)?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    let arrays: Vec<String> = d
        .manifest
        .arrays
        .iter()
        .map(|array| format!("{} {:?} {:?}", array.name, array.dtype, array.row_shape))
        .collect();
    println!(
        "{}: {} data, {} rows in {} shards, all checksums match",
        a.data.display(),
        d.manifest.kind,
        d.rows(),
        d.shards()
    );
    println!("arrays: {}", arrays.join("; "));
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<()> {
    let b = Bundle::load(&a.bundle)?;
    let m = &b.manifest;
    println!("hash {}", b.hash());
    println!(
        "vae {}x{}x3 latent {} channels {:?}",
        m.vae.image_size, m.vae.image_size, m.vae.latent, m.vae.channels
    );
    println!(
        "memory hidden {} action {}",
        m.memory.hidden, m.memory.action
    );
    println!("controller_params {}", m.controller_params);
    Ok(())
}

fn recon(a: ReconArgs) -> Result<()> {
    let vae = Vae::load(&a.vae)?;
    ensure!(a.frames > 0, "--frames must be positive");
    let mut groups = Vec::new();
    for dir in &a.data {
        groups.push(pick_frames(&Dataset::open(dir)?, &vae.config, a.frames)?);
    }
    model::picture::reconstruction_grid(&vae, &groups, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

fn score_vae(a: ScoreVaeArgs) -> Result<()> {
    let vae = Vae::load(&a.vae)?;
    let scores = model::score::score_segmentation(&vae, &Dataset::open(&a.data)?, a.target, 64)?;
    print!("{}", model::score::score_table(&scores));
    if let Some(path) = a.json {
        support::write_json(&path, &scores)?;
    }
    Ok(())
}

fn four(channels: &[usize]) -> Result<[usize; 4]> {
    channels
        .try_into()
        .map_err(|_| anyhow::anyhow!("--channels takes 4 numbers, got {}", channels.len()))
}

/// `n` frames spread evenly over a data set (reads only the shards it needs).
fn pick_frames(data: &Dataset, config: &VaeConfig, n: usize) -> Result<Vec<Vec<u8>>> {
    model::train_vae::check_frames(data, config)?;
    let total = data.rows();
    ensure!(total > 0, "{} holds no frames", data.dir.display());
    let fb = config.frame_bytes();
    let wanted: Vec<usize> = (0..n.min(total))
        .map(|i| i * total / n.min(total))
        .collect();
    let mut out = Vec::new();
    let mut first = 0;
    for (s, entry) in data.manifest.shards.iter().enumerate() {
        let here: Vec<usize> = wanted
            .iter()
            .filter(|&&r| r >= first && r < first + entry.rows)
            .map(|r| r - first)
            .collect();
        if !here.is_empty() {
            let shard = data.read_shard(s)?;
            let bytes = shard.u8("frames")?;
            out.extend(here.iter().map(|&r| bytes[r * fb..(r + 1) * fb].to_vec()));
        }
        first += entry.rows;
    }
    Ok(out)
}
