#!/usr/bin/env python3
"""A seqrun robot driver over gym-aloha's MuJoCo ALOHA (end-effector control; the transfer-cube
scene, or `--task insertion`): the zenoh robot protocol (`<prefix>/robot/{observe,execute,stop,
home}`) on physics seqrun did not write.

`execute` steps the simulation once per action (50 Hz of simulated time; `--realtime` also
takes the time on the wall clock), `observe` renders the three cameras (small by default:
rendering is the slow part on a CPU), `home` moves the grippers to the pose in 50 steps (only
the arm whose dimensions it names, `dims`, when a parallel region sends one arm home: the
other arm's rows meanwhile move only the other arm), `stop` holds. Each stage the scene's
staged reward reaches (transfer: 1 touched, 2 lifted, 3 both touch, 4 handed over; insertion:
1 both touch, 2 both lifted, 3 peg touches socket, 4 inserted; 4 is gym-aloha's `is_success`)
goes back to the engine as a `truth` event, and at every homing a summary of the attempt of
each arm it sends home (`detail`: `arm`, left, right or all; the step it started at, the step
the robot stopped at, the step each reward was first reached, `held`: the step each arm first
held its part, insertion only; both the attempt's first step for what held when it began);
`<prefix>/aloha/state` tells the expert the scene's true state.

Recording (`seqrun run ... --record DIR`): an `execute` with `frames: true` is answered with a
frame per row it names (`frame_rows`; every row without it), rendered just before the row as the
physics steps (no round trip per row; rendering three cameras costs about 50 ms here, so record
every 5th row or so: `--record-every 5`), each labelled from the scene: in progress until the
stage's work was done in this attempt (`Scene.achieved`: the reward at the stage's level, 2
for the pick and 4 for the handover and the insertion, or, for a grasp of the insertion, the
arm holding its part off the table; with `--label-lift M`, holding it M metres above where it
lay). In a parallel region the engine names every stage running (`stages`) and each frame
carries a label per stage. `--measured-state` reports what the robot measures after the 16
commanded values (scene.py).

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
from scene import ARMS, CAMERAS, DOF, REWARDS, Scene, arm_of  # noqa: E402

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
    ap.add_argument("--measured-state", action="store_true",
                    help="report the 14 values a real ALOHA measures after the 16 commanded (the task file then says "
                         "`state_dim: 30`)")
    ap.add_argument("--label-lift", type=float, default=0.0, metavar="M",
                    help="recording: label a grasp of the insertion done only once its part is also M metres above "
                         "where it lay (default: once held off the table)")
    args = ap.parse_args()
    h, w = (int(x) for x in args.image.split("x"))
    scene = Scene(args.seed, args.task)
    rewards = REWARDS[args.task]
    lock = threading.Lock()
    stopping = threading.Event()
    homes = [0]
    # What each arm has done since it last went home (`all`: the robot as a whole, as a stage
    # that moves both arms sees it): where that started, where the robot stopped, the step at
    # which each staged reward was first reached and each arm first held its part.
    slots = {}
    # The stage attempts a recording engine named, by stage: their prompt, arm and the step at
    # which their work was first done.
    attempts = {}
    # The dimensions of an arm going home beside the other's rows: those rows leave it alone.
    homing = set()

    def new_slot(arm):
        slots[arm] = {"start": scene.steps, "stopped": None, "reached": {}, "held": {}}
        # An attempt that starts with its work done (a retry whose part the arm still holds)
        # has it done from its first step: its first reply may rightly complete it before a
        # row runs.
        mark(slots[arm])

    def mark(slot):
        for r in range(1, scene.reward + 1):
            slot["reached"].setdefault(r, scene.steps)
        for arm, held in scene.held.items():
            if held:
                slot["held"].setdefault(arm, scene.steps)

    for arm in (*ARMS, "all"):
        new_slot(arm)

    def truth(what):
        # Stamped with the scene's simulated time (20 ms a step): the driver has no share of
        # the engine's clock.
        return {"event": "truth", "t_ms": scene.steps * 20.0, "stage": "aloha", "what": what,
                "progress": scene.reward / 4}

    def truth_events(before):
        # The staged reward as it first reaches each stage (contacts flicker from step to step).
        if scene.max_reward <= before:
            return []
        return [truth(f"reached {scene.max_reward}: {rewards[scene.max_reward]}")]

    def ack(events):
        return packb({"ok": True, "seqrun_events": events} if events else {"ok": True})

    def observe(_):
        with lock:
            return packb(observation())

    def note_progress():
        for slot in slots.values():
            mark(slot)
        for a in attempts.values():
            if a["done_at"] is None and scene.achieved(a["prompt"], args.label_lift):
                a["done_at"] = scene.steps

    def run(rows, frames=None, stages=(), frame_rows=(), homing_dims=None):
        events = []
        stopping.clear()
        for i, row in enumerate(rows):
            if stopping.is_set() and homing_dims is None:
                break
            with lock:
                if frames is not None and i in frame_rows:
                    # The observation this row is executed from, labelled by the scene.
                    # (An attempt whose arm went home meanwhile has no label.)
                    labels = {s: attempts[s]["done_at"] is None for s in stages if s in attempts}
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
                before = scene.max_reward
                scene.step(row)
                events += truth_events(before)
                note_progress()
            if args.realtime:
                time.sleep(0.02)
        return events

    def observation():
        images = {name: np.ascontiguousarray(scene.render(cam, h, w).transpose(2, 0, 1)) for name, cam in CAMERAS.items()}
        # The command (the positions the engine's rules measure from), and with
        # --measured-state what the robot measures after it (scene.py).
        state = np.concatenate([scene.command, scene.measured()]) if args.measured_state else scene.command
        return {"state": state.astype(np.float32), "images": images}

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
                if st["stage"] not in attempts:
                    attempts[st["stage"]] = {"prompt": st["prompt"], "arm": arm_of(st["prompt"]), "done_at": None}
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
            summaries = []
            for arm in ending:
                slot = slots[arm]
                stopped = scene.steps if slot["stopped"] is None else slot["stopped"]
                summaries.append({"arm": arm, "start": slot["start"], "stopped": stopped,
                                  "reached": {str(r): k for r, k in sorted(slot["reached"].items())},
                                  "held": dict(slot["held"])})
            if not whole:
                homing.update(dims)
        target = start.copy()
        target[sorted(dims)] = pose[sorted(dims)]
        rows = [start + (target - start) * (k + 1) / 50 for k in range(50)]
        events = run(rows) if whole else run(rows, homing_dims=sorted(dims))
        with lock:
            homing.difference_update(dims)
            done = {"transfer": "handed over", "insertion": "inserted"}[args.task]
            ok = done if scene.max_reward == 4 else f"not {done}"
            for summary in summaries:
                who = "" if summary["arm"] == "all" else f"{summary['arm']} arm "
                events.append({**truth(f"{who}at home: reward {scene.reward}, {ok}"), "detail": summary})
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

    def state(_):
        with lock:
            return packb(scene.truth())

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
    print(f"aloha driver: final reward {scene.reward}, success {scene.max_reward == 4}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
