//! The coordinator's HTTP listener: the operator's page and its JSON ([`super::page`]) and the
//! Prometheus metrics ([`super::metrics`]), on one address (127.0.0.1 unless told otherwise).

use super::server::Shared;
use anyhow::{Context, Result};
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::task::JoinHandle;

/// Serves until the task is aborted; the address it listens on (port 0 picks one).
pub(crate) async fn serve(
    shared: Arc<Shared>,
    at: SocketAddr,
    token: Option<String>,
) -> Result<(JoinHandle<()>, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(at)
        .await
        .with_context(|| format!("listening for the page and metrics on {at}"))?;
    let addr = listener.local_addr()?;
    let page = if addr.ip().is_unspecified() {
        format!("port {} of this host", addr.port())
    } else {
        format!("http://{addr}/")
    };
    tracing::info!(%addr, "operator's page at {page} (JSON at /api/status, metrics at /metrics)");
    let app = super::page::router(shared.clone(), token).merge(super::metrics::router(shared));
    let task = tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::warn!(error = %e, "page and metrics server stopped");
        }
    });
    Ok((task, addr))
}
