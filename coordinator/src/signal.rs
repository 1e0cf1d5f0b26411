//! The signals that stop a process cleanly: `coordinator serve` and `worker run` both end on
//! SIGTERM (what Docker, Kubernetes and systemd send) or Ctrl-C, and say which it was.

/// Resolves on SIGTERM or Ctrl-C, naming which.
pub async fn shutdown() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "Ctrl-C",
            },
            // Without a SIGTERM handler (none can be installed), Ctrl-C still stops it.
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                "Ctrl-C"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "Ctrl-C"
    }
}
