#!/usr/bin/env python3
"""A VLA server that stands in for the model on the simulated ALOHA: a scripted expert that
reads the simulation's true state from the driver (`<prefix>/aloha/state`) — a privileged
oracle, not a learned policy.

For the transfer's prompts ("Pick up the cube with the right arm", "Hand the cube to the left
arm") and the insertion's ("Pick up the socket with the left arm", "Pick up the peg with the
right arm", "Insert the peg into the socket") it plans waypoints from the scene as each stage
attempt starts (a new prompt for that arm, or a retry after the arm went home) and answers each
inference with the next 50 actions of the plan (end-effector space, 16 values: see scene.py;
past its end the plan holds its last pose), and a `p` from the stage's goal (scene.py,
`GOALS`): near 1 while its plan runs or the goal does not stand, near 0 once the plan is done
and the goal stands. The two grasps of the
insertion run at once, one per arm (a parallel region): each arm has its own plan. The
insertion is planned again at every inference, from where the parts are in the grippers.
`--miss P` aims a grasp 4 cm beside its part with probability P (recording: attempts that fail,
a closed empty gripper among them, labelled in progress throughout, for a detector to learn
from); `--miss-insert P` aims an insertion attempt 2.5 cm beside the socket's mouth with
probability P (the peg meets the rim: insertions that fail, with the peg at the socket);
`--timing-seed N` runs each plan with timing variation drawn from a random stream of its own
(timing.py: a speed per stretch, pauses, a hesitation before a grasp, a grasp retried), the
stream chosen by N and the episode (`--seed`); without it, the plans run as written.
`--drop P` makes the right gripper let go of the cube early in a handover with probability
P (recording: failed handovers, the cube on the table, labelled in progress).
`--no-p` answers with actions only, as openpi's servers do; `--hold S` keeps saying "in
progress" S seconds longer, `--hold-arm ARM=S` as long for the stages of one arm (so that a
recording has one arm at home while the other still holds its part).

It answers on `<prefix>/vla/infer` over zenoh (`--listen`), or, with `--openpi HOST:PORT`, as an
openpi websocket policy server (metadata frame first, then one msgpack_numpy frame each way,
`GET /healthz`, a traceback as a text frame), so that `seqrun run --vla openpi` drives it as it
would drive openpi's `serve_policy.py`. Either way it reads the true scene from the driver over
zenoh (`--connect`).

    python3 examples/aloha_sim/expert.py --listen tcp/127.0.0.1:7449 --connect tcp/127.0.0.1:7448

Needs: pip install gym-aloha eclipse-zenoh msgpack (and openpi-client websockets for --openpi)
"""

import argparse
import os
import signal
import sys
import threading

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import packb, unpackb, zenoh_session  # noqa: E402


# The handover's approach (scene.plan: the left gripper 12 cm beside the cube by step 80, at it
# by step 140, closed by 170) is aimed again at a cube that moved more than TRACK_MOVE since it
# was last aimed, until step 80: a pick that stopped soon after the lift leaves the cube
# swinging at the meeting point for longer than the approach. (Aimed again once the fingers are
# near, it chases a cube they push.)
TRACK_UNTIL, TRACK_MOVE = 80, 0.003
# Before it, the handover waits for the cube to move less than SETTLE_MOVE between two
# inferences, at most SETTLE_MAX steps.
SETTLE_MOVE, SETTLE_MAX = 0.002, 150


class Expert:
    """The scripted policy: `infer(obs)` as openpi's policies have it."""

    def __init__(self, session, prefix, horizon, no_p, hold_steps, miss=0.0, miss_seed=0, hold_arm=None,
                 miss_insert=0.0, miss_by=(0.04, 0.04), timing_seed=None, drop=0.0):
        import scene
        import timing

        self.scene, self.timing = scene, timing
        self.session, self.prefix = session, prefix
        self.horizon, self.no_p, self.hold_steps = horizon, no_p, hold_steps
        # Steps of holding on for the stages of an arm, where they differ from `hold_steps`.
        self.hold_arm = hold_arm or {}
        # One stream of draws per arm (left, right, both): the two grasps' requests come at
        # once, in whichever order the network delivers them, and each arm's draws must not
        # depend on that order (`seqrun run --clock steps` repeats a recording exactly).
        self.miss, self.miss_seed, self.rngs = miss, miss_seed, {}
        self.miss_insert = miss_insert
        self.drop = drop
        self.miss_by = miss_by
        # Its own streams, so that the timing leaves the draws of the misses as they were.
        self.timing_seed, self.timing_rngs = timing_seed, {}
        self.lock = threading.Lock()
        # The plan of the stage attempt in progress, by the arm it moves (left, right, both).
        self.plans = {}

    def truth(self):
        for r in self.session.get(f"{self.prefix}/aloha/state", timeout=5.0):
            if r.ok is not None:
                return unpackb(r.ok.payload.to_bytes())
        raise RuntimeError("the driver does not answer on aloha/state")

    def timemap(self, prompt, arm, left, right, length):
        """The timing of a stage attempt's plan (timing.py): as written without a timing seed,
        else drawn from this arm's stream."""
        tm = self.timing
        if self.timing_seed is None:
            return tm.TimeMap.identity()
        if arm not in self.timing_rngs:
            self.timing_rngs[arm] = tm.stream(self.timing_seed, self.miss_seed, arm)
        rng = self.timing_rngs[arm]
        goal = self.scene.goal_of(prompt)
        if goal == "insert":
            # The insertion, planned again at every inference, varies in the speeds of its phases
            # (scene.py's schedule) and in a hesitation before the slide.
            sc = self.scene
            return tm.draw(rng, [0, sc.ALIGNED, sc.SLIDE, sc.INSERTED, sc.INSERT_END], hesitate_at=sc.SLIDE)
        grasp = self.scene.GRASPS.get(goal)
        bounds = [k for k, _ in left] + [k for k, _ in right] + [length]
        if grasp is None:
            return tm.draw(rng, bounds)
        who, closing, closed = grasp
        return tm.draw(rng, bounds, hesitate_at=closing, retry=(who, closed))

    def infer(self, obs):
        sc = self.scene
        with self.lock:
            prompt = obs.get("prompt", "")
            state = self.truth()
            arm = sc.arm_of(prompt)
            # A stage moving both arms ends the plans of either, and the other way round.
            for other in [k for k in self.plans if k != arm and "both" in (k, arm)]:
                del self.plans[other]
            current = self.plans.setdefault(arm, {})
            homes = state["homes"] if arm == "both" else state["arm_homes"][arm]
            # A new plan from the scene for each stage attempt: a new prompt, or the same one
            # again after the arm went home (a retry), or after the oracle said done.
            if current.get("prompt") != prompt or current.get("homes") != homes or current.get("done"):
                plan_state = state
                if arm not in self.rngs:
                    self.rngs[arm] = np.random.RandomState([self.miss_seed, ["left", "right", "both"].index(arm)])
                rng = self.rngs[arm]
                if sc.goal_of(prompt) in sc.PART.values() and self.miss and rng.uniform() < self.miss:
                    # A grasp aimed beside its part: it closes on nothing, or near enough to touch
                    # the part without holding it.
                    part = sc.PART[arm]
                    lo, hi = self.miss_by
                    by = lo if lo == hi else rng.uniform(lo, hi)
                    plan_state = {**state, part: list(np.add(state[part], [0, by, 0]))}
                aside = (0.0, 0.0)
                if "insert" in prompt.lower() and self.miss_insert and rng.uniform() < self.miss_insert:
                    # The peg aimed at the rim, on a side drawn at random.
                    a = rng.uniform(0, 2 * np.pi)
                    aside = (0.025 * np.cos(a), 0.025 * np.sin(a))
                left, right, length = sc.plan(prompt, plan_state)
                if "hand" in prompt.lower() and self.drop and rng.uniform() < self.drop:
                    # The right gripper lets go before the left has the cube: it falls.
                    opened = np.concatenate([right[0][1][:7], [1.0]])
                    right = [right[0], (100, right[0][1]), (120, opened), (length, opened)]
                timemap = self.timemap(prompt, arm, left, right, length)
                current.clear()
                current.update(prompt=prompt, left=timemap.apply(left, 0), right=timemap.apply(right, 1),
                               length=timemap.forward(length), start=clock(state, arm), homes=homes, done=False,
                               aside=aside, timemap=timemap)
                if "hand" in prompt.lower():
                    current["settling"] = state["cube"]
            if current.get("settling") is not None:
                # The handover waits, both arms still, until the cube hangs still in the right
                # gripper (a pick said done soon after the lift leaves it swinging), at most
                # SETTLE_MAX steps; then its plan starts from the scene as it is.
                moved = float(np.linalg.norm(np.subtract(state["cube"], current["settling"])))
                waited = clock(state, arm) - current["start"]
                if waited == 0 or (moved > SETTLE_MOVE and waited < SETTLE_MAX):
                    current["settling"] = state["cube"]
                    hold = np.asarray(state["command"], dtype=np.float32)
                    reply = {"actions": np.tile(hold, (self.horizon, 1)),
                             "oracle": {"step": int(waited), "plan_step": 0.0, "reward": state["reward"],
                                        "goals": state["goals"], "settling": True}}
                    if not self.no_p:
                        reply["p"] = 0.95
                    return reply
                current["settling"] = None
                left, right, length = sc.plan(prompt, state)
                timemap = current["timemap"]
                current.update(left=timemap.apply(left, 0), right=timemap.apply(right, 1),
                               length=timemap.forward(length), start=clock(state, arm), cube=state["cube"])
            t = clock(state, arm) - current["start"]
            timemap = current["timemap"]
            u = timemap.inverse(t)  # the plan step executed now
            text = prompt.lower()
            # How far the cube moved since the left gripper's approach was last aimed.
            current.setdefault("cube", state.get("cube", 0))
            moved = float(np.linalg.norm(np.subtract(state.get("cube", 0), current["cube"])))
            if "hand" in text and 0 < u < TRACK_UNTIL and moved > TRACK_MOVE:
                # While the cube still swings or sags in the right gripper (a pick said done
                # soon after the lift leaves it swinging at the meeting point), the left
                # gripper's approach is aimed at it again, until it comes near the cube.
                current["cube"] = state["cube"]
                left, _, _ = sc.plan(prompt, state)
                current["left"] = [(t, np.asarray(state["command"][:8]))] + [
                    w for w in timemap.apply(left, 0) if w[0] > t]
            if "insert" in text and 0 < u < sc.INSERT_END:
                # The peg's path, corrected from where the parts are now.
                cmd = np.asarray(state["command"])
                left, right, _ = sc.insertion(cmd[:8], cmd[8:], state, u, current["aside"])
                current["left"], current["right"] = timemap.apply(left, 0), timemap.apply(right, 1)
            part = sc.PART.get(arm)
            if part is not None and sc.goal_of(prompt) == part:
                self.check_hold(current, state, arm, part, t)
            hold = self.hold_arm.get(arm, self.hold_steps)
            finished = t >= current["length"] + hold and state["goals"][sc.goal_of(prompt)]
            reply = {"actions": sc.chunk(current["left"], current["right"], t, self.horizon),
                     "oracle": {"step": int(t), "plan_step": round(float(u), 1), "reward": state["reward"],
                                "goals": state["goals"]}}
            if "cube" in state:
                reply["oracle"]["cube"] = [round(c, 4) for c in state["cube"]]
            if not self.no_p:
                reply["p"] = 0.05 if finished else 0.95
                current["done"] = finished
            return reply


    def check_hold(self, current, state, arm, part, t):
        """The grasp's check of its hold (scene.py, HOLD_CHECK): where the part sits in the
        gripper at the first inference after the fingers closed, and once it is lifted whether
        it slid down them since; if so, a new plan that puts it down and grasps it again."""
        sc = self.scene
        k = sc.ARMS.index(arm)
        sits = float(state[part][2] - state[f"{arm}_gripper"][2])
        if "check_step" not in current:
            timemap = current["timemap"]
            current["close_step"] = timemap.forward(sc.GRASPS[part][2])
            current["check_step"] = timemap.forward(sc.HOLD_CHECK)
        if current.get("sits") is None and t >= current["close_step"]:
            current["sits"] = sits
        if current.get("sits") is None or t < current["check_step"]:
            return
        slid = current["sits"] - sits
        current["sits"], current["close_step"], current["check_step"] = None, float("inf"), float("inf")
        if slid <= sc.SLIPPED or current.get("regrasps", 0) >= sc.REGRASPS:
            return
        cmd = np.asarray(state["command"], dtype=float)
        own, length = sc.regrasp(arm, cmd, state)
        still = cmd[8 * (1 - k):8 * (1 - k) + 8]
        other = [(t, still), (t + 1, still)]
        mine = [(t + w, p) for w, p in own]
        current["left"], current["right"] = (mine, other) if k == 0 else (other, mine)
        current["length"] = t + length
        current["regrasps"] = current.get("regrasps", 0) + 1
        # The new grasp closes and lifts at its own plan steps, PUT_DOWN steps on.
        current["close_step"] = t + sc.PUT_DOWN + sc.GRASPS[part][2]
        current["check_step"] = t + sc.PUT_DOWN + sc.HOLD_CHECK


def clock(state, arm):
    """The steps of an arm's plan: those in which it executed a stage's rows (a grasp does not
    skip ahead while the other arm's homing holds it still); both arms' together, the scene's."""
    return state["steps"] if arm == "both" else state["arm_steps"][arm]


def serve_zenoh(expert, session, prefix):
    def on_query(query):
        try:
            query.reply(query.key_expr, packb(expert.infer(unpackb(query.payload.to_bytes()))))
        except Exception as e:
            query.reply_err(packb({"error": str(e), "kind": type(e).__name__}))

    queryable = session.declare_queryable(f"{prefix}/vla/infer", on_query)
    print(f"aloha expert: answering on {prefix}/vla/infer (a privileged oracle)", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    queryable.undeclare()


def serve_openpi(expert, address):
    """openpi's websocket policy protocol, as its `WebsocketPolicyServer` speaks it."""
    import asyncio
    import http
    import traceback

    import websockets
    import websockets.asyncio.server as ws_server
    import websockets.frames
    from openpi_client import msgpack_numpy

    host, _, port = address.rpartition(":")
    packer = msgpack_numpy.Packer()

    def health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def handler(ws):
        await ws.send(packer.pack({"policy": "aloha expert (a privileged oracle)", "action_horizon": expert.horizon}))
        while True:
            try:
                obs = msgpack_numpy.unpackb(await ws.recv())
                reply = await asyncio.to_thread(expert.infer, obs)
                await ws.send(packer.pack(reply))
            except websockets.ConnectionClosed:
                break
            except Exception:
                await ws.send(traceback.format_exc())
                await ws.close(code=websockets.frames.CloseCode.INTERNAL_ERROR, reason="Internal server error")
                raise

    async def main():
        async with ws_server.serve(handler, host or "127.0.0.1", int(port), compression=None, max_size=None,
                                   process_request=health) as server:
            print(f"aloha expert: answering on ws://{address} (openpi's protocol; a privileged oracle)", flush=True)
            loop = asyncio.get_running_loop()
            stopping = loop.create_future()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, lambda: stopping.done() or stopping.set_result(None))
            await stopping
            server.close()

    asyncio.run(main())


def miss_by(text):
    """`M` or `M,M2` (metres) as a range."""
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2) or not all(0 <= v <= 0.2 for v in parts) or parts[0] > parts[-1]:
        sys.exit(f"--miss-by {text!r}: write M or M,M2 metres (0 to 0.2, M <= M2)")
    return parts[0], parts[-1]


def parse_hold_arm(spec):
    """`--hold-arm ARM=SECONDS`: (ARM, the seconds in 20 ms steps); a ValueError says what is wrong."""
    arm, _, secs = spec.partition("=")
    try:
        seconds = float(secs)
    except ValueError:
        arm = None
    if arm not in ("left", "right", "both"):
        raise ValueError(f"--hold-arm {spec!r}: write ARM=SECONDS with ARM left, right or both")
    return arm, int(round(seconds * 50))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", default="seqrun")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--openpi", metavar="HOST:PORT", help="serve openpi's websocket protocol here instead of zenoh")
    ap.add_argument("--no-p", action="store_true",
                    help="answer with actions only, as openpi's servers do: the engine's detector (or a budget) gates")
    ap.add_argument("--miss", type=float, default=0.0, metavar="P",
                    help="aim a grasp of the insertion 4 cm beside its part with probability P (recording failures)")
    ap.add_argument("--miss-insert", type=float, default=0.0, metavar="P",
                    help="aim an insertion attempt 2.5 cm beside the socket's mouth with probability P (recording "
                         "failures)")
    ap.add_argument("--drop", type=float, default=0.0, metavar="P",
                    help="the right gripper lets go of the cube early in a handover with probability P, so that it "
                         "falls (recording failed handovers, the cube on the table)")
    ap.add_argument("--miss-by", default="0.04", metavar="M[,M2]",
                    help="how far beside its part --miss aims a grasp: M metres, or drawn between M and M2 for each "
                         "missed grasp (near misses touch the part without holding it)")
    ap.add_argument("--timing-seed", type=int, default=None, metavar="N",
                    help="run the plans with timing variation drawn from stream N (timing.py): speeds, pauses, a "
                         "hesitation before a grasp, a grasp retried [default: the plans as written]")
    ap.add_argument("--seed", "--miss-seed", dest="miss_seed", type=int, default=0,
                    help="the episode's seed: with it, the misses' and the timing's draws differ between episodes")
    ap.add_argument("--hold", type=float, default=0.0,
                    help="seconds of simulated time the oracle keeps saying 'in progress' after the step succeeded "
                         "(recording: so that done frames are well represented)")
    ap.add_argument("--hold-arm", action="append", default=[], metavar="ARM=SECONDS",
                    help="--hold for the stages of one arm (left, right, both); repeatable")
    args = ap.parse_args()
    hold_arm = {}
    for spec in args.hold_arm:
        try:
            arm, steps = parse_hold_arm(spec)
        except ValueError as e:
            ap.error(str(e))
        hold_arm[arm] = steps
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    session = zenoh_session(args.listen, args.connect)
    prefix = args.prefix.rstrip("/")
    expert = Expert(session, prefix, args.horizon, args.no_p, int(round(args.hold * 50)), args.miss, args.miss_seed,
                    hold_arm, args.miss_insert, miss_by(args.miss_by), args.timing_seed, args.drop)
    try:
        if args.openpi:
            serve_openpi(expert, args.openpi)
        else:
            serve_zenoh(expert, session, prefix)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
