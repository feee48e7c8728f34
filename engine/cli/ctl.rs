//! `seqrun ctl`: the operator's actions from a shell, as requests on `<prefix>/operator` of a
//! running engine (and `estop`, a put on `<prefix>/estop`).

use std::path::PathBuf;
use std::time::Duration;

use super::args::Session;
use super::{EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_UNREACHABLE};
use crate::exec::Action;
use crate::transport::peer::{self, OperatorAnswer};

#[derive(Debug, clap::Args)]
pub struct CtlArgs {
    /// pause, resume, skip, redo, goto STAGE, done, abort, confirm, reject; or estop.
    action: String,
    /// The stage of `goto`.
    target: Option<String>,
    /// The branch of a parallel region the action is for [default: the run; in a region,
    /// every branch for pause and resume, else the only running one].
    #[arg(long, value_name = "B")]
    branch: Option<String>,
    /// Refused unless this stage is the one running (guards against acting on the next stage).
    #[arg(long, value_name = "ID")]
    stage: Option<String>,
    /// Your name, recorded in the trace with the action [default: $USER].
    #[arg(long, value_name = "NAME")]
    who: Option<String>,
    /// Print the engine's acknowledgement as JSON.
    #[arg(long)]
    json: bool,
    /// The engine's zenoh endpoint, such as tcp/10.0.0.5:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A zenoh JSON5 config file (credentials, TLS), such as examples/acl/operator.json5.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Key-expression prefix of the engine.
    #[arg(long, default_value = "seqrun")]
    prefix: String,
    /// The session's zenoh mode [default: the config's, else peer]; `client` behind a fleet's
    /// router.
    #[arg(long, value_enum, value_name = "MODE")]
    zenoh_mode: Option<peer::Mode>,
    /// Seconds to wait for the engine, then for its answer.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    timeout: f64,
}

pub fn ctl(a: CtlArgs) -> u8 {
    let estop = a.action == "estop";
    if !estop {
        if let Err(e) = Action::parse(&a.action, a.target.as_deref()) {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    }
    if a.connect.is_empty() && a.zenoh_config.is_none() {
        eprintln!("error: say where the engine is: --connect ENDPOINT or --zenoh-config FILE");
        return EXIT_INVALID;
    }
    let engine = Session {
        connect: &a.connect,
        listen: &[],
        config: a.zenoh_config.as_ref(),
        prefix: &a.prefix,
        mode: a.zenoh_mode,
    };

    let who = a.who.clone().or_else(|| std::env::var("USER").ok());
    let mut request = serde_json::json!({ "action": a.action });
    for (k, v) in [
        ("target", &a.target),
        ("branch", &a.branch),
        ("stage", &a.stage),
        ("who", &who),
    ] {
        if let Some(v) = v {
            request[k] = v.clone().into();
        }
    }
    let Some(rt) = super::runtime() else {
        return EXIT_NOT_SUCCESS;
    };
    rt.block_on(async {
        let (session, opts) = match engine
            .open(("timeout", a.timeout), ("timeout", a.timeout))
            .await
        {
            Ok(s) => s,
            Err(code) => return code,
        };
        let timeout = opts.request_timeout;
        let code = if estop {
            send_estop(&session, &opts.prefix, who.as_deref().unwrap_or("ctl")).await
        } else {
            match peer::operator_request(&session, &opts.prefix, &request, timeout).await {
                Ok(OperatorAnswer::Accepted(ack)) => {
                    print_ack(&ack, a.json);
                    EXIT_OK
                }
                Ok(OperatorAnswer::Refused(ack)) => {
                    if a.json {
                        print_ack(&ack, true);
                    }
                    eprintln!(
                        "refused: {}: {}",
                        ack.action,
                        ack.error.as_deref().unwrap_or("no reason given")
                    );
                    EXIT_NOT_SUCCESS
                }
                Err(e) => {
                    eprintln!(
                        "error: {e}; is the engine running with these zenoh settings, and are \
                         you allowed the operator role?"
                    );
                    EXIT_UNREACHABLE
                }
            }
        };
        let _ = session.close().await;
        code
    })
}

fn print_ack(ack: &crate::exec::Ack, json: bool) {
    if json {
        println!("{}", serde_json::to_string(ack).expect("an ack is JSON"));
        return;
    }
    let mut line = format!("{}: {}", ack.action, ack.state.as_deref().unwrap_or("done"));
    if let Some(s) = &ack.stage {
        line.push_str(&format!(" (stage {s})"));
    }
    if let Some(b) = &ack.branch {
        line.push_str(&format!(" (branch {b})"));
    }
    println!("{line}");
}

async fn send_estop(session: &zenoh::Session, prefix: &str, who: &str) -> u8 {
    match session
        .put(peer::key(prefix, "estop"), who.to_owned())
        .await
    {
        Ok(()) => {
            // A put has no answer: give it time to leave before the session closes.
            tokio::time::sleep(Duration::from_millis(200)).await;
            println!("estop: sent");
            EXIT_OK
        }
        Err(e) => {
            eprintln!("error: {e}");
            EXIT_UNREACHABLE
        }
    }
}
