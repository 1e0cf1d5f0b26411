//! Prometheus metrics (`GET /metrics`), read from the run's status at scrape time.

use super::server::Shared;
use axum::Router;
use axum::extract::State;
use axum::routing::get;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;

type FGauge = Gauge<f64, AtomicU64>;

/// The metrics and the registry that names them.
struct Metrics {
    registry: Registry,
    generation: Gauge,
    checkpointed_generation: Gauge,
    evaluations: Counter,
    tasks_issued: Counter,
    tasks_reissued: Counter,
    results_rejected: Counter,
    results_duplicate: Counter,
    leases_expired: Counter,
    workers_failed: Counter,
    results_verified: Counter,
    workers: Gauge,
    in_flight: Gauge,
    best: FGauge,
    median: FGauge,
    best_ever: FGauge,
    sigma: FGauge,
    evaluations_per_second: FGauge,
    finished: Gauge,
}

impl Metrics {
    fn new() -> Metrics {
        let mut registry = Registry::with_prefix("coordinator");
        let m = Metrics {
            generation: Gauge::default(),
            checkpointed_generation: Gauge::default(),
            evaluations: Counter::default(),
            tasks_issued: Counter::default(),
            tasks_reissued: Counter::default(),
            results_rejected: Counter::default(),
            results_duplicate: Counter::default(),
            leases_expired: Counter::default(),
            workers_failed: Counter::default(),
            results_verified: Counter::default(),
            workers: Gauge::default(),
            in_flight: Gauge::default(),
            best: FGauge::default(),
            median: FGauge::default(),
            best_ever: FGauge::default(),
            sigma: FGauge::default(),
            evaluations_per_second: FGauge::default(),
            finished: Gauge::default(),
            registry: Registry::default(),
        };
        registry.register("generation", "Generations completed", m.generation.clone());
        registry.register(
            "checkpointed_generation",
            "Generations saved in the checkpoint on disk",
            m.checkpointed_generation.clone(),
        );
        registry.register("evaluations", "Candidates evaluated", m.evaluations.clone());
        registry.register(
            "tasks_issued",
            "Tasks sent to workers",
            m.tasks_issued.clone(),
        );
        registry.register(
            "tasks_reissued",
            "Tasks sent again (lease lost or tail duplicated)",
            m.tasks_reissued.clone(),
        );
        registry.register(
            "results_rejected",
            "Results refused as invalid",
            m.results_rejected.clone(),
        );
        registry.register(
            "results_duplicate",
            "Results dropped as duplicates or late",
            m.results_duplicate.clone(),
        );
        registry.register(
            "leases_expired",
            "Leases that missed their deadline",
            m.leases_expired.clone(),
        );
        registry.register(
            "workers_failed",
            "Workers that stopped on an error of their own (WorkerFailure)",
            m.workers_failed.clone(),
        );
        registry.register(
            "results_verified",
            "Candidates a second worker confirmed bit for bit (--verify-fraction)",
            m.results_verified.clone(),
        );
        registry.register("workers", "Worker streams connected", m.workers.clone());
        registry.register(
            "tasks_in_flight",
            "Tasks leased and not yet answered",
            m.in_flight.clone(),
        );
        registry.register(
            "best_fitness",
            "Best fitness of the last generation",
            m.best.clone(),
        );
        registry.register(
            "median_fitness",
            "Median fitness of the last generation",
            m.median.clone(),
        );
        registry.register(
            "best_ever_fitness",
            "Best fitness so far",
            m.best_ever.clone(),
        );
        registry.register("sigma", "CMA-ES step size", m.sigma.clone());
        registry.register(
            "evaluations_per_second",
            "Evaluations per second since start",
            m.evaluations_per_second.clone(),
        );
        registry.register(
            "finished",
            "1 once the run has finished",
            m.finished.clone(),
        );
        Metrics { registry, ..m }
    }

    fn render(&self, shared: &Shared) -> String {
        let (status, counters) = {
            let run = shared.lock();
            (run.status(), run.counters.clone())
        };
        let set_counter = |c: &Counter, v: u64| {
            c.inc_by(v.saturating_sub(c.get()));
        };
        self.generation.set(status.generation as i64);
        self.checkpointed_generation
            .set(status.checkpointed_generation as i64);
        set_counter(&self.evaluations, status.evaluations);
        set_counter(&self.tasks_issued, counters.tasks_issued);
        set_counter(&self.tasks_reissued, counters.tasks_reissued);
        set_counter(&self.results_rejected, counters.results_rejected);
        set_counter(&self.results_duplicate, counters.results_duplicate);
        set_counter(&self.leases_expired, counters.leases_expired);
        set_counter(&self.workers_failed, counters.workers_failed);
        set_counter(&self.results_verified, counters.results_verified);
        self.workers.set(status.workers_connected as i64);
        self.in_flight.set(status.tasks_in_flight as i64);
        self.best.set(status.best_fitness);
        self.median.set(status.median_fitness);
        self.best_ever.set(status.best_ever_fitness);
        self.sigma.set(status.sigma);
        self.evaluations_per_second
            .set(status.evaluations_per_second);
        self.finished.set(status.finished as i64);
        let mut out = String::new();
        if encode(&mut out, &self.registry).is_err() {
            out = "# metrics could not be encoded\n".into();
        }
        out
    }
}

/// The content type of prometheus_client's text encoding.
pub const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// `GET /metrics`, read from the run at each scrape. Not behind the token: Prometheus scrapes
/// it, and it is bound to 127.0.0.1 unless told otherwise.
pub(crate) fn router(shared: Arc<Shared>) -> Router {
    let metrics = Arc::new(Metrics::new());
    Router::new()
        .route(
            "/metrics",
            get(
                |State((m, s)): State<(Arc<Metrics>, Arc<Shared>)>| async move {
                    // OpenMetrics text, and said so: served as text/plain, the classic parser reads
                    // the counters as untyped.
                    (
                        [(axum::http::header::CONTENT_TYPE, OPENMETRICS)],
                        m.render(&s),
                    )
                },
            ),
        )
        .with_state((metrics, shared))
}
