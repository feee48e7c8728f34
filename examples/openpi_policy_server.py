#!/usr/bin/env python3
"""An openpi-style policy server, for trying and testing `seqrun run --vla openpi`.

It speaks openpi's websocket policy protocol as openpi's `WebsocketPolicyServer` does, with the
`openpi-client` package's own `msgpack_numpy` and the `websockets` package: on each connection
it sends its metadata frame, then answers each observation frame with one action frame
(`actions`, `p`, `policy_timing`, `server_timing`); a request it cannot serve gets the
traceback as a text frame and the connection is closed with 1011; `GET /healthz` answers 200.
Several clients may connect at once. A
`request_id` in the observation (seqrun sends one) is echoed in the reply, so that the client
can refuse a reply to another request. The policy is a scripted stand-in: `p` follows a schedule
(`0.9*5,0.1`: five times 0.9, then 0.1, which ends the stage), the actions hold the state.

    python3 examples/openpi_policy_server.py --port 8000 --schedule "0.9*5,0.1"

A real openpi deployment runs `scripts/serve_policy.py` instead; seqrun talks to both alike.
Misbehaviours for tests: --misbehave no-metadata | garbage | close-mid-reply | wrong-id (the
server's third reply echoes another request's id, as a server that mixed up the slices of a
batch would; once).

Needs: pip install openpi-client websockets
"""

import argparse
import asyncio
import http
import time
import traceback

import numpy as np
import websockets.asyncio.server as ws_server
import websockets.frames
from openpi_client import msgpack_numpy


class ScriptedPolicy:
    """`p` walks the schedule and starts over after its last value; actions hold the state."""

    def __init__(self, schedule, horizon):
        self.schedule = schedule
        self.horizon = horizon
        self.step = 0

    def infer(self, obs):
        state = np.asarray(obs["state"], dtype=np.float32)
        if state.ndim != 1:
            raise ValueError(f"state must have one dimension, found shape {state.shape}")
        for name, img in obs["images"].items():
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[0] != 3:
                raise ValueError(f"image {name} must be uint8 CHW, found {img.dtype} {img.shape}")
        if not isinstance(obs.get("prompt"), str):
            raise ValueError("the observation has no prompt")
        p = self.schedule[min(self.step, len(self.schedule) - 1)]
        self.step = 0 if self.step + 1 >= len(self.schedule) else self.step + 1
        return {"actions": np.tile(state, (self.horizon, 1)), "p": float(p)}


def parse_schedule(text):
    values = []
    for part in text.split(","):
        value, _, count = part.strip().partition("*")
        values += [float(value)] * int(count or 1)
    if not values:
        raise ValueError("empty schedule")
    return values


async def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--schedule", default="0.9*5,0.1")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--api-key", help="refuse connections without `Authorization: Api-Key KEY`")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds each inference takes")
    ap.add_argument("--fail-on", default="", help="raise on requests whose prompt contains this")
    ap.add_argument("--misbehave", choices=["no-metadata", "garbage", "close-mid-reply", "wrong-id"])
    args = ap.parse_args()
    schedule = parse_schedule(args.schedule)
    packer = msgpack_numpy.Packer()
    metadata = {"policy": "scripted", "schedule": schedule, "action_horizon": args.horizon}
    connections = 0
    served = 0

    def health_and_auth(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if args.api_key and request.headers.get("Authorization") != f"Api-Key {args.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "bad API key\n")
        return None

    async def handler(ws):
        nonlocal connections, served
        connections += 1
        policy = ScriptedPolicy(schedule, args.horizon)
        if args.misbehave == "no-metadata":
            await asyncio.sleep(3600)
            return
        await ws.send(packer.pack({**metadata, "connection": connections}))
        prev_total = None
        while True:
            try:
                start = time.monotonic()
                obs = msgpack_numpy.unpackb(await ws.recv())
                if args.fail_on and args.fail_on in obs.get("prompt", ""):
                    raise RuntimeError(f"the policy cannot do `{obs['prompt']}`")
                t0 = time.monotonic()
                if args.delay:
                    await asyncio.sleep(args.delay)
                action = policy.infer(obs)
                served += 1
                if "request_id" in obs:
                    action["request_id"] = obs["request_id"]
                    if args.misbehave == "wrong-id" and served == 3:
                        action["request_id"] = f"{obs['request_id']}-of-another-robot"
                action["policy_timing"] = {"infer_ms": (time.monotonic() - t0) * 1000}
                action["server_timing"] = {"infer_ms": (time.monotonic() - t0) * 1000}
                if prev_total is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total * 1000
                if args.misbehave == "garbage":
                    await ws.send(b"\xc1 not msgpack")
                elif args.misbehave == "close-mid-reply":
                    # A frame cut short: the connection drops in the middle of the reply.
                    ws.transport.write(b"\x82\x7e\xff\xff" + b"\x00" * 100)
                    ws.transport.close()
                    return
                else:
                    await ws.send(packer.pack(action))
                prev_total = time.monotonic() - start
            except websockets.ConnectionClosed:
                break
            except Exception:
                await ws.send(traceback.format_exc())
                await ws.close(code=websockets.frames.CloseCode.INTERNAL_ERROR, reason="Internal server error")
                raise

    async with ws_server.serve(
        handler, args.host, args.port, compression=None, max_size=None, process_request=health_and_auth
    ) as server:
        print(f"openpi_policy_server: serving on ws://{args.host}:{args.port}", flush=True)
        await server.serve_forever()


if __name__ == "__main__":
    asyncio.run(main())
