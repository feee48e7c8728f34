#!/usr/bin/env python3
"""A VLA server that stands in for the model on the simulated ALOHA: a scripted expert that
reads the simulation's true state from the driver (`<prefix>/aloha/state`) — a privileged
oracle, not a learned policy.

For "Pick up the cube with the right arm" and "Hand the cube to the left arm" it plans
waypoints from the scene as the stage starts and answers each inference with the next 50
actions of the plan (end-effector space, 16 values: see scene.py), and a `p` from the true task
stage: near 1 while its plan runs or the scene is not there yet, near 0 once the plan is done
and the staged reward says the step succeeded (lifted; handed over).

    python3 examples/aloha_sim/expert.py --listen tcp/127.0.0.1:7449 --connect tcp/127.0.0.1:7448

Needs: pip install gym-aloha eclipse-zenoh msgpack
"""

import argparse
import os
import signal
import sys
import threading

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import packb, unpackb, zenoh_session  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--horizon", type=int, default=50)
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    from scene import chunk, plan

    session = zenoh_session(args.listen, args.connect)
    p = args.prefix.rstrip("/")
    lock = threading.Lock()
    current = {}  # the plan of the stage in progress

    def truth():
        for r in session.get(f"{p}/aloha/state", timeout=5.0):
            if r.ok is not None:
                return unpackb(r.ok.payload.to_bytes())
        raise RuntimeError("the driver does not answer on aloha/state")

    def on_query(query):
        with lock:
            try:
                obs = unpackb(query.payload.to_bytes())
                prompt = obs.get("prompt", "")
                state = truth()
                if current.get("prompt") != prompt or current.get("done"):
                    left, right, length = plan(prompt, state)
                    current.update(prompt=prompt, left=left, right=right, length=length, start=state["steps"], done=False)
                t = state["steps"] - current["start"]
                goal = 2 if "pick" in prompt.lower() else 4
                finished = t >= current["length"] and state["reward"] >= goal
                p_value = 0.05 if finished else 0.95
                if finished:
                    current["done"] = True
                actions = chunk(current["left"], current["right"], t, args.horizon)
                reply = {"actions": actions, "p": p_value,
                         "oracle": {"plan_step": int(t), "reward": state["reward"], "cube": [round(c, 4) for c in state["cube"]]}}
                query.reply(query.key_expr, packb(reply))
            except Exception as e:
                query.reply_err(packb({"error": str(e), "kind": type(e).__name__}))

    queryable = session.declare_queryable(f"{p}/vla/infer", on_query)
    print(f"aloha expert: answering on {p}/vla/infer (a privileged oracle)", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    queryable.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
