//! seqrun on physics it did not write: gym-aloha's MuJoCo ALOHA behind the robot protocol
//! (`examples/aloha_sim/driver.py`), a scripted expert as the VLA (`expert.py`, a privileged
//! oracle), the transfer-cube task as two stages; a recording labelled by the env; a
//! completion detector fitted on recorded episodes gating the task when the expert sends no
//! `p`, over zenoh and over openpi's websocket protocol; and the insertion task, whose two
//! grasps run as a parallel region, recorded with a label per arm.

use std::process::Command;

use crate::common::{Peer, engine, events, free_port, python, start};

fn driver(port: u16, seed: u32) -> Peer {
    driver_sized(port, seed, "96x128")
}

fn driver_sized(port: u16, seed: u32, image: &str) -> Peer {
    driver_of("transfer", port, seed, image)
}

fn driver_of(task: &str, port: u16, seed: u32, image: &str) -> Peer {
    driver_with(task, port, seed, image, &[])
}

fn driver_with(task: &str, port: u16, seed: u32, image: &str, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(python());
    cmd.args(["examples/aloha_sim/driver.py", "--listen"])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .args([
            "--seed",
            &seed.to_string(),
            "--image",
            image,
            "--task",
            task,
        ])
        .args(extra);
    start(
        cmd,
        "examples/aloha_sim/driver.py",
        "aloha driver: answering",
    )
}

fn expert(port: u16, driver: u16) -> Peer {
    expert_with(port, driver, &[])
}

fn expert_with(port: u16, driver: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(python());
    cmd.args(["examples/aloha_sim/expert.py"])
        .args(extra)
        .arg("--listen")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{driver}"));
    start(
        cmd,
        "examples/aloha_sim/expert.py",
        "aloha expert: answering",
    )
}

/// `seqrun run` of the transfer task against the driver and the expert on these ports.
fn transfer(
    dport: u16,
    eport: u16,
    trace: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let e = format!("tcp/127.0.0.1:{eport}");
    let mut vla = vec!["--vla", "zenoh", "--connect", &e];
    vla.extend_from_slice(extra);
    run_on_driver("examples/aloha_sim/transfer.yaml", dport, trace, &vla)
}

/// Both stages of transfer were left by completion, in order.
fn assert_both_completed(ev: &[serde_json::Value]) {
    let transitions: Vec<(&str, &str)> = ev
        .iter()
        .filter(|e| e["event"] == "transition")
        .map(|e| (e["from"].as_str().unwrap(), e["reason"].as_str().unwrap()))
        .collect();
    assert_eq!(
        transitions,
        [("pick", "completion"), ("handover", "completion")]
    );
}

/// Transfer recorded into the LeRobot dataset `ds` (every 5th step), which must complete:
/// recording does not change the run.
fn record_transfer(dport: u16, eport: u16, trace: &std::path::Path, ds: &std::path::Path) {
    let ds = ds.to_str().unwrap();
    let o = transfer(
        dport,
        eport,
        trace,
        &["--record", ds, "--record-every", "5"],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

/// `seqrun run TASK` against the driver on `dport`, with the VLA (and anything else) `extra`
/// names.
fn run_on_driver(
    task: &str,
    dport: u16,
    trace: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let d = format!("tcp/127.0.0.1:{dport}");
    let mut args = vec![
        "run",
        task,
        "--robot",
        "zenoh",
        "--connect",
        &d,
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    engine(&args)
}

#[test]
fn transfer_cube_completes_on_mujoco_and_the_env_says_the_cube_was_handed_over() {
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver(dport, 0);
    let _expert = expert(eport, dport);
    let trace = dir.path().join("t.jsonl");
    let o = transfer(dport, eport, &trace, &[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    assert_both_completed(&ev);
    // Each stage ended on the expert's low p, sent once the env's staged reward said so.
    for stage in ["pick", "handover"] {
        let last = ev
            .iter()
            .rfind(|e| e["event"] == "inference" && e["stage"] == stage)
            .unwrap();
        assert_eq!(last["gate"], "complete", "{last}");
        assert!(last["p"].as_f64().unwrap() < 0.2);
        let reward = last["reply"]["oracle"]["reward"].as_i64().unwrap();
        assert!(reward >= if stage == "pick" { 2 } else { 4 }, "{last}");
    }
    // The env's own signal, reported by the driver as ground truth: the staged reward reached
    // 4 (gym-aloha's `is_success`: handed over), and the left arm still holds the cube after
    // the last homing.
    let truths: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "truth")
        .map(|e| e["what"].as_str().unwrap())
        .collect();
    assert!(
        truths.iter().any(|t| t.starts_with("reached 2")),
        "{truths:?}"
    );
    assert!(
        truths.iter().any(|t| t.starts_with("reached 4")),
        "{truths:?}"
    );
    assert_eq!(
        truths.last(),
        Some(&"at home: reward 4, handed over"),
        "{truths:?}"
    );
    // Every executed step went through the safety rules; what they changed, the trace says.
    let executed: u64 = ev
        .iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum();
    assert!(executed >= 500, "{executed}");
    assert_eq!(ev.last().unwrap()["outcome"], "success");
    // The handover's attempt began with the cube lifted in the right gripper (the pick's homing
    // carried it): the driver's summary of it has that reward reached at its first step, so a
    // stage whose work is done when it starts, completed on its first reply, is judged on time
    // (demo.py), not early.
    let handover = ev
        .iter()
        .rfind(|e| e["event"] == "truth" && e.get("detail").is_some())
        .map(|e| &e["detail"])
        .unwrap();
    assert!(handover["start"].as_u64().unwrap() > 0, "{handover}");
    assert_eq!(handover["reached"]["2"], handover["start"], "{handover}");
    assert_ne!(handover["reached"]["4"], handover["start"], "{handover}");
}

#[test]
fn a_recording_takes_its_frames_from_the_driver_labelled_by_the_staged_reward() {
    // The oracle holds on a second after each step succeeded, so each episode has done frames;
    // every 5th executed step is a frame, rendered by the driver as it steps. The driver
    // reports what the robot measures after its 16 positions, and the recording keeps it.
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver_with("transfer", dport, 0, "96x128", &["--measured-state"]);
    let _expert = expert_with(eport, dport, &["--hold", "1.0"]);
    let trace = dir.path().join("t.jsonl");
    let ds = dir.path().join("ds");
    // Recording does not change the run: it completes as unrecorded.
    record_transfer(dport, eport, &trace, &ds);
    let ev = events(&trace);
    let steps: Vec<u64> = ["pick", "handover"]
        .iter()
        .map(|stage| {
            ev.iter()
                .filter(|e| e["event"] == "actions" && e["stage"] == *stage)
                .map(|e| e["steps"].as_u64().unwrap())
                .sum()
        })
        .collect();
    // Each episode: the frames of every 5th step, labelled `truth`, in progress until the env's
    // staged reward reached the stage's level, done from then on; the stage attempt's summary
    // (the steps where each reward was reached) agrees.
    let script = format!(
        "import json, pyarrow.dataset as ds\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         info = json.load(open('{d}/meta/info.json'))\n\
         out = {{'fps': info['fps'], 'sources': sorted(set(t['subtask.label_source']))}}\n\
         out['state'] = [info['features']['observation.state']['shape'], sorted(set(map(len, t['observation.state'])))]\n\
         for e in (0, 1):\n\
         \x20   labels = [l for l, i in zip(t['subtask.in_progress'], t['episode_index']) if i == e]\n\
         \x20   out[e] = [len(labels), labels.index(0), sum(labels)]\n\
         print(json.dumps(out))",
        d = ds.display()
    );
    let got: serde_json::Value =
        serde_json::from_str(crate::common::python_script(&script).trim()).unwrap();
    assert_eq!(got["fps"], 10.0);
    assert_eq!(got["sources"], serde_json::json!(["truth"]));
    // The whole state the driver reports, wider than the robot's 16 positions: what it measures
    // (per arm six joint angles and the gripper's opening) is recorded too.
    assert_eq!(got["state"], serde_json::json!([[30], [30]]));
    let summaries: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "truth" && e.get("detail").is_some())
        .map(|e| &e["detail"])
        .collect();
    assert_eq!(summaries.len(), 2, "{summaries:?}");
    for (e, level) in [(0usize, "2"), (1, "4")] {
        let [frames, first_done, in_progress] =
            [0, 1, 2].map(|k| got[e.to_string()][k].as_u64().unwrap());
        assert_eq!(frames, steps[e].div_ceil(5), "episode {e}: {got}");
        // The labels switch once, where the driver says the level was reached.
        assert_eq!(in_progress, first_done, "episode {e}: {got}");
        let d = summaries[e];
        let reached = d["reached"][level].as_u64().unwrap() - d["start"].as_u64().unwrap();
        assert_eq!(first_done, reached.div_ceil(5), "episode {e}: {d}");
    }
}

#[test]
fn a_detector_fitted_on_recorded_episodes_gates_transfer_when_the_expert_sends_no_p() {
    let dir = tempfile::tempdir().unwrap();
    // Seeds 1-3 recorded with the oracle gate (holding on a second after each step succeeded),
    // every 5th step, at a small image size, labelled by the env's staged reward.
    let mut fit: Vec<String> = vec!["head".into(), "fit".into()];
    for seed in [1, 2, 3] {
        let (dport, eport) = (free_port(), free_port());
        let _driver = driver_sized(dport, seed, "48x64");
        let _expert = expert_with(eport, dport, &["--hold", "1.0"]);
        let ds = dir.path().join(format!("seed-{seed}"));
        record_transfer(
            dport,
            eport,
            &dir.path().join(format!("rec-{seed}.jsonl")),
            &ds,
        );
        fit.push(ds.to_str().unwrap().to_owned());
    }
    let det = dir.path().join("transfer.safetensors");
    fit.extend(
        [
            "--detector",
            "--image",
            "24x32",
            "-o",
            det.to_str().unwrap(),
        ]
        .map(str::to_owned),
    );
    let args: Vec<&str> = fit.iter().map(String::as_str).collect();
    let o = crate::common::seqrun(&args);
    let report = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{report}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        report.contains(" truth") && !report.contains(" transition"),
        "{report}"
    );
    let task = dir.path().join("transfer-detector.yaml");
    std::fs::write(
        &task,
        std::fs::read_to_string("examples/aloha_sim/transfer.yaml")
            .unwrap()
            .replace(
                "defaults:\n",
                &format!("defaults:\n  detector: {}\n", det.display()),
            ),
    )
    .unwrap();
    // Seed 0, which the detector never saw; the expert sends actions only, over zenoh and as
    // an openpi websocket policy server.
    for openpi in [false, true] {
        let (dport, port) = (free_port(), free_port());
        let _driver = driver_sized(dport, 0, "48x64");
        let mut cmd = Command::new(python());
        cmd.args(["examples/aloha_sim/expert.py", "--no-p", "--connect"])
            .arg(format!("tcp/127.0.0.1:{dport}"));
        let vla = if openpi {
            cmd.arg("--openpi").arg(format!("127.0.0.1:{port}"));
            vec![
                "--vla".to_owned(),
                "openpi".into(),
                "--vla-url".into(),
                format!("ws://127.0.0.1:{port}"),
            ]
        } else {
            cmd.arg("--listen").arg(format!("tcp/127.0.0.1:{port}"));
            vec![
                "--vla".to_owned(),
                "zenoh".into(),
                "--connect".into(),
                format!("tcp/127.0.0.1:{port}"),
            ]
        };
        let _expert = start(
            cmd,
            "examples/aloha_sim/expert.py",
            "aloha expert: answering",
        );
        let trace = dir.path().join(format!("gated-{openpi}.jsonl"));
        let vla: Vec<&str> = vla.iter().map(String::as_str).collect();
        let o = run_on_driver(task.to_str().unwrap(), dport, &trace, &vla);
        assert_eq!(
            o.status.code(),
            Some(0),
            "openpi {openpi}: {}",
            String::from_utf8_lossy(&o.stdout)
        );
        let ev = events(&trace);
        let inferences: Vec<&serde_json::Value> =
            ev.iter().filter(|e| e["event"] == "inference").collect();
        assert!(!inferences.is_empty());
        for e in &inferences {
            assert_eq!(e["p_source"], "detector", "{e}");
            assert!(e.get("p_reply").is_none(), "the expert sent a p: {e}");
        }
        assert_both_completed(&ev);
        // The env's own signal: the staged reward reached 4, the cube was handed over; and no
        // stage was left before the reward reached its level (the driver's attempt summaries).
        let summaries: Vec<&serde_json::Value> = ev
            .iter()
            .filter(|e| e["event"] == "truth" && e.get("detail").is_some())
            .map(|e| &e["detail"])
            .collect();
        assert!(
            ev.iter()
                .any(|e| e["event"] == "truth"
                    && e["what"].as_str().unwrap().starts_with("reached 4")),
            "openpi {openpi}: {summaries:?}"
        );
        for (d, level) in summaries.iter().zip(["2", "4"]) {
            let reached = d["reached"][level].as_u64();
            assert!(
                reached.is_some_and(|r| r <= d["stopped"].as_u64().unwrap()),
                "openpi {openpi}: left early: {d}"
            );
        }
    }
}

#[test]
fn insertion_grasps_side_by_side_and_a_recording_labels_each_arm_by_its_own_grasp() {
    // The oracle holds on a second after each step succeeded, so each attempt has done frames.
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver_of("insertion", dport, 3, "48x64");
    let _expert = expert_with(eport, dport, &["--hold", "1.0"]);
    let trace = dir.path().join("t.jsonl");
    let ds = dir.path().join("ds");
    let e = format!("tcp/127.0.0.1:{eport}");
    let ds_arg = ds.to_str().unwrap();
    run_on_driver(
        "examples/aloha_sim/insertion.yaml",
        dport,
        &trace,
        &[
            "--vla",
            "zenoh",
            "--connect",
            &e,
            "--record",
            ds_arg,
            "--record-every",
            "5",
        ],
    );
    let ev = events(&trace);
    // The grasps ran at once: each started before either stopped.
    let at = |event: &str, stage: &str| {
        ev.iter()
            .position(|e| e["event"] == event && e["stage"] == stage)
            .unwrap_or_else(|| panic!("no {event} of {stage}"))
    };
    assert!(at("stage_started", "peg") < at("stop", "socket"));
    assert!(at("stage_started", "socket") < at("stop", "peg"));
    // Each arm went home on its own, and the driver summed up that arm's attempt.
    let summaries: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "truth" && e.get("detail").is_some())
        .map(|e| &e["detail"])
        .collect();
    let of_arm = |arm: &str| -> Vec<&serde_json::Value> {
        summaries
            .iter()
            .copied()
            .filter(|d| d["arm"] == arm)
            .collect()
    };
    // Each grasp attempt is an episode with its own prompt, every 5th control step of the
    // robot while it ran, labelled `truth`: in progress until the driver says the arm first
    // held its part, done from then on (all in progress for an attempt that never did).
    let script = format!(
        "import json, pyarrow.dataset as ds, pyarrow.parquet as pq\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         eps = pq.read_table('{d}/meta/episodes/chunk-000/file-000.parquet').to_pydict()\n\
         out = []\n\
         for e, task in zip(eps['episode_index'], eps['tasks']):\n\
         \x20   labels = [l for l, i in zip(t['subtask.in_progress'], t['episode_index']) if i == e]\n\
         \x20   out.append([task[0], labels])\n\
         print(json.dumps([out, sorted(set(t['subtask.label_source']))]))",
        d = ds.display()
    );
    let got: serde_json::Value =
        serde_json::from_str(crate::common::python_script(&script).trim()).unwrap();
    assert_eq!(got[1], serde_json::json!(["truth"]));
    let episodes = got[0].as_array().unwrap();
    for (prompt, arm) in [
        ("Pick up the socket with the left arm", "left"),
        ("Pick up the peg with the right arm", "right"),
    ] {
        let labels: Vec<Vec<u64>> = episodes
            .iter()
            .filter(|e| e[0] == prompt)
            .map(|e| {
                e[1].as_array()
                    .unwrap()
                    .iter()
                    .map(|l| l.as_u64().unwrap())
                    .collect()
            })
            .collect();
        let summaries = of_arm(arm);
        assert!(!labels.is_empty(), "no episode of {prompt}: {episodes:?}");
        assert_eq!(labels.len(), summaries.len(), "{arm}: {summaries:?}");
        for (l, d) in labels.iter().zip(&summaries) {
            let start = d["start"].as_u64().unwrap();
            let ones = match d["held"][arm].as_u64() {
                Some(held) => (held - start).div_ceil(5) as usize,
                None => l.len(),
            };
            let want: Vec<u64> = (0..l.len()).map(|i| u64::from(i < ones)).collect();
            assert_eq!(l, &want, "{arm}: {d}");
        }
        // The last attempt held its part: the region went on to the insertion.
        assert!(labels.last().unwrap().contains(&0), "{arm}: {summaries:?}");
    }
    assert!(at("stage_started", "insert") > at("stop", "peg"));
}
