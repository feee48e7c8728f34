#!/usr/bin/env python3
"""Episodes of gym-aloha's transfer-cube or insertion task (`--task`) on its MuJoCo ALOHA, end
to end: for each seed, the driver and the expert as separate processes on loopback and `seqrun
run` (the release binary) against them; one line per episode, then per gate the figures of the
run, judged by `judge.py`; `--results FILE` writes them as JSON.

    cargo build --release
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --seeds 5                      # the oracle's p
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --gate detector --first-seed 120 --seeds 20
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --gate budget --first-seed 120 --seeds 20
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --task insertion --seeds 5

Gates: `oracle` (the expert's privileged `p`, from the stage's goal in the physics), `detector`
(the expert sends no `p`; the engine's completion detector, `--detector FILE`, gates from the
cameras and the measured state; `--stage-detector STAGE=FILE` names one for a stage, and the
insertion is gated by default by the two `train.py` fits for it, one for the grasps, one for
the insertion), `budget` (no `p`; each stage completes after `--budget` seconds, the naive
chaining the paper compares against). `--vla openpi` serves the expert as an openpi websocket
policy server (actions only) instead of a zenoh peer.

The expert runs its plans with the timing variation of `--timing-seed N` (timing.py; default 3,
a stream no recording of `train.py`, whose default is 1, uses: the detector is judged on a
policy it was not fitted on). Each episode runs on `seqrun run --clock steps` (`--clock`): the
run's time is the rows the driver executed, 20 ms of simulated time each, and every request is
answered before anything else happens, so the same seed gives the same episode again and the
figures are those of the detector, not of the machine's load; timeouts and budgets count
simulated seconds. `--clock wall` runs on the wall clock instead (a budget's driver then keeps
the control rate, so that its seconds mean what they mean on a robot). `--jobs N` runs N
episodes at once (steps clock only: the figures do not change, the wall time does).

The judge (`judge.py`) reads each stage's goal from the physics once the robot is home again
after the transition: `early` when it does not stand, `on_time` or `late` (more than 3 s from
the goal first standing to the stop) when it does, `missed` for a timeout after it stood; a run
succeeds when seqrun's outcome is success and the task's goal stands at the run's end, after
the last motion and 2 s of standing still. The env's final and highest staged reward are
printed beside it (gym-aloha's `is_success` is the highest reaching 4), never as success.
`--record DIR` records each episode as a LeRobot dataset `DIR/seed-N`, labelled from the
stages' goals (`train.py` uses it).

Needs: pip install gym-aloha eclipse-zenoh msgpack (and openpi-client websockets for
`--vla openpi`); libosmesa for headless rendering.
"""

import argparse
import concurrent.futures
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
from common import packb, unpackb, zenoh_session  # noqa: E402
from judge import END_HOLD, LATE_AFTER_MS, judge_run, summarize  # noqa: E402

TASKS = {"transfer": os.path.join(HERE, "transfer.yaml"), "insertion": os.path.join(HERE, "insertion.yaml")}
# The timing stream the expert runs with by default: one that no recording uses.
EVAL_TIMING = 3


# Ports handed out in this process: episodes run at once (`--jobs`) must not share one.
_PORTS, _PORTS_LOCK = set(), threading.Lock()


def free_port():
    with _PORTS_LOCK:
        while True:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            if port not in _PORTS:
                _PORTS.add(port)
                return port


def start(cmd, ready):
    # Its stderr goes to a file, so that a peer that exits before it is ready says why.
    err = tempfile.TemporaryFile(mode="w+")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        line = p.stdout.readline()
        if ready in line:
            return p
        if not line and p.poll() is not None:
            break
    p.kill()
    p.wait()
    err.seek(0)
    tail = "".join(err.readlines()[-5:]).strip()
    raise RuntimeError(f"{cmd[1]} did not start" + (f": {tail}" if tail else ""))


def stop(procs):
    for p in procs:
        p.terminate()
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def stage_detectors(task):
    """The detectors `train.py` fits for a task's stages of their own (stage id -> file): the
    insertion's grasps read the three cameras and the grippers' openings, its insertion the two
    wrist cameras and the grippers' poses and openings (train.py `STAGE_FITS`)."""
    if task != "insertion":
        return {}
    at = lambda name: os.path.join(HERE, "detectors", f"insertion-{name}.safetensors")  # noqa: E731
    return {"socket": at("grasp"), "peg": at("grasp"), "insert": at("insert")}


def task_file(task, detector, tmp, stages=None):
    """The task file, or a copy of it that names the detector in its defaults and each of
    `stages`' (stage id -> detector) in that stage."""
    stages = stages or {}
    if detector is None and not stages:
        return TASKS[task]
    text = open(TASKS[task]).read()
    if detector is not None:
        text = text.replace("defaults:\n", f"defaults:\n  detector: {os.path.abspath(detector)}\n", 1)
    for stage, det in stages.items():
        # Beside each `id:` of the stage, at its indentation: a recovery's stage of the same id
        # (the insertion's re-picks) reads the same detector.
        def beside(line, det=det):
            return f"{line.group(0)}\n{' ' * len(line.group(1))}detector: {os.path.abspath(det)}"
        text, n = re.subn(rf"^(.*?)(id: {re.escape(stage)})$", beside, text, flags=re.M)
        if n == 0:
            raise ValueError(f"{TASKS[task]} has no stage `{stage}`")
    path = os.path.join(tmp, f"{task}-detector.yaml")
    with open(path, "w") as f:
        f.write(text)
    return path


def env_state(dport, settle=END_HOLD):
    """The scene at the run's end, asked of the driver after the robot held still `settle`
    steps."""
    session = zenoh_session([], [f"tcp/127.0.0.1:{dport}"])
    state = None
    for _ in range(20):
        for r in session.get("seqrun/aloha/state", payload=packb({"settle": settle}), timeout=10.0):
            if r.ok is not None:
                state = unpackb(r.ok.payload.to_bytes())
        if state:
            break
        time.sleep(0.1)
    session.close()
    return state


def episode(args, seed, task, tmp):
    dport, eport = free_port(), free_port()
    driver_cmd = [sys.executable, os.path.join(HERE, "driver.py"), "--listen", f"tcp/127.0.0.1:{dport}",
                  "--seed", str(seed), "--image", args.image, "--task", args.task]
    if args.gate == "budget" and getattr(args, "clock", "wall") == "wall":
        # A budget in seconds of the wall clock means what it means on a robot only at its pace.
        driver_cmd.append("--realtime")
    driver = start(driver_cmd, "aloha driver: answering")
    procs = [driver]
    try:
        expert_cmd = [sys.executable, os.path.join(HERE, "expert.py"), "--connect", f"tcp/127.0.0.1:{dport}"]
        if args.gate != "oracle":
            expert_cmd.append("--no-p")
        if args.hold:
            expert_cmd += ["--hold", str(args.hold)]
        for spec in getattr(args, "hold_arm", None) or []:
            expert_cmd += ["--hold-arm", spec]
        if getattr(args, "miss", 0):
            expert_cmd += ["--miss", str(args.miss)]
        if getattr(args, "miss_insert", 0):
            expert_cmd += ["--miss-insert", str(args.miss_insert)]
        if getattr(args, "drop", 0):
            expert_cmd += ["--drop", str(args.drop)]
        if getattr(args, "miss", 0) and getattr(args, "miss_by", None):
            expert_cmd += ["--miss-by", args.miss_by]
        if getattr(args, "timing_seed", None) is not None:
            expert_cmd += ["--timing-seed", str(args.timing_seed)]
        expert_cmd += ["--seed", str(seed)]
        run = [args.seqrun, "run", task, "--robot", "zenoh", "--connect", f"tcp/127.0.0.1:{dport}", "-q",
               "--clock", getattr(args, "clock", "wall")]
        if args.vla == "openpi":
            expert_cmd += ["--openpi", f"127.0.0.1:{eport}"]
            procs.append(start(expert_cmd, "aloha expert: answering"))
            run += ["--vla", "openpi", "--vla-url", f"ws://127.0.0.1:{eport}"]
        else:
            expert_cmd += ["--listen", f"tcp/127.0.0.1:{eport}"]
            procs.append(start(expert_cmd, "aloha expert: answering"))
            run += ["--vla", "zenoh", "--connect", f"tcp/127.0.0.1:{eport}"]
        if args.gate == "budget":
            run += ["--completion", f"budget={args.budget}"]
        if args.record:
            run += ["--record", os.path.join(args.record, f"seed-{seed}"), "--record-fps", "50",
                    "--record-every", str(args.record_every)]
        trace = os.path.join(tmp, f"t{seed}.jsonl")
        t0 = time.time()
        done = subprocess.run(run + ["--trace", trace], capture_output=True, text=True)
        took = time.time() - t0
        if not os.path.exists(trace):
            raise RuntimeError(f"seed {seed}: seqrun wrote no trace (exit {done.returncode}): {done.stderr.strip()}")
        events = [json.loads(line) for line in open(trace) if line.strip()]
        state = env_state(dport)
    finally:
        stop(reversed(procs))
    return done, events, state, took


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", choices=sorted(TASKS), default="transfer")
    ap.add_argument("--gate", choices=["oracle", "detector", "budget"], default="oracle")
    ap.add_argument("--detector", help="the detector of --gate detector, named in the task's defaults [default: "
                                       "detectors/TASK.safetensors where no stage has its own]")
    ap.add_argument("--stage-detector", action="append", default=[], metavar="STAGE=FILE",
                    help="the detector of one stage (its id), named in that stage (repeatable); without --detector "
                         "the other stages keep their default [for the insertion: "
                         "detectors/insertion-grasp.safetensors for the grasps and "
                         "detectors/insertion-insert.safetensors for the insertion, where both exist]")
    ap.add_argument("--budget", type=float, default=6.0, help="seconds per stage of --gate budget")
    ap.add_argument("--vla", choices=["zenoh", "openpi"], default="zenoh")
    ap.add_argument("--clock", choices=["steps", "wall"], default="steps",
                    help="the run's time (seqrun run --clock): `steps`, the rows the driver executed, so that "
                         "each episode repeats; `wall`, the wall clock")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=1, metavar="N",
                    help="run N episodes at once (each a driver, an expert and seqrun of its own; on the steps clock "
                         "the figures are the same as one at a time)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--image", default="96x128", help="camera image size HxW the driver renders")
    ap.add_argument("--hold", type=float, default=0.0, help="the oracle says done this many seconds later")
    ap.add_argument("--miss", type=float, default=0.0, metavar="P",
                    help="the expert aims a grasp of the insertion beside its part with probability P")
    ap.add_argument("--miss-by", default=None, metavar="M[,M2]",
                    help="how far beside its part --miss aims a grasp: M metres (default 0.04), or drawn between M "
                         "and M2 for each missed grasp, so that some touch their part without holding it "
                         "(expert.py --miss-by)")
    ap.add_argument("--drop", type=float, default=0.0, metavar="P",
                    help="the expert's right gripper lets go of the cube early in a handover with probability P "
                         "(expert.py --drop)")
    ap.add_argument("--miss-insert", type=float, default=0.0, metavar="P",
                    help="the expert aims an insertion attempt at the socket's rim with probability P")
    ap.add_argument("--timing-seed", type=int, default=EVAL_TIMING, metavar="N",
                    help="the expert's timing variation stream (expert.py --timing-seed; -1: the plans as written) "
                         f"[default: {EVAL_TIMING}, which no recording of train.py uses]")
    ap.add_argument("--late-after", type=float, default=LATE_AFTER_MS / 1000, metavar="S",
                    help="a stage said done more than S seconds after its goal first stood is `late`")
    ap.add_argument("--results", metavar="FILE", help="write the judged runs and their figures as JSON here")
    ap.add_argument("--held-out", action="store_true",
                    help="the results file says these are runs of the held-out seeds (run once per shipped detector)")
    ap.add_argument("--record", help="record each episode as a LeRobot dataset DIR/seed-N")
    ap.add_argument("--record-every", type=int, default=5, help="record every Nth executed step (rendering is slow)")
    ap.add_argument("--traces", help="keep each episode's trace as DIR/seed-N.jsonl")
    ap.add_argument("--seqrun", default=os.path.join(ROOT, "target", "release", "seqrun"))
    args = ap.parse_args()
    if not os.path.exists(args.seqrun):
        sys.exit(f"{args.seqrun} not found: build it with `cargo build --release`")
    per_stage = {}
    for spec in args.stage_detector:
        stage, eq, det = spec.partition("=")
        if not eq or not stage or not det:
            ap.error(f"--stage-detector {spec!r}: write STAGE=FILE")
        per_stage[stage] = det
    if args.detector is None:
        # The shipped stage detectors, where the task has them, for the stages not named.
        own = stage_detectors(args.task)
        if own and all(os.path.exists(path) for path in own.values()):
            per_stage = {**own, **per_stage}
        elif not per_stage:
            args.detector = os.path.join(HERE, "detectors", f"{args.task}.safetensors")
    for det in [args.detector, *per_stage.values()] if args.gate == "detector" else []:
        if det is not None and not os.path.exists(det):
            sys.exit(f"{det} not found: fit one with examples/aloha_sim/train.py")
    if args.jobs < 1:
        ap.error("--jobs: at least 1")
    if args.jobs > 1 and args.clock == "wall":
        ap.error("--jobs runs episodes at once: on the wall clock they would share the machine's time (use --clock "
                 "steps)")
    if args.timing_seed is not None and args.timing_seed < 0:
        args.timing_seed = None
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    runs, times = [], []
    gated = args.gate == "detector"
    with tempfile.TemporaryDirectory() as tmp:
        task = task_file(args.task, args.detector if gated else None, tmp, per_stage if gated else None)

        def one(seed):
            done, events, state, took = episode(args, seed, task, tmp)
            run = {"seed": seed, **judge_run(args.task, events, state, args.late_after * 1000)}
            if args.traces:
                os.makedirs(args.traces, exist_ok=True)
                shutil.copy(os.path.join(tmp, f"t{seed}.jsonl"), os.path.join(args.traces, f"seed-{seed}.jsonl"))
            print(f"seed {seed}: {line(run, events, done.returncode, took)}", flush=True)
            return run, took

        # Episodes are independent (each its own driver, expert and engine on ports of its own,
        # on the steps clock): `--jobs` runs that many at once, with the same figures.
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        began = time.time()
        with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for run, took in pool.map(one, seeds):
                runs.append(run)
                times.append(took)
    summary = summarize(runs)
    print(f"gate {args.gate}: {figures(summary)}, run time {time.time() - began:.0f} s ({statistics.mean(times):.1f} s "
          "per episode)")
    if args.results:
        write_results(args, per_stage if gated else {}, runs, summary)
    return 0


def line(run, events, code, took):
    """One episode as the demo prints it."""
    said = {"early": "EARLY (its goal did not stand after the home)", "missed": "MISSED (timed out after its goal stood)"}
    path = "; ".join(f"{s['stage']} " + (said.get(s["verdict"]) or f"{s['verdict']} +{s['late_ms']:.0f} ms")
                     for s in run["stages"])
    sources = {e.get("p_source", "reply") for e in events if e["event"] == "inference"}
    return (f"seqrun {run['outcome']} (exit {code}) in {took:.1f} s, p from {'/'.join(sorted(sources)) or '-'}: "
            f"{path or 'no stage said done'}; at the end the goal {'stands' if run['goal_at_end'] else 'does not stand'}"
            f" (reward {run['final_reward']}, highest {run['max_reward']}): "
            f"{'success' if run['success'] else 'failure'}")


def figures(s):
    lateness = (f"mean {s['lateness_mean_ms']:.0f} ms, p95 {s['lateness_p95_ms']:.0f} ms"
                if s["lateness_mean_ms"] is not None else "none")
    return (f"success {s['success']}/{s['runs']}, early transitions {s['early']}, missed stages {s['missed']}, "
            f"late {s['late']}, lateness {lateness} (highest reward 4 in {s['max_reward_4']}/{s['runs']})")


def sha256(path):
    import hashlib

    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def write_results(args, per_stage, runs, summary):
    """The results file (the README's and the book's tables are made from these)."""
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    if args.gate != "detector":
        detector = None
    elif per_stage:
        detector = {stage: sha256(path) for stage, path in sorted(per_stage.items())}
    else:
        detector = sha256(args.detector)
    out = {
        "task": args.task,
        "gate": args.gate if args.gate != "budget" else f"budget {args.budget:g} s",
        "vla": args.vla,
        "clock": args.clock,
        "commit": commit + ("-dirty" if dirty else ""),
        "detector_sha256": detector,
        "timing_seed": args.timing_seed,
        "held_out": args.held_out,
        "image": args.image,
        "late_after_ms": args.late_after * 1000,
        "seeds": [r["seed"] for r in runs],
        "runs": runs,
        "summary": summary,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.results)), exist_ok=True)
    with open(args.results, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"results: {args.results}")


if __name__ == "__main__":
    sys.exit(main())
