//! `seqrun router` (a zenoh router for a fleet's engines, drivers and VLA servers) and
//! `seqrun fleet status` (every engine on the network, from its events).

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Duration;

use super::args::Session;
use super::{EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_UNREACHABLE, runtime};
use crate::transport::fleet::{Engine, Fleet};
use crate::transport::peer::{self};

#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Where the router listens, such as tcp/0.0.0.0:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/127.0.0.1:7447")]
    listen: Vec<String>,
    /// A zenoh JSON5 config file (access control per robot, TLS), such as
    /// examples/fleet/router.json5; run in router mode whatever it says.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
pub enum FleetCmd {
    /// Every engine under a prefix: its task, stage, latest p, elapsed time and outcome.
    Status(StatusArgs),
}

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// The router's (or an engine's) zenoh endpoint, such as tcp/10.0.0.5:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A zenoh JSON5 config file (credentials, TLS).
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// The session's zenoh mode: a client of the router it connects to (it only watches), or
    /// a peer.
    #[arg(long, value_enum, value_name = "MODE", default_value = "client")]
    zenoh_mode: peer::Mode,
    /// The fleet's prefix: `lab` finds the engines on `lab/r1`, `lab/r2`, ...
    #[arg(long, default_value = "seqrun")]
    prefix: String,
    /// Print the engines once, as JSON, and exit.
    #[arg(long)]
    json: bool,
    /// Seconds to wait for the network and the engines' answers.
    #[arg(long, value_name = "SECS", default_value_t = 2.0)]
    wait: f64,
    /// Seconds between refreshes of the table. On a terminal it is redrawn in place; piped or
    /// redirected (a log), it is printed once and then only the rows that change, until every
    /// engine has ended (or none is there).
    #[arg(long, value_name = "SECS", default_value_t = 0.5)]
    every: f64,
}

pub fn router(a: RouterArgs) -> u8 {
    let cfg = match peer::router_config(&a.listen, a.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let Some(rt) = runtime() else {
        return EXIT_NOT_SUCCESS;
    };
    rt.block_on(async {
        let session = match zenoh::open(cfg).await {
            Ok(s) => s,
            Err(e) => {
                eprintln!("error: cannot start the router: {e}");
                return EXIT_UNREACHABLE;
            }
        };
        println!(
            "seqrun router: {} listening on {}",
            session.zid(),
            a.listen.join(", ")
        );
        let _ = std::io::stdout().flush();
        wait_for_signal().await;
        let _ = session.close().await;
        EXIT_OK
    })
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let (Ok(mut int), Ok(mut term)) = (
            signal(SignalKind::interrupt()),
            signal(SignalKind::terminate()),
        ) {
            tokio::select! {
                _ = int.recv() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

pub fn fleet(c: FleetCmd) -> u8 {
    let FleetCmd::Status(a) = c;
    // `--wait` is checked with the peer options (`Session`).
    if !(a.every.is_finite() && a.every > 0.0 && a.every < 1e6) {
        eprintln!("error: --every must be a positive number of seconds");
        return EXIT_INVALID;
    }
    if a.connect.is_empty() && a.zenoh_config.is_none() {
        eprintln!("error: say where the fleet is: --connect ENDPOINT or --zenoh-config FILE");
        return EXIT_INVALID;
    }
    let fleet = Session {
        connect: &a.connect,
        listen: &[],
        config: a.zenoh_config.as_ref(),
        prefix: &a.prefix,
        mode: Some(a.zenoh_mode),
    };

    let Some(rt) = runtime() else {
        return EXIT_NOT_SUCCESS;
    };
    rt.block_on(async {
        let (session, opts) = match fleet.open(("wait", a.wait), ("wait", a.wait)).await {
            Ok(s) => s,
            Err(code) => return code,
        };
        let wait = opts.request_timeout;
        let fleet = match Fleet::watch(&session, &opts.prefix, wait).await {
            Ok(f) => f,
            Err(e) => {
                eprintln!("error: {e}");
                return EXIT_UNREACHABLE;
            }
        };
        if a.json {
            let engines = fleet.engines();
            let rows: Vec<_> = engines.iter().map(Engine::json).collect();
            println!(
                "{}",
                serde_json::to_string_pretty(&rows).expect("rows are JSON")
            );
        } else {
            let tty = std::io::stdout().is_terminal();
            let every = Duration::from_secs_f64(a.every);
            let stop = wait_for_signal();
            tokio::pin!(stop);
            let mut lines = 0;
            let mut log = Log::default();
            loop {
                let engines = fleet.engines();
                let mut out = std::io::stdout().lock();
                if tty {
                    let text = table(&engines, &opts.prefix);
                    if lines > 0 {
                        // Back to the table's first line, and clear to the end: refreshed in
                        // place.
                        let _ = write!(out, "\x1b[{lines}F\x1b[J");
                    }
                    let _ = write!(out, "{text}");
                    lines = text.lines().count();
                } else {
                    // A refresh cannot replace what a log or a pipe holds: the table once, then
                    // a row whenever an engine's changes (its elapsed time aside), until every
                    // engine has ended.
                    let _ = write!(out, "{}", log.next(&engines, &opts.prefix));
                }
                let _ = out.flush();
                drop(out);
                let ended = engines.iter().all(|e| e.status.outcome.is_some());
                if !tty && ended {
                    break;
                }
                tokio::select! {
                    _ = &mut stop => break,
                    _ = tokio::time::sleep(every) => {}
                }
            }
        }
        let _ = session.close().await;
        EXIT_OK
    })
}

/// The fleet as a table, one engine a line.
pub(crate) fn table(engines: &[Engine], prefix: &str) -> String {
    if engines.is_empty() {
        return format!("no engine under `{prefix}` yet\n");
    }
    render(
        &[header()]
            .into_iter()
            .chain(rows(engines))
            .collect::<Vec<_>>(),
    )
}

/// The column of the elapsed time, which changes at every refresh.
const ELAPSED: usize = 4;

/// The fleet printed off a terminal, as a log: the whole table the first time there is one
/// (or, once, the line saying there is none yet), then only the rows of engines that are new
/// or whose row changed, its elapsed time aside.
#[derive(Default)]
pub(crate) struct Log {
    /// What was printed of each engine, by its prefix.
    printed: std::collections::BTreeMap<String, [String; 6]>,
    said_none: bool,
}

impl Log {
    /// What to print now.
    pub(crate) fn next(&mut self, engines: &[Engine], prefix: &str) -> String {
        if engines.is_empty() {
            if self.printed.is_empty() && !self.said_none {
                self.said_none = true;
                return format!("no engine under `{prefix}` yet\n");
            }
            return String::new();
        }
        let first = self.printed.is_empty();
        let all = rows(engines);
        let same = |a: &[String; 6], b: &[String; 6]| {
            (0..6).filter(|&c| c != ELAPSED).all(|c| a[c] == b[c])
        };
        let changed: Vec<&[String; 6]> = all
            .iter()
            .filter(|r| self.printed.get(&r[0]).is_none_or(|p| !same(p, r)))
            .collect();
        if changed.is_empty() {
            return String::new();
        }
        // The rows line up with the header printed first.
        let widths = widths(
            &[header()]
                .into_iter()
                .chain(all.iter().cloned())
                .collect::<Vec<_>>(),
        );
        let mut out = String::new();
        if first {
            out.push_str(&line(&header(), &widths));
        }
        for r in changed {
            out.push_str(&line(r, &widths));
            self.printed.insert(r[0].clone(), r.clone());
        }
        out
    }
}

fn header() -> [String; 6] {
    [
        "ENGINE",
        "TASK",
        "STAGE",
        "P / THRESHOLD",
        "ELAPSED",
        "OUTCOME",
    ]
    .map(str::to_owned)
}

fn widths(rows: &[[String; 6]]) -> Vec<usize> {
    (0..6)
        .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
        .collect()
}

fn line(r: &[String; 6], widths: &[usize]) -> String {
    let cells: Vec<String> = r
        .iter()
        .zip(widths)
        .map(|(cell, w)| format!("{cell:<w$}"))
        .collect();
    format!("{}\n", cells.join("  ").trim_end())
}

fn render(rows: &[[String; 6]]) -> String {
    let widths = widths(rows);
    rows.iter().map(|r| line(r, &widths)).collect()
}

/// One row per engine.
fn rows(engines: &[Engine]) -> Vec<[String; 6]> {
    let mut rows = Vec::new();
    for e in engines {
        let s = &e.status;
        let (stage, p) = match &s.stage {
            Some(r) => (
                format!("{}/{} {} (attempt {})", r.index, r.of, r.id, r.attempt),
                format!(
                    "{} / {:.2}",
                    r.p.map_or("-".to_owned(), |p| format!("{p:.2}")),
                    r.threshold
                ),
            ),
            None => (
                format!("{} of {} done", s.completed, s.stages),
                "-".to_owned(),
            ),
        };
        let outcome = match (&s.outcome, &s.reason) {
            (Some(o), Some(r)) => format!("{o} ({r})"),
            (Some(o), None) => o.clone(),
            (None, _) => "running".to_owned(),
        };
        rows.push([
            e.prefix.clone(),
            if s.task.is_empty() {
                "?".to_owned()
            } else {
                s.task.clone()
            },
            stage,
            p,
            format!("{:.1} s", e.elapsed_ms() / 1e3),
            outcome,
        ]);
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::RunStatus;

    fn engine(prefix: &str, completed: usize, t_ms: f64, outcome: Option<&str>) -> Engine {
        Engine {
            prefix: prefix.into(),
            console: None,
            status: RunStatus {
                task: "candy".into(),
                stages: 6,
                completed,
                t_ms,
                outcome: outcome.map(str::to_owned),
                ..RunStatus::default()
            },
            seen: std::time::Instant::now(),
        }
    }

    #[test]
    fn off_a_terminal_the_table_comes_once_then_only_the_rows_that_change() {
        let mut log = Log::default();
        assert_eq!(log.next(&[], "lab"), "no engine under `lab` yet\n");
        // Nothing new: nothing printed, however often it refreshes.
        assert_eq!(log.next(&[], "lab"), "");
        let a = engine("lab/r1", 1, 1000.0, Some("success"));
        let b = engine("lab/r2", 2, 1000.0, Some("success"));
        let first = log.next(&[a.clone(), b.clone()], "lab");
        assert_eq!(first.lines().count(), 3, "{first}");
        assert!(first.starts_with("ENGINE"), "{first}");
        // The elapsed time alone changing prints nothing.
        let later = engine("lab/r1", 1, 2000.0, Some("success"));
        assert_eq!(log.next(&[later.clone(), b.clone()], "lab"), "");
        // A row that changes is printed, alone and without the header.
        let moved = engine("lab/r2", 3, 2000.0, Some("success"));
        let out = log.next(&[later, moved], "lab");
        assert_eq!(out.lines().count(), 1, "{out}");
        assert!(
            out.starts_with("lab/r2") && out.contains("3 of 6 done"),
            "{out}"
        );
    }
}
