//! `seqrun bench fleet`: what replicas and batching buy a fleet. For each configuration of the
//! Ray Serve deployment (`examples/fleet/serve_vla.py`: 1 and 2 replicas, with and without
//! `@serve.batch`) it starts the server, then lets 1, 2, 4 and 8 simulated robots ask it at
//! once, each through the engine's own openpi adapter, in lock-step (a robot asks again as soon
//! as its reply came: the load of pipelined inference), and measures inferences per second and
//! the latency of each request, on loopback. The model's cost is the deployment's stated cost
//! model (a fixed cost per batch plus a cost per observation in it).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use comfy_table::Table;
use serde::Serialize;

use super::{EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_UNREACHABLE};
use crate::exec::{Image, Observation, Vla};
use crate::transport::openpi::{OpenpiOptions, OpenpiVla};

#[derive(Debug, clap::Args)]
pub struct FleetArgs {
    /// The Ray Serve deployment to start for each configuration.
    #[arg(long, default_value = "examples/fleet/serve_vla.py")]
    server: PathBuf,
    /// The Python that runs it (with ray[serve] and openpi-client).
    #[arg(long, default_value = "python3")]
    python: String,
    /// Robot counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    robots: Vec<usize>,
    /// Replica counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    replicas: Vec<usize>,
    /// Seconds each robot count is measured (after a second of warm-up).
    #[arg(long, default_value_t = 6.0)]
    seconds: f64,
    /// The model's cost per batch, ms.
    #[arg(long, default_value_t = 60.0)]
    fixed_ms: f64,
    /// The model's cost per observation in a batch, ms.
    #[arg(long, default_value_t = 8.0)]
    per_item_ms: f64,
    /// `@serve.batch`'s max_batch_size when batching.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    /// `@serve.batch`'s batch_wait_timeout_s when batching, ms.
    #[arg(long, default_value_t = 10.0)]
    batch_wait_ms: f64,
    /// Milliseconds a robot spends between a reply and its next request (executing the
    /// chunk); 0: it asks again at once, the load of pipelined inference.
    #[arg(long, default_value_t = 0.0)]
    think_ms: f64,
    /// Seconds to wait for each server to come up.
    #[arg(long, default_value_t = 180.0)]
    startup: f64,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct Row {
    replicas: usize,
    batching: bool,
    robots: usize,
    inferences: usize,
    per_second: f64,
    p50_ms: f64,
    p99_ms: f64,
    /// Requests that failed (none expected).
    faults: usize,
    /// Mean observations per batch the replicas reported.
    mean_batch: f64,
}

/// A server process in a process group of its own: Ray's processes go with it.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let pid = self.0.id() as i32;
        // SIGTERM to the group (serve_vla.py shuts Ray down), then SIGKILL to what is left.
        send_signal(-pid, 15);
        let deadline = Instant::now() + Duration::from_secs(15);
        while Instant::now() < deadline {
            if matches!(self.0.try_wait(), Ok(Some(_))) {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        send_signal(-pid, 9);
        let _ = self.0.wait();
    }
}

/// `kill -SIGNAL -- PID` (a negative pid: its process group); a process already gone is no error.
fn send_signal(pid: i32, signal: i32) {
    let _ = Command::new("kill")
        .args([format!("-{signal}"), "--".into(), pid.to_string()])
        .stderr(Stdio::null())
        .status();
}

fn free_port() -> Option<u16> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .ok()?
        .local_addr()
        .ok()
        .map(|a| a.port())
}

fn start_server(a: &FleetArgs, replicas: usize, batching: bool) -> Result<(Server, u16), String> {
    use std::os::unix::process::CommandExt;
    let port = free_port().ok_or("no free port on 127.0.0.1")?;
    let mut cmd = Command::new(&a.python);
    cmd.arg(&a.server)
        .args(["--port", &port.to_string()])
        .args(["--replicas", &replicas.to_string()])
        .args(["--max-batch", &a.max_batch.to_string()])
        .args(["--batch-wait-ms", &a.batch_wait_ms.to_string()])
        .args(["--fixed-ms", &a.fixed_ms.to_string()])
        .args(["--per-item-ms", &a.per_item_ms.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .process_group(0);
    if !batching {
        cmd.arg("--no-batch");
    }
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot start {} {}: {e}", a.python, a.server.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let server = Server(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line.contains("serving on") {
                let _ = tx.send(());
            }
        }
    });
    rx.recv_timeout(Duration::from_secs_f64(a.startup))
        .map_err(|_| format!("{} did not come up in {} s", a.server.display(), a.startup))?;
    Ok((server, port))
}

/// What one robot sends: 14 state values and three small cameras, as an ALOHA's.
fn observation() -> Observation {
    let image = |name: &str| Image {
        name: name.into(),
        shape: vec![3, 48, 64],
        data: vec![128u8; 3 * 48 * 64].into(),
    };
    Observation {
        state: vec![0.0; 14],
        images: vec![
            image("cam_high"),
            image("cam_left_wrist"),
            image("cam_right_wrist"),
        ],
    }
}

/// `robots` clients asking at once for `warmup + seconds`; the latencies of the requests
/// sent after the warm-up, the faults, and the batch sizes reported.
async fn measure(
    port: u16,
    robots: usize,
    seconds: f64,
    think: Duration,
) -> Result<(Vec<f64>, usize, Vec<f64>), String> {
    let warmup = Duration::from_secs(1);
    let span = Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for r in 0..robots {
        let opts = OpenpiOptions {
            url: format!("ws://127.0.0.1:{port}"),
            api_key: None,
            connect_timeout: Duration::from_secs(30),
            client: format!("bench/r{r}"),
        };
        let mut vla = OpenpiVla::connect(opts, 14)
            .await
            .map_err(|e| e.to_string())?;
        tasks.push(tokio::spawn(async move {
            let obs = observation();
            let (mut lat, mut faults, mut batches) = (Vec::new(), 0, Vec::new());
            let t0 = Instant::now();
            while t0.elapsed() < warmup + span {
                let t = Instant::now();
                let measured = t.duration_since(t0) >= warmup;
                match vla.infer(&obs, "Pick up the kinder").await {
                    Ok(reply) => {
                        if measured && t0.elapsed() <= warmup + span {
                            lat.push(t.elapsed().as_secs_f64() * 1e3);
                            if let Some(b) = reply.extra.get("batch").and_then(|b| b.as_f64()) {
                                batches.push(b);
                            }
                        }
                    }
                    Err(_) => faults += usize::from(measured),
                }
                if !think.is_zero() {
                    tokio::time::sleep(think).await;
                }
            }
            (lat, faults, batches)
        }));
    }
    let (mut lat, mut faults, mut batches) = (Vec::new(), 0, Vec::new());
    for t in tasks {
        let (l, f, b) = t.await.map_err(|e| e.to_string())?;
        lat.extend(l);
        faults += f;
        batches.extend(b);
    }
    Ok((lat, faults, batches))
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

pub fn fleet(a: FleetArgs) -> u8 {
    if a.robots.is_empty()
        || a.replicas.is_empty()
        || a.robots.contains(&0)
        || a.replicas.contains(&0)
    {
        eprintln!("error: --robots and --replicas must be counts of at least 1");
        return EXIT_INVALID;
    }
    if !(a.seconds.is_finite() && a.seconds > 0.0) {
        eprintln!("error: --seconds must be a positive number");
        return EXIT_INVALID;
    }
    let Some(rt) = super::runtime() else {
        return EXIT_NOT_SUCCESS;
    };
    if !(a.think_ms.is_finite() && a.think_ms >= 0.0) {
        eprintln!("error: --think-ms must be a number of milliseconds, 0 or more");
        return EXIT_INVALID;
    }
    let think = Duration::from_secs_f64(a.think_ms / 1e3);
    let mut rows = Vec::new();
    for &replicas in &a.replicas {
        for batching in [false, true] {
            let (server, port) = match start_server(&a, replicas, batching) {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("error: {e}");
                    return EXIT_UNREACHABLE;
                }
            };
            for &robots in &a.robots {
                let (mut lat, faults, batches) =
                    match rt.block_on(measure(port, robots, a.seconds, think)) {
                        Ok(m) => m,
                        Err(e) => {
                            eprintln!("error: {e}");
                            return EXIT_UNREACHABLE;
                        }
                    };
                lat.sort_by(f64::total_cmp);
                let row = Row {
                    replicas,
                    batching,
                    robots,
                    inferences: lat.len(),
                    per_second: lat.len() as f64 / a.seconds,
                    p50_ms: quantile(&lat, 0.5),
                    p99_ms: quantile(&lat, 0.99),
                    faults,
                    mean_batch: batches.iter().sum::<f64>() / batches.len().max(1) as f64,
                };
                if !a.json {
                    eprintln!(
                        "replicas {replicas}, batching {batching}, robots {robots}: {:.1}/s, p50 {:.0} ms, p99 {:.0} ms",
                        row.per_second, row.p50_ms, row.p99_ms
                    );
                }
                rows.push(row);
            }
            drop(server);
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&rows).expect("rows are JSON")
        );
        return EXIT_OK;
    }
    println!(
        "cost model: {} ms per batch + {} ms per observation, one batch at a time per replica; \
         batching: max_batch_size {}, batch_wait_timeout {} ms; each robot asks again {} ms \
         after its reply",
        a.fixed_ms, a.per_item_ms, a.max_batch, a.batch_wait_ms, a.think_ms
    );
    let mut t = Table::new();
    t.set_header([
        "replicas",
        "batching",
        "robots",
        "inferences/s",
        "p50 ms",
        "p99 ms",
        "mean batch",
        "faults",
    ]);
    for r in &rows {
        t.add_row([
            r.replicas.to_string(),
            if r.batching { "yes" } else { "no" }.to_owned(),
            r.robots.to_string(),
            format!("{:.1}", r.per_second),
            format!("{:.0}", r.p50_ms),
            format!("{:.0}", r.p99_ms),
            format!("{:.2}", r.mean_batch),
            r.faults.to_string(),
        ]);
    }
    println!("{t}");
    EXIT_OK
}
