#!/usr/bin/env python3
"""A seqrun robot driver over gym-aloha's MuJoCo ALOHA (end-effector control; the transfer-cube
scene, or `--task insertion`): the zenoh robot protocol (`<prefix>/robot/{observe,execute,stop,
home}`) on physics seqrun did not write.

`execute` steps the simulation once per action (50 Hz of simulated time; `--realtime` also
takes the time on the wall clock), `observe` renders the three cameras (small by default:
rendering is the slow part on a CPU) and reports the state the robot measures (scene.py,
`STATE_NAMES`: each gripper's pose and opening as measured, then `agent_pos`; never the last
command), `home` moves the grippers to the pose in 50 steps (only the arm whose dimensions it
names, `dims`, when a parallel region sends one arm home: the other arm's rows meanwhile move
only the other arm), `stop` holds.

Each stage's goal (scene.py, `GOALS`: a physics predicate, computed at every step) is what
the driver reports: a `truth` event each time one starts or stops standing, and at every
homing a summary of the attempt of each arm it sends home (`detail`: `arm`, left, right or
all; `start`, the step the attempt started at; `stopped`, the step the robot stopped at;
`stood`, the step each goal first stood in the attempt, the attempt's first step for one that
stood when it began; `at_stop`, each goal when the robot stopped; `after`, each goal once the
home is done). `<prefix>/aloha/state` tells
the expert and the demo the scene's true state (with `{"settle": N}`, after holding the last
command N more steps: the end of a run, read after the robot stood still), with the attempts
still open (`open`, as the summaries).

Recording (`seqrun run ... --record DIR`): an `execute` with `frames: true` is answered with a
frame per row it names (`frame_rows`; every row without it), rendered just before the row as the
physics steps (no round trip per row; rendering three cameras costs about 50 ms here, so record
every 5th row or so: `--record-every 5`), each labelled from the scene: in progress unless the
goal of the stage it was taken in stands then. In a parallel region the engine names every
stage running (`stages`) and each frame carries a label per stage.

    MUJOCO_GL=osmesa python3 examples/aloha_sim/driver.py --listen tcp/127.0.0.1:7448 --seed 0

Needs: pip install gym-aloha eclipse-zenoh msgpack; for headless rendering, libosmesa
(MUJOCO_GL=osmesa).
"""

import argparse
import os
import signal
import sys
import threading
import time

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import packb, unpackb, zenoh_session  # noqa: E402
from scene import ARMS, CAMERAS, DOF, REWARDS, TASK_GOAL, Scene, arm_of, goal_of  # noqa: E402

# Each arm's dimensions of the 16 (scene.py's action space).
DIMS = {"left": set(range(8)), "right": set(range(8, 16))}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--task", choices=["transfer", "insertion"], default="transfer")
    ap.add_argument("--seed", type=int, default=0, help="where the cube (the peg and the socket) starts")
    ap.add_argument("--image", default="96x128", help="camera image size HxW")
    ap.add_argument("--realtime", action="store_true", help="take each action's 20 ms on the wall clock")
    ap.add_argument("--frames", help="save the top camera at every home (one frame per stage) in this directory")
    args = ap.parse_args()
    h, w = (int(x) for x in args.image.split("x"))
    scene = Scene(args.seed, args.task)
    rewards = REWARDS[args.task]
    lock = threading.Lock()
    stopping = threading.Event()
    homes = [0]
    # What each arm has done since it last went home (`all`: the robot as a whole, as a stage
    # that moves both arms sees it): where that started, where the robot stopped, the step at
    # which each goal first stood.
    slots = {}
    # The stage attempts a recording engine named, by stage: their prompt and arm.
    attempts = {}
    # The dimensions of an arm going home beside the other's rows: those rows leave it alone.
    homing = set()

    def new_slot(arm):
        slots[arm] = {"start": scene.steps, "stopped": None, "stood": {}, "at_stop": None}
        # An attempt that starts with its goal standing (a retry whose part the arm still
        # holds) has it from its first step: its first reply may rightly complete it before a
        # row runs.
        mark(slots[arm])

    def mark(slot):
        for goal, stands in scene.goals.items():
            if stands:
                slot["stood"].setdefault(goal, scene.steps)

    def summary(arm):
        slot = slots[arm]
        stopped = scene.steps if slot["stopped"] is None else slot["stopped"]
        at_stop = dict(scene.goals) if slot["at_stop"] is None else slot["at_stop"]
        return {"arm": arm, "start": slot["start"], "stopped": stopped, "stood": dict(slot["stood"]),
                "at_stop": at_stop}

    for arm in (*ARMS, "all"):
        new_slot(arm)

    def truth(what):
        # Stamped with the scene's simulated time (20 ms a step): the driver has no share of
        # the engine's clock.
        return {"event": "truth", "t_ms": scene.steps * 20.0, "stage": "aloha", "what": what,
                "progress": scene.reward / 4}

    def step(row, events):
        """One physics step; a `truth` event for each goal that starts or stops standing, and
        for each staged reward first reached (shown beside, never a verdict)."""
        before, goals = scene.max_reward, dict(scene.goals)
        scene.step(row)
        for goal, stands in scene.goals.items():
            if stands != goals[goal]:
                events.append(truth(f"{goal}: {'stands' if stands else 'no longer stands'}"))
        if scene.max_reward > before:
            events.append(truth(f"reward {scene.max_reward}: {rewards[scene.max_reward]}"))
        for slot in slots.values():
            mark(slot)

    def ack(events):
        return packb({"ok": True, "seqrun_events": events} if events else {"ok": True})

    def observe(_):
        with lock:
            return packb(observation())

    def run(rows, frames=None, stages=(), frame_rows=(), homing_dims=None):
        events = []
        stopping.clear()
        for i, row in enumerate(rows):
            if stopping.is_set() and homing_dims is None:
                break
            with lock:
                if frames is not None and i in frame_rows:
                    # The observation this row is executed from, labelled by the scene: in
                    # progress unless the stage's goal stands now. (An attempt whose arm went
                    # home meanwhile has no label.)
                    labels = {s: not scene.goals[goal_of(attempts[s]["prompt"])] for s in stages if s in attempts}
                    frame = observation()
                    if len(stages) > 1:
                        frame["in_progress"] = labels
                    elif labels:
                        frame["in_progress"] = labels[stages[0]]
                    frames.append(frame)
                row = np.array(row, dtype=np.float64)
                if homing_dims is not None:
                    # This arm's way home, from where the other arm's rows left the robot.
                    mine = row
                    row = scene.command.copy()
                    row[homing_dims] = mine[homing_dims]
                elif homing:
                    dims = sorted(homing)
                    row[dims] = scene.command[dims]
                step(row, events)
                if homing_dims is None:
                    # A stage's row: an arm not going home executed it.
                    for arm in ARMS:
                        if not DIMS[arm] <= homing:
                            scene.arm_steps[arm] += 1
            if args.realtime:
                time.sleep(0.02)
        return events

    def observation():
        images = {name: np.ascontiguousarray(scene.render(cam, h, w).transpose(2, 0, 1)) for name, cam in CAMERAS.items()}
        # What the robot measures (scene.py), not the command.
        return {"state": scene.measured().astype(np.float32), "images": images}

    def execute(msg):
        actions = np.asarray(msg["actions"], dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != DOF:
            raise ValueError(f"actions: expected [N, {DOF}], got {list(actions.shape)}")
        if not msg.get("frames"):
            return ack(run(actions))
        # A recording engine: a frame per row, labelled for each stage it names.
        named = msg.get("stages") or [{"stage": msg.get("stage"), "prompt": msg.get("prompt", "")}]
        with lock:
            for st in named:
                attempts.setdefault(st["stage"], {"prompt": st["prompt"], "arm": arm_of(st["prompt"])})
        stages = [st["stage"] for st in named]
        frames = []
        events = run(actions, frames, stages, set(msg.get("frame_rows", range(len(actions)))))
        reply = {"ok": True, "frames": frames}
        if events:
            reply["seqrun_events"] = events
        return packb(reply)

    def stop(_):
        stopping.set()
        with lock:
            for slot in slots.values():
                slot["stopped"] = scene.steps
                slot["at_stop"] = dict(scene.goals)
        return ack([])

    def home(msg):
        pose = np.asarray(msg["pose"], dtype=np.float64)
        if pose.shape != (DOF,):
            raise ValueError(f"pose: expected {DOF} values, got {list(pose.shape)}")
        dims = set(int(d) for d in msg.get("dims") or range(DOF))
        arms = [arm for arm in ARMS if DIMS[arm] <= dims]
        whole = len(dims) == DOF
        # One summary for the robot as a whole, or one for each arm sent home on its own.
        ending = ["all"] if whole else arms
        with lock:
            start = scene.command.copy()
            summaries = [summary(arm) for arm in ending]
            if not whole:
                homing.update(dims)
        target = start.copy()
        target[sorted(dims)] = pose[sorted(dims)]
        rows = [start + (target - start) * (k + 1) / 50 for k in range(50)]
        events = run(rows) if whole else run(rows, homing_dims=sorted(dims))
        with lock:
            homing.difference_update(dims)
            for s in summaries:
                # What stands once the home is done: the judge's reading of the attempt.
                s["after"] = dict(scene.goals)
                who = "" if s["arm"] == "all" else f"{s['arm']} arm "
                standing = ", ".join(g for g, v in scene.goals.items() if v) or "no goal"
                events.append({**truth(f"{who}at home: {standing} stands; reward {scene.reward}"), "detail": s})
            scene.went_home(arms)
            for arm in (*arms, "all") if whole else arms:
                new_slot(arm)
            # The attempts of the stages on these arms have ended.
            for stage in [s for s, a in attempts.items() if a["arm"] in arms or (whole and a["arm"] == "both")]:
                del attempts[stage]
        if args.frames:
            from PIL import Image

            os.makedirs(args.frames, exist_ok=True)
            with lock:
                Image.fromarray(scene.picture("angle", 360, 480)).save(os.path.join(args.frames, f"home-{homes[0]}.png"))
            homes[0] += 1
        return ack(events)

    def state(msg):
        with lock:
            # The end of a run: the robot holds its last command this many steps first.
            for _ in range(int(msg.get("settle", 0)) if isinstance(msg, dict) else 0):
                step(scene.command, [])
            return packb({**scene.truth(), "open": {arm: summary(arm) for arm in slots}})

    def guarded(handler):
        def on_query(query):
            try:
                query.reply(query.key_expr, handler(unpackb(query.payload.to_bytes() if query.payload else b"")))
            except Exception as e:
                query.reply_err(packb({"error": str(e), "kind": type(e).__name__}))

        return on_query

    session = zenoh_session(args.listen, args.connect)
    p = args.prefix.rstrip("/")
    handlers = {"robot/observe": observe, "robot/execute": execute, "robot/stop": stop, "robot/home": home, "aloha/state": state}
    queryables = [session.declare_queryable(f"{p}/{k}", guarded(f)) for k, f in handlers.items()]
    parts = ", ".join(f"{n} at {np.round(scene.position(n), 3).tolist()}" for n in scene.objects)
    print(f"aloha driver: answering on {p}/robot/*, {parts}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    for q in queryables:
        q.undeclare()
    session.close()
    goal = TASK_GOAL[args.task]
    print(f"aloha driver: {goal} {'stands' if scene.goals[goal] else 'does not stand'}, reward {scene.reward} "
          f"(max {scene.max_reward})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
