//! seqrun on physics it did not write: gym-aloha's MuJoCo ALOHA behind the robot protocol
//! (`examples/aloha_sim/driver.py`, reporting what the robot measures), a scripted expert as
//! the VLA (`expert.py`, a privileged oracle), the transfer-cube task as two stages; a
//! recording labelled by each stage's goal in the physics; a completion detector fitted on
//! recorded episodes, on the measured state, gating the task when the expert sends no `p`,
//! over zenoh and over openpi's websocket protocol, judged by `judge.py` as `demo.py` judges
//! (the goal read after the home, success at the run's end); the insertion task, whose two
//! grasps run as a parallel region, recorded with a label per arm and ending with the
//! assembly intact (`end: stay`); and the judge itself on crafted traces.

use std::process::Command;

use crate::common::{BIN, Peer, engine, events, free_port, python, python_script, start};

fn driver(task: &str, port: u16, seed: u32, image: &str) -> Peer {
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
        ]);
    start(
        cmd,
        "examples/aloha_sim/driver.py",
        "aloha driver: answering",
    )
}

fn expert(port: u16, driver: u16, extra: &[&str]) -> Peer {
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

/// `seqrun run TASK` against the driver on `dport` and the expert (zenoh) on `eport`, on the
/// steps clock as `demo.py` runs it, with `extra` arguments.
fn run_on(
    task: &str,
    dport: u16,
    eport: u16,
    trace: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let (d, e) = (
        format!("tcp/127.0.0.1:{dport}"),
        format!("tcp/127.0.0.1:{eport}"),
    );
    let mut args = vec![
        "run",
        task,
        "--robot",
        "zenoh",
        "--connect",
        &d,
        "--vla",
        "zenoh",
        "--connect",
        &e,
        "-q",
        "--clock",
        "steps",
        "--trace",
    ];
    let t = trace.to_str().unwrap();
    args.push(t);
    args.extend_from_slice(extra);
    engine(&args)
}

/// The scene at the run's end, asked of the driver after it held still (`demo.env_state`).
fn end_state(dport: u16) -> serde_json::Value {
    let out = python_script(&format!(
        "import json, sys; sys.path.insert(0, 'examples/aloha_sim'); import demo\n\
         print(json.dumps(demo.env_state({dport})))"
    ));
    serde_json::from_str(out.trim()).unwrap()
}

/// `judge.judge_run` over a trace and the end state: the run's results as the demo writes them.
fn judged(task: &str, trace: &std::path::Path, end: &serde_json::Value) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("end.json");
    std::fs::write(&state, end.to_string()).unwrap();
    let out = python_script(&format!(
        "import json, sys; sys.path.insert(0, 'examples/aloha_sim'); import judge\n\
         ev = [json.loads(l) for l in open('{}') if l.strip()]\n\
         print(json.dumps(judge.judge_run('{task}', ev, json.load(open('{}')))))",
        trace.display(),
        state.display()
    ));
    serde_json::from_str(out.trim()).unwrap()
}

fn transitions(ev: &[serde_json::Value]) -> Vec<(&str, &str)> {
    ev.iter()
        .filter(|e| e["event"] == "transition")
        .map(|e| (e["from"].as_str().unwrap(), e["reason"].as_str().unwrap()))
        .collect()
}

fn summaries(ev: &[serde_json::Value]) -> Vec<&serde_json::Value> {
    ev.iter()
        .filter(|e| e["event"] == "truth" && e.get("detail").is_some())
        .map(|e| &e["detail"])
        .collect()
}

#[test]
fn transfer_cube_completes_on_mujoco_and_the_handover_stands_at_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver("transfer", dport, 0, "96x128");
    let _expert = expert(eport, dport, &[]);
    let trace = dir.path().join("t.jsonl");
    let o = run_on(
        "examples/aloha_sim/transfer.yaml",
        dport,
        eport,
        &trace,
        &[],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    assert_eq!(
        transitions(&ev),
        [("pick", "completion"), ("handover", "completion")]
    );
    // Each stage ended on the expert's low p, sent once its goal stood in the physics.
    for stage in ["pick", "handover"] {
        let last = ev
            .iter()
            .rfind(|e| e["event"] == "inference" && e["stage"] == stage)
            .unwrap();
        assert_eq!(last["gate"], "complete", "{last}");
        assert_eq!(last["reply"]["oracle"]["goals"][stage], true, "{last}");
    }
    // The state is what the robot measures, named by the task file, 30 values: never the
    // command (the first observation's right gripper opening is measured, not the 0 sent).
    let truths: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "truth")
        .map(|e| e["what"].as_str().unwrap())
        .collect();
    for t in ["pick: stands", "handover: stands"] {
        assert!(truths.contains(&t), "{truths:?}");
    }
    // Every executed step went through the safety rules, measured from the commands sent.
    let executed: u64 = ev
        .iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum();
    assert!(executed >= 500, "{executed}");
    assert_eq!(ev.last().unwrap()["outcome"], "success");
    // The judge: both stages on time (their goals stood after the home), and the run a
    // success: the cube still in the left gripper, off the table, at the end.
    let end = end_state(dport);
    assert_eq!(end["goals"]["handover"], true, "{end}");
    let run = judged("transfer", &trace, &end);
    assert_eq!(run["success"], true, "{run}");
    let verdicts: Vec<&str> = run["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["verdict"].as_str().unwrap())
        .collect();
    assert_eq!(verdicts.len(), 2, "{run}");
    assert!(
        verdicts.iter().all(|v| *v == "on_time" || *v == "late"),
        "{run}"
    );
    // The handover's attempt began with the cube held by the right gripper (the pick's homing
    // carried it): the driver's account of it has the pick's goal standing at its first step.
    // The task ends with `end: stay`, so no homing summed that attempt up in the trace: it is
    // still open in the end state, with the pick's the only summary.
    let s = summaries(&ev);
    assert_eq!(s.len(), 1, "{s:?}");
    assert_eq!(s[0]["after"]["pick"], true, "{}", s[0]);
    let handover = &end["open"]["all"];
    assert_eq!(handover["stood"]["pick"], handover["start"], "{handover}");
    assert!(handover["stood"]["handover"].is_u64(), "{handover}");
    assert_ne!(
        handover["stood"]["handover"], handover["start"],
        "{handover}"
    );
}

#[test]
fn a_recording_takes_its_frames_from_the_driver_labelled_by_each_stages_goal() {
    // The oracle holds on a second after each goal stood, so each episode has done frames;
    // every 5th executed step is a frame, rendered by the driver as it steps.
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver("transfer", dport, 0, "96x128");
    let _expert = expert(eport, dport, &["--hold", "1.0"]);
    let trace = dir.path().join("t.jsonl");
    let ds = dir.path().join("ds");
    let ds_arg = ds.to_str().unwrap();
    let o = run_on(
        "examples/aloha_sim/transfer.yaml",
        dport,
        eport,
        &trace,
        &["--record", ds_arg, "--record-every", "5"],
    );
    // Recording does not change the run: it completes as unrecorded.
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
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
    let script = format!(
        "import json, pyarrow.dataset as ds\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         info = json.load(open('{d}/meta/info.json'))\n\
         out = {{'fps': info['fps'], 'sources': sorted(set(t['subtask.label_source']))}}\n\
         out['state'] = info['features']['observation.state']\n\
         out['widths'] = sorted(set(map(len, t['observation.state'])))\n\
         for e in (0, 1):\n\
         \x20   labels = [l for l, i in zip(t['subtask.in_progress'], t['episode_index']) if i == e]\n\
         \x20   out[e] = [len(labels), labels.index(0)]\n\
         print(json.dumps(out))",
        d = ds.display()
    );
    let got: serde_json::Value = serde_json::from_str(python_script(&script).trim()).unwrap();
    assert_eq!(got["fps"], 10.0);
    assert_eq!(got["sources"], serde_json::json!(["truth"]));
    // The state the driver reports, named as the task file's `robot.state` names it.
    let names = python_script(
        "import json, sys; sys.path.insert(0, 'examples/aloha_sim'); import scene\n\
         print(json.dumps(scene.STATE_NAMES))",
    );
    let names: serde_json::Value = serde_json::from_str(names.trim()).unwrap();
    assert_eq!(got["state"]["shape"], serde_json::json!([30]));
    assert_eq!(got["state"]["names"], names);
    assert_eq!(got["widths"], serde_json::json!([30]));
    // The pick's attempt summed up at its homing, the handover's (the task ends with `end:
    // stay`) still open at the end.
    let mut s = summaries(&ev);
    assert_eq!(s.len(), 1, "{s:?}");
    let end = end_state(dport);
    s.push(&end["open"]["all"]);
    for (e, goal) in [(0usize, "pick"), (1, "handover")] {
        let [frames, first_done] = [0, 1].map(|k| got[e.to_string()][k].as_u64().unwrap());
        assert_eq!(frames, steps[e].div_ceil(5), "episode {e}: {got}");
        // The first frame labelled done is the first taken once the goal stood, as the
        // driver's summary of the attempt says.
        let d = s[e];
        let stood = d["stood"][goal].as_u64().unwrap() - d["start"].as_u64().unwrap();
        assert_eq!(first_done, stood.div_ceil(5), "episode {e}: {d}");
    }
}

/// `demo.py` on one seed with the dev binary; the results file it wrote.
fn demo(dir: &std::path::Path, name: &str, args: &[&str]) -> serde_json::Value {
    let results = dir.join(format!("{name}.json"));
    let o = Command::new(python())
        .args(["examples/aloha_sim/demo.py", "--seqrun", BIN, "--results"])
        .arg(&results)
        .args(args)
        .env("MUJOCO_GL", "osmesa")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&results).unwrap()).unwrap()
}

#[test]
fn a_detector_fitted_on_recorded_episodes_gates_transfer_to_success_when_the_expert_sends_no_p() {
    let dir = tempfile::tempdir().unwrap();
    // Seeds 1-3 recorded with the oracle gate (holding on a second after the handover),
    // every 5th step, at a small image size, labelled by the stages' goals, the expert on a
    // timing stream of its own (1); then a detector fitted on them, on the measured state.
    let data = dir.path().join("data");
    let o = Command::new(python())
        .args([
            "examples/aloha_sim/train.py",
            "--seqrun",
            BIN,
            "--no-fit",
            "--data",
        ])
        .arg(&data)
        .args([
            "--first-seed",
            "1",
            "--seeds",
            "3",
            "--image",
            "48x64",
            "--hold",
            "0",
            "--hold-arm",
            "both=1",
            "--timing-seed",
            "1",
        ])
        .env("MUJOCO_GL", "osmesa")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let det = dir.path().join("transfer.safetensors");
    let mut fit: Vec<String> = vec!["head".into(), "fit".into()];
    for seed in [1, 2, 3] {
        fit.push(
            data.join(format!("seed-{seed}"))
                .to_str()
                .unwrap()
                .to_owned(),
        );
    }
    fit.extend(
        [
            "--detector",
            "--image",
            "24x32",
            "--settle",
            "1",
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
    // The detector reads the measured state, by the names the task file gives it.
    let d = seqrun::signal::Detector::load(&det).unwrap();
    let names = d.config().state_names.clone().unwrap();
    assert_eq!(names.len(), 30);
    assert_eq!(names[7], "left_opening");
    // Seed 0, which no recording used, on another timing stream (3): the expert sends actions
    // only, over zenoh and as an openpi websocket policy server. Success as the demo reads it:
    // seqrun's outcome and the handover standing at the end; no stage left early.
    for vla in ["zenoh", "openpi"] {
        let det_arg = det.to_str().unwrap();
        let r = demo(
            dir.path(),
            vla,
            &[
                "--gate",
                "detector",
                "--detector",
                det_arg,
                "--vla",
                vla,
                "--first-seed",
                "0",
                "--seeds",
                "1",
                "--image",
                "48x64",
                "--timing-seed",
                "3",
            ],
        );
        assert_eq!(r["gate"], "detector");
        assert_eq!(r["timing_seed"], 3);
        let run = &r["runs"][0];
        assert_eq!(run["outcome"], "success", "{vla}: {run}");
        assert_eq!(run["goal_at_end"], true, "{vla}: {run}");
        assert_eq!(run["success"], true, "{vla}: {run}");
        let stages = run["stages"].as_array().unwrap();
        assert_eq!(stages.len(), 2, "{vla}: {run}");
        assert!(
            stages.iter().all(|s| s["verdict"] != "early"),
            "{vla}: {run}"
        );
        assert_eq!(r["summary"]["success"], 1);
        assert_eq!(r["detector_sha256"].as_str().map(str::len), Some(64), "{r}");
    }
}

#[test]
fn insertion_grasps_side_by_side_labels_each_arm_by_its_own_goal_and_ends_assembled() {
    // The oracle holds on a second after each goal stood, so each attempt has done frames.
    let dir = tempfile::tempdir().unwrap();
    let (dport, eport) = (free_port(), free_port());
    let _driver = driver("insertion", dport, 3, "48x64");
    let _expert = expert(eport, dport, &["--hold", "1.0"]);
    let trace = dir.path().join("t.jsonl");
    let ds = dir.path().join("ds");
    let ds_arg = ds.to_str().unwrap();
    let o = run_on(
        "examples/aloha_sim/insertion.yaml",
        dport,
        eport,
        &trace,
        &["--record", ds_arg, "--record-every", "5"],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    assert_eq!(ev.last().unwrap()["outcome"], "success");
    // The grasps ran at once: each started before either stopped.
    let at = |event: &str, stage: &str| {
        ev.iter()
            .position(|e| e["event"] == event && e["stage"] == stage)
            .unwrap_or_else(|| panic!("no {event} of {stage}"))
    };
    assert!(at("stage_started", "peg") < at("stop", "socket"));
    assert!(at("stage_started", "socket") < at("stop", "peg"));
    assert!(at("stage_started", "insert") > at("stop", "peg"));
    // The insertion is the last stage and the task says `end: stay`: the robot stays where
    // it stopped, holding the assembly, and the peg is still in the socket at the end.
    let finish = ev.iter().find(|e| e["event"] == "finish").unwrap();
    assert_eq!(finish["stage"], "insert");
    assert_eq!(finish["motion"], "stay");
    assert!(
        !ev.iter()
            .any(|e| e["event"] == "home" && e["stage"] == "insert"),
        "the insertion went home"
    );
    let end = end_state(dport);
    assert_eq!(end["goals"]["insert"], true, "{end}");
    let run = judged("insertion", &trace, &end);
    assert_eq!(run["success"], true, "{run}");
    // Each arm went home on its own, and the driver summed up that arm's attempt.
    let s = summaries(&ev);
    let of_arm = |arm: &str| -> Vec<&serde_json::Value> {
        s.iter().copied().filter(|d| d["arm"] == arm).collect()
    };
    // Each grasp attempt is an episode with its own prompt, every 5th control step of the
    // robot while it ran, labelled `truth`: in progress until its goal first stood.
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
    let got: serde_json::Value = serde_json::from_str(python_script(&script).trim()).unwrap();
    assert_eq!(got[1], serde_json::json!(["truth"]));
    let episodes = got[0].as_array().unwrap();
    for (prompt, arm, goal) in [
        ("Pick up the socket with the left arm", "left", "socket"),
        ("Pick up the peg with the right arm", "right", "peg"),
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
            let first = match d["stood"][goal].as_u64() {
                Some(stood) => (stood - start).div_ceil(5) as usize,
                None => l.len(),
            };
            assert!(
                l[..first.min(l.len())].iter().all(|&x| x == 1),
                "{arm}: {d}"
            );
            if first < l.len() {
                assert_eq!(l[first], 0, "{arm}: {d}");
            }
        }
        // The last attempt's goal stood: the region went on to the insertion.
        assert!(labels.last().unwrap().contains(&0), "{arm}: {summaries:?}");
    }
}

/// The expert's check of a grasp's hold and the insertion goal's table clause, on states set by
/// hand (no episode): a part that slid down the fingers while they lifted it is put down and
/// grasped again, at most twice, one that held is left alone; a peg in the socket's bore counts
/// as inserted only with both parts off the table.
#[test]
fn a_grasp_that_slid_is_grasped_again_and_an_insertion_resting_on_the_table_is_not_one() {
    let script = r#"import json, os, sys
os.environ.setdefault('MUJOCO_GL', 'osmesa')
sys.path.insert(0, 'examples/aloha_sim')
import numpy as np
import scene as sc
import timing as tm
from expert import Expert

out = {}
ex = Expert(None, 'seqrun', 50, False, 0)
def state(sits):
    peg = [0.15, 0.5, 0.10]
    return {'command': list(np.concatenate([sc.START_LEFT, sc.START_RIGHT])), 'peg': peg,
            'right_gripper': [0.15, 0.5, 0.10 - sits, 1.0, 0.0, 0.0, 0.0]}
for name, lifted in (('slid', -0.03), ('held', -0.012)):
    plan = [(0, sc.START_RIGHT), (260, sc.START_RIGHT)]
    current = {'timemap': tm.TimeMap.identity(), 'left': [(0, sc.START_LEFT)], 'right': list(plan), 'length': 260}
    ex.check_hold(current, state(-0.007), 'right', 'peg', 175)
    ex.check_hold(current, state(lifted), 'right', 'peg', 262)
    out[name] = {'regrasps': current.get('regrasps', 0), 'length': current['length'],
                 'right_from': current['right'][0][0], 'opens': bool(any(p[7] == 1.0 for _, p in current['right']))}
# Two slides at most are grasped again.
current = {'timemap': tm.TimeMap.identity(), 'left': [(0, sc.START_LEFT)], 'right': [(0, sc.START_RIGHT)], 'length': 260}
t = 175
for _ in range(4):
    ex.check_hold(current, state(-0.007), 'right', 'peg', t)
    ex.check_hold(current, state(-0.03), 'right', 'peg', t + 100)
    t = current['length'] - 85 if current.get('regrasps') else t + 400
out['regrasps_at_most'] = current['regrasps']

s = sc.Scene(0, 'insertion')
q = s.physics.data.qpos
def place(z):
    so, pe = s.objects['socket'], s.objects['peg']
    q[so:so + 7] = [-0.1, 0.5, z, 1, 0, 0, 0]
    q[pe:pe + 7] = [-0.1 + 0.105, 0.5, z, 1, 0, 0, 0]
    s.physics.forward()
    return {'in': bool(s._peg_in(s.physics)), 'inserted': bool(s._inserted(s.physics))}
out['on_table'] = place(sc.REST['socket'])
out['in_air'] = place(0.15)
print(json.dumps(out))
"#;
    let got: serde_json::Value =
        serde_json::from_str(python_script(script).lines().last().unwrap()).unwrap();
    // Slid 23 mm: a new plan from this step, down, open and grasped again (45 + 260 steps).
    assert_eq!(got["slid"]["regrasps"], 1, "{got}");
    assert_eq!(got["slid"]["right_from"], 262, "{got}");
    assert_eq!(got["slid"]["length"], 262 + 45 + 260, "{got}");
    assert_eq!(got["slid"]["opens"], true, "{got}");
    // Slid 5 mm (within SLIPPED): the plan is left as it was.
    assert_eq!(got["held"]["regrasps"], 0, "{got}");
    assert_eq!(got["held"]["length"], 260, "{got}");
    assert_eq!(got["held"]["opens"], false, "{got}");
    assert_eq!(got["regrasps_at_most"], 2, "{got}");
    // The same peg in the same bore: lying on the table, not inserted; held up, inserted.
    assert_eq!(
        got["on_table"],
        serde_json::json!({"in": true, "inserted": false})
    );
    assert_eq!(
        got["in_air"],
        serde_json::json!({"in": true, "inserted": true})
    );
}

#[test]
fn the_judge_reads_each_stage_after_its_home_and_the_run_at_its_end() {
    // Crafted traces of the transfer task: the driver's summaries say what stood when.
    let summary = |arm: &str,
                   start: u64,
                   stopped: u64,
                   stood: serde_json::Value,
                   at_stop: bool,
                   after: bool,
                   goal: &str| {
        serde_json::json!({"event": "truth", "t_ms": 0.0, "stage": "aloha", "what": "at home",
            "detail": {"arm": arm, "start": start, "stopped": stopped, "stood": stood,
                       "at_stop": {goal: at_stop}, "after": {goal: after}}})
    };
    let started = |stage: &str| {
        let prompt = match stage {
            "pick" => "Pick up the cube with the right arm",
            _ => "Hand the cube to the left arm",
        };
        serde_json::json!({"event": "stage_started", "stage": stage, "prompt": prompt, "arm": "both", "attempt": 1})
    };
    let transition = |from: &str, reason: &str| serde_json::json!({"event": "transition", "from": from, "to": "x", "reason": reason});
    let finished = serde_json::json!({"event": "run_finished", "outcome": "success"});
    let judge = |ev: Vec<serde_json::Value>, end_goal: bool| -> serde_json::Value {
        let dir = tempfile::tempdir().unwrap();
        let trace = dir.path().join("t.jsonl");
        let lines: Vec<String> = ev.iter().map(|e| e.to_string()).collect();
        std::fs::write(&trace, lines.join("\n")).unwrap();
        let end = serde_json::json!({"goals": {"handover": end_goal}, "reward": 4, "max_reward": 4, "open": {}});
        judged("transfer", &trace, &end)
    };
    // The pick said done at step 300 with its goal standing from 200 and after the home (2 s
    // late); the handover said done while the right gripper still held the cube: its goal did
    // not stand after the home, early, whatever the reward said.
    let run = judge(
        vec![
            started("pick"),
            summary(
                "all",
                0,
                300,
                serde_json::json!({"pick": 200}),
                true,
                true,
                "pick",
            ),
            transition("pick", "completion"),
            started("handover"),
            summary(
                "all",
                350,
                500,
                serde_json::json!({"handover": 480}),
                true,
                false,
                "handover",
            ),
            transition("handover", "completion"),
            finished.clone(),
        ],
        false,
    );
    let stages = run["stages"].as_array().unwrap();
    assert_eq!(stages[0]["verdict"], "on_time", "{run}");
    assert_eq!(stages[0]["late_ms"], 2000.0, "{run}");
    assert_eq!(stages[1]["verdict"], "early", "{run}");
    // seqrun's outcome was success, the goal did not stand at the end: not a success.
    assert_eq!(run["outcome"], "success");
    assert_eq!(run["success"], false, "{run}");
    // A timeout with the goal standing at the stop is missed; one whose goal stood and fell
    // again before the stop is a failed attempt, not the gate's miss; lateness over 3 s is late.
    let run = judge(
        vec![
            started("pick"),
            summary(
                "all",
                0,
                1000,
                serde_json::json!({"pick": 200}),
                true,
                true,
                "pick",
            ),
            transition("pick", "timeout"),
            started("pick"),
            summary(
                "all",
                1050,
                2000,
                serde_json::json!({"pick": 1100}),
                false,
                false,
                "pick",
            ),
            transition("pick", "timeout"),
            started("pick"),
            summary(
                "all",
                2050,
                2400,
                serde_json::json!({"pick": 2100}),
                true,
                true,
                "pick",
            ),
            transition("pick", "completion"),
            finished,
        ],
        true,
    );
    let verdicts: Vec<&str> = run["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["verdict"].as_str().unwrap())
        .collect();
    assert_eq!(verdicts, ["missed", "late"], "{run}");
    assert_eq!(run["failed_attempts"], 1, "{run}");
    assert_eq!(run["success"], true, "{run}");
    // The last attempt's timeout ends the run (no retry left): no transition follows its stop,
    // and it is judged as a timeout all the same, a failed attempt here (its goal stood, then
    // fell before the stop).
    let stop = |stage: &str, reason: &str| serde_json::json!({"event": "stop", "stage": stage, "reason": reason});
    let run = judge(
        vec![
            started("pick"),
            summary(
                "all",
                0,
                1000,
                serde_json::json!({"pick": 200}),
                true,
                true,
                "pick",
            ),
            transition("pick", "timeout"),
            started("pick"),
            stop("pick", "timeout"),
            summary(
                "all",
                1050,
                2000,
                serde_json::json!({"pick": 1100}),
                false,
                false,
                "pick",
            ),
            serde_json::json!({"event": "run_finished", "outcome": "aborted"}),
        ],
        false,
    );
    let stages = run["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 1, "{run}");
    assert_eq!(stages[0]["verdict"], "missed", "{run}");
    assert_eq!(run["failed_attempts"], 1, "{run}");
    assert_eq!(run["success"], false, "{run}");
}

#[test]
fn the_readme_and_book_aloha_tables_match_their_results_files() {
    // Every table between `<!-- results: GLOB -->` and `<!-- /results -->` (and the fits')
    // is what `tables.py` makes of the committed results files.
    let o = Command::new(python())
        .args(["examples/aloha_sim/tables.py", "--check"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A figure typed over is caught.
    let dir = tempfile::tempdir().unwrap();
    let readme = std::fs::read_to_string("README.md").unwrap();
    let start = readme
        .find("<!-- results: transfer-")
        .expect("the README has a transfer table");
    let row = start + readme[start..].find("| detector over zenoh |").unwrap();
    let cell = row + readme[row..].find("/20 |").unwrap();
    let mut typed = readme.clone();
    typed.replace_range(cell - 2..cell, "99");
    let path = dir.path().join("README.md");
    std::fs::write(&path, typed).unwrap();
    let o = Command::new(python())
        .args(["examples/aloha_sim/tables.py", "--check"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("differ from their results files"));
}
