//! The lab deployment of `examples/acl/`: the engine as an authenticating router with an
//! access-control list. A peer without credentials, or with another role's, can neither move
//! the robot nor stop the engine, while the engine runs the task with the VLA server and the
//! robot driver.

use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::*;

fn client(port: u16, role: Option<&str>) -> zenoh::Config {
    let auth = role.map_or(String::new(), |r| {
        format!(r#"transport: {{ auth: {{ usrpwd: {{ user: "{r}", password: "example-{r}-password" }} }} }},"#)
    });
    zenoh::Config::from_json5(&format!(
        r#"{{
            mode: "client",
            scouting: {{ multicast: {{ enabled: false }} }},
            listen: {{ endpoints: [] }},
            connect: {{ endpoints: ["tcp/127.0.0.1:{port}"], timeout_ms: 2000, exit_on_failure: true }},
            {auth}
        }}"#
    ))
    .unwrap()
}

/// Replies to one query within a bound.
async fn replies(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> usize {
    let r = session
        .get(key)
        .payload(payload)
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut n = 0;
    while let Ok(reply) = r.recv_async().await {
        n += usize::from(reply.result().is_ok());
    }
    n
}

#[test]
fn without_the_right_credentials_no_peer_moves_the_robot_or_stops_the_engine() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let trace = dir.path().join("t.jsonl");
    let mut engine = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--zenoh-config",
            "examples/acl/engine.json5",
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "-q",
            "--trace",
            trace.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let connect = format!("tcp/127.0.0.1:{port}");
    let _robot = start(
        {
            let mut c = Command::new(python());
            c.args([
                "examples/robot_driver.py",
                "--zenoh-config",
                "examples/acl/robot.json5",
                "--connect",
                &connect,
                "--hz",
                "0",
                "--image",
                "3x8x8",
            ]);
            c
        },
        "robot driver",
        "robot_driver: answering",
    );
    let _vla = start(
        {
            let mut c = Command::new(python());
            c.args([
                "examples/vla_server.py",
                "--zenoh-config",
                "examples/acl/vla.json5",
                "--connect",
                &connect,
                "--schedule",
                "0.9*40,0.1",
                "--delay",
                "0.01",
            ]);
            c
        },
        "VLA server",
        "vla_server: answering",
    );
    wait_lines(&trace, 20);

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        // No credentials: the engine does not even let it in.
        assert!(
            zenoh::open(client(port, None)).await.is_err(),
            "a peer without credentials got in"
        );

        // The VLA server's credentials, used for what only the engine may do.
        let rogue = zenoh::open(client(port, Some("vla"))).await.unwrap();
        let command = seqrun::transport::wire::encode_execute(&[0.5; 14 * 5], 14);
        assert_eq!(
            replies(&rogue, "seqrun/robot/execute", command).await,
            0,
            "the robot took a command"
        );
        assert_eq!(replies(&rogue, "seqrun/robot/stop", vec![0x80]).await, 0);
        rogue.put("seqrun/estop", "rogue").await.unwrap();
        let _ = rogue.close().await;

        // An operator may watch the run.
        let operator = zenoh::open(client(port, Some("operator"))).await.unwrap();
        let events = operator.declare_subscriber("seqrun/events").await.unwrap();
        let first = tokio::time::timeout(Duration::from_secs(10), events.recv_async()).await;
        assert!(matches!(first, Ok(Ok(_))), "the operator saw no event");
        let _ = operator.close().await;
    });

    let status = wait_exit(&mut engine, 60);
    assert_eq!(status.code(), Some(0));
    let ev = events(&trace);
    assert_eq!(ev.last().unwrap()["outcome"], "success");
    assert!(
        !ev.iter().any(|e| e["reason"] == "estop"),
        "a rogue e-stop was obeyed"
    );
}

/// `seqrun ctl` as a role of the lab deployment: its exit code and stderr.
fn ctl_as(role: &str, port: u16, action: &str) -> (i32, String) {
    let out = Command::new(BIN)
        .args(["ctl", action, "--zenoh-config"])
        .arg(format!("examples/acl/{role}.json5"))
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--timeout",
            "3",
            "--who",
            role,
        ])
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn only_the_operator_role_may_pause_or_skip() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let trace = dir.path().join("t.jsonl");
    let listen = format!("tcp/127.0.0.1:{port}");
    let acl = [
        "--zenoh-config",
        "examples/acl/engine.json5",
        "--listen",
        &listen,
    ];
    let sim = ["--vla", "sim", "--robot", "sim"];
    let mut engine = paced_candy(&trace, "4x", &[&sim[..], &acl[..]].concat());
    wait_lines(&trace, 5);
    // The robot driver's credentials: the engine's operator queryable is not even visible.
    let (code, err) = ctl_as("robot", port, "pause");
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("operator role"), "{err}");
    let (code, err) = ctl_as("operator", port, "pause");
    assert_eq!(code, 0, "{err}");
    let (code, err) = ctl_as("vla", port, "skip");
    assert_eq!(code, 3, "{err}");
    let (code, err) = ctl_as("operator", port, "resume");
    assert_eq!(code, 0, "{err}");
    let status = wait_exit(&mut engine.child, 60);
    assert_eq!(status.code(), Some(0));
    let ev = events(&trace);
    let ops: Vec<(&str, &str)> = ev
        .iter()
        .filter(|e| e["event"] == "operator")
        .map(|e| (e["action"].as_str().unwrap(), e["origin"].as_str().unwrap()))
        .collect();
    assert_eq!(
        ops,
        [
            ("pause", "zenoh (operator)"),
            ("resume", "zenoh (operator)")
        ]
    );
    assert!(!ev.iter().any(|e| e["reason"] == "skipped"));
    assert_eq!(ev.last().unwrap()["outcome"], "success");
}
