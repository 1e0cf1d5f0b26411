//! `pipeline`: an experiment end to end, by default the quick one.

use anyhow::Result;
use clap::Parser;
use std::path::PathBuf;
use worker::experiment;
use worker::pipeline::{self, RunOptions};

#[derive(Parser)]
#[command(
    name = "pipeline",
    about = "Runs an experiment end to end: collect expert driving, train V and M, evolve C with an in-process coordinator and local workers, evaluate on CoRL2017 and print the table.",
    after_help = "Embedded experiments: tiny (every stage in seconds), quick (the default; 8 to 13 minutes on 2 quiet cores), paper (the paper as written; days), paper-scaled (the paper's method at best's budget), best (the README's best row; about 3 hours).\nRerunning in the same --dir continues where the last run stopped, and reruns only the stages whose part of the experiment changed."
)]
struct Cli {
    /// The experiment: an embedded one's name, or a TOML file (worker/experiments/*.toml show
    /// the keys; docs/experiment-reference.md explains them).
    #[arg(default_value = "quick")]
    experiment: String,
    /// Override one key of the experiment, as TOML (repeatable), e.g.
    /// `--set evolution.generations=20` or `--set evolution.cma.separable=false`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The run directory (default: runs/<experiment's name>).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Local workers during evolution, and the evaluations' threads. Results do not depend
    /// on it.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=256))]
    workers: u32,
    /// Print the resolved experiment as TOML, and exit.
    #[arg(long)]
    print: bool,
    /// Run (or continue) the stages up to the evolution (the data, V and M, the subspace),
    /// write each evolution's run configuration and print the `coordinator serve` and `worker`
    /// commands that run the experiment's evolutions as a service for separate `worker`
    /// processes, and exit: same run, same seeds, same result as `pipeline` alone.
    #[arg(long, conflicts_with = "print")]
    serve_command: bool,
}

fn main() {
    support::malloc::keep_large_blocks();
    support::cli::init_logging("warn,model=info");
    support::cli::exit_on_error(run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    let loaded = experiment::load_named(&cli.experiment, &cli.sets)?;
    if cli.print {
        println!(
            "# {} ({})\n# sha256 {}\n\n{}",
            loaded.name,
            loaded.sources.join(" + "),
            loaded.experiment.sha256(),
            loaded.experiment.to_toml()
        );
        return Ok(());
    }
    let dir = cli
        .dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&loaded.name));
    let options = RunOptions {
        workers: cli.workers as usize,
        command: std::env::args().collect(),
    };
    if cli.serve_command {
        pipeline::prepare(&dir, &loaded, &options, |line| eprintln!("{line}"))?;
        println!("{}", pipeline::serve_command(&dir, &loaded)?);
        return Ok(());
    }
    let report = pipeline::run(&dir, &loaded, &options, |line| eprintln!("{line}"))?;
    println!("\nSuccess rate (%), CoRL2017 benchmark in the embedded simulator:\n");
    println!("{}", report.paper_table);
    if let Some(table) = &report.tasks_table {
        println!("Every task:\n");
        println!("{table}");
    }
    if let Some(table) = &report.members_table {
        println!("Each member alone, their mean and their average (%, Straight):\n");
        println!("{table}");
    }
    if let Some(table) = &report.weathers_table {
        println!("Their successes per weather (Straight):\n");
        println!("{table}");
    }
    println!("bundle {}", report.bundle_hash);
    if report.evolutions.len() > 1 {
        println!(
            "controller: the average of {} evolutions' (ensemble.json)",
            report.evolutions.len()
        );
    }
    for m in &report.evolutions {
        println!(
            "  {}: best training return {:.1} after {} generations",
            m.source, m.fitness, m.generations
        );
    }
    let width = report
        .timings
        .iter()
        .map(|(s, _)| s.len())
        .max()
        .unwrap_or(0);
    for (stage, secs) in &report.timings {
        println!("  {stage:<width$} {secs:>8.1} s");
    }
    println!("run directory: {}", dir.display());
    Ok(())
}
