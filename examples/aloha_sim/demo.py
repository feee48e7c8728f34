#!/usr/bin/env python3
"""Episodes of gym-aloha's transfer-cube or insertion task (`--task`) on its MuJoCo ALOHA, end
to end: for each seed, the driver and the expert as separate processes on loopback and `seqrun
run` (the release binary) against them; one line per episode, then per gate the figures of the
run.

    cargo build --release
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --seeds 5                      # the oracle's p
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --gate detector --first-seed 100 --seeds 20
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --gate budget --first-seed 100 --seeds 20
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --task insertion --seeds 5

Gates: `oracle` (the expert's privileged `p`, from the scene's true state), `detector` (the
expert sends no `p`; the engine's completion detector, `--detector FILE`, gates from the
cameras and the state; `--stage-detector STAGE=FILE` names one for a stage, and the insertion
is gated by default by the two `train.py` fits for it, one for the grasps, one for the
insertion), `budget` (no `p`; each stage completes after `--budget` seconds, the naive
chaining the paper compares against). `--vla openpi` serves the expert as an openpi websocket
policy server (actions only) instead of a zenoh peer.

Each episode runs on `seqrun run --clock steps` (`--clock`): the run's time is the rows the
driver executed, 20 ms of simulated time each, and every request is answered before anything
else happens, so the same seed gives the same episode again (rarely, two arms' requests made at
one instant go in the other order) and the figures are those of the detector, not of the
machine's load; timeouts and budgets count simulated seconds.
`--clock wall` runs on the wall clock instead (a budget's driver then keeps the control rate, so
that its seconds mean what they mean on a robot).

Figures, from the env's own signals: `success K/N` (gym-aloha's `is_success`: the staged reward
reached 4, the cube handed over, the peg inserted), early transitions (a stage completed before
the scene said its work was done in that attempt: the staged reward at 2, lifted, for the pick;
at 4 for the handover and the insertion; the arm holding its part off the table for each grasp
of the insertion), missed stages (one that timed out although its work was done in that
attempt: the gate never said so; `success` counts the env's signal, so a run whose peg went in
and whose insertion was missed counts as a success although seqrun retried or aborted it), mean
and p95 lateness (from the work being done to the arm's stop, in simulated time, of the stages
that completed), and the run time. `--record DIR` records each episode as a LeRobot dataset `DIR/seed-N`, labelled
from the staged reward (`train.py` uses it).

Needs: pip install gym-aloha eclipse-zenoh msgpack (and openpi-client websockets for
`--vla openpi`); libosmesa for headless rendering.
"""

import argparse
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
from common import unpackb, zenoh_session  # noqa: E402

TASKS = {"transfer": os.path.join(HERE, "transfer.yaml"), "insertion": os.path.join(HERE, "insertion.yaml")}
# What says each stage's work is done (scene.goal_of, by stage id): the staged reward's level,
# or the arm that holds its part.
GOALS = {"pick": 2, "handover": 4, "socket": "left", "peg": "right", "insert": 4}
STEP_MS = 20.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(cmd, ready):
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        line = p.stdout.readline()
        if ready in line:
            return p
        if not line and p.poll() is not None:
            break
    p.kill()
    raise RuntimeError(f"{cmd[1]} did not start")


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
    insertion's grasps read the wrist cameras alone, which see a held part in the same place in
    their view wherever it lay, and its insertion all three cameras and the state."""
    if task != "insertion":
        return {}
    at = lambda name: os.path.join(HERE, "detectors", f"insertion-{name}.safetensors")  # noqa: E731
    return {"socket": at("grasp"), "peg": at("grasp"), "insert": at("insert")}


def task_file(task, detector, tmp, measured=False, stages=None):
    """The task file, or a copy of it that names the detector in its defaults and each of
    `stages`' (stage id -> detector) in that stage (and, with the driver's measured state, says
    that the robot reports 30 state values)."""
    stages = stages or {}
    if detector is None and not stages and not measured:
        return TASKS[task]
    text = open(TASKS[task]).read()
    if detector is not None:
        text = text.replace("defaults:\n", f"defaults:\n  detector: {os.path.abspath(detector)}\n", 1)
    for stage, det in stages.items():
        # Beside the stage's `id:`, at its indentation.
        line = re.search(rf"^(.*?)(id: {re.escape(stage)})$", text, re.M)
        if line is None:
            raise ValueError(f"{TASKS[task]} has no stage `{stage}`")
        indent = " " * len(line.group(1))
        text = text[:line.end()] + f"\n{indent}detector: {os.path.abspath(det)}" + text[line.end():]
    if measured:
        text = text.replace("  dof: 16\n", "  dof: 16\n  state_dim: 30\n", 1)
    path = os.path.join(tmp, f"{task}-detector.yaml")
    with open(path, "w") as f:
        f.write(text)
    return path


def env_state(dport):
    """The env's own signal, asked of the driver after the run."""
    session = zenoh_session([], [f"tcp/127.0.0.1:{dport}"])
    state = None
    for _ in range(20):
        for r in session.get("seqrun/aloha/state", timeout=2.0):
            if r.ok is not None:
                state = unpackb(r.ok.payload.to_bytes())
        if state:
            break
        time.sleep(0.1)
    session.close()
    return state


def judge(events):
    """Per stage that ended, by completion or by its timeout: (stage, kind, value), from the
    driver's summary of each attempt (the `truth` event with `detail` at the homing that ends
    it: of the arm, for a stage of a parallel region whose arm went home alone, else of the
    robot, `all`). `kind` is "late" (completed after its work was done; value the lateness in
    ms), "early" (completed before; value the highest reward its attempt reached) or "missed"
    (timed out although its work was done: the gate never said so; value the ms from the work
    being done to the stop)."""
    out = []
    summaries = {}
    for e in events:
        if e["event"] == "truth" and isinstance(e.get("detail"), dict):
            summaries[e["detail"].get("arm", "all")] = e["detail"]
        if e["event"] == "transition" and e["reason"] in ("completion", "timeout"):
            stage = e["from"].split("#")[0]
            if stage not in GOALS:
                continue  # a parallel region's join, not a stage
            goal = GOALS[stage]
            summary = summaries.pop(goal if isinstance(goal, str) else "all", None) or {}
            if isinstance(goal, str):
                done = summary.get("held", {}).get(goal)
            else:
                done = summary.get("reached", {}).get(str(goal))
            stopped = summary.get("stopped")
            worked = done is not None and stopped is not None and done <= stopped
            if e["reason"] == "timeout":
                if worked:
                    out.append((e["from"], "missed", (stopped - done) * STEP_MS))
            elif worked:
                out.append((e["from"], "late", (stopped - done) * STEP_MS))
            else:
                top = max((int(r) for r in summary.get("reached", {})), default=0)
                out.append((e["from"], "early", top))
    return out


def episode(args, seed, task, tmp):
    dport, eport = free_port(), free_port()
    driver_cmd = [sys.executable, os.path.join(HERE, "driver.py"), "--listen", f"tcp/127.0.0.1:{dport}",
                  "--seed", str(seed), "--image", args.image, "--task", args.task]
    if args.gate == "budget" and getattr(args, "clock", "wall") == "wall":
        # A budget in seconds of the wall clock means what it means on a robot only at its pace.
        driver_cmd.append("--realtime")
    if getattr(args, "measured_state", False):
        driver_cmd.append("--measured-state")
    if getattr(args, "label_lift", 0):
        driver_cmd += ["--label-lift", str(args.label_lift)]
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
        if getattr(args, "miss", 0) and getattr(args, "miss_by", None):
            expert_cmd += ["--miss-by", args.miss_by]
        if getattr(args, "linger", 0):
            expert_cmd += ["--linger", str(args.linger)]
        if getattr(args, "miss", 0) or getattr(args, "miss_insert", 0) or getattr(args, "linger", 0):
            expert_cmd += ["--miss-seed", str(seed)]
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
                    help="the detector of one stage (its id), named in that stage (repeatable) [default for the "
                         "insertion: detectors/insertion-grasp.safetensors for the grasps and "
                         "detectors/insertion-insert.safetensors for the insertion, where both exist]")
    ap.add_argument("--budget", type=float, default=6.0, help="seconds per stage of --gate budget")
    ap.add_argument("--vla", choices=["zenoh", "openpi"], default="zenoh")
    ap.add_argument("--clock", choices=["steps", "wall"], default="steps",
                    help="the run's time (seqrun run --clock): `steps`, the rows the driver executed, so that "
                         "each episode repeats; `wall`, the wall clock")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--image", default="96x128", help="camera image size HxW the driver renders")
    ap.add_argument("--hold", type=float, default=0.0, help="the oracle says done this many seconds later")
    ap.add_argument("--miss", type=float, default=0.0, metavar="P",
                    help="the expert aims a grasp of the insertion beside its part with probability P")
    ap.add_argument("--miss-by", default=None, metavar="M[,M2]",
                    help="how far beside its part --miss aims a grasp: M metres (default 0.04), or drawn between M "
                         "and M2 for each missed grasp, so that some touch their part without holding it "
                         "(expert.py --miss-by)")
    ap.add_argument("--miss-insert", type=float, default=0.0, metavar="P",
                    help="the expert aims an insertion attempt at the socket's rim with probability P")
    ap.add_argument("--linger", type=float, default=0.0, metavar="P",
                    help="the expert pauses a grasp's close, its part between the fingers, with probability P "
                         "(expert.py --linger)")
    ap.add_argument("--measured-state", action="store_true",
                    help="the driver reports what the robot measures after the 16 commanded values (driver.py)")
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
    if args.detector is None and not per_stage:
        own = stage_detectors(args.task)
        if own and all(os.path.exists(path) for path in own.values()):
            per_stage = own
        else:
            args.detector = os.path.join(HERE, "detectors", f"{args.task}.safetensors")
    for det in [args.detector, *per_stage.values()] if args.gate == "detector" else []:
        if det is not None and not os.path.exists(det):
            sys.exit(f"{det} not found: fit one with examples/aloha_sim/train.py")
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    successes, early, missed, late, times = 0, 0, 0, [], []
    with tempfile.TemporaryDirectory() as tmp:
        gated = args.gate == "detector"
        task = task_file(args.task, args.detector if gated else None, tmp, args.measured_state,
                         per_stage if gated else None)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            done, events, state, took = episode(args, seed, task, tmp)
            stages = judge(events)
            success = bool(state and state["success"])
            successes += success
            early += sum(1 for _, kind, _ in stages if kind == "early")
            missed += sum(1 for _, kind, _ in stages if kind == "missed")
            late += [ms for _, kind, ms in stages if kind == "late"]
            if args.traces:
                os.makedirs(args.traces, exist_ok=True)
                shutil.copy(os.path.join(tmp, f"t{seed}.jsonl"), os.path.join(args.traces, f"seed-{seed}.jsonl"))
            times.append(took)
            outcome = events[-1].get("outcome", "?") if events else "no trace"
            said = {"early": lambda v: f"EARLY at reward {v}", "late": lambda v: f"+{v:.0f} ms",
                    "missed": lambda v: f"MISSED (timed out {v:.0f} ms after its work was done)"}
            path = "; ".join(f"{s} {said[kind](v)}" for s, kind, v in stages)
            sources = {e.get("p_source", "reply") for e in events if e["event"] == "inference"}
            print(f"seed {seed}: seqrun {outcome} (exit {done.returncode}) in {took:.1f} s, p from "
                  f"{'/'.join(sorted(sources)) or '-'}: {path or 'no stage completed'}; env reward "
                  f"{state['reward'] if state else '?'}, {'success' if success else 'failure'}", flush=True)
    n = args.seeds
    lateness = (f"mean {statistics.mean(late):.0f} ms, p95 {sorted(late)[int(0.95 * (len(late) - 1))]:.0f} ms"
                if late else "none")
    print(f"gate {args.gate}: success {successes}/{n}, early transitions {early}, missed stages {missed}, "
          f"lateness {lateness}, "
          f"run time {sum(times):.0f} s ({statistics.mean(times):.1f} s per episode)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
