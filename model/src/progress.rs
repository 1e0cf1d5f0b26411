//! Progress bars (hidden when stderr is not a terminal, e.g. in tests and CI).

use indicatif::{ProgressBar, ProgressState, ProgressStyle};

/// A bar counting `unit` (frames, windows...) with rate and ETA; `msg` carries the loss.
pub fn bar(total: u64, prefix: &str, unit: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    let template =
        format!("{{prefix}} {{bar:30}} {{pos}}/{{len}} {unit} {{rate}} ETA {{eta}} {{msg}}");
    let style = ProgressStyle::with_template(&template)
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .with_key("rate", |s: &ProgressState, w: &mut dyn std::fmt::Write| {
            let _ = write!(w, "{:.1}/s", s.per_sec());
        });
    pb.set_style(style);
    pb.set_prefix(prefix.to_string());
    pb
}
