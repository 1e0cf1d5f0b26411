//! End-to-end tests of the coordinator's operations side: TLS, Prometheus metrics, the history
//! file and its CSV, the fitness plot and the Status RPC.

use coordinator::client::{self, BuiltinEvaluator, ClientTls, run_worker};
use coordinator::service::ServerTls;
use coordinator::{Coordinator, Objective};
use e2e::*;
use std::sync::Arc;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_coordinator_serves_tls_workers_only() {
    let dir = scratch_dir("tls");
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    std::fs::write(dir.join("cert.pem"), cert.cert.pem()).unwrap();
    std::fs::write(dir.join("key.pem"), cert.signing_key.serialize_pem()).unwrap();
    let mut service = service_config();
    service.tls = Some(ServerTls {
        cert_pem: dir.join("cert.pem"),
        key_pem: dir.join("key.pem"),
    });
    let c = Coordinator::start(run_config(Objective::Sphere, 4, 6, 1), service)
        .await
        .unwrap();
    assert!(c.url().starts_with("https://"));

    // Plain text cannot talk to it.
    let mut plain = worker_options(&c, "plain", 1);
    plain.connect.url = c.url().replace("https://", "http://");
    plain.max_attempts = Some(2);
    assert!(
        run_worker(plain, Arc::new(BuiltinEvaluator::default()))
            .await
            .is_err()
    );

    let mut w = worker_options(&c, "tls", 2);
    w.connect.tls = Some(ClientTls {
        ca_pem: dir.join("cert.pem"),
        domain: Some("localhost".into()),
    });
    let report = run_worker(w, Arc::new(BuiltinEvaluator::default()))
        .await
        .unwrap();
    assert_eq!(report.finish_reason, "max_generations");
    assert_eq!(c.wait().await.unwrap().generations, 6);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_history_plot_and_status_report_the_run() {
    let dir = scratch_dir("ops");
    let mut service = service_config();
    service.http_listen = Some("127.0.0.1:0".parse().unwrap());
    // The outputs name a folder that does not exist yet: the service makes it at its start
    // (the history's append once failed there after the first generation, losing the run).
    let out = dir.join("outputs");
    service.history = Some(out.join("history.jsonl"));
    service.plot = Some(out.join("fitness.png"));
    service.plot_every = 5;
    let run = run_config(Objective::Ellipsoid, 6, 12, 2);
    let c = Coordinator::start(run, service).await.unwrap();
    let metrics = c.http_addr().unwrap();
    let workers = spawn_workers(&c, 2, 2);
    c.finished().await;

    let status = client::status(&coordinator::client::ConnectOptions::new(c.url()))
        .await
        .unwrap();
    assert!(status.finished);
    assert_eq!(status.termination, "max_generations");
    assert_eq!(status.generation, 12);
    assert_eq!(status.objective, "ellipsoid");
    assert!(status.best_ever_fitness <= status.best_fitness);

    let text = http(metrics, "GET", "/metrics", &[], "").await.raw;
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(
        text.to_ascii_lowercase().contains(&format!(
            "content-type: {}",
            coordinator::service::metrics::OPENMETRICS
        )),
        "{text}"
    );
    assert!(
        text.contains("# TYPE coordinator_generation gauge"),
        "{text}"
    );
    assert!(text.contains("coordinator_generation 12"), "{text}");
    assert!(text.contains("coordinator_evaluations_total"), "{text}");
    assert!(text.contains("coordinator_finished 1"), "{text}");

    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    let history = coordinator::service::history::read(&out.join("history.jsonl")).unwrap();
    assert_eq!(history.len(), 12);
    let last = history.last().unwrap();
    assert_eq!(last.evaluations, summary.evaluations);
    assert!(last.best <= last.median && last.median <= last.worst);
    assert_eq!(last.best_ever, summary.best.unwrap().1);
    // The CSV beside the history: its header, then the same generations.
    let csv = std::fs::read_to_string(out.join("history.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows[0], coordinator::service::history::CSV_HEADER);
    assert_eq!(rows.len(), 1 + history.len());
    for (row, record) in rows[1..].iter().zip(&history) {
        assert_eq!(
            *row,
            coordinator::service::history::csv_row(record).trim_end()
        );
    }
    let png = std::fs::read(out.join("fitness.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // Written atomically: no temporary file is left beside it.
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("tmp")), "{names:?}");
}
