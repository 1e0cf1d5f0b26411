//! Encoding a frame data set once into latents (mean and log-variance per frame) for M's
//! training, with the fast encoder; shard boundaries are kept.

use std::path::Path;

use anyhow::Result;

use crate::dataset::{Dataset, DatasetWriter, KIND_LATENTS, Value, latent_arrays};
use crate::fast::FastEncoder;
use crate::train_vae::check_frames;
use crate::vae::Vae;

pub fn encode_dataset(vae: &Vae, data: &Dataset, out: &Path, batch: usize) -> Result<usize> {
    check_frames(data, &vae.config)?;
    let enc = FastEncoder::from_vae(vae)?;
    let l = vae.config.latent;
    let shard_rows = data
        .manifest
        .shards
        .iter()
        .map(|s| s.rows)
        .max()
        .unwrap_or(1)
        .max(1);
    let attrs = serde_json::json!({ "source": data.dir.display().to_string(), "vae": vae.config });
    let mut w = DatasetWriter::create(out, KIND_LATENTS, latent_arrays(l), shard_rows, attrs)?;
    let pb = crate::progress::bar(data.rows() as u64, "encode", "frames");
    for i in 0..data.shards() {
        let s = data.read_shard(i)?;
        let frames: Vec<&[u8]> = s
            .u8("frames")?
            .chunks_exact(vae.config.frame_bytes())
            .collect();
        let (actions, episode) = (s.f32("actions")?, s.u32("episode")?);
        let mut row = 0;
        for chunk in frames.chunks(batch.max(1)) {
            let z = enc.encode(chunk)?;
            for zr in z.chunks_exact(2 * l) {
                w.push(&[
                    Value::F32(&zr[..l]),
                    Value::F32(&zr[l..]),
                    Value::F32(&actions[row * 2..row * 2 + 2]),
                    Value::U32(&episode[row..row + 1]),
                ])?;
                row += 1;
            }
            pb.inc(chunk.len() as u64);
        }
    }
    pb.finish_and_clear();
    Ok(w.finish()?.rows())
}
