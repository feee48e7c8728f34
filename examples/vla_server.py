#!/usr/bin/env python3
"""A VLA server for seqrun, over zenoh.

Wraps any object with openpi's policy interface, `infer(obs: dict) -> dict`, and answers the
engine's queries on `<prefix>/vla/infer` (seqrun wire protocol v1, see schema/wire.schema.json).
The observation is `{"state", "images", "prompt"}` as openpi's ALOHA policies expect it; the
reply must hold `actions` [H, dof] and `p`, the completion-head probability that the subtask is
still in progress. Other fields of the reply are kept in the engine's trace.

With openpi installed, serve a trained policy:

    python3 examples/vla_server.py --listen tcp/0.0.0.0:7447 \
        --openpi-config pi0_aloha --checkpoint /path/to/checkpoint

Without it, a scripted stand-in answers with a `p` schedule, for trying the engine:

    python3 examples/vla_server.py --listen tcp/127.0.0.1:7447 --schedule "0.9*5,0.1"

Needs: pip install eclipse-zenoh msgpack numpy
"""

import argparse
import json
import signal
import sys
import threading
import time
import zlib

import msgpack
import numpy as np
import zenoh


def pack_numpy(obj):
    """msgpack `default=` hook writing arrays as openpi's msgpack_numpy does (bin keys)."""
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj)}")


def unpack_numpy(obj):
    """msgpack `object_hook=` reading arrays back."""
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj):
    return msgpack.packb(obj, default=pack_numpy)


def unpackb(data):
    return msgpack.unpackb(data, object_hook=unpack_numpy)


class ScriptedPolicy:
    """Stand-in for a completion-aware policy.

    `schedule` is a list of p values, `0.9*5` meaning five times 0.9; each stage walks through it
    and the last value ends the stage, after which the next inference starts the schedule again.
    The actions hold the robot at its current state. `outputs`, when given, are sent beside `p`
    with every reply (the named outputs a task file's `next` rules and any-order groups read).
    """

    def __init__(self, schedule, horizon, dtype, outputs=None, per_prompt=False, signature=False):
        self.schedule = schedule
        self.horizon = horizon
        self.dtype = dtype
        self.outputs = outputs or {}
        self.per_prompt = per_prompt
        self.signature = signature
        self.steps = {}

    def infer(self, obs):
        # One schedule for all prompts, or one per prompt (parallel branches ask at once).
        key = obs.get("prompt", "") if self.per_prompt else ""
        step = self.steps.get(key, 0)
        p = self.schedule[min(step, len(self.schedule) - 1)]
        self.steps[key] = 0 if step + 1 >= len(self.schedule) else step + 1
        state = np.asarray(obs["state"], dtype=np.float64)
        actions = np.tile(state, (self.horizon, 1))
        if self.signature:
            # Every value of the chunk names the prompt it answers (plus a millionth per row,
            # so that every row moves the arm): a driver's log shows which branch each
            # dimension of each executed step came from.
            rows = np.arange(self.horizon, dtype=np.float64)[:, None] * 1e-6
            actions = prompt_signature(obs.get("prompt", "")) + rows + 0.0 * actions
        actions = actions.astype(self.dtype)
        reply = {"actions": actions, "p": float(p), "policy_timing": {"infer_ms": 0.0}}
        if self.outputs:
            reply["outputs"] = dict(self.outputs)
        return reply


def prompt_signature(prompt):
    """A value in [0.01, 0.1) that tells prompts apart (what `--signature` actions hold)."""
    return 0.01 + (zlib.crc32(prompt.encode()) % 900) / 10000.0


def parse_outputs(text):
    """`missing=0.9,bowl_full=0.2` as {name: value}."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        if not sep or not name:
            raise ValueError(f"`{part}`: expected NAME=VALUE")
        out[name] = float(value)
    return out


def parse_schedule(text):
    values = []
    for part in text.split(","):
        value, _, count = part.strip().partition("*")
        values += [float(value)] * int(count or 1)
    if not values:
        raise ValueError("empty schedule")
    return values


def load_openpi(config_name, checkpoint):
    from openpi.policies import policy_config
    from openpi.training import config as openpi_config

    return policy_config.create_trained_policy(openpi_config.get_config(config_name), checkpoint)


# Deliberately broken replies, for testing an engine's fault handling.
MALFORMED = ["garbage", "nan", "shape", "dtype", "p", "missing-p"]


def malform(mode, reply):
    actions = np.asarray(reply["actions"])
    if mode == "garbage":
        return b"\xc1 not msgpack"
    if mode == "nan":
        actions = actions.astype(np.float32).copy()
        actions[0, 0] = np.nan
        return packb({**reply, "actions": actions})
    if mode == "shape":
        return packb({**reply, "actions": actions[:, :7]})
    if mode == "dtype":
        return packb({**reply, "actions": actions.astype(np.int64)})
    if mode == "p":
        return packb({**reply, "p": 1.5})
    if mode == "missing-p":
        return packb({k: v for k, v in reply.items() if k != "p"})
    raise ValueError(mode)


def zenoh_config(args):
    if args.zenoh_config:
        conf = zenoh.Config.from_file(args.zenoh_config)
    else:
        # Listen only where told and never scout by multicast.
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
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--zenoh-config", help="zenoh JSON5 config file (TLS, access control, routers)")
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--openpi-config", help="openpi training config name, such as pi0_aloha")
    ap.add_argument("--checkpoint", help="openpi checkpoint directory")
    ap.add_argument("--schedule", default="0.95*8,0.05", help="p schedule of the scripted stand-in")
    ap.add_argument("--horizon", type=int, default=50, help="actions per chunk of the stand-in")
    ap.add_argument("--dtype", choices=["f4", "f8"], default="f4", help="action dtype of the stand-in")
    ap.add_argument("--outputs", default="", help="named outputs the stand-in sends beside p, such as missing=0.9")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds each inference takes")
    ap.add_argument("--malform", choices=MALFORMED + ["cycle"], help="send broken replies (testing)")
    ap.add_argument("--concurrent", action="store_true",
                    help="answer requests at the same time (parallel branches), each prompt on its own "
                         "schedule; replies say how many requests were in flight (`server.in_flight`)")
    ap.add_argument("--name", help="sent as `replica` in every reply: which of several servers on one key answered")
    ap.add_argument("--signature", action="store_true",
                    help="the stand-in's actions hold a value that names the prompt (testing)")
    args = ap.parse_args()

    if args.openpi_config:
        policy = load_openpi(args.openpi_config, args.checkpoint)
    else:
        policy = ScriptedPolicy(
            parse_schedule(args.schedule),
            args.horizon,
            {"f4": np.float32, "f8": np.float64}[args.dtype],
            parse_outputs(args.outputs),
            per_prompt=args.concurrent,
            signature=args.signature,
        )

    lock = threading.Lock()  # one inference at a time, in arrival order
    policy_lock = threading.Lock()
    served = [0]
    in_flight = [0]

    def on_query(query):
        if args.concurrent:
            threading.Thread(target=answer, args=(query,), daemon=True).start()
        else:
            with lock:
                answer(query)

    def answer(query):
        with policy_lock:
            in_flight[0] += 1
            now = in_flight[0]
        try:
            obs = unpackb(query.payload.to_bytes())
            if args.delay:
                time.sleep(args.delay)
            with policy_lock:
                reply = policy.infer(obs)
            if args.concurrent:
                reply["server"] = {"in_flight": now}
            if args.name:
                reply["replica"] = args.name
            if args.malform:
                mode = MALFORMED[served[0] % len(MALFORMED)] if args.malform == "cycle" else args.malform
                payload = malform(mode, reply)
            else:
                payload = packb(reply)
            served[0] += 1
            query.reply(query.key_expr, payload)
        except Exception as e:  # report to the engine instead of going silent
            query.reply_err(packb({"error": str(e), "kind": type(e).__name__}))
        finally:
            with policy_lock:
                in_flight[0] -= 1

    session = zenoh.open(zenoh_config(args))
    key = f"{args.prefix.rstrip('/')}/vla/infer"
    queryable = session.declare_queryable(key, on_query)
    print(f"vla_server: answering on {key}, listening on {args.listen or 'the configured endpoints'}", flush=True)

    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    queryable.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
