//! The `model` command: train V and M, encode data sets, build the frozen bundle, draw
//! reconstructions. Run `model <command> --help` for each command's options.

use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use clap::{Parser, Subcommand};
use model::dataset::Dataset;
use model::train_memory::{MemoryTrainOptions, train_memory};
use model::train_vae::{VaeTrainOptions, train_vae};
use model::{Bundle, Exposure, Memory, MemoryConfig, Vae, VaeConfig};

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
    Collect {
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
        /// Each episode puts the camera at its height times a factor in [1 - J, 1 + J].
        #[arg(long, value_name = "J", default_value_t = 0.0)]
        camera_height_jitter: f32,
        /// Each episode draws every surface's colour with gains in [1 - J, 1 + J] per channel.
        #[arg(long, value_name = "J", default_value_t = 0.0)]
        material_jitter: f32,
        /// Each episode paints each kind of lane marking yellow with probability P.
        #[arg(long, value_name = "P", default_value_t = 0.0)]
        yellow_markings: f32,
        /// Each episode draws the pavement's colour a share in [0, B] of the way towards the
        /// asphalt's (the kerb stone left as it is), so that V finds the kerb in low contrast.
        #[arg(long, value_name = "B", default_value_t = 0.0)]
        pavement_blend: f32,
        /// Drive in N restyled copies of the town besides the town itself (other lane,
        /// pavement and kerb widths, buildings and markings), each episode in one of them.
        #[arg(long, value_name = "N", default_value_t = 0)]
        town_variants: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Train V, the VAE, on a frame data set (paper Algorithm 1, step 2).
    TrainVae {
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
        /// How V sets each frame's brightness before its first convolution: `fixed` (the bytes
        /// as recorded, the paper's V) or `auto` (one gain per frame brings the ground ahead to
        /// a set mean brightness, as a camera's auto-exposure).
        #[arg(long, default_value = "fixed")]
        exposure: Exposure,
        /// What the decoder learns to draw: `frame` (the paper's VAE), `segmentation` (the
        /// frame's classes in colours; the data set must hold segmentations), `road` (the
        /// segmentation with buildings and sky drawn as background) or `surface` (the road
        /// segmentation with lane markings drawn as road).
        #[arg(long, default_value = "frame")]
        target: model::train_vae::VaeTarget,
        /// Continue from the checkpoint in --out.
        #[arg(long)]
        resume: bool,
    },
    /// Encode a frame data set into latents (mean, log-variance) for M's training.
    Encode {
        /// Directory with vae.json and vae.safetensors (or a bundle).
        #[arg(long)]
        vae: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 64)]
        batch: usize,
    },
    /// Train M, the LSTM memory, on encoded latents (paper Algorithm 1, step 3).
    TrainMemory {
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
    },
    /// Put trained V and M into one hashed bundle directory; prints the bundle hash.
    Bundle {
        #[arg(long)]
        vae: PathBuf,
        #[arg(long)]
        memory: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write an untrained bundle (seeded random weights) for tests and smoke runs; prints its hash.
    InitBundle {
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
    },
    /// Read every shard of a data set, checking sizes, SHA-256 and headers; print a summary.
    CheckData { data: PathBuf },
    /// Verify a bundle (hashes, shapes) and print its hash and dimensions.
    Inspect { bundle: PathBuf },
    /// Write a PNG of frames and their reconstructions: one pair of rows per --data set.
    Recon {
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
    },
    /// Score the segmentation V draws against the simulator's, per weather: pixel accuracy and
    /// the drivable surface's IoU and recall (e.g. on frames collected in Town02).
    ScoreVae {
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
    },
}

fn main() {
    model::malloc::keep_large_blocks();
    model::cli::init_logging("info");
    model::cli::exit_on_error(run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Collect {
            out,
            hours,
            frames,
            town,
            weathers,
            image_size,
            shard_rows,
            no_traffic,
            no_noise,
            camera_height_jitter,
            material_jitter,
            yellow_markings,
            pavement_blend,
            town_variants,
            seed,
        } => {
            use model::collect::{CollectOptions, collect, frames_for_hours};
            ensure!(hours.is_finite() && hours > 0.0, "--hours must be positive");
            let mut opts = CollectOptions {
                town: town
                    .parse()
                    .map_err(|e| anyhow::anyhow!("--town {town}: {e}"))?,
                frames: frames.unwrap_or_else(|| frames_for_hours(hours)),
                image_size,
                shard_rows,
                camera_height_jitter,
                material_jitter,
                yellow_markings,
                pavement_blend,
                town_variants,
                seed,
                ..CollectOptions::default()
            };
            opts.weathers = weathers
                .iter()
                .map(|w| {
                    w.parse()
                        .map_err(|e| anyhow::anyhow!("--weathers {w}: {e}"))
                })
                .collect::<Result<_>>()?;
            if no_traffic {
                opts.traffic = Default::default();
            }
            if no_noise {
                opts.noise = sim::NoiseConfig::OFF;
            }
            let r = collect(&out, &opts)?;
            println!(
                "collected {} frames in {} episodes, {} shards, into {}",
                r.frames,
                r.episodes,
                r.shards,
                out.display()
            );
        }
        Command::TrainVae {
            data,
            out,
            image_size,
            latent,
            channels,
            epochs,
            batch,
            lr,
            weight_decay,
            kl_tolerance,
            seed,
            val_fraction,
            shuffle_shards,
            colour_jitter,
            exposure,
            target,
            resume,
        } => {
            let data = Dataset::open(&data)?;
            let config = VaeConfig {
                image_size,
                latent,
                channels: four(&channels)?,
                exposure,
            };
            let opts = VaeTrainOptions {
                epochs,
                batch,
                lr,
                weight_decay,
                kl_tolerance,
                seed,
                val_fraction,
                shuffle_shards,
                colour_jitter,
                target,
            };
            let h = train_vae(&data, &out, &config, &opts, resume)?;
            if let Some(last) = h.last() {
                println!(
                    "trained V: held-out loss {:.3}, weights in {}",
                    last.val_loss,
                    out.display()
                );
            }
        }
        Command::Encode {
            vae,
            data,
            out,
            batch,
        } => {
            let vae = Vae::load(&vae)?;
            let n = model::encode::encode_dataset(&vae, &Dataset::open(&data)?, &out, batch)?;
            println!("encoded {n} frames into {}", out.display());
        }
        Command::TrainMemory {
            data,
            out,
            hidden,
            epochs,
            batch,
            seq,
            lr,
            weight_decay,
            seed,
            val_fraction,
            resume,
        } => {
            let data = Dataset::open(&data)?;
            let latent = data
                .array("mu")
                .and_then(|a| a.row_shape.first().copied())
                .with_context(|| {
                    format!(
                        "{} has no `mu` array: not a latent data set",
                        data.dir.display()
                    )
                })?;
            let config = MemoryConfig {
                latent,
                action: 2,
                hidden,
            };
            let opts = MemoryTrainOptions {
                epochs,
                batch,
                seq,
                lr,
                weight_decay,
                seed,
                val_fraction,
            };
            let h = train_memory(&data, &out, &config, &opts, resume)?;
            if let Some(last) = h.last() {
                println!(
                    "trained M: held-out KL {:.4} (naive predictor {:.4}) after {} optimiser steps, weights in {}",
                    last.val_kl,
                    last.val_naive_kl,
                    h.iter().map(|e| e.steps).sum::<usize>(),
                    out.display()
                );
            }
        }
        Command::Bundle { vae, memory, out } => {
            let hash = Bundle::write(&out, &Vae::load(&vae)?, &Memory::load(&memory)?)?;
            Bundle::load(&out)?;
            println!("{hash}");
        }
        Command::InitBundle {
            out,
            image_size,
            latent,
            channels,
            hidden,
            seed,
        } => {
            let vae = VaeConfig {
                image_size,
                latent,
                channels: four(&channels)?,
                ..VaeConfig::default()
            };
            let memory = MemoryConfig {
                latent,
                action: 2,
                hidden,
            };
            println!("{}", Bundle::write_untrained(&out, &vae, &memory, seed)?);
        }
        Command::CheckData { data } => {
            let d = Dataset::open(&data)?;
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
                .map(|a| format!("{} {:?} {:?}", a.name, a.dtype, a.row_shape))
                .collect();
            println!(
                "{}: {} data, {} rows in {} shards, all checksums match",
                data.display(),
                d.manifest.kind,
                d.rows(),
                d.shards()
            );
            println!("arrays: {}", arrays.join("; "));
        }
        Command::Inspect { bundle } => {
            let b = Bundle::load(&bundle)?;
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
        }
        Command::Recon {
            vae,
            data,
            frames,
            out,
        } => {
            let vae = Vae::load(&vae)?;
            ensure!(frames > 0, "--frames must be positive");
            let mut groups = Vec::new();
            for dir in &data {
                groups.push(pick_frames(&Dataset::open(dir)?, &vae.config, frames)?);
            }
            model::picture::reconstruction_grid(&vae, &groups, &out)?;
            println!("wrote {}", out.display());
        }
        Command::ScoreVae {
            vae,
            data,
            target,
            json,
        } => {
            let vae = Vae::load(&vae)?;
            let scores =
                model::score::score_segmentation(&vae, &Dataset::open(&data)?, target, 64)?;
            print!("{}", model::score::score_table(&scores));
            if let Some(path) = json {
                model::write_json(&path, &scores)?;
            }
        }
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
