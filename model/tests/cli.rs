//! The `model` command end to end on a tiny data set: train V, encode, train M, bundle, inspect,
//! reconstruction picture, and a clear error on bad input.
mod common;

use std::process::Command;

use common::*;
use model::dataset::{DatasetWriter, KIND_FRAMES, Value, frame_arrays};

fn model(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_model"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn collect_records_expert_driving() {
    let root = tempdir("collect");
    let out = root.join("data");
    let o = out.display().to_string();
    let (ok, stdout, err) = model(&[
        "collect",
        "--out",
        &o,
        "--frames",
        "120",
        "--image-size",
        "64",
        "--shard-rows",
        "50",
        "--weathers",
        "1,HardRainNoon",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("collected 120 frames"), "{stdout}");
    let data = model::dataset::Dataset::open(&out).unwrap();
    assert_eq!((data.rows(), data.shards()), (120, 3));
    let s = data.read_shard(0).unwrap();
    let frames = s.u8("frames").unwrap();
    assert!(
        frames
            .chunks(64 * 64 * 3)
            .any(|f| f != &frames[..64 * 64 * 3]),
        "all frames identical"
    );
    let weather = s.u8("weather").unwrap();
    assert!(weather.iter().all(|w| [1, 6].contains(w)), "{weather:?}");
    let speed: Vec<f32> = s
        .f32("measurements")
        .unwrap()
        .chunks(5)
        .map(|m| m[0])
        .collect();
    assert!(
        speed.iter().any(|&v| v > 1.0),
        "the expert never drove: {speed:?}"
    );
    let actions = s.f32("actions").unwrap();
    assert!(
        actions
            .iter()
            .all(|a| a.is_finite() && (-1.0..=1.0).contains(a))
    );
    // The planner's command and the expert's clean action, row by row: the clean action is
    // what the expert steered before its noise, so the two differ only while noise is on.
    let mut commands = Vec::new();
    let mut clean = Vec::new();
    for i in 0..data.shards() {
        let s = data.read_shard(i).unwrap();
        commands.extend(s.u8("command").unwrap().iter().copied());
        clean.extend(s.f32("clean_actions").unwrap());
    }
    assert_eq!(commands.len(), 120);
    assert!(commands.iter().all(|&c| c < 4), "{commands:?}");
    assert_eq!(clean.len(), 240);
    assert!(
        clean
            .iter()
            .all(|a| a.is_finite() && (-1.0..=1.0).contains(a))
    );
    let (ok, stdout, err) = model(&["check-data", &o]);
    assert!(
        ok && stdout.contains("120 rows in 3 shards, all checksums match"),
        "{stdout}{err}"
    );
    let shard = out.join("shard-00001.frames.npy");
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[200] ^= 1;
    std::fs::write(&shard, bytes).unwrap();
    let (ok, _, err) = model(&["check-data", &o]);
    assert!(
        !ok && err.contains("shard-00001.frames.npy") && err.contains("corrupt"),
        "{err}"
    );
    // Bad options are clear errors, and nothing is written.
    for (flag, value, says) in [
        ("--town", "Town09", "--town Town09"),
        ("--material-jitter", "1.5", "material jitter"),
    ] {
        let out = root.join(format!("bad{flag}"));
        let (ok, _, err) = model(&["collect", "--out", &out.display().to_string(), flag, value]);
        assert!(!ok && err.contains(says), "{err}");
        assert!(!out.exists(), "{flag} {value} wrote {}", out.display());
    }
}

#[test]
fn pipeline_from_frames_to_bundle() {
    let root = tempdir("cli");
    let data = root.join("frames");
    let mut w = DatasetWriter::create(
        &data,
        KIND_FRAMES,
        frame_arrays(64),
        12,
        serde_json::Value::Null,
    )
    .unwrap();
    for (i, f) in synthetic_frames(36, 64, 5).iter().enumerate() {
        let a = [0.1, 0.5];
        w.push(&[
            Value::U8(f),
            Value::F32(&a),
            Value::F32(&[0.0; 5]),
            Value::U32(&[(i / 12) as u32]),
            Value::U8(&[1]),
            Value::U8(&synthetic_segmentation(f)),
            Value::U8(&[0]),
            Value::F32(&a),
        ])
        .unwrap();
    }
    w.finish().unwrap();
    let p = |name: &str| root.join(name).display().to_string();
    let d = data.display().to_string();

    let (ok, out, err) = model(&[
        "train-vae",
        "--data",
        &d,
        "--out",
        &p("vae"),
        "--image-size",
        "64",
        "--latent",
        "8",
        "--epochs",
        "1",
        "--batch",
        "12",
        "--val-fraction",
        "0.34",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("trained V"), "{out}");
    assert!(
        err.contains("V epoch 1: train loss"),
        "per-epoch log line missing: {err}"
    );

    let (ok, _, err) = model(&[
        "encode",
        "--vae",
        &p("vae"),
        "--data",
        &d,
        "--out",
        &p("latents"),
    ]);
    assert!(ok, "{err}");
    let (ok, out, err) = model(&[
        "train-memory",
        "--data",
        &p("latents"),
        "--out",
        &p("memory"),
        "--hidden",
        "16",
        "--epochs",
        "2",
        "--seq",
        "4",
        "--val-fraction",
        "0.34",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("naive predictor"), "{out}");
    let (ok, _, err) = model(&[
        "train-memory",
        "--data",
        &p("latents"),
        "--out",
        &p("m0"),
        "--seq",
        "0",
    ]);
    assert!(
        !ok && err.contains("--seq") && !err.contains("panicked"),
        "{err}"
    );

    let (ok, hash, err) = model(&[
        "bundle",
        "--vae",
        &p("vae"),
        "--memory",
        &p("memory"),
        "--out",
        &p("bundle"),
    ]);
    assert!(ok, "{err}");
    let (ok, out, err) = model(&["inspect", &p("bundle")]);
    assert!(ok, "{err}");
    assert!(out.contains(&format!("hash {}", hash.trim())), "{out}");
    assert!(out.contains("controller_params 75"), "{out}");

    // IL on z: C fitted to the clean actions, a controller file naming the bundle.
    let (ok, out, err) = model(&[
        "imitate",
        "--bundle",
        &p("bundle"),
        "--data",
        &d,
        "--out",
        &p("il.json"),
        "--epochs",
        "3",
        "--heads",
        "4",
        "--val-fraction",
        "0.34",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("IL on z (conditional): held-out loss"),
        "{out}"
    );
    let il: model::imitate::ImitationFile = support::read_json(&root.join("il.json")).unwrap();
    assert_eq!(il.parameters.len(), 4 * 75);
    assert_eq!(il.bundle_hash, hash.trim());
    assert_eq!(
        (il.rows, il.held_out_rows, il.held_out_loss.len()),
        (24, 12, 3)
    );

    let png = p("recon.png");
    let (ok, _, err) = model(&[
        "recon",
        "--vae",
        &p("vae"),
        "--data",
        &d,
        "--data",
        &d,
        "--frames",
        "4",
        "--out",
        &png,
    ]);
    assert!(ok, "{err}");
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (4 * 66 + 2, 4 * 66 + 2));

    // Bad input: a clear message naming the file, exit code 1, no panic.
    std::fs::write(root.join("bundle/manifest.json"), "{ not json").unwrap();
    let (ok, _, err) = model(&["inspect", &p("bundle")]);
    assert!(
        !ok && err.contains("manifest.json") && !err.contains("panicked"),
        "{err}"
    );
    let (ok, _, err) = model(&["train-vae", "--help"]);
    assert!(ok && err.is_empty());

    // An untrained bundle for smoke tests of the driving side.
    let (ok, hash, err) = model(&[
        "init-bundle",
        "--out",
        &p("untrained"),
        "--image-size",
        "64",
        "--latent",
        "8",
        "--channels",
        "8,16,16,32",
        "--hidden",
        "16",
    ]);
    assert!(ok, "{err}");
    model::Bundle::load_expecting(&root.join("untrained"), hash.trim()).unwrap();
    let e = model::Bundle::load_expecting(&root.join("untrained"), "abc")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("expected abc"), "{e}");
    let (ok, _, err) = model(&["init-bundle", "--out", &p("bad"), "--channels", "1,2"]);
    assert!(!ok && err.contains("--channels takes 4 numbers"), "{err}");
}
