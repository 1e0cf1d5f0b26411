//! The `coordinator` binary end to end: serve, a separate worker process, status, SIGTERM
//! (checkpoint, clean exit) and `--resume`, with the token passed through the environment.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_coordinator");
const TOKEN: &str = "cli-test-token";

fn coordinator(args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args)
        .env("COORDINATOR_TOKEN", TOKEN)
        .env("RUST_LOG", "info");
    c
}

/// Starts `serve` and reads its JSON logs until it says where it listens.
fn serve(args: &[&str]) -> (Child, String) {
    let mut all = vec!["--log-format", "json", "serve", "--listen", "127.0.0.1:0"];
    all.extend_from_slice(args);
    let mut child = coordinator(&all)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr = loop {
        let line = lines
            .next()
            .expect("serve exited before listening")
            .unwrap();
        if line.contains("coordinator listening") {
            let v: serde_json::Value = serde_json::from_str(&line).unwrap();
            break v["fields"]["addr"].as_str().unwrap().to_string();
        }
    };
    // Keep draining stderr so the child never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    (child, format!("http://{addr}"))
}

fn status(url: &str) -> Option<serde_json::Value> {
    let out = coordinator(&["status", "--json", "--connect", url])
        .output()
        .unwrap();
    out.status
        .success()
        .then(|| serde_json::from_slice(&out.stdout).unwrap())
}

fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stdout_of(child: Child) -> String {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "exit status {:?}", out.status);
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn sigterm_checkpoints_and_resume_finishes_the_run() {
    let dir = std::env::temp_dir().join(format!("coordinator-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let ckpt = dir.join("run.ckpt");
    let ckpt_s = ckpt.to_str().unwrap();
    let run = [
        "--objective",
        "sphere",
        "--dimension",
        "20",
        "--x0",
        "1",
        "--max-generations",
        "60",
    ];
    let best = dir.join("best.json");
    let best_s = best.to_str().unwrap();
    let mut args = run.to_vec();
    args.extend_from_slice(&["--checkpoint", ckpt_s, "--best", best_s]);
    let (server, url) = serve(&args);

    // A separate worker process, slowed down so the run is still going when we stop it.
    let worker = coordinator(&["worker", "--connect", &url, "--delay-seconds", "0.003"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for("a few generations", || {
        status(&url).is_some_and(|s| s["generation"].as_u64().unwrap() >= 3)
    });
    let s = status(&url).unwrap();
    assert_eq!(s["objective"], "sphere");
    assert_eq!(s["dimension"], 20);
    assert_eq!(s["workers_connected"], 1);

    let killed = Command::new("kill")
        .args(["-TERM", &server.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let out = stdout_of(server);
    assert!(out.contains("finished: SIGTERM"), "{out}");
    assert!(Path::new(&ckpt).exists());
    assert!(!best.exists(), "a stopped run has no final controller yet");
    let mut worker = worker;
    let _ = worker.kill();
    let _ = worker.wait();

    // Run flags beside --resume must describe the checkpoint's run: another objective, or
    // another budget alone, is refused by name (they used to be ignored, and the other run
    // ran), and the checkpoint is left as it was.
    let before = std::fs::read(&ckpt).unwrap();
    for (flags, field) in [
        (
            vec![
                "--objective",
                "rastrigin",
                "--dimension",
                "20",
                "--x0",
                "1",
                "--max-generations",
                "60",
            ],
            "objective: \"sphere\" vs \"rastrigin\"",
        ),
        (
            vec!["--max-generations", "150"],
            "--max-generations: checkpoint 60, flag 150",
        ),
        (
            vec!["--dimension", "8"],
            "--dimension: checkpoint 20, flag 8",
        ),
    ] {
        let mut args = vec![
            "serve",
            "--checkpoint",
            ckpt_s,
            "--resume",
            "--local-workers",
            "1",
        ];
        args.extend_from_slice(&flags);
        let out = coordinator(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?} resumed");
        assert!(
            err.contains(field) && err.contains("differs from the flags"),
            "{err}"
        );
    }
    assert_eq!(std::fs::read(&ckpt).unwrap(), before);

    // The run's settings come from the checkpoint (the same flags again are accepted).
    let args = [
        "--checkpoint",
        ckpt_s,
        "--resume",
        "--local-workers",
        "2",
        "--best",
        best_s,
    ];
    let (resumed, _) = serve(&args);
    let out = stdout_of(resumed);
    assert!(
        out.contains("finished: max_generations after 60 generations"),
        "{out}"
    );
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&best).unwrap()).unwrap();
    assert_eq!(best["generations"], 60);
    assert_eq!(best["parameters"].as_array().unwrap().len(), 20);
    assert_eq!(best["best_sample"].as_array().unwrap().len(), 20);
    // A textbook run serves no bundle, and its best.json says so.
    assert_eq!(best["bundle_sha256"], "");
    // Sphere from x0 = 1 in 20 dimensions starts at f = 20; 60 generations get well below.
    assert!(best["fitness"].as_f64().unwrap() < 1.0, "{best}");
    // The mean went from x0 = 1 to near the optimum at 0, sqrt(20) away, and the blind walk
    // went on from the checkpoint.
    assert!(out.contains("drift: the mean moved"), "{out}");
    let moved = best["drift"]["moved"].as_f64().unwrap();
    let blind = best["drift"]["blind"].as_f64().unwrap();
    assert!((moved - 20f64.sqrt()).abs() < 0.5, "{best}");
    assert!(blind > 0.0 && blind.is_finite(), "{best}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_gives_a_clear_error() {
    let out = coordinator(&[
        "serve",
        "--objective",
        "sphere",
        "--dimension",
        "3",
        "--sigma0=-1",
    ])
    .output()
    .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sigma0 must be positive"), "{err}");

    let out = coordinator(&[
        "serve",
        "--objective",
        "sphere",
        "--checkpoint",
        "/nonexistent/x",
        "--resume",
    ])
    .output()
    .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("reading checkpoint /nonexistent/x"));

    // Numbers that used to panic, abort or run something else than asked: each is an error
    // that names the flag, before anything is allocated or served.
    let max = u64::MAX.to_string();
    for (flags, says) in [
        (vec!["--dimension", max.as_str()], "too large"),
        (vec!["--dimension", "1000000000000"], "too large"),
        (
            vec!["--dimension", "10", "--population", max.as_str()],
            "too large",
        ),
        (
            vec!["--dimension", "10", "--max-generations", "0"],
            "--max-generations must be at least 1",
        ),
        (
            vec!["--dimension", "10", "--target", "NaN"],
            "--target must be a finite number",
        ),
        (
            vec!["--dimension", "10", "--sigma0", "1e308"],
            "drawing generation 0",
        ),
    ] {
        let mut args = vec![
            "serve",
            "--objective",
            "sphere",
            "--listen",
            "127.0.0.1:0",
            "--local-workers",
            "1",
        ];
        args.extend_from_slice(&flags);
        let out = coordinator(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?} ran");
        assert!(
            err.contains(says) && !err.contains("panicked"),
            "{flags:?}: {err}"
        );
    }
    // A worker whose settings cannot work exits at once with the reason (it used to retry
    // every 10 s forever); an unknown host gets a few tries, not endless ones.
    for (flags, says) in [
        (vec!["--connect", "not-a-url"], "invalid coordinator URL"),
        (
            vec![
                "--connect",
                "https://127.0.0.1:1",
                "--tls-ca",
                "/nope/ca.pem",
            ],
            "reading CA certificate /nope/ca.pem",
        ),
        (
            vec!["--connect", "http://no-such-host.invalid:50051"],
            "does not resolve",
        ),
    ] {
        let mut args = vec!["worker"];
        args.extend_from_slice(&flags);
        let start = Instant::now();
        let out = coordinator(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?}");
        assert!(err.contains(says), "{flags:?}: {err}");
        assert!(start.elapsed() < Duration::from_secs(90), "{flags:?}");
    }

    // An --x0-file whose length is not --dimension (a worker would have failed on it).
    let x0 = std::env::temp_dir().join(format!("cli-x0-{}.json", std::process::id()));
    std::fs::write(&x0, "[1.0, 2.0, 3.0]").unwrap();
    let out = coordinator(&[
        "serve",
        "--objective",
        "sphere",
        "--dimension",
        "4",
        "--x0-file",
        x0.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("has 3 numbers but --dimension is 4"),
        "{err}"
    );
    let _ = std::fs::remove_file(&x0);

    // A token variable that is set but empty is a mistake, not a wish to run open.
    let out = coordinator(&["serve", "--objective", "sphere", "--dimension", "3"])
        .env("COORDINATOR_TOKEN", "")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("COORDINATOR_TOKEN is set but empty"));

    // An empty objective (a variable that was not set, in a compose file) is refused.
    let out = coordinator(&["serve", "--objective", "", "--dimension", "3", "--no-http"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--objective is empty"));
}

#[test]
fn ask_tell_drives_the_library_over_json_lines() {
    use std::io::Write;
    let mut child = coordinator(&["ask-tell"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let start = r#"{"x0": [1.0, 1.0, 1.0], "sigma0": 0.5, "options": {"seed": 3, "stop": {"target_fitness": 1e-10}}}"#;
    writeln!(stdin, "{start}").unwrap();
    let end = loop {
        let msg: serde_json::Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
        let Some(ask) = msg["ask"].as_array() else {
            break msg;
        };
        let fitness: Vec<f64> = ask
            .iter()
            .map(|x| {
                x.as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap().powi(2))
                    .sum()
            })
            .collect();
        writeln!(stdin, "{}", serde_json::json!({ "tell": fitness })).unwrap();
    };
    assert_eq!(end["stopped"], "target_fitness", "{end}");
    assert!(end["best"].as_f64().unwrap() <= 1e-10);
    assert!(child.wait().unwrap().success());
}
