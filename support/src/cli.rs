//! What the command-line binaries built on V and M (`model`, `worker`, `pipeline`) share: where
//! their logs go and how they exit on an error.

/// Logs to stderr, filtered by `RUST_LOG` when it is set and by `default_filter` otherwise.
///
/// Colour codes only for a terminal, so that logs in files and `docker logs` stay plain text.
pub fn init_logging(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Ends a binary whose work failed: the error with its whole chain of causes on stderr (`error:
/// reading --bundle runs/x: No such file or directory`), and exit status 1.
pub fn exit_on_error(result: anyhow::Result<()>) {
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
