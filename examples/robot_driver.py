#!/usr/bin/env python3
"""A robot driver for seqrun, over zenoh: a stand-in to adapt to a real robot.

Answers the engine on `<prefix>/robot/{observe,execute,stop,home}` (seqrun wire protocol v1,
see schema/wire.schema.json). Replace the three marked functions with calls into your robot's
SDK (for ALOHA: read the joint states and the three cameras; command joint positions at 50 Hz).

Per-arm homing (parallel regions): a home request with `dims` sends only those dimensions home,
beside the other arm's actions, which keep coming; until it is done, the homing arm's values
in those actions are ignored.

    python3 examples/robot_driver.py --listen tcp/127.0.0.1:7448 --dof 14

Needs: pip install eclipse-zenoh msgpack numpy
"""

import argparse
import json
import signal
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh


def pack_numpy(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    raise TypeError(f"cannot pack {type(obj)}")


def unpack_numpy(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def packb(obj):
    return msgpack.packb(obj, default=pack_numpy)


def unpackb(data):
    return msgpack.unpackb(data, object_hook=unpack_numpy) if data else {}


class Robot:
    """Replace read_state, read_images and command with your robot's SDK."""

    def __init__(self, dof, image_shape, hz, home_s=0.0, log=None):
        self.state = np.zeros(dof, dtype=np.float32)
        self.image_shape = image_shape
        self.period = 1.0 / hz if hz > 0 else 0.0
        self.home_s = home_s
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        self.homing = set()  # dimensions going home: actions do not move them meanwhile
        self.log = open(log, "a", buffering=1) if log else None

    def record(self, **entry):
        if self.log:
            self.log.write(json.dumps(entry) + "\n")

    def read_state(self):  # <- joint positions from the robot
        return self.state.copy()

    def read_images(self):  # <- camera frames, uint8
        return {name: np.zeros(self.image_shape, dtype=np.uint8) for name in ("cam_high", "cam_left_wrist", "cam_right_wrist")}

    def command(self, joints):  # <- send one joint-position target
        with self.lock:
            target = np.asarray(joints, dtype=np.float32).copy()
            for d in self.homing:
                target[d] = self.state[d]
            self.state = target
            self.record(op="step", state=[float(x) for x in target])

    def home(self, pose, dims=None):
        """The whole pose, or only `dims` (the other dimensions keep what they are doing)."""
        pose = np.asarray(pose, dtype=np.float32)
        if dims is None:
            self.record(op="home", dims=None)
            if self.home_s:
                time.sleep(self.home_s)
            with self.lock:
                self.state = pose.copy()
            return
        with self.lock:
            self.homing |= set(dims)
        self.record(op="home", dims=list(dims))
        if self.home_s:
            time.sleep(self.home_s)
        with self.lock:
            for d in dims:
                self.state[d] = pose[d]
            self.homing -= set(dims)
        self.record(op="homed", dims=list(dims))

    def execute(self, actions, frames=None, rows=()):
        """Runs the actions at the control rate; a stop request ends it between two steps.
        With `frames` (a list), the observation just before each row of `rows` is appended:
        what a recording engine asks for (`frames: true`), in the same round trip."""
        self.stopping.clear()
        for i, row in enumerate(actions):
            if self.stopping.is_set():
                return
            if frames is not None and i in rows:
                frames.append({"state": self.read_state(), "images": self.read_images()})
            self.command(row)
            if self.period:
                time.sleep(self.period)


def zenoh_config(args):
    if args.zenoh_config:
        conf = zenoh.Config.from_file(args.zenoh_config)
    else:
        conf = zenoh.Config.from_json5(
            json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}}, "listen": {"endpoints": []}})
        )
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    return conf


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--zenoh-config")
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--dof", type=int, default=14)
    ap.add_argument("--image", default="3x224x224", help="image shape, such as 3x224x224 or 480x640x3")
    ap.add_argument("--hz", type=float, default=50.0, help="control rate (0: as fast as possible)")
    ap.add_argument("--home-s", type=float, default=0.0, help="seconds going home takes")
    ap.add_argument("--log", help="append every commanded step and home as JSON lines (testing)")
    args = ap.parse_args()

    robot = Robot(args.dof, tuple(int(x) for x in args.image.split("x")), args.hz, args.home_s, args.log)
    ok = packb({"ok": True})

    def guarded(handler):
        def on_query(query):
            try:
                reply = handler(unpackb(query.payload.to_bytes() if query.payload else b""))
                query.reply(query.key_expr, reply)
            except Exception as e:
                query.reply_err(packb({"error": str(e), "kind": type(e).__name__}))

        return on_query

    def observe(_):
        return packb({"state": robot.read_state(), "images": robot.read_images()})

    def execute(msg):
        actions = np.asarray(msg["actions"])
        if actions.ndim != 2 or actions.shape[1] != args.dof:
            raise ValueError(f"actions: expected [N, {args.dof}], got {list(actions.shape)}")
        if msg.get("frames"):
            # A recording engine: a frame per executed row, observed just before it.
            frames = []
            robot.execute(actions, frames, set(msg.get("frame_rows", range(len(actions)))))
            return packb({"ok": True, "frames": frames})
        robot.execute(actions)
        return ok

    def stop(_):
        robot.stopping.set()
        return ok

    def home(msg):
        dims = msg.get("dims")
        if dims is not None and not all(isinstance(d, int) and 0 <= d < args.dof for d in dims):
            raise ValueError(f"dims: expected dimensions 0 to {args.dof - 1}, got {dims}")
        robot.home(msg["pose"], dims)
        return ok

    def on_home(query):
        # An arm going home takes its time while the other arm's actions keep coming: answered
        # from a thread of its own.
        threading.Thread(target=guarded(home), args=(query,), daemon=True).start()

    def on_execute(query):
        threading.Thread(target=guarded(execute), args=(query,), daemon=True).start()

    session = zenoh.open(zenoh_config(args))
    p = args.prefix.rstrip("/")
    handlers = {"observe": guarded(observe), "execute": on_execute, "stop": guarded(stop), "home": on_home}
    queryables = [session.declare_queryable(f"{p}/robot/{name}", h) for name, h in handlers.items()]
    print(f"robot_driver: answering on {p}/robot/*, listening on {args.listen or 'the configured endpoints'}", flush=True)

    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    for q in queryables:
        q.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
