//! The arguments several verbs share (`run`, `resume`, `sim serve`, `ctl`, `fleet status`): the
//! simulator's settings, the zenoh peers and their session ([`Session`], the one place peer
//! options are built and checked), the backends, the console, the clock, `--completion` and
//! `--record-episodes`.

use std::path::PathBuf;
use std::time::Duration;

use clap::ValueEnum;

use super::{EXIT_INVALID, EXIT_UNREACHABLE};
use crate::compile::TaskGraph;
use crate::sim::{ImageLayout, SimConfig, Stall};
use crate::transport::peer::{self, PeerError, PeerOptions};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Simulator seed: the same seed gives the same trace, byte for byte.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub(super) seed: u64,
    /// A simulator model of `p` calibrated to a real head: `seqvla-j`, the paper's Table I
    /// (per-stage entropy and KS of SeqVLA-J's `p`).
    #[arg(long, value_name = "NAME")]
    pub(super) sim_preset: Option<String>,
    /// Standard deviation of the noise on the simulated p.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().noise)]
    pub(super) sim_noise: f64,
    /// Probability per inference of a spurious dip of the simulated p.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_dip_rate: f64,
    /// Probability per inference that the simulated VLA does not answer.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_fault_rate: f64,
    /// Make a stage stall: STAGE (every attempt) or STAGE:N (its first N attempts). Repeatable.
    #[arg(long, value_name = "STAGE[:N]")]
    pub(super) sim_stall: Vec<Stall>,
    /// Probability per attempt that the item slips from the gripper (the robot reports a
    /// failure; only a recovery stage puts the item back).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_fail_rate: f64,
    /// Only items under this subtask or group id slip. Repeatable; none: every item.
    #[arg(long, value_name = "ID")]
    pub(super) sim_fail_on: Vec<String>,
    /// Probability that an item of an any-order group is blocked at the start, for up to
    /// --sim-block-s seconds (prompting it stalls meanwhile).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_block_rate: f64,
    #[arg(long, value_name = "SECONDS", default_value_t = SimConfig::default().block_s)]
    pub(super) sim_block_s: f64,
    /// Standard deviation of the noise on named outputs.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().output_noise)]
    pub(super) sim_output_noise: f64,
    /// Simulated camera image size.
    #[arg(long, value_name = "HxW", default_value = "224x224", value_parser = crate::sim::parse_image_size)]
    pub(super) sim_image: (usize, usize),
    /// Simulated camera image layout.
    #[arg(long, value_enum, default_value_t = Layout::Chw)]
    pub(super) sim_layout: Layout,
    /// The simulated VLA also sends `features` (for a completion head in the engine).
    #[arg(long)]
    pub(super) sim_features: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(super) enum Layout {
    Chw,
    Hwc,
}

#[derive(Debug, clap::Args)]
pub struct PeerArgs {
    /// A zenoh endpoint to connect to, such as tcp/10.0.0.5:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub(super) connect: Vec<String>,
    /// A zenoh endpoint to listen on, such as tcp/127.0.0.1:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub(super) listen: Vec<String>,
    /// A zenoh JSON5 config file, used as given (TLS, access control, routers).
    #[arg(long, value_name = "FILE")]
    pub(super) zenoh_config: Option<PathBuf>,
    /// Key-expression prefix of this robot's peers.
    #[arg(long, default_value = "seqrun")]
    pub(super) prefix: String,
    /// The session's zenoh mode [default: the config's, else peer]; `client` behind a fleet's
    /// router.
    #[arg(long, value_enum, value_name = "MODE")]
    pub(super) zenoh_mode: Option<crate::transport::peer::Mode>,
    /// Seconds to wait for the peers before giving up (exit 3).
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub(super) connect_timeout: f64,
    /// Seconds to wait for each reply of a peer.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub(super) request_timeout: f64,
    /// With `--vla openpi`: the openpi policy server, such as ws://gpu-box:8000.
    #[arg(long, value_name = "URL")]
    pub(super) vla_url: Option<String>,
    /// With `--vla openpi`: sent as `Authorization: Api-Key KEY`.
    #[arg(long, value_name = "KEY")]
    pub(super) vla_api_key: Option<String>,
}

impl PeerArgs {
    pub(super) fn any(&self) -> bool {
        !self.connect.is_empty()
            || !self.listen.is_empty()
            || self.zenoh_config.is_some()
            || self.zenoh_mode.is_some()
    }

    pub(super) fn options(&self) -> Result<PeerOptions, String> {
        Session {
            connect: &self.connect,
            listen: &self.listen,
            config: self.zenoh_config.as_ref(),
            prefix: &self.prefix,
            mode: self.zenoh_mode,
        }
        .options(
            ("connect-timeout", self.connect_timeout),
            ("request-timeout", self.request_timeout),
        )
    }
}

/// Where a zenoh session goes: the one place the peer options of `run`, `ctl` and `fleet
/// status` are built, so that each checks its prefix and its waits alike.
pub(super) struct Session<'a> {
    pub(super) connect: &'a [String],
    pub(super) listen: &'a [String],
    pub(super) config: Option<&'a PathBuf>,
    pub(super) prefix: &'a str,
    pub(super) mode: Option<peer::Mode>,
}

impl Session<'_> {
    /// The peer options, with the waits for the peers and for each reply given as (the
    /// flag that set them, seconds); an error names the flag at fault.
    pub(super) fn options(
        &self,
        connect_timeout: (&str, f64),
        request_timeout: (&str, f64),
    ) -> Result<PeerOptions, String> {
        let secs = |(name, v): (&str, f64)| {
            if v.is_finite() && v > 0.0 && v < 1e6 {
                Ok(Duration::from_secs_f64(v))
            } else {
                Err(format!("--{name} must be a positive number of seconds"))
            }
        };
        // A wildcard would make the session's key expressions match other robots' peers.
        if self.prefix.is_empty() || self.prefix.contains(['*', '$', '#', '?']) {
            return Err(format!(
                "--prefix `{}` is not a valid key-expression prefix",
                self.prefix
            ));
        }
        Ok(PeerOptions {
            connect: self.connect.to_vec(),
            listen: self.listen.to_vec(),
            config_file: self.config.cloned(),
            prefix: self.prefix.trim_end_matches('/').to_owned(),
            connect_timeout: secs(connect_timeout)?,
            request_timeout: secs(request_timeout)?,
            mode: self.mode,
        })
    }

    /// The session opened with [`Session::options`], and the options; the exit code where
    /// that fails, the error printed (a bad option or config: invalid; no network: unreachable).
    pub(super) async fn open(
        &self,
        connect_timeout: (&str, f64),
        request_timeout: (&str, f64),
    ) -> Result<(zenoh::Session, PeerOptions), u8> {
        let opts = self
            .options(connect_timeout, request_timeout)
            .map_err(|e| {
                eprintln!("error: {e}");
                EXIT_INVALID
            })?;
        match peer::open(&opts).await {
            Ok(s) => Ok((s, opts)),
            Err(e) => {
                eprintln!("error: {e}");
                Err(match e {
                    PeerError::Config(_) => EXIT_INVALID,
                    _ => EXIT_UNREACHABLE,
                })
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(super) enum Backend {
    Sim,
    Zenoh,
    /// An openpi policy server over its websocket protocol (`--vla-url`; VLA only).
    Openpi,
}

/// The operator's console of a run.
#[derive(Debug, Clone, clap::Args)]
pub struct ConsoleArgs {
    /// Serve the operator's console (a web page: stages, live p, cameras, the operator's
    /// buttons and the e-stop) at this address, such as 127.0.0.1:8080. A run on the
    /// simulator alone then runs at `--sim-pace`, so that there is time to watch it.
    #[arg(long, value_name = "ADDR")]
    pub(super) console: Option<std::net::SocketAddr>,
    /// The token the console asks of every request (required off loopback).
    #[arg(long, value_name = "TOKEN", requires = "console")]
    pub(super) console_token: Option<String>,
}

impl ConsoleArgs {
    pub(super) fn get(self) -> Option<(std::net::SocketAddr, Option<String>)> {
        self.console.map(|addr| (addr, self.console_token))
    }
}

/// `--clock`: what a run's time is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum RunClock {
    /// The wall clock.
    #[default]
    Wall,
    /// The robot's executed rows, each one control period.
    Steps,
}

/// `--completion budget[=S]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompletionArg(pub(super) Option<f64>);

impl std::str::FromStr for CompletionArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once('=') {
            None if s == "budget" => Ok(CompletionArg(None)),
            Some(("budget", v)) => match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x >= 0.001 => Ok(CompletionArg(Some(x))),
                _ => Err(format!(
                    "`{v}`: the budget is a number of seconds, at least 0.001"
                )),
            },
            _ => Err(format!("`{s}`: expected budget or budget=SECONDS")),
        }
    }
}

impl std::fmt::Display for CompletionArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            None => f.write_str("budget"),
            Some(s) => write!(f, "budget={s}"),
        }
    }
}

pub(super) fn sim_config(a: &SimArgs, graph: &TaskGraph) -> Result<SimConfig, String> {
    for stall in &a.sim_stall {
        if graph.node_by_id(&stall.stage).is_none() {
            let ids: Vec<&str> = graph.stage_list().map(|s| s.id.as_str()).collect();
            return Err(format!(
                "--sim-stall: no stage `{}` (stages: {})",
                stall.stage,
                ids.join(", ")
            ));
        }
    }
    let cfg = SimConfig {
        seed: a.seed,
        noise: a.sim_noise,
        dip_rate: a.sim_dip_rate,
        fault_rate: a.sim_fault_rate,
        stalls: a.sim_stall.clone(),
        image_height: a.sim_image.0,
        image_width: a.sim_image.1,
        image_layout: match a.sim_layout {
            Layout::Chw => ImageLayout::Chw,
            Layout::Hwc => ImageLayout::Hwc,
        },
        features: a.sim_features,
        fail_rate: a.sim_fail_rate,
        fail_on: a.sim_fail_on.clone(),
        block_rate: a.sim_block_rate,
        block_s: a.sim_block_s,
        output_noise: a.sim_output_noise,
        ..SimConfig::default()
    };
    let mut cfg = cfg;
    if let Some(name) = &a.sim_preset {
        cfg.p_models = crate::sim::preset(name)
            .ok_or_else(|| format!("--sim-preset: no preset `{name}` (there is: seqvla-j)"))?;
        cfg.preset = Some(name.clone());
    }
    let rates = [cfg.dip_rate, cfg.fault_rate, cfg.fail_rate, cfg.block_rate];
    if rates.iter().any(|r| !(0.0..=1.0).contains(r))
        || !(cfg.noise >= 0.0 && cfg.output_noise >= 0.0 && cfg.block_s >= 0.0)
    {
        return Err(
            "--sim-noise, --sim-output-noise and --sim-block-s must be ≥ 0; --sim-dip-rate, \
             --sim-fault-rate, --sim-fail-rate and --sim-block-rate in [0, 1]"
                .into(),
        );
    }
    Ok(cfg)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RecordEpisodes {
    Attempt,
    Run,
}
