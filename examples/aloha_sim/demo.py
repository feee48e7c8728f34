#!/usr/bin/env python3
"""N episodes of the transfer-cube task on gym-aloha's MuJoCo ALOHA, end to end: for each
seed, the driver and the expert as separate processes on loopback and `seqrun run` (the
release binary) against them; one line per episode, then `success K/N` by the env's own
success signal (its staged reward is 4: the cube is handed over to the left arm).

    cargo build --release
    MUJOCO_GL=osmesa python3 examples/aloha_sim/demo.py --seeds 5

Needs: pip install gym-aloha eclipse-zenoh msgpack; libosmesa for headless rendering.
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
from common import unpackb, zenoh_session  # noqa: E402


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


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--seqrun", default=os.path.join(ROOT, "target", "release", "seqrun"))
    args = ap.parse_args()
    if not os.path.exists(args.seqrun):
        sys.exit(f"{args.seqrun} not found: build it with `cargo build --release`")
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    successes = 0
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        dport, eport = free_port(), free_port()
        driver = start([sys.executable, os.path.join(HERE, "driver.py"), "--listen", f"tcp/127.0.0.1:{dport}",
                        "--seed", str(seed)], "aloha driver: answering")
        expert = start([sys.executable, os.path.join(HERE, "expert.py"), "--listen", f"tcp/127.0.0.1:{eport}",
                        "--connect", f"tcp/127.0.0.1:{dport}"], "aloha expert: answering")
        try:
            with tempfile.TemporaryDirectory() as tmp:
                trace = os.path.join(tmp, "t.jsonl")
                t0 = time.time()
                run = subprocess.run([args.seqrun, "run", os.path.join(HERE, "transfer.yaml"), "--vla", "zenoh",
                                      "--robot", "zenoh", "--connect", f"tcp/127.0.0.1:{dport}",
                                      "--connect", f"tcp/127.0.0.1:{eport}", "-q", "--trace", trace],
                                     capture_output=True, text=True)
                took = time.time() - t0
                events = [json.loads(line) for line in open(trace) if line.strip()]
            # The env's own signal, asked of the driver after the run.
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
        finally:
            for p in (expert, driver):
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        stages = [e for e in events if e["event"] == "transition"]
        outcome = events[-1].get("outcome", "?") if events else "no trace"
        success = bool(state and state["success"])
        successes += success
        path = " → ".join(f"{e['from']} ({e['reason']}, {e['inferences']} inferences)" for e in stages)
        print(f"seed {seed}: seqrun {outcome} (exit {run.returncode}) in {took:.1f} s: {path}; "
              f"env reward {state['reward'] if state else '?'}, {'success' if success else 'failure'}", flush=True)
    print(f"success {successes}/{args.seeds}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
