//! Headline figures at paper sizes, one `name value` line each (`cargo bench -p model`).
//! Threads: rayon's default (all cores) unless RAYON_NUM_THREADS is set.

use std::sync::Arc;
use std::time::Instant;

use model::fast::FastEncoder;
use model::train_vae::VaeTrainer;
use model::vae::frames_to_nchw;
use model::{BatchedPolicy, Bundle, Controller, Memory, MemoryConfig, Vae, VaeConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn frames(n: usize, side: usize) -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    (0..n)
        .map(|_| (0..side * side * 3).map(|_| rng.random()).collect())
        .collect()
}

/// Items per second of `f` (which handles `items` per call), after a warm-up, over at least
/// `min_secs`.
fn rate(items: usize, min_secs: f64, mut f: impl FnMut()) -> f64 {
    f();
    let t = Instant::now();
    let mut calls = 0;
    while calls < 3 || t.elapsed().as_secs_f64() < min_secs {
        f();
        calls += 1;
    }
    (items * calls) as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    support::malloc::keep_large_blocks();
    // `cargo bench` passes `--bench`; a name filter as the first free argument selects figures.
    let filter = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with("--"))
        .unwrap_or_default();
    let want = |name: &str| name.contains(&filter);
    println!("threads {}", rayon::current_num_threads());
    for side in [128, 64] {
        let cfg = VaeConfig {
            image_size: side,
            ..VaeConfig::default()
        };
        let vae = Vae::new(&cfg, 0).unwrap();
        let enc = FastEncoder::from_vae(&vae).unwrap();
        for b in [1, 32] {
            let fr = frames(b, side);
            let refs: Vec<&[u8]> = fr.iter().map(|f| f.as_slice()).collect();
            let name = format!("vae_encode_fps_{side}_b{b}");
            if want(&name) {
                println!(
                    "{name} {:.1}",
                    rate(b, 2.0, || drop(enc.encode(&refs).unwrap()))
                );
            }
            let name = format!("vae_encode_candle_fps_{side}_b{b}");
            if want(&name) {
                let x = frames_to_nchw(&refs, &vae.config).unwrap();
                println!(
                    "{name} {:.1}",
                    rate(b, 2.0, || drop(vae.encode_native(&x).unwrap()))
                );
            }
        }
        let name = format!("vae_train_fps_{side}_b32");
        if want(&name) {
            let mut t = VaeTrainer::new(Vae::new(&cfg, 0).unwrap(), 1e-4, 0.0, 0.5).unwrap();
            let fr = frames(32, side);
            let refs: Vec<&[u8]> = fr.iter().map(|f| f.as_slice()).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            println!(
                "{name} {:.1}",
                rate(32, 5.0, || {
                    t.step(&refs, &mut rng).unwrap();
                })
            );
        }
    }
    // A full policy step (V encode + M step + C) per episode, K episodes at once.
    let dir = std::env::temp_dir().join(format!("model-bench-bundle-{}", std::process::id()));
    let vae = Vae::new(&VaeConfig::default(), 0).unwrap();
    let memory = Memory::new(&MemoryConfig::default(), 1).unwrap();
    Bundle::write(&dir, &vae, &memory).unwrap();
    let bundle = Arc::new(Bundle::load(&dir).unwrap());
    let name = "memory_steps_per_s";
    if want(name) {
        let mut state = model::fast::LstmState::zeros(256);
        let z = vec![0.1f32; 128];
        println!(
            "{name} {:.1}",
            rate(1, 1.0, || bundle.memory.step(&z, [0.1, 0.2], &mut state))
        );
    }
    // M's training step at the paper's sizes (latent 128, LSTM 256), batch 32 x 32 steps, as
    // model/bench/torch_lstm.sh times PyTorch's fused nn.LSTM.
    let name = "memory_train_steps_per_s";
    if want(name) {
        let (batch, seq, latent) = (32, 32, 128);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut t = |d: usize| {
            let v: Vec<f32> = (0..batch * seq * d)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            candle_core::Tensor::from_vec(v, (batch, seq, d), &candle_core::Device::Cpu).unwrap()
        };
        let window = model::memory::Window {
            z: t(latent),
            logvar: t(latent),
            action: t(2),
            next_mu: t(latent),
            next_logvar: t(latent),
        };
        let memory = Memory::new(&MemoryConfig::default(), 1).unwrap();
        let mut trainer = model::train_memory::MemoryTrainer::new(memory, 1e-3, 0.0).unwrap();
        println!(
            "{name} {:.2}",
            rate(1, 3.0, || {
                trainer.step(&window).unwrap();
            })
        );
    }
    let n = Controller::param_count(128, 256);
    for k in [1, 8, 32] {
        let name = format!("policy_steps_per_s_b{k}");
        if !want(&name) {
            continue;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(k as u64);
        let params: Vec<Vec<f32>> = (0..k)
            .map(|_| (0..n).map(|_| rng.random_range(-0.1..0.1)).collect())
            .collect();
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let mut policy = BatchedPolicy::new(bundle.clone(), &refs).unwrap();
        let fr = frames(k, 128);
        let input: Vec<Option<&[u8]>> = fr.iter().map(|f| Some(f.as_slice())).collect();
        println!(
            "{name} {:.1}",
            rate(k, 2.0, || drop(policy.step(&input).unwrap()))
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
