//! The data set format, V's and M's training, and encoding.
mod common;

use common::*;
use model::dataset::{
    Dataset, DatasetWriter, KIND_FRAMES, KIND_LATENTS, MEASUREMENTS, Value, frame_arrays,
    latent_arrays,
};
use model::fast::FastEncoder;
use model::score::score_segmentation;
use model::train_memory::{MemoryTrainOptions, train_memory};
use model::train_vae::{VaeTarget, VaeTrainOptions, VaeTrainer, evaluate_shards, train_vae};
use model::{MemoryConfig, Vae};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A frame data set of `n` synthetic frames, episodes of 10 frames.
fn frame_dataset(name: &str, n: usize, shard_rows: usize) -> (TempDir, Vec<Vec<u8>>) {
    let dir = tempdir(name);
    let frames = synthetic_frames(n, 64, 7);
    write_frames(&dir, &frames, shard_rows, true);
    (dir, frames)
}

/// A frame data set from [`frame_dataset`], opened, and an empty folder for V's checkpoints.
fn vae_case(name: &str, n: usize, shard_rows: usize) -> (TempDir, Dataset, TempDir) {
    let (dir, _) = frame_dataset(name, n, shard_rows);
    let data = Dataset::open(&dir).unwrap();
    (dir, data, tempdir(&format!("{name}-out")))
}

/// Writes `frames` as a frame data set, with or without their segmentations.
fn write_frames(dir: &std::path::Path, frames: &[Vec<u8>], shard_rows: usize, segmentation: bool) {
    let arrays = frame_arrays(64)
        .into_iter()
        .filter(|a| segmentation || a.name != "segmentation")
        .collect();
    let mut w = DatasetWriter::create(
        dir,
        KIND_FRAMES,
        arrays,
        shard_rows,
        serde_json::json!({"image_size": 64}),
    )
    .unwrap();
    for (i, f) in frames.iter().enumerate() {
        let a = [(i as f32 * 0.1).sin(), 0.5];
        let m = [20.0, 1.0, 0.0, 0.0, 0.0];
        let (seg, episode) = (synthetic_segmentation(f), [(i / 10) as u32]);
        let mut row = vec![
            Value::U8(f),
            Value::F32(&a),
            Value::F32(&m),
            Value::U32(&episode),
            Value::U8(&[1]),
        ];
        if segmentation {
            row.push(Value::U8(&seg));
        }
        row.extend([Value::U8(&[0]), Value::F32(&a)]);
        w.push(&row).unwrap();
    }
    assert_eq!(w.finish().unwrap().rows(), frames.len());
}

#[test]
fn dataset_round_trip_and_errors() {
    let (dir, frames) = frame_dataset("data", 25, 10);
    let data = Dataset::open(&dir).unwrap();
    assert_eq!((data.shards(), data.rows()), (3, 25));
    let mut back = Vec::new();
    for i in 0..3 {
        let s = data.read_shard(i).unwrap();
        back.extend(
            s.u8("frames")
                .unwrap()
                .chunks(64 * 64 * 3)
                .map(|c| c.to_vec()),
        );
        assert_eq!(s.row_len("measurements").unwrap(), MEASUREMENTS.len());
        assert_eq!(s.u32("episode").unwrap()[0], (i * 10 / 10) as u32);
    }
    assert_eq!(back, frames);
    // The header is plain NumPy: dtype, shape.
    let bytes = std::fs::read(dir.join("shard-00002.frames.npy")).unwrap();
    assert!(
        String::from_utf8_lossy(&bytes[..128])
            .contains("'descr': '|u1', 'fortran_order': False, 'shape': (5, 64, 64, 3)")
    );

    // A flipped byte: the shard read fails naming the file.
    let path = dir.join("shard-00001.actions.npy");
    let mut b = std::fs::read(&path).unwrap();
    let last = b.len() - 1;
    b[last] ^= 0x40;
    std::fs::write(&path, &b).unwrap();
    let e = format!("{:#}", data.read_shard(1).err().unwrap());
    assert!(
        e.contains("shard-00001.actions.npy") && e.contains("corrupt"),
        "{e}"
    );
    // A truncated file: opening fails naming the file.
    std::fs::write(&path, &b[..b.len() - 7]).unwrap();
    let e = format!("{:#}", Dataset::open(&dir).err().unwrap());
    assert!(
        e.contains("shard-00001.actions.npy") && e.contains("truncated"),
        "{e}"
    );
    // A missing manifest.
    let e = format!("{:#}", Dataset::open(&dir.join("nowhere")).err().unwrap());
    assert!(e.contains("manifest.json"), "{e}");
    // Wrong values are rejected when writing.
    let mut w = DatasetWriter::create(
        &tempdir("bad-row"),
        KIND_FRAMES,
        frame_arrays(64),
        4,
        serde_json::Value::Null,
    )
    .unwrap();
    let e = w.push(&[Value::U8(&[0; 5])]).unwrap_err().to_string();
    assert!(e.contains("row has 1 values"), "{e}");
}

#[test]
fn vae_training_lowers_held_out_loss() {
    let cfg = tiny_vae();
    let train = synthetic_frames(256, 64, 1);
    let held_out = synthetic_frames(64, 64, 2);
    let held: Vec<&[u8]> = held_out.iter().map(|f| f.as_slice()).collect();
    let mut t = VaeTrainer::new(Vae::new(&cfg, 0).unwrap(), 3e-3, 0.0, 0.0).unwrap();
    let before = t.evaluate(&held, 32).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for step in 0..300 {
        let batch: Vec<&[u8]> = (0..16)
            .map(|i| train[(step * 16 + i) % train.len()].as_slice())
            .collect();
        let l = t.step(&batch, &mut rng).unwrap();
        assert!(l.total.is_finite());
    }
    let after = t.evaluate(&held, 32).unwrap();
    eprintln!("V held-out loss {before:?} -> {after:?}");
    assert!(
        after.total < 0.3 * before.total,
        "held-out loss {} -> {} (reconstruction {} -> {})",
        before.total,
        after.total,
        before.reconstruction,
        after.reconstruction
    );
}

#[test]
fn a_vae_learns_to_draw_the_segmentation_of_what_it_sees() {
    let (_dir, data, out) = vae_case("vae-seg", 120, 40);
    let opts = VaeTrainOptions {
        epochs: 6,
        batch: 8,
        lr: 3e-3,
        val_fraction: 0.34,
        kl_tolerance: 0.0,
        target: VaeTarget::Segmentation,
        ..Default::default()
    };
    let h = train_vae(&data, &out, &tiny_vae(), &opts, false).unwrap();
    let val = [2usize];
    let untrained = Vae::new(&tiny_vae(), opts.seed).unwrap();
    let score = |vae: &Vae, target| evaluate_shards(vae, &data, &val, target, 8, 0.0).unwrap();
    let (before, after) = (
        score(&untrained, VaeTarget::Segmentation),
        score(&Vae::load(&out).unwrap(), VaeTarget::Segmentation),
    );
    assert_eq!(h.last().unwrap().val_loss, after.total);
    assert!(
        after.reconstruction < 0.5 * before.reconstruction,
        "segmentation loss {} -> {}",
        before.reconstruction,
        after.reconstruction
    );
    // It drew the classes, not the frames: against the frames it does worse.
    let as_frames = score(&Vae::load(&out).unwrap(), VaeTarget::Frame);
    assert!(
        as_frames.reconstruction > 2.0 * after.reconstruction,
        "{as_frames:?} vs {after:?}"
    );

    // Read back as classes, the trained V's drawing matches more pixels than an untrained one's.
    let classes = |vae: &Vae| {
        let scores = score_segmentation(vae, &data, VaeTarget::Segmentation, 16).unwrap();
        let all = scores.last().unwrap().clone();
        assert_eq!((all.weather, all.frames), (None, 120));
        all.pixel_accuracy
    };
    let (untrained_acc, trained_acc) = (classes(&untrained), classes(&Vae::load(&out).unwrap()));
    assert!(
        trained_acc > untrained_acc + 0.1,
        "pixel accuracy {untrained_acc} -> {trained_acc}"
    );
    let e = score_segmentation(&untrained, &data, VaeTarget::Frame, 16).unwrap_err();
    assert!(e.to_string().contains("draws no classes"), "{e}");

    // A data set without segmentations is refused with the reason.
    let bare = tempdir("vae-seg-bare");
    write_frames(&bare, &synthetic_frames(20, 64, 3), 10, false);
    let e = train_vae(
        &Dataset::open(&bare).unwrap(),
        &tempdir("vae-seg-bare-out"),
        &tiny_vae(),
        &opts,
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no `segmentation` array"), "{e}");
}

#[test]
fn train_vae_checkpoints_and_resumes() {
    let (_dir, data, out) = vae_case("vae-data", 40, 10);
    let opts = VaeTrainOptions {
        epochs: 1,
        batch: 8,
        val_fraction: 0.25,
        ..Default::default()
    };
    let h = train_vae(&data, &out, &tiny_vae(), &opts, false).unwrap();
    assert_eq!(h.len(), 1);
    assert!(h[0].val_loss.is_finite() && h[0].frames_per_s > 0.0);
    let opts2 = VaeTrainOptions { epochs: 2, ..opts };
    let h = train_vae(&data, &out, &tiny_vae(), &opts2, true).unwrap();
    assert_eq!(h.iter().map(|e| e.epoch).collect::<Vec<_>>(), vec![1, 2]);
    // Stopping after epoch 1 and resuming gives the same weights as 2 epochs in one go:
    // the checkpoint carries the optimiser's moments and the shuffles are seeded per epoch.
    let straight = tempdir("vae-out-straight");
    train_vae(&data, &straight, &tiny_vae(), &opts2, false).unwrap();
    let (a, b) = (Vae::load(&out).unwrap(), Vae::load(&straight).unwrap());
    for (name, t) in a.params.tensors() {
        let x = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let y = b
            .weight(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(
            x, y,
            "{name} differs between resumed and uninterrupted training"
        );
    }

    // Encoding keeps rows, shards, actions and episodes, and matches the fast encoder.
    let vae = Vae::load(&out).unwrap();
    let lat = tempdir("latents");
    assert_eq!(
        model::encode::encode_dataset(&vae, &data, &lat, 16).unwrap(),
        40
    );
    let latents = Dataset::open(&lat).unwrap();
    assert_eq!(
        (latents.manifest.kind.as_str(), latents.shards()),
        (KIND_LATENTS, 4)
    );
    let s = latents.read_shard(0).unwrap();
    let frames = data.read_shard(0).unwrap();
    let f0 = &frames.u8("frames").unwrap()[..64 * 64 * 3];
    let z = FastEncoder::from_vae(&vae)
        .unwrap()
        .encode_mean(&[f0])
        .unwrap();
    assert_eq!(&s.f32("mu").unwrap()[..8], z.as_slice());
    assert_eq!(s.f32("actions").unwrap(), frames.f32("actions").unwrap());

    // A data set of another frame size is refused with both sizes named.
    let e = train_vae(&data, &out, &model::VaeConfig::default(), &opts2, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("[64, 64, 3]") && e.contains("[128, 128, 3]"),
        "{e}"
    );
}

/// Latents with action-driven dynamics: z_{t+1} = 0.9 z_t rotated + B a_t, encoder sigma 0.2.
fn latent_dataset(name: &str, cfg: &MemoryConfig) -> TempDir {
    let dir = tempdir(name);
    let l = cfg.latent;
    let mut w = DatasetWriter::create(
        &dir,
        KIND_LATENTS,
        latent_arrays(l),
        200,
        serde_json::Value::Null,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for ep in 0..20u32 {
        let mut z: Vec<f32> = (0..l).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _ in 0..50 {
            let a = [
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            ];
            let lv = vec![(0.2f32 * 0.2).ln(); l];
            w.push(&[
                Value::F32(&z),
                Value::F32(&lv),
                Value::F32(&a),
                Value::U32(&[ep]),
            ])
            .unwrap();
            let prev = z.clone();
            for i in 0..l {
                z[i] =
                    0.9 * prev[(i + 1) % l] + 0.5 * a[i % 2] * if i < l / 2 { 1.0 } else { -1.0 };
            }
        }
    }
    w.finish().unwrap();
    dir
}

#[test]
fn memory_beats_the_naive_predictor() {
    let cfg = MemoryConfig {
        latent: 8,
        action: 2,
        hidden: 32,
    };
    let dir = latent_dataset("latents-m", &cfg);
    let data = Dataset::open(&dir).unwrap();
    let out = tempdir("memory-out");
    let opts = MemoryTrainOptions {
        epochs: 30,
        batch: 8,
        seq: 16,
        lr: 1e-2,
        val_fraction: 0.2,
        ..Default::default()
    };
    let h = train_memory(&data, &out, &cfg, &opts, false).unwrap();
    let last = h.last().unwrap();
    eprintln!(
        "M held-out KL {} (first epoch {}), naive {}",
        last.val_kl, h[0].val_kl, last.val_naive_kl
    );
    assert!(
        last.val_kl < 0.5 * last.val_naive_kl,
        "M's held-out KL {} vs naive {}",
        last.val_kl,
        last.val_naive_kl
    );
    assert!(last.val_kl < h[0].val_kl, "no progress: {h:?}");
    // One step per batch of 8 windows, and every epoch the same windows' count.
    assert!(h[0].windows > 8, "{h:?}");
    assert!(
        h.iter()
            .all(|e| e.windows == h[0].windows && e.steps == e.windows.div_ceil(8)),
        "{h:?}"
    );
    model::Memory::load(&out).unwrap();

    // Resuming M after 2 of 4 epochs ends where 4 epochs in one go end, bit for bit.
    let short = MemoryTrainOptions {
        epochs: 4,
        ..opts.clone()
    };
    let (a, b) = (tempdir("memory-a"), tempdir("memory-b"));
    train_memory(&data, &a, &cfg, &short, false).unwrap();
    train_memory(
        &data,
        &b,
        &cfg,
        &MemoryTrainOptions { epochs: 2, ..opts },
        false,
    )
    .unwrap();
    let h = train_memory(&data, &b, &cfg, &short, true).unwrap();
    assert_eq!(h.len(), 4);
    let (ma, mb) = (
        model::Memory::load(&a).unwrap(),
        model::Memory::load(&b).unwrap(),
    );
    for (name, t) in ma.params.tensors() {
        let x = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let y = mb
            .weight(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(
            x, y,
            "{name} differs between resumed and uninterrupted training"
        );
    }
}

/// Road IoU over some frames: `drawn[i]` the classes a predictor gives frame i, `truth[i]` the
/// simulator's.
fn road_iou(drawn: &[Vec<u8>], truth: &[&[u8]]) -> f64 {
    use sim::SegClass;
    let road = |c: u8| c == SegClass::Road as u8 || c == SegClass::LaneMarking as u8;
    let (mut both, mut either) = (0u64, 0u64);
    for (d, t) in drawn.iter().zip(truth) {
        for (&a, &b) in d.iter().zip(t.iter()) {
            both += (road(a) && road(b)) as u64;
            either += (road(a) || road(b)) as u64;
        }
    }
    both as f64 / either.max(1) as f64
}

#[test]
fn v_drawing_the_road_beats_a_constant_road_below_the_horizon_on_held_out_frames() {
    use model::collect::{CollectOptions, collect};
    use model::score::drawn_classes;
    use model::vae::inputs_to_tensor;
    use sim::{CameraConfig, SegClass, TownId};
    // Town01 as the expert drives it, traffic and noise included: 600 frames, the last shard
    // held out.
    let dir = tempdir("seg-vs-constant");
    let side = 64;
    collect(
        &dir,
        &CollectOptions {
            town: TownId::Town01,
            frames: 600,
            image_size: side,
            shard_rows: 200,
            seed: 5,
            ..CollectOptions::default()
        },
    )
    .unwrap();
    let data = Dataset::open(&dir).unwrap();
    let out = tempdir("seg-vs-constant-out");
    let opts = VaeTrainOptions {
        epochs: 8,
        batch: 16,
        lr: 3e-3,
        val_fraction: 0.34,
        kl_tolerance: 0.0,
        target: VaeTarget::Road,
        ..Default::default()
    };
    train_vae(&data, &out, &tiny_vae(), &opts, false).unwrap();
    let vae = Vae::load(&out).unwrap();

    let shard = data.read_shard(2).unwrap();
    let (frames, segs) = (
        shard.u8("frames").unwrap(),
        shard.u8("segmentation").unwrap(),
    );
    let fb = side * side * 3;
    let inputs: Vec<&[u8]> = frames.chunks_exact(fb).collect();
    let truth: Vec<&[u8]> = segs.chunks_exact(side * side).collect();
    let (mu, _) = vae
        .encode(&inputs_to_tensor(&inputs, &vae.config).unwrap())
        .unwrap();
    let drawn: Vec<f32> = vae
        .decode(&mu)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let by_v: Vec<Vec<u8>> = drawn
        .chunks_exact(fb)
        .map(|d| drawn_classes(d, VaeTarget::Road).unwrap())
        .collect();
    // The constant: road on every row below the horizon (where the ground 1 km ahead shows).
    let camera = CameraConfig::sized(side, side);
    let (_, horizon) = camera.project([1000.0, 0.0, -camera.height_m]).unwrap();
    let constant: Vec<u8> = (0..side * side)
        .map(|p| match (p / side) as f32 > horizon {
            true => SegClass::Road as u8,
            false => SegClass::Sky as u8,
        })
        .collect();
    let constant = vec![constant; truth.len()];
    let (v, c) = (road_iou(&by_v, &truth), road_iou(&constant, &truth));
    assert!(v > c + 0.1, "road IoU: V {v:.3}, the constant {c:.3}");
}
