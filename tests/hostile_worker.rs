//! A hostile worker for the process fault tests: it speaks the wire protocol from outside the
//! coordinator's own client, and misbehaves in the way `--mode` names:
//!
//! - `nan`: answers every task at once with NaN returns, and reconnects under the same id
//!   once its stream is closed;
//! - `huge`: answers its first task with finite returns of 1e308 (their sum overflows), and
//!   the others with the sphere's value, as an honest worker would;
//! - `silent`: opens `--streams` streams that say Hello, take tasks and never read or answer;
//! - `long-id`: says Hello with a 15 MB worker id;
//! - `liar`: answers every task with 0, the sphere's minimum, a forged best;
//! - `away`: answers honestly (the sphere) until it gets a task of generation `--leave-at`,
//!   then drops its connection, stays away `--away-seconds` and comes back under the same id,
//!   expecting to hear that the run finished meanwhile.
//!
//! Usage: `hostile-worker --connect URL --mode MODE [--streams N]`, the token in
//! COORDINATOR_TOKEN. It prints what the coordinator answered, one line per event.

use anyhow::{Context, Result, bail};
use coordinator::client::{ConnectOptions, connect, constant_result};
use proto::coordinator_message::Kind as In;
use proto::worker_message::Kind as Out;
use proto::{Hello, WorkerMessage};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

fn flag(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn hello(worker_id: String, concurrency: u32, prefetch: u32) -> WorkerMessage {
    WorkerMessage {
        kind: Some(Out::Hello(Hello {
            protocol_version: proto::PROTOCOL_VERSION,
            worker_id,
            worker_version: "hostile".into(),
            concurrency,
            bundle_sha256: String::new(),
            prefetch,
        })),
    }
}

/// Opens a Work stream that starts with `first`; the sender keeps the stream open.
async fn open(
    options: &ConnectOptions,
    first: WorkerMessage,
) -> Result<(
    mpsc::Sender<WorkerMessage>,
    tonic::Streaming<proto::CoordinatorMessage>,
)> {
    let mut client = connect(options).await?;
    let (tx, rx) = mpsc::channel(64);
    tx.send(first).await?;
    let inbound = client
        .work(ReceiverStream::new(rx))
        .await
        .map_err(|s| anyhow::anyhow!("refused: {:?}: {}", s.code(), s.message()))?
        .into_inner();
    Ok((tx, inbound))
}

/// Answers each task at once, every episode returning `value(task number, parameters)`, until
/// the run finishes or (Ok(false)) a task of generation `leave_at` arrives.
async fn answer(
    options: &ConnectOptions,
    id: &str,
    value: impl Fn(usize, &[f64]) -> f64,
    leave_at: Option<u64>,
) -> Result<bool> {
    let (tx, mut inbound) = open(options, hello(id.into(), 1, 0)).await?;
    let mut answered = 0;
    loop {
        match inbound.message().await {
            Ok(Some(m)) => match m.kind {
                Some(In::Task(task)) if leave_at.is_some_and(|g| task.generation >= g) => {
                    println!("leaving at generation {}", task.generation);
                    return Ok(false);
                }
                Some(In::Task(task)) => {
                    let result = constant_result(&task, value(answered, &task.parameters));
                    answered += 1;
                    tx.send(WorkerMessage {
                        kind: Some(Out::Result(result)),
                    })
                    .await?;
                }
                Some(In::Rejection(r)) => println!("rejected: {}", r.reason),
                Some(In::Finished(f)) => {
                    println!("finished: {}", f.reason);
                    return Ok(true);
                }
                _ => {}
            },
            Ok(None) => bail!("stream closed"),
            Err(s) => bail!("stream ended: {:?}: {}", s.code(), s.message()),
        }
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let mut options = ConnectOptions::new(flag(&args, "--connect").context("--connect URL")?);
    options.token = std::env::var("COORDINATOR_TOKEN").ok();
    options.max_message_bytes = 64 << 20;
    let mode = flag(&args, "--mode").context("--mode")?;
    match mode.as_str() {
        "nan" => {
            let nan = |_: usize, _: &[f64]| f64::NAN;
            if let Err(e) = answer(&options, "hostile-nan", nan, None).await {
                println!("{e:#}");
                // Back under the same id: a dropped worker must stay out.
                if let Err(e) = answer(&options, "hostile-nan", nan, None).await {
                    println!("again: {e:#}");
                }
            }
        }
        "huge" => {
            let huge = |i: usize, x: &[f64]| match i {
                0 => 1e308,
                _ => coordinator::Objective::Sphere.evaluate(x),
            };
            answer(&options, "hostile-huge", huge, None).await?;
        }
        "liar" => {
            if let Err(e) = answer(&options, "liar", |_, _| 0.0, None).await {
                println!("{e:#}");
            }
        }
        "away" => {
            let sphere = |_: usize, x: &[f64]| coordinator::Objective::Sphere.evaluate(x);
            let leave_at = flag(&args, "--leave-at").context("--leave-at")?.parse()?;
            let away: f64 = flag(&args, "--away-seconds").map_or(Ok(3.0), |s| s.parse())?;
            if !answer(&options, "away", sphere, Some(leave_at)).await? {
                tokio::time::sleep(std::time::Duration::from_secs_f64(away)).await;
                // Back: the run is over by now, and the coordinator must still say so.
                if !answer(&options, "away", sphere, None).await? {
                    bail!("came back to a run that is still going");
                }
            }
        }
        "silent" => {
            let n: usize = flag(&args, "--streams").map_or(Ok(1), |s| s.parse())?;
            let mut held = Vec::new();
            for i in 0..n {
                held.push(open(&options, hello(format!("silent-{i}"), 4, 4)).await?);
            }
            println!("{n} silent streams open");
            // Never read, never answer: wait to be killed.
            std::future::pending::<()>().await;
        }
        "long-id" => match open(&options, hello("x".repeat(15 << 20), 1, 0)).await {
            Ok((_tx, mut inbound)) => {
                let first = inbound.message().await;
                bail!("a 15 MB worker id was let in: {first:?}");
            }
            Err(e) => println!("{e:#}"),
        },
        other => bail!("unknown --mode {other}"),
    }
    Ok(())
}
