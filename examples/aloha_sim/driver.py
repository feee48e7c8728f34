#!/usr/bin/env python3
"""A seqrun robot driver over gym-aloha's MuJoCo ALOHA (the transfer-cube scene, end-effector
control): the zenoh robot protocol (`<prefix>/robot/{observe,execute,stop,home}`) on physics
seqrun did not write.

`execute` steps the simulation once per action (50 Hz of simulated time; `--realtime` also
takes the time on the wall clock), `observe` renders the three cameras (small by default:
rendering is the slow part on a CPU), `home` moves both grippers to the pose in 50 steps,
`stop` holds. Each stage the scene's staged reward reaches (1 touched, 2 lifted, 3 both touch,
4 handed over: gym-aloha's `is_success`) goes back to the engine as a `truth` event, and at
every homing a summary of the stage attempt it ends (`detail`: the step it started at, the step
the robot stopped at, the step each reward was first reached); `<prefix>/aloha/state` tells
the expert the scene's true state.

Recording (`seqrun run ... --record DIR`): an `execute` with `frames: true` is answered with a
frame per row it names (`frame_rows`; every row without it), rendered just before the row as the
physics steps (no round trip per row; rendering three cameras costs about 50 ms here, so record
every 5th row or so: `--record-every 5`), each labelled from the env's staged reward: in progress until the reward reached the
stage's level (`scene.level`: 2 for the pick, 4 for the handover) in this stage attempt.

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
from scene import CAMERAS, DOF, Scene, level  # noqa: E402

REWARDS = {0: "nothing held", 1: "right gripper touches the cube", 2: "cube lifted by the right arm",
           3: "left gripper touches the cube", 4: "cube handed over to the left arm"}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--seed", type=int, default=0, help="where the cube starts")
    ap.add_argument("--image", default="96x128", help="camera image size HxW")
    ap.add_argument("--realtime", action="store_true", help="take each action's 20 ms on the wall clock")
    ap.add_argument("--frames", help="save the top camera at every home (one frame per stage) in this directory")
    args = ap.parse_args()
    h, w = (int(x) for x in args.image.split("x"))
    scene = Scene(args.seed)
    lock = threading.Lock()
    stopping = threading.Event()
    homes = [0]
    # The stage attempt under way: where it started, where the robot stopped, the step at which
    # each staged reward was first reached; the stage and prompt a recording engine names.
    attempt = {"start": 0, "stopped": None, "reached": {}, "stage": None, "prompt": None}

    def new_attempt():
        attempt.update(start=scene.steps, stopped=None, reached={}, stage=None, prompt=None)

    def truth(what):
        # Stamped with the scene's simulated time (20 ms a step): the driver has no share of
        # the engine's clock.
        return {"event": "truth", "t_ms": scene.steps * 20.0, "stage": "aloha", "what": what,
                "progress": scene.reward / 4}

    def truth_events(before):
        # The staged reward as it first reaches each stage (contacts flicker from step to step).
        if scene.max_reward <= before:
            return []
        return [truth(f"reached {scene.max_reward}: {REWARDS[scene.max_reward]}")]

    def ack(events):
        return packb({"ok": True, "seqrun_events": events} if events else {"ok": True})

    def observe(_):
        with lock:
            return packb(observation())

    def run(rows, frames=None, goal=None, frame_rows=()):
        events = []
        stopping.clear()
        for i, row in enumerate(rows):
            if stopping.is_set():
                break
            with lock:
                if frames is not None and i in frame_rows:
                    # The observation this row is executed from, labelled by the env's reward.
                    done = any(r >= goal for r in attempt["reached"])
                    frames.append({**observation(), "in_progress": not done})
                before = scene.max_reward
                scene.step(row)
                events += truth_events(before)
                for r in range(1, scene.reward + 1):
                    attempt["reached"].setdefault(r, scene.steps)
            if args.realtime:
                time.sleep(0.02)
        return events

    def observation():
        images = {name: np.ascontiguousarray(scene.render(cam, h, w).transpose(2, 0, 1)) for name, cam in CAMERAS.items()}
        return {"state": scene.command.astype(np.float32), "images": images}

    def execute(msg):
        actions = np.asarray(msg["actions"], dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != DOF:
            raise ValueError(f"actions: expected [N, {DOF}], got {list(actions.shape)}")
        if not msg.get("frames"):
            return ack(run(actions))
        # A recording engine: a frame per row, labelled for the stage it names.
        stage, prompt = msg.get("stage"), msg.get("prompt", "")
        with lock:
            if attempt["stage"] not in (None, stage):
                new_attempt()
            attempt.update(stage=stage, prompt=prompt)
        frames = []
        events = run(actions, frames, level(prompt), set(msg.get("frame_rows", range(len(actions)))))
        reply = {"ok": True, "frames": frames}
        if events:
            reply["seqrun_events"] = events
        return packb(reply)

    def stop(_):
        stopping.set()
        with lock:
            attempt["stopped"] = scene.steps
        return ack([])

    def home(msg):
        pose = np.asarray(msg["pose"], dtype=np.float64)
        if pose.shape != (DOF,):
            raise ValueError(f"pose: expected {DOF} values, got {list(pose.shape)}")
        start = scene.command.copy()
        with lock:
            stopped = scene.steps if attempt["stopped"] is None else attempt["stopped"]
            summary = {"start": attempt["start"], "stopped": stopped,
                       "reached": {str(r): k for r, k in sorted(attempt["reached"].items())}}
        events = run([start + (pose - start) * (k + 1) / 50 for k in range(50)])
        with lock:
            ok = "handed over" if scene.max_reward == 4 else "not handed over"
            events.append({**truth(f"at home: reward {scene.reward}, {ok}"), "detail": summary})
            scene.homes += 1
            new_attempt()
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
    print(f"aloha driver: answering on {p}/robot/*, cube at {np.round(scene.cube(), 3).tolist()}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    for q in queryables:
        q.undeclare()
    session.close()
    print(f"aloha driver: final reward {scene.reward}, handed over {scene.max_reward == 4}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
