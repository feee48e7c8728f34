#!/usr/bin/env python3
"""A VLA for a fleet on Ray Serve: model replicas with batching, behind openpi's websocket policy
protocol, so that every engine reaches it with `seqrun run TASK --vla openpi --vla-url
ws://HOST:PORT`.

Two deployments:

- `Policy`, the model: `--replicas` copies (Ray actors, one process each), each answering a
  batch of observations at a time (`@serve.batch(max_batch_size, batch_wait_timeout_s)`). Its
  cost is modelled, stated and fixed: `--fixed-ms` (60) plus `--per-item-ms` (8) per
  observation in the batch, one batch at a time per replica, as a GPU runs them. It is the
  reference scripted policy (`examples/openpi_policy_server.py`): the actions hold the state,
  `p` walks a schedule. A replica keeps no state between requests (any replica may answer any
  request): the schedule's position travels with the observation.
- `Gateway`, the ingress: openpi's protocol (`GET /healthz`; per websocket the metadata frame
  first, then one msgpack_numpy observation frame answered by one action frame, in lock-step; a
  traceback as a text frame, then close 1011, when a request fails). Per connection it counts
  the schedule per prompt, hands each observation to `Policy` through Ray Serve's router, and
  sends back that robot's own slice of the batch. The observation's `request_id` is echoed, so
  that the engine refuses a reply to another request; `replica` and `batch` say which replica
  answered and how many observations its batch held.

Ray Serve's router spreads the requests over the replicas; a replica that dies is restarted by
Serve's controller, and the requests it held fail (the engine sees a traceback, reconnects and
asks again). `--no-batch` sets `max_batch_size` to 1.

`--stall-file PATH`, for a test that kills a replica while it holds a batch: once PATH exists,
the first replica to start a batch writes its process id to `PATH.held` and never finishes that
batch, so that a kill of that process is known to cut a batch short; every other batch (the
other replica's, and those of the replica Serve starts in the dead one's place) runs as usual.

    python3 examples/fleet/serve_vla.py --port 8000 --replicas 2
    seqrun run tasks/candy.yaml --vla openpi --vla-url ws://127.0.0.1:8000 --robot sim --prefix lab/r1

Prints `serve_vla: serving on ws://HOST:PORT` once it answers, and the replicas' process ids
(`serve_vla: replica PID`), so that a test can kill one.

Needs: pip install "ray[serve]" openpi-client
"""

import argparse
import asyncio
import os
import signal
import sys
import time
import traceback

import numpy as np
import ray
from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import PlainTextResponse
from openpi_client import msgpack_numpy
from ray import serve


def parse_schedule(text):
    values = []
    for part in text.split(","):
        value, _, count = part.strip().partition("*")
        values += [float(value)] * int(count or 1)
    if not values:
        raise ValueError("empty schedule")
    return values


def build(args):
    """The application: `Gateway` bound to `Policy`, configured from the command line."""
    schedule = parse_schedule(args.schedule)
    max_batch = 1 if args.no_batch else args.max_batch

    @serve.deployment(num_replicas=args.replicas, max_ongoing_requests=64, ray_actor_options={"num_cpus": 0})
    class Policy:
        def __init__(self):
            self.name = f"replica-{os.getpid()}"

        async def pid(self):
            return os.getpid()

        # One batch at a time (max_concurrent_batches=1), as on one GPU; what comes meanwhile
        # waits for the next batch.
        @serve.batch(
            max_batch_size=max_batch,
            batch_wait_timeout_s=args.batch_wait_ms / 1000.0,
            max_concurrent_batches=1,
        )
        async def infer(self, items):
            if args.stall_file and os.path.exists(args.stall_file):
                try:
                    # "x": only one replica ever takes the stall.
                    with open(args.stall_file + ".held", "x") as f:
                        f.write(f"{os.getpid()} {len(items)}\n")
                except FileExistsError:
                    pass
                else:
                    while True:
                        await asyncio.sleep(3600)
            # The modelled cost: a fixed cost per batch plus a cost per observation in it.
            await asyncio.sleep((args.fixed_ms + args.per_item_ms * len(items)) / 1000.0)
            out = []
            for obs, step in items:
                state = np.asarray(obs["state"], dtype=np.float32)
                if state.ndim != 1:
                    raise ValueError(f"state must have one dimension, found shape {state.shape}")
                reply = {
                    "actions": np.tile(state, (args.horizon, 1)),
                    "p": float(schedule[min(step, len(schedule) - 1)]),
                    "replica": self.name,
                    "batch": len(items),
                }
                if "request_id" in obs:
                    reply["request_id"] = obs["request_id"]
                out.append(reply)
            return out

        async def __call__(self, obs, step):
            return await self.infer((obs, step))

    app = FastAPI()

    @serve.deployment(num_replicas=1, max_ongoing_requests=1024, ray_actor_options={"num_cpus": 0})
    @serve.ingress(app)
    class Gateway:
        def __init__(self, policy):
            self.policy = policy
            self.packer = msgpack_numpy.Packer()
            self.metadata = {
                "policy": "scripted",
                "server": "ray-serve",
                "replicas": args.replicas,
                "max_batch_size": max_batch,
                "cost_ms": {"fixed": args.fixed_ms, "per_item": args.per_item_ms},
                "action_horizon": args.horizon,
            }

        @app.get("/healthz")
        def healthz(self):
            return PlainTextResponse("OK\n")

        @app.websocket("/")
        async def session(self, ws: WebSocket):
            await ws.accept()
            await ws.send_bytes(self.packer.pack(self.metadata))
            steps = {}
            while True:
                try:
                    obs = msgpack_numpy.unpackb(await ws.receive_bytes())
                except WebSocketDisconnect:
                    return
                try:
                    t0 = time.monotonic()
                    prompt = obs.get("prompt", "")
                    step = steps.get(prompt, 0)
                    reply = await self.policy.remote(obs, step)
                    steps[prompt] = 0 if step + 1 >= len(schedule) else step + 1
                    reply["server_timing"] = {"infer_ms": (time.monotonic() - t0) * 1000}
                    await ws.send_bytes(self.packer.pack(reply))
                except WebSocketDisconnect:
                    return
                except Exception:
                    # As openpi's server does: the traceback, then close 1011.
                    await ws.send_text(traceback.format_exc())
                    await ws.close(code=1011, reason="Internal server error")
                    return

    return Gateway.bind(Policy.bind())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--replicas", type=int, default=2)
    ap.add_argument("--max-batch", type=int, default=8, help="@serve.batch's max_batch_size")
    ap.add_argument("--batch-wait-ms", type=float, default=10.0, help="@serve.batch's batch_wait_timeout_s, in ms")
    ap.add_argument("--no-batch", action="store_true", help="max_batch_size 1: each request alone")
    ap.add_argument("--fixed-ms", type=float, default=60.0, help="the modelled cost of a batch")
    ap.add_argument("--per-item-ms", type=float, default=8.0, help="the modelled cost of each observation in it")
    ap.add_argument("--schedule", default="0.9*5,0.1", help="p per inference of a stage, as openpi_policy_server.py")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--stall-file", metavar="PATH",
                    help="once PATH exists, one replica holds the next batch it starts for ever (see above)")
    args = ap.parse_args()
    parse_schedule(args.schedule)

    # A local Ray of its own, on loopback, without its dashboard and without usage reports.
    # Its proxy is given a minute to come up and answer (5 s by default): on a busy machine
    # starting it takes longer, and Serve would kill it as unhealthy.
    for name, value in [
        ("RAY_USAGE_STATS_ENABLED", "0"),
        ("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "60"),
        ("RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S", "60"),
    ]:
        os.environ.setdefault(name, value)
    ray.init(
        include_dashboard=False,
        num_cpus=max(2, args.replicas + 1),
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
        configure_logging=False,
    )
    # Serve waits 60 s for its proxy, which on a loaded machine is not always enough: the proxy
    # goes on starting, so wait again.
    for attempt in range(5):
        try:
            serve.start(http_options={"host": args.host, "port": args.port})
            break
        except TimeoutError:
            if attempt == 4:
                raise
    handle = serve.run(build(args), name="vla", route_prefix="/")
    policy = serve.get_deployment_handle("Policy", app_name="vla")
    # Every replica's process, for whoever wants to kill one: ask until each has answered.
    pids, deadline = set(), time.monotonic() + 60
    while len(pids) < args.replicas and time.monotonic() < deadline:
        pids.add(policy.pid.remote().result())
    for pid in sorted(pids):
        print(f"serve_vla: replica {pid}", flush=True)
    del handle
    print(f"serve_vla: serving on ws://{args.host}:{args.port}", flush=True)

    stop = {"now": False}

    def on_signal(*_):
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop["now"]:
        time.sleep(0.2)
    serve.shutdown()
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
