//! The fast inference path against candle, the policy, save/load and the bundle.
mod common;

use std::sync::Arc;

use candle_core::{Device, Tensor};
use common::*;
use model::fast::{FastEncoder, FastMemory, LstmState};
use model::vae::{frames_to_nchw, inputs_to_tensor};
use model::{BatchedPolicy, Bundle, Controller, Memory, Policy, Vae, VaeConfig};

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn fast_encoder_matches_candle() {
    for cfg in [tiny_vae(), VaeConfig::small()] {
        let vae = Vae::new(&cfg, 3).unwrap();
        let frames = random_frames(3, cfg.image_size, 9);
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let x = frames_to_nchw(&refs, &cfg).unwrap();
        let (mu, lv) = vae.encode_native(&x).unwrap();
        // The training path (NHWC im2col convolutions) agrees with candle's conv2d too.
        let (mu2, _) = vae.encode(&inputs_to_tensor(&refs, &cfg).unwrap()).unwrap();
        let mu2 = mu2.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mu = mu.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let d2 = max_diff(&mu, &mu2);
        assert!(d2 < 1e-5, "training encoder differs from candle by {d2}");
        let lv = lv.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let fast = FastEncoder::from_vae(&vae).unwrap().encode(&refs).unwrap();
        let l = cfg.latent;
        let fast_mu: Vec<f32> = fast.chunks(2 * l).flat_map(|r| r[..l].to_vec()).collect();
        let fast_lv: Vec<f32> = fast.chunks(2 * l).flat_map(|r| r[l..].to_vec()).collect();
        let d = max_diff(&mu, &fast_mu).max(max_diff(&lv, &fast_lv));
        assert!(
            d < 1e-5,
            "fast encoder differs from candle by {d} at {cfg:?}"
        );
        assert!(
            mu.iter().any(|v| v.abs() > 1e-3),
            "degenerate test: all means zero"
        );
    }
}

#[test]
fn fast_encoder_is_batch_invariant_bit_for_bit() {
    let cfg = tiny_vae();
    let enc = FastEncoder::from_vae(&Vae::new(&cfg, 1).unwrap()).unwrap();
    // 11 frames: more than one head tile of 8, the last one partly padding.
    let frames = random_frames(11, cfg.image_size, 2);
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let batched = enc.encode(&refs).unwrap();
    let single: Vec<f32> = refs
        .iter()
        .flat_map(|f| enc.encode(&[f]).unwrap())
        .collect();
    assert_eq!(batched, single);
    // The same frames at other positions in another batch.
    let per_frame = batched.len() / refs.len();
    let tail = enc.encode(&refs[3..]).unwrap();
    assert_eq!(tail, batched[3 * per_frame..]);
}

#[test]
fn fast_memory_matches_candle() {
    let cfg = tiny_memory();
    let m = Memory::new(&cfg, 4).unwrap();
    let fast = FastMemory::from_memory(&m).unwrap();
    let x = random_params(cfg.input(), 1.0, 5);
    let (h0, c0) = (
        random_params(cfg.hidden, 0.5, 6),
        random_params(cfg.hidden, 0.5, 7),
    );
    let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), (1, v.len()), &Device::Cpu).unwrap();
    let (h, c) = m.step(&t(&x), &t(&h0), &t(&c0)).unwrap();
    let mut state = LstmState { h: h0, c: c0 };
    fast.step(
        &x[..cfg.latent],
        [x[cfg.latent], x[cfg.latent + 1]],
        &mut state,
    );
    let d = max_diff(&h.flatten_all().unwrap().to_vec1().unwrap(), &state.h).max(max_diff(
        &c.flatten_all().unwrap().to_vec1().unwrap(),
        &state.c,
    ));
    assert!(d < 1e-5, "fast LSTM differs from candle by {d}");
}

fn tiny_bundle(name: &str, seed: u64) -> (TempDir, String) {
    let dir = tempdir(name);
    let vae = Vae::new(&tiny_vae(), seed).unwrap();
    let mem = Memory::new(&tiny_memory(), seed + 1).unwrap();
    let hash = Bundle::write(&dir, &vae, &mem).unwrap();
    (dir, hash)
}

#[test]
fn sampled_z_is_seeded_per_episode_and_spread_by_vs_posterior() {
    let (dir, _) = tiny_bundle("sampled", 12);
    let bundle = Arc::new(Bundle::load(&dir).unwrap());
    let params = random_params(bundle.controller_params(), 1.0, 7);
    let refs = [params.as_slice(); 3];
    let drive = |seeds: Option<&[u64]>| {
        let mut p = BatchedPolicy::new(bundle.clone(), &refs).unwrap();
        if let Some(s) = seeds {
            p = p.sampling_z(s).unwrap();
        }
        (0..4)
            .map(|t| {
                let frame = random_frames(1, 64, 50 + t).remove(0);
                p.step(&[Some(frame.as_slice()); 3]).unwrap()
            })
            .collect::<Vec<_>>()
    };
    let mean = drive(None);
    let sampled = drive(Some(&[1, 1, 2]));
    assert_eq!(
        sampled,
        drive(Some(&[1, 1, 2])),
        "the same seeds draw the same z"
    );
    let per_episode = |run: &[Vec<Option<model::Action>>], i: usize| -> Vec<_> {
        run.iter().map(|step| step[i]).collect()
    };
    // Same controller and frames: the mean gives one action sequence for all three episodes;
    // the draws differ by seed, not by the episode's slot.
    assert_eq!(per_episode(&mean, 0), per_episode(&mean, 2));
    assert_eq!(per_episode(&sampled, 0), per_episode(&sampled, 1));
    assert_ne!(per_episode(&sampled, 0), per_episode(&sampled, 2));
    assert_ne!(per_episode(&sampled, 0), per_episode(&mean, 0));
    let e = BatchedPolicy::new(bundle.clone(), &refs)
        .unwrap()
        .sampling_z(&[1])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("1 noise seeds given for 3 episodes"), "{e}");
}

#[test]
fn batched_policy_equals_single_policies() {
    let (dir, _) = tiny_bundle("batched", 10);
    let bundle = Arc::new(Bundle::load(&dir).unwrap());
    let n = bundle.controller_params();
    assert_eq!(n, Controller::param_count(8, 16));
    let k = 4;
    let params: Vec<Vec<f32>> = (0..k)
        .map(|i| random_params(n, 1.0, 100 + i as u64))
        .collect();
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut batched = BatchedPolicy::new(bundle.clone(), &refs).unwrap();
    let mut singles: Vec<Policy> = params
        .iter()
        .map(|p| Policy::new(bundle.clone(), p).unwrap())
        .collect();
    for t in 0..6 {
        let frames = random_frames(k, 64, 1000 + t);
        // Episode 2 ends after step 3: it gets no more frames.
        let input: Vec<Option<&[u8]>> = frames
            .iter()
            .enumerate()
            .map(|(i, f)| (i != 2 || t < 3).then_some(f.as_slice()))
            .collect();
        let got = batched.step(&input).unwrap();
        for i in 0..k {
            match input[i] {
                Some(f) => assert_eq!(
                    got[i],
                    Some(singles[i].step(f).unwrap()),
                    "episode {i} step {t}"
                ),
                None => assert_eq!(got[i], None),
            }
            assert_eq!(batched.state(i), singles[i].state());
        }
    }
    assert!(
        singles[0].state().h.iter().any(|v| v.abs() > 1e-4),
        "LSTM state not carried"
    );
    let e = batched.step(&[None]).unwrap_err().to_string();
    assert!(e.contains("1 frames given for 4 episodes"), "{e}");
    let e = singles[0].step(&[0u8; 10]).unwrap_err().to_string();
    assert!(e.contains("64x64x3"), "{e}");
    // Simulator frames: the same actions, and a clear error for a camera of another size.
    let frame = sim::Frame {
        width: 64,
        height: 64,
        rgb: random_frames(1, 64, 5).remove(0),
    };
    let mut a = Policy::new(bundle.clone(), &params[0]).unwrap();
    let mut b = Policy::new(bundle.clone(), &params[0]).unwrap();
    assert_eq!(a.step_frame(&frame).unwrap(), b.step(&frame.rgb).unwrap());
    let act: sim::Action = a.step_frame(&frame).unwrap().into();
    assert!(act.steer.is_finite());
    let e = a
        .step_frame(&sim::Frame::new(128, 96))
        .unwrap_err()
        .to_string();
    assert!(e.contains("128x96") && e.contains("64x64"), "{e}");
    let e = batched
        .step_frames(&[None, None, Some(&sim::Frame::new(32, 32)), None])
        .unwrap_err()
        .to_string();
    assert!(e.contains("32x32"), "{e}");
}

#[test]
fn save_load_round_trip_is_bit_identical() {
    let dir = tempdir("roundtrip");
    let vae = Vae::new(&tiny_vae(), 21).unwrap();
    vae.save(&dir).unwrap();
    let back = Vae::load(&dir).unwrap();
    for (name, t) in vae.params.tensors() {
        let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = back
            .weight(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} changed"
        );
    }
    let m = Memory::new(&tiny_memory(), 22).unwrap();
    m.save(&dir).unwrap();
    let back = Memory::load(&dir).unwrap();
    for (name, t) in m.params.tensors() {
        let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = back
            .weight(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} changed"
        );
    }
    // Writing the same weights again gives the same bytes, hence the same bundle hash.
    let (d1, h1) = tiny_bundle("same-a", 30);
    let (_, h2) = tiny_bundle("same-b", 30);
    assert_eq!(h1, h2);
    assert_eq!(Bundle::load(&d1).unwrap().hash(), h1);
}

#[test]
fn bundle_hash_changes_with_any_weight() {
    let (dir, hash) = tiny_bundle("hash", 40);
    let vae = Vae::load(&dir).unwrap();
    let mem = Memory::load(&dir).unwrap();
    let mut seen = std::collections::HashSet::from([hash.clone()]);
    // Nudge one element of each tensor in turn, in V and in M.
    for (which, names) in [
        ("vae", vae.params.shapes()),
        ("memory", mem.params.shapes()),
    ] {
        for name in names.keys() {
            let (v2, m2) = (Vae::load(&dir).unwrap(), Memory::load(&dir).unwrap());
            let params = if which == "vae" {
                &v2.params
            } else {
                &m2.params
            };
            let t = params.tensors()[name].clone();
            let mut vals = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            vals[0] += 1e-3;
            let var = params
                .vars()
                .into_iter()
                .find(|v| v.as_tensor().id() == t.id())
                .unwrap();
            var.set(&Tensor::from_vec(vals, t.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let out = tempdir("hash-out");
            let h = Bundle::write(&out, &v2, &m2).unwrap();
            assert!(
                seen.insert(h),
                "hash unchanged after changing {which} `{name}`"
            );
        }
    }
}

#[test]
fn corrupt_and_mismatched_bundles_are_clear_errors() {
    // A flipped byte in the weights: named by file and SHA-256.
    let (dir, _) = tiny_bundle("corrupt", 50);
    let path = dir.join("vae.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&path, &bytes).unwrap();
    let e = format!("{:#}", Bundle::load(&dir).err().unwrap());
    assert!(e.contains("vae.safetensors has SHA-256"), "{e}");

    // A truncated file: named by file and size.
    let (dir, _) = tiny_bundle("truncated", 51);
    let path = dir.join("memory.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", Bundle::load(&dir).err().unwrap());
    assert!(
        e.contains("memory.safetensors has") && e.contains("bytes, the manifest says"),
        "{e}"
    );

    // A missing file.
    let (dir, _) = tiny_bundle("missing", 52);
    std::fs::remove_file(dir.join("vae.json")).unwrap();
    let e = format!("{:#}", Bundle::load(&dir).err().unwrap());
    assert!(e.contains("vae.json"), "{e}");

    // Weights of another size under a consistent manifest: the tensor and both shapes named.
    let dir = tempdir("mismatch");
    let other = VaeConfig {
        latent: 8,
        channels: [8, 16, 16, 16],
        ..tiny_vae()
    };
    Vae::new(&other, 1).unwrap().save(&dir).unwrap();
    let wrong = dir.join("vae.safetensors");
    let (dir2, _) = tiny_bundle("mismatch2", 53);
    std::fs::copy(&wrong, dir2.join("vae.safetensors")).unwrap();
    let e = format!("{:#}", Vae::load(&dir2).err().unwrap());
    assert!(
        e.contains("tensor `enc.3.weight` has shape [16, 16, 4, 4], expected [32, 16, 4, 4]"),
        "{e}"
    );

    // A wrong controller vector length.
    let (dir, _) = tiny_bundle("ctrl", 54);
    let bundle = Arc::new(Bundle::load(&dir).unwrap());
    let e = Policy::new(bundle, &[0.0; 5]).err().unwrap().to_string();
    assert!(e.contains("has 5 numbers, expected 75"), "{e}");
}

#[test]
fn bundle_and_policies_cross_threads() {
    fn send_sync<T: Send + Sync>() {}
    fn send<T: Send>() {}
    send_sync::<Bundle>();
    send::<Policy>();
    send::<BatchedPolicy>();
}

#[test]
fn policy_drives_the_simulator() {
    // What a worker does: frames from the simulator in, actions out, for a few episodes at once.
    let dir = tempdir("drive");
    let (vae, mem) = (tiny_vae(), tiny_memory());
    let hash = Bundle::write_untrained(&dir, &vae, &mem, 3).unwrap();
    let bundle = Arc::new(Bundle::load_expecting(&dir, &hash).unwrap());
    let camera = sim::CameraConfig::sized(64, 64);
    let mut envs: Vec<sim::Env> = (0..2)
        .map(|_| {
            sim::Env::new(sim::EnvConfig {
                camera: Some(camera.clone()),
                ..Default::default()
            })
            .unwrap()
        })
        .collect();
    let (start, goal) = sim::benchmark::poses(sim::TownId::Town01, sim::Task::Straight)[0];
    for (i, env) in envs.iter_mut().enumerate() {
        let spec = sim::EpisodeSpec {
            start,
            goal,
            traffic: Default::default(),
        };
        env.reset(spec, i as u64).unwrap();
    }
    let params: Vec<Vec<f32>> = (0..2)
        .map(|i| random_params(bundle.controller_params(), 0.3, i))
        .collect();
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut policy = BatchedPolicy::new(bundle, &refs).unwrap();
    let mut returns = [0f32; 2];
    for _ in 0..50 {
        let frames: Vec<Option<&sim::Frame>> = envs
            .iter()
            .map(|e| (!e.done()).then(|| e.frame()))
            .collect();
        let actions = policy.step_frames(&frames).unwrap();
        for (i, a) in actions.into_iter().enumerate() {
            if let Some(a) = a {
                returns[i] += envs[i].step(a.into()).unwrap().reward;
            }
        }
    }
    assert!(returns.iter().all(|r| r.is_finite()), "{returns:?}");
}
