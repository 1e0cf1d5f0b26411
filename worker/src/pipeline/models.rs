//! The model stages: collect expert driving, train V, encode the data set, train M, and freeze
//! V and M into the bundle the evolution and the workers load.

use super::run_dir::{Reads, Stages, nothing};
use crate::experiment::Experiment;
use anyhow::{Result, ensure};
use model::collect::{CollectOptions, collect, frames_for_hours};
use model::dataset::Dataset;
use model::train_memory::{MemoryEpoch, MemoryTrainOptions, train_memory};
use model::train_vae::{VaeTrainOptions, train_vae};
use model::{Bundle, Memory, MemoryConfig, Vae, VaeConfig};
use sim::{TownId, Weather};
use std::path::Path;

/// Runs (or skips, where done) every stage up to the frozen bundle in the run directory.
pub(super) fn train_models(
    stages: &mut Stages,
    experiment: &Experiment,
    say: &mut dyn FnMut(&str),
) -> Result<()> {
    let run = stages.dir();
    let (sizes, seed) = (&experiment.models.sizes, experiment.seed);
    let vae_config = VaeConfig {
        image_size: sizes.image_size,
        latent: sizes.latent,
        channels: sizes.channels,
    };
    let collect_reads = Reads {
        part: experiment.collect_part(),
        after: &[],
        outputs: &["data", "heldout"],
    };
    stages.run("collect", collect_reads, say, &mut |_say| {
        let data = &experiment.models.data;
        let frames = frames_for_hours(data.hours);
        let opts = CollectOptions {
            frames,
            image_size: sizes.image_size,
            // At least ten shards, so that a validation split and shuffling across shards work.
            shard_rows: (frames / 10).clamp(50, 1000),
            material_jitter: data.material_jitter,
            pavement_blend: data.pavement_blend,
            seed,
            ..CollectOptions::default()
        };
        collect(&run.path("data"), &opts)?;
        let heldout = CollectOptions {
            town: TownId::Town02,
            weathers: Weather::TEST.to_vec(),
            frames: 400,
            image_size: sizes.image_size,
            shard_rows: 400,
            seed: seed + 1,
            ..CollectOptions::default()
        };
        collect(&run.path("heldout"), &heldout).map(|_| ())
    })?;
    let vae_reads = Reads {
        part: experiment.vae_part(),
        after: &["collect"],
        outputs: &["vae"],
    };
    stages.run("train-vae", vae_reads, say, &mut |_say| {
        let vae = &experiment.models.vae;
        let opts = VaeTrainOptions {
            epochs: vae.epochs,
            batch: vae.batch,
            seed,
            colour_jitter: vae.colour_jitter,
            target: vae.target,
            ..VaeTrainOptions::default()
        };
        let resume = run.path("vae").exists();
        train_vae(
            &Dataset::open(&run.path("data"))?,
            &run.path("vae"),
            &vae_config,
            &opts,
            resume,
        )
        .map(|_| ())
    })?;
    let encode_reads = Reads {
        part: nothing(),
        after: &["train-vae"],
        outputs: &["latents"],
    };
    stages.run("encode", encode_reads, say, &mut |_say| {
        let vae = Vae::load(&run.path("vae"))?;
        model::encode::encode_dataset(
            &vae,
            &Dataset::open(&run.path("data"))?,
            &run.path("latents"),
            64,
        )
        .map(|_| ())
    })?;
    let memory_reads = Reads {
        part: experiment.memory_part(),
        after: &["encode"],
        outputs: &["memory"],
    };
    stages.run("train-memory", memory_reads, say, &mut |say| {
        let config = MemoryConfig {
            latent: sizes.latent,
            action: 2,
            hidden: sizes.hidden,
        };
        let memory = &experiment.models.memory;
        let opts = MemoryTrainOptions {
            epochs: memory.epochs,
            seq: memory.seq,
            seed,
            ..MemoryTrainOptions::default()
        };
        let resume = run.path("memory").exists();
        let history = train_memory(
            &Dataset::open(&run.path("latents"))?,
            &run.path("memory"),
            &config,
            &opts,
            resume,
        )?;
        say(&memory_steps_note(&history, experiment.models.data.hours));
        Ok(())
    })?;
    let bundle_reads = Reads {
        part: nothing(),
        after: &["train-vae", "train-memory"],
        outputs: &["bundle"],
    };
    stages.run("bundle", bundle_reads, say, &mut |_say| {
        let vae = Vae::load(&run.path("vae"))?;
        let hash = Bundle::write(
            &run.path("bundle"),
            &vae,
            &Memory::load(&run.path("memory"))?,
        )?;
        // Read it back as a worker will, checking every file against the hash just written.
        Bundle::load_expecting(&run.path("bundle"), &hash)?;
        let pics = run.path("report");
        std::fs::create_dir_all(&pics)?;
        let groups = [
            pick(&run.path("data"), &vae_config, 8)?,
            pick(&run.path("heldout"), &vae_config, 8)?,
        ];
        model::picture::reconstruction_grid(&vae, &groups, &pics.join("reconstructions.png"))?;
        Ok(())
    })?;
    Ok(())
}

/// The data and the epochs set how many optimiser steps M takes, and a run on less than the
/// paper's 5 hours of data takes fewer steps at the same epochs: the note says how many, and
/// how many the paper's data would have given at the paper's 20 epochs.
fn memory_steps_note(history: &[MemoryEpoch], data_hours: f64) -> String {
    let steps: usize = history.iter().map(|e| e.steps).sum();
    let per_epoch = history.last().map_or(0, |e| e.steps);
    let paper = (per_epoch as f64 * PAPER_DATA_HOURS / data_hours.max(1e-9) * 20.0).round();
    format!(
        "[train-memory] M took {steps} optimiser steps in {} epochs ({per_epoch} an epoch on \
         {data_hours} hours of data); the paper's {PAPER_DATA_HOURS} hours at its 20 epochs \
         would give about {paper:.0} (models.memory.epochs sets the epochs)",
        history.len()
    )
}

/// The hours of expert driving the paper trained V and M on.
const PAPER_DATA_HOURS: f64 = 5.0;

/// `n` frames spread over a data set, for the reconstruction picture.
fn pick(dir: &Path, config: &VaeConfig, n: usize) -> Result<Vec<Vec<u8>>> {
    let data = Dataset::open(dir)?;
    model::train_vae::check_frames(&data, config)?;
    let shard = data.read_shard(0)?;
    let frames = shard.u8("frames")?;
    let fb = config.frame_bytes();
    let rows = frames.len() / fb;
    ensure!(rows > 0, "{} holds no frames", dir.display());
    Ok((0..n)
        .map(|i| frames[(i * rows / n) * fb..(i * rows / n + 1) * fb].to_vec())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn epoch(steps: usize) -> MemoryEpoch {
        MemoryEpoch {
            epoch: 1,
            train_kl: 1.0,
            val_kl: 1.0,
            val_naive_kl: 1.0,
            windows_per_s: 1.0,
            windows: steps * 32,
            steps,
        }
    }

    #[test]
    fn the_memory_note_counts_the_steps_and_scales_them_to_the_papers_data() {
        // 0.5 hours: 5 steps an epoch, 100 in 20 epochs; ten times the data, ten times the steps.
        let note = memory_steps_note(&vec![epoch(5); 20], 0.5);
        assert!(
            note.contains("M took 100 optimiser steps in 20 epochs"),
            "{note}"
        );
        assert!(note.contains("would give about 1000"), "{note}");
    }
}
