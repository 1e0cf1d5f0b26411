//! The operator's page on a live run: its JSON against the coordinator's own state, the token
//! in front of it, and the page as headless Chromium renders it.

use coordinator::client::{BuiltinEvaluator, Evaluator, run_worker};
use coordinator::{Coordinator, Objective};
use e2e::*;
use proto::{EpisodeStats, Task, Welcome};
use serde_json::Value;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// A built-in worker whose every third result is NaN: rejected now and then, never twice in a
/// row (it is not dropped).
struct Flaky(BuiltinEvaluator, AtomicU64);

impl Evaluator for Flaky {
    fn prepare(&self, run: &Welcome) -> anyhow::Result<()> {
        self.0.prepare(run)
    }
    fn evaluate(&self, run: &Welcome, task: &Task) -> anyhow::Result<Vec<EpisodeStats>> {
        let mut episodes = self.0.evaluate(run, task)?;
        if self.1.fetch_add(1, Ordering::Relaxed) % 3 == 2 {
            for e in &mut episodes {
                e.episode_return = f64::NAN;
            }
        }
        Ok(episodes)
    }
}

fn page_service() -> coordinator::ServiceConfig {
    let mut service = service_config();
    service.http_listen = Some("127.0.0.1:0".parse().unwrap());
    service
}

async fn json(addr: SocketAddr, headers: &[(&str, &str)]) -> Value {
    let reply = http(addr, "GET", "/api/status", headers, "").await;
    assert_eq!(reply.status, 200, "{}", reply.raw);
    assert_eq!(reply.header("content-type"), Some("application/json"));
    serde_json::from_str(&reply.body).unwrap()
}

fn rejected_per_worker(j: &Value) -> u64 {
    j["workers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["rejected"].as_u64().unwrap())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_json_agrees_with_the_coordinators_state_during_and_after_a_run() {
    let dir = scratch_dir("page-json");
    let mut service = page_service();
    service.checkpoint = Some(dir.join("run.ckpt"));
    let run = run_config(Objective::Ellipsoid, 6, 60, 1);
    let c = Coordinator::start(run, service).await.unwrap();
    let addr = c.http_addr().unwrap();
    let slow = BuiltinEvaluator {
        delay: Duration::from_millis(15),
    };
    let workers = vec![
        tokio::spawn(run_worker(
            worker_options(&c, "steady", 1),
            Arc::new(slow.clone()),
        )),
        tokio::spawn(run_worker(
            worker_options(&c, "flaky", 1),
            Arc::new(Flaky(slow, AtomicU64::new(0))),
        )),
    ];
    while c.status().workers_connected < 2 {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }

    // During the run: each reading lies between the coordinator's own before and after it.
    let mut readings = 0;
    while !c.status().finished && readings < 200 {
        let before = c.dashboard();
        let j = json(addr, &[]).await;
        let after = c.dashboard();
        if after.run.finished {
            break;
        }
        readings += 1;
        let g = j["run"]["generation"].as_u64().unwrap();
        assert!(before.run.generation <= g && g <= after.run.generation);
        let r = j["counters"]["results_rejected"].as_u64().unwrap();
        assert!(before.counters.results_rejected <= r && r <= after.counters.results_rejected);
        assert_eq!(
            rejected_per_worker(&j),
            r,
            "one snapshot: rows and counters agree"
        );
        assert_eq!(j["run"]["workers_connected"], 2);
        assert_eq!(j["workers"].as_array().unwrap().len(), 2);
        assert_eq!(j["kind"], "evolution");
        assert_eq!(j["run"]["max_generations"], 60);
        assert_eq!(j["history"].as_array().unwrap().len() as u64, g);
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(readings >= 3, "the run was over after {readings} readings");

    // Finished: the JSON and the coordinator say the same, exactly.
    c.finished().await;
    let j = json(addr, &[]).await;
    let d = c.dashboard();
    assert_eq!(j["run"]["finished"], true);
    assert_eq!(j["run"]["termination"], "max_generations");
    assert_eq!(j["run"]["generation"].as_u64().unwrap(), d.run.generation);
    assert_eq!(d.run.generation, 60);
    assert_eq!(
        j["counters"]["results_rejected"].as_u64().unwrap(),
        d.counters.results_rejected
    );
    assert!(d.counters.results_rejected >= 5, "{:?}", d.counters);
    let flaky = j["workers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["id"] == "flaky")
        .unwrap()
        .clone();
    assert_eq!(
        flaky["rejected"].as_u64().unwrap(),
        d.counters.results_rejected,
        "only the flaky worker's results were rejected"
    );
    assert!(
        flaky["last_rejection"]
            .as_str()
            .unwrap()
            .contains("not finite"),
        "{flaky}"
    );
    assert!(flaky["address"].as_str().unwrap().starts_with("127.0.0.1:"));
    let done: u64 = j["workers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["tasks_done"].as_u64().unwrap())
        .sum();
    assert_eq!(done, d.counters.results_accepted);
    let checkpoint = &j["checkpoint"];
    assert_eq!(checkpoint["generation"], 60);
    assert_eq!(
        checkpoint["bytes"].as_u64().unwrap(),
        std::fs::metadata(dir.join("run.ckpt")).unwrap().len()
    );
    assert!(j["throughput"]["tasks_per_second"].as_f64().unwrap() > 0.0);
    let summary = c.wait().await.unwrap();
    assert_eq!(summary.generations, 60);
    join_all(workers).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_the_page_and_its_json_need_it() {
    let mut service = page_service();
    service.token = Some("s3cret-page-token".into());
    let run = run_config(Objective::Sphere, 4, 100_000, 1);
    let c = Coordinator::start(run, service).await.unwrap();
    let addr = c.http_addr().unwrap();

    let page = http(addr, "GET", "/", &[], "").await;
    assert_eq!(page.status, 401);
    assert!(page.body.contains("action=\"/login\""), "a login form");
    assert!(!page.body.contains("fitness-chart"), "not the page");
    let j = http(addr, "GET", "/api/status", &[], "").await;
    assert_eq!(j.status, 401);
    assert!(j.body.contains("requires a token"), "{}", j.body);
    assert!(!j.body.contains("run_id"));
    let wrong = [("Authorization", "Bearer guess")];
    assert_eq!(
        http(addr, "GET", "/api/status", &wrong, "").await.status,
        401
    );
    let right = [("Authorization", "Bearer s3cret-page-token")];
    assert_eq!(json(addr, &right).await["token_required"], true);

    // A browser: the form posts the token in the body, and gets a cookie that is not it.
    let form = [("Content-Type", "application/x-www-form-urlencoded")];
    let refused = http(addr, "POST", "/login", &form, "token=guess").await;
    assert_eq!(refused.status, 401);
    assert!(refused.header("set-cookie").is_none());
    let login = http(addr, "POST", "/login", &form, "token=s3cret-page-token").await;
    assert_eq!(login.status, 303, "{}", login.raw);
    assert_eq!(login.header("location"), Some("/"));
    let cookie = login.header("set-cookie").unwrap().to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"));
    assert!(
        !cookie.contains("s3cret"),
        "the cookie holds a hash: {cookie}"
    );
    let session = cookie.split(';').next().unwrap();
    let with_cookie = [("Cookie", session)];
    let page = http(addr, "GET", "/", &with_cookie, "").await;
    assert_eq!(page.status, 200);
    assert!(page.body.contains("fitness-chart"));
    assert_eq!(json(addr, &with_cookie).await["run"]["objective"], "sphere");
    let forged = [("Cookie", "coordinator_session=s3cret-page-token")];
    assert_eq!(http(addr, "GET", "/", &forged, "").await.status, 401);
    let logout = http(addr, "POST", "/logout", &with_cookie, "").await;
    assert!(logout.header("set-cookie").unwrap().contains("Max-Age=0"));
    c.shutdown("test over").await.unwrap();
}

/// Chromium from `$CHROMIUM`, or the first of Debian's and Google's names on the PATH.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("CHROMIUM") {
        return Some(p.into());
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| {
            ["chromium", "chromium-browser", "google-chrome"]
                .iter()
                .map(move |n| d.join(n))
        })
        .find(|p| p.is_file())
}

fn headless(chromium: &Path, profile: &Path, args: &[String]) -> String {
    let out = std::process::Command::new(chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--hide-scrollbars",
            // Time enough for the page's script to fetch the JSON and draw.
            "--virtual-time-budget=5000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .output()
        .expect("running chromium");
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Where CI keeps what a run leaves to look at: `target/ci-artifacts/` of the workspace.
fn artifacts_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/ci-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chromium_renders_the_chart_with_its_axes_and_a_row_per_worker() {
    let Some(chromium) = chromium() else {
        eprintln!(
            "SKIPPED: no Chromium (install Debian's chromium package, as .ci/run does, or set \
             CHROMIUM to its path)"
        );
        return;
    };
    let run = run_config(Objective::Rosenbrock, 8, 100_000, 1);
    let c = Coordinator::start(run, page_service()).await.unwrap();
    let url = format!("http://{}/", c.http_addr().unwrap());
    let workers = spawn_slow_workers(&c, 2, 1, Duration::from_millis(5));
    while c.status().generation < 20 || c.status().workers_connected < 2 {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let profile = scratch_dir("chromium");
    let (dom, shot) = {
        let (chromium, profile, url) = (chromium.clone(), profile.clone(), url.clone());
        let shot = artifacts_dir().join("operator-page.png");
        let path = shot.clone();
        tokio::task::spawn_blocking(move || {
            let dom = headless(&chromium, &profile, &["--dump-dom".into(), url.clone()]);
            headless(
                &chromium,
                &profile,
                &[
                    "--window-size=1100,1500".into(),
                    format!("--screenshot={}", path.display()),
                    url,
                ],
            );
            (dom, shot)
        })
        .await
        .unwrap()
    };
    c.shutdown("test over").await.unwrap();
    for w in workers {
        let _ = w.await;
    }

    let text_of = |class: &str| -> Vec<String> {
        let mut found = Vec::new();
        let mut rest = dom.as_str();
        while let Some(i) = rest.find(&format!("class=\"{class}\"")) {
            rest = &rest[i..];
            let start = rest.find('>').unwrap() + 1;
            let end = rest[start..].find('<').unwrap() + start;
            found.push(rest[start..end].to_string());
            rest = &rest[end..];
        }
        found
    };
    assert_eq!(text_of("x-label")[0], "generation", "{dom}");
    assert!(text_of("y-label")[0].contains("fitness (smaller is better)"));
    assert!(text_of("x-tick").len() >= 3, "x axis ticks");
    assert!(text_of("y-tick").len() >= 3, "y axis ticks");
    assert!(dom.contains("class=\"axis x-axis\"") && dom.contains("class=\"axis y-axis\""));
    assert!(
        dom.matches("class=\"series\"").count() >= 2,
        "best, mean, median lines"
    );
    for id in ["worker-0", "worker-1"] {
        assert!(
            dom.contains(&format!("class=\"worker-row\" data-id=\"{id}\"")),
            "a row for {id}: {dom}"
        );
    }
    assert!(text_of("legend").contains(&"median".to_string()));
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000);
    eprintln!("screenshot of the page: {}", shot.display());
}

/// Every episode succeeds on even seeds, for the batch's success column.
struct Judged;

impl Evaluator for Judged {
    fn evaluate(&self, _: &Welcome, task: &Task) -> anyhow::Result<Vec<EpisodeStats>> {
        Ok(task
            .episode_seeds
            .iter()
            .map(|&seed| EpisodeStats {
                seed,
                episode_return: 1.0,
                steps: 10,
                metrics: [("success".to_string(), (seed % 2 == 0) as u8 as f64)].into(),
                ..Default::default()
            })
            .collect())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_shows_its_episodes_and_success_per_label() {
    use coordinator::service::{BatchConfig, BatchTask};
    let task = |label: &str, seeds: Vec<u64>| BatchTask {
        parameters: vec![0.0; 3],
        episode_seeds: seeds,
        label: label.into(),
    };
    let batch = BatchConfig {
        run_id: "evaluate-test".into(),
        objective: "judged".into(),
        tasks: vec![
            task("Straight / Town01", vec![0, 1, 2]),
            task("Straight / Town01", vec![4, 6]),
            task("One turn / Town01", vec![7, 9, 11, 12]),
        ],
    };
    let c = Coordinator::start_batch(batch, page_service())
        .await
        .unwrap();
    let addr = c.http_addr().unwrap();
    let before = json(addr, &[]).await;
    assert_eq!(before["kind"], "batch");
    assert_eq!(before["batch"]["episodes"], 9);
    assert_eq!(before["batch"]["episodes_done"], 0);
    let w = tokio::spawn(run_worker(worker_options(&c, "judge", 2), Arc::new(Judged)));
    c.finished().await;
    let j = json(addr, &[]).await;
    let groups = j["batch"]["groups"].as_array().unwrap();
    let row = |g: &Value| {
        (
            g["label"].as_str().unwrap().to_string(),
            g["episodes_done"].as_u64().unwrap(),
            g["episodes"].as_u64().unwrap(),
            g["successes"].as_u64().unwrap(),
            g["with_success"].as_u64().unwrap(),
        )
    };
    assert_eq!(
        groups.iter().map(row).collect::<Vec<_>>(),
        vec![
            ("Straight / Town01".to_string(), 5, 5, 4, 5),
            ("One turn / Town01".to_string(), 4, 4, 1, 4),
        ]
    );
    assert_eq!(j["batch"]["episodes_done"], 9);
    assert_eq!(j["run"]["termination"], "batch_complete");
    c.wait_batch().await.unwrap();
    let _ = w.await;
}
