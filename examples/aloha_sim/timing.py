"""The expert's timing variation (`expert.py --timing-seed N`): the same plans (scene.py), run
at other speeds, with pauses, a hesitation before a grasp and a grasp retried, drawn from a
random stream of their own, so that a detector fitted on one timing seed's episodes is judged
on another's and plan phase does not stand in for progress.

A plan's waypoints are at plan steps; a `TimeMap` maps them to the steps they are executed at.
It is piecewise linear through knots (plan step, step): each stretch between two of the plan's
waypoints runs at a speed of its own, and a pause is a knot pair with the same plan step, where
every arm holds where it is. A retried grasp is a pause in which the grasping arm opens its
gripper around its part and closes it again.
"""

import bisect

import numpy as np

# Each stretch between waypoints takes this many times its planned steps.
SPEED = (0.75, 1.35)
# A pause at a waypoint: how likely, and how many steps.
PAUSE_P, PAUSE = 0.2, (10, 40)
# A hesitation just before a grasp closes: how likely, and how many steps.
HESITATE_P, HESITATE = 0.5, (15, 50)
# A grasp retried once closed: how likely; it opens over REOPEN steps, waits, closes over RECLOSE.
RETRY_P, REOPEN, REOPENED, RECLOSE = 0.25, 15, 10, 30


class TimeMap:
    """Plan steps to executed steps, and back (see the module's doc)."""

    def __init__(self, knots):
        self.knots = knots  # [(plan step, step)], both non-decreasing, steps increasing
        self.plan = [u for u, _ in knots]
        self.real = [r for _, r in knots]
        # The grasp retried: (arm index, first step, last step) of the pause it takes.
        self.retries = []

    @staticmethod
    def identity():
        return TimeMap([(0, 0), (1, 1)])

    def forward(self, u):
        """The step at which plan step `u` is reached (the start of a pause at it)."""
        if u <= self.plan[0]:
            return self.real[0] + (u - self.plan[0])
        if u >= self.plan[-1]:
            return self.real[-1] + (u - self.plan[-1])
        k = bisect.bisect_left(self.plan, u)
        if self.plan[k] == u:
            return self.real[k]
        (u0, r0), (u1, r1) = self.knots[k - 1], self.knots[k]
        return r0 + (r1 - r0) * (u - u0) / (u1 - u0)

    def inverse(self, r):
        """The plan step executed at step `r` (within a pause, the plan step it holds)."""
        if r <= self.real[0]:
            return self.plan[0] + (r - self.real[0])
        if r >= self.real[-1]:
            return self.plan[-1] + (r - self.real[-1])
        k = bisect.bisect_right(self.real, r)
        (u0, r0), (u1, r1) = self.knots[k - 1], self.knots[k]
        return u0 + (u1 - u0) * (r - r0) / (r1 - r0)

    def pauses(self):
        """(plan step, first step, last step) of each pause."""
        return [(u0, r0, r1) for (u0, r0), (u1, r1) in zip(self.knots, self.knots[1:]) if u0 == u1]

    def apply(self, waypoints, arm):
        """One arm's waypoints at the steps they are executed at; across a pause the arm holds
        (or, in a retried grasp, reopens and closes its gripper)."""
        out = {self.forward(u): pose for u, pose in waypoints}
        for u, r0, r1 in self.pauses():
            if u < waypoints[0][0] or u >= waypoints[-1][0]:
                continue
            pose = _at(waypoints, u)
            out.setdefault(r0, pose)
            out[r1] = pose
            for k, first, _ in self.retries:
                if k == arm and first == r0:
                    opened = np.concatenate([pose[:-1], [1.0]])
                    out[r0 + REOPEN] = out[r0 + REOPEN + REOPENED] = opened
        return sorted(out.items(), key=lambda w: w[0])


def _at(waypoints, u):
    for (t0, p0), (t1, p1) in zip(waypoints, waypoints[1:]):
        if t0 <= u <= t1:
            return p0 + (p1 - p0) * ((u - t0) / (t1 - t0) if t1 > t0 else 0.0)
    return waypoints[-1][1]


def draw(rng, boundaries, hesitate_at=None, retry=None):
    """A TimeMap over a plan whose waypoints are at `boundaries` (plan steps): a speed per
    stretch, pauses, a hesitation at `hesitate_at` (the plan step just before a grasp closes)
    and, for `retry` (arm index, plan step at which the grasp is closed), a grasp retried."""
    bounds = sorted(set(int(b) for b in boundaries))
    knots, r = [(bounds[0], 0.0)], 0.0
    for u0, u1 in zip(bounds, bounds[1:]):
        r += (u1 - u0) * rng.uniform(*SPEED)
        knots.append((u1, r))
    timemap = TimeMap(knots)
    pauses = []
    own = {hesitate_at, retry[1] if retry else None}
    for u in bounds[1:-1]:
        if rng.uniform() < PAUSE_P and u not in own:
            pauses.append((u, int(rng.uniform(*PAUSE)), None))
    if hesitate_at is not None and rng.uniform() < HESITATE_P:
        pauses.append((hesitate_at, int(rng.uniform(*HESITATE)), None))
    if retry is not None and rng.uniform() < RETRY_P:
        pauses.append((retry[1], REOPEN + REOPENED + RECLOSE, retry[0]))
    for u, steps, arm in sorted(pauses, key=lambda p: p[0]):
        timemap = _paused(timemap, u, steps, arm)
    return timemap


def _paused(timemap, u, steps, arm):
    """`timemap` with a pause of `steps` at plan step `u` (a retried grasp of `arm`'s if not
    None); later knots move by as much."""
    r0 = timemap.forward(u)
    knots = [(pu, pr) for pu, pr in timemap.knots if pr <= r0 and not (pu == u and pr == r0)]
    knots += [(u, r0), (u, r0 + steps)]
    knots += [(pu, pr + steps) for pu, pr in timemap.knots if pr > r0]
    out = TimeMap(knots)
    out.retries = [(k, f if f <= r0 else f + steps, l if l <= r0 else l + steps) for k, f, l in timemap.retries]
    if arm is not None:
        out.retries.append((arm, r0, r0 + steps))
    return out


def stream(timing_seed, episode, arm):
    """The random stream of one arm's timing in one episode (an arm's draws do not depend on
    when the other arm's requests come)."""
    return np.random.RandomState([timing_seed, episode, ["left", "right", "both"].index(arm), 2])
