"""gym-aloha's MuJoCo ALOHA with end-effector control, its transfer-cube and insertion scenes,
as the driver and the expert share them.

Action space (16 values, the one `transfer.yaml` describes): for the left arm then the right,
the gripper's target position (x, y, z in metres), its orientation (a unit quaternion w, x, y,
z) and the gripper (0 closed, 1 open) — gym-aloha's end-effector (mocap) scene.

The state the driver reports is what the robot measures, never the last command
(`Scene.measured`, 30 values, named in `STATE_NAMES`): each gripper's pose as read from its
simulated link (the action space's position and orientation) and its measured opening (the
action space's gripper value, measured: a gripper closed on a part stops short of 0), left then
right, followed by gym-aloha's `agent_pos` (per arm six joint angles and the gripper's opening).

The expert's plans are time-indexed waypoints (50 Hz steps) from the scene at a stage's start,
which the expert reads from the driver: a privileged oracle, not a model.

**Each stage's goal is a physics predicate** (`GOALS`, computed at every step by `Scene.step`):
it is what a recording labels as done, what the oracle's `p` follows, and what the judge
(`judge.py`) reads after the robot went home. A stage's work is done when stopping the robot
there and sending it home leaves the goal standing, so each predicate asks for what the home
needs: a part held by both fingers of its gripper and off the table, and for the handover the
giving gripper clear of the cube (a gripper that still touches it pulls it away on its way
home). Contacts flicker from one physics step to the next, so a contact counts for `HELD_STEPS`
steps after it was last seen.
"""

import collections

import numpy as np
from dm_control import mujoco
from dm_control.mujoco.engine import Camera
from dm_control.mujoco.wrapper.mjbindings import enums
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask

DOF = 16
CAMERAS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}
# Where the grippers start, as gym-aloha's end-effector scene puts them.
START_LEFT = np.array([-0.31718881, 0.5, 0.29525084, 1, 0, 0, 0, 0.0])
START_RIGHT = np.array([0.31718881, 0.49999888, 0.29525084, 1, 0, 0, 0, 0.0])
# Where the cube is handed over.
MEET = np.array([0.0, 0.5, 0.25])
# Where the right arm stands, in x and y.
RIGHT_BASE = np.array([0.469, 0.5])


def qmul(a, b):
    """Hamilton product of two quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def qconj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


def qrot(q, v):
    """The vector `v` rotated by the unit quaternion `q`."""
    return qmul(qmul(q, np.concatenate([[0], v])), qconj(q))[1:]


def qaxis(axis, degrees):
    half = np.radians(degrees) / 2
    axis = np.asarray(axis, dtype=float)
    return np.concatenate([[np.cos(half)], np.sin(half) * axis / np.linalg.norm(axis)])


PICK_Q = qmul(START_RIGHT[3:7], qaxis([0, 1, 0], -60))  # the right gripper, tilted down
MEET_LEFT_Q = qaxis([1, 0, 0], 90)  # the left gripper, fingers closing vertically
PICK_LEFT_Q = qmul(START_LEFT[3:7], qaxis([0, 1, 0], 60))  # the left gripper, tilted down
# Insertion: where the socket is brought, 5 cm left of it.
INSERT_AT = np.array([0.0, 0.5, 0.15])


class _Transfer(TransferCubeEndEffectorTask):
    """gym-aloha's task, without rendering three 480×640 images at every physics step."""

    def get_observation(self, physics):
        return collections.OrderedDict(qpos=self.get_qpos(physics))


class _Insertion(InsertionEndEffectorTask):
    def get_observation(self, physics):
        return collections.OrderedDict(qpos=self.get_qpos(physics))


# Per task: the scene file, the task, where its objects' free joints sit in qpos (x, y, z, then
# the quaternion) and the ranges gym-aloha draws their positions from.
TASKS = {
    "transfer": ("bimanual_viperx_end_effector_transfer_cube.xml", _Transfer,
                 {"cube": (16, [0.0, 0.4, 0.05], [0.2, 0.6, 0.05])}),
    "insertion": ("bimanual_viperx_end_effector_insertion.xml", _Insertion,
                  {"peg": (16, [0.1, 0.4, 0.05], [0.2, 0.6, 0.05]),
                   "socket": (23, [-0.2, 0.4, 0.05], [-0.1, 0.6, 0.05])}),
}
REWARDS = {
    "transfer": {0: "nothing held", 1: "right gripper touches the cube", 2: "cube lifted by the right arm",
                 3: "left gripper touches the cube", 4: "cube handed over to the left arm"},
    "insertion": {0: "nothing held", 1: "both grippers touch their part", 2: "peg and socket both lifted",
                  3: "peg touches the socket in the air", 4: "peg inserted (touches the pin)"},
}
SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")
# Each object's geoms, as the contacts name them.
GEOMS = {"cube": ("red_box",), "peg": ("red_peg",), "socket": SOCKET}
# How high each object's centre is as it lies on the table (its half-height; the socket's walls
# are 2 mm thick around its 36 mm bore).
REST = {"cube": 0.02, "peg": 0.01, "socket": 0.022}
# Off the table: no contact with it, and the centre at least this far above where it lies.
CLEAR = 0.01
# Lifted (a grasp of the insertion): the centre at least this far above where it lay.
LIFT = 0.03
# A contact counts for this many steps after it was last seen (contacts flicker).
HELD_STEPS = 10
ARMS = ("left", "right")
# The part each arm picks up in the insertion.
PART = {"left": "socket", "right": "peg"}
# The socket's bore along its x axis: its mouths at x = ±0.06, the pin filling its middle
# to x = ±0.04; the peg's end is in when it lies between the mouth and the pin, at least
# INSERT_DEPTH past the mouth, within the bore and along its axis.
MOUTH, PIN, BORE = 0.06, 0.04, 0.018
INSERT_DEPTH = 0.008
INSERT_ANGLE = 15.0
# The insertion is done when the peg stays in after the robot stops: held still this many steps
# (2 s), simulated on a copy of the physics every STOP_EVERY steps. A peg just pushed in does
# not: the arms' soft grip and slow tracking pull it out within a second or two of a stop,
# until they have settled, about 2 s later. (Over 1 s the test is not monotone: a stop just
# after the peg went in keeps it for a second, then loses it.) The end of a run is read after
# as long a hold.
STOP_STEPS = 100
STOP_EVERY = 5

# Each stage's goal, by stage id (the task files' ids), as `Scene.goals` computes it.
GOALS = {
    "transfer": {
        "pick": "the cube held by both fingers of the right gripper, off the table",
        "handover": "the cube held by both fingers of the left gripper, off the table, and no part of the right "
                    "gripper touching it",
    },
    "insertion": {
        "socket": "the socket held by both fingers of the left gripper, off the table and lifted 3 cm",
        "peg": "the peg held by both fingers of the right gripper, off the table and lifted 3 cm",
        "insert": "the peg's end in the socket's bore, at least 8 mm past its mouth, along its axis, both parts off the "
                  "table, and still so after the robot holds still for 2 s from here",
    },
}
# The goal that says a run succeeded, read at its end after the last motion.
TASK_GOAL = {"transfer": "handover", "insertion": "insert"}
# The 30 values of the measured state (`Scene.measured`), as the task files name them.
_EE = ("x", "y", "z", "qw", "qx", "qy", "qz", "opening")
_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
STATE_NAMES = [f"{arm}_{v}" for arm in ARMS for v in _EE] + [f"{arm}_{j}" for arm in ARMS for j in _JOINTS]


class Scene:
    """The physics, the last command, the objects, the staged reward (0 to 4) and each stage's
    goal."""

    def __init__(self, seed, task="transfer"):
        xml, cls, objects = TASKS[task]
        self.task = task
        self.physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
        self.env = control.Environment(
            self.physics, cls(random=seed), time_limit=1e9, control_timestep=0.02, n_sub_steps=None, flat_observation=False
        )
        self.env.reset()
        # The observation cameras render without multisampling (see `render`).
        self.physics.model.vis.quality.offsamples = 0
        self.cameras = {}
        # The objects where this seed puts them (gym-aloha's own draw is not seeded).
        rng = np.random.RandomState(seed)
        self.objects = {}
        for name, (at, low, high) in objects.items():
            self.objects[name] = at
            self.physics.data.qpos[at:at + 7] = np.concatenate([rng.uniform(low, high), [1, 0, 0, 0]])
        self.physics.forward()
        self.command = np.concatenate([START_LEFT, START_RIGHT]).astype(np.float64)
        self.steps = 0
        self.reward = 0
        self.max_reward = 0
        self.homes = 0
        # Times each arm went home (a whole-robot homing counts for both).
        self.arm_homes = {arm: 0 for arm in ARMS}
        # Steps each arm executed a stage's rows in (not held still while the other arm went
        # home): the time of an arm's own plan.
        self.arm_steps = {arm: 0 for arm in ARMS}
        # The last step each (geom, geom) contact was seen, both ways round.
        self.seen = {}
        # Each goal of the task's stages, now.
        self.goals = {name: False for name in GOALS[task]}
        # Whether the peg's end was in the socket at the last step.
        self._inside = False

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        ts = self.env.step(a)
        self.command = a.copy()
        self.steps += 1
        self.reward = int(ts.reward or 0)
        self.max_reward = max(self.max_reward, self.reward)
        d, m = self.physics.data, self.physics.model
        for c in d.contact[: d.ncon]:
            g1, g2 = m.id2name(c.geom1, "geom"), m.id2name(c.geom2, "geom")
            self.seen[(g1, g2)] = self.seen[(g2, g1)] = self.steps
        self.goals = self._goals()
        return self.reward

    def _touch(self, a, b):
        """Geoms `a` and `b` touched within the last HELD_STEPS steps."""
        k = self.seen.get((a, b))
        return k is not None and self.steps - k < HELD_STEPS

    def touches(self, geoms, obj):
        return any(self._touch(g, o) for g in geoms for o in GEOMS[obj])

    def held(self, arm, obj):
        """Both fingers of `arm`'s gripper touch `obj`."""
        fingers = [f"vx300s_{arm}/10_{side}_gripper_finger" for side in ("left", "right")]
        return all(self.touches([f], obj) for f in fingers)

    def gripper_touches(self, arm, obj):
        """Any part of `arm`'s gripper (its fingers, their carriage, the bar) touches `obj`."""
        parts = [f"vx300s_{arm}/{p}" for p in ("7_gripper", "8_gripper_prop", "9_gripper_bar",
                                                 "10_left_gripper_finger", "10_right_gripper_finger")]
        return self.touches(parts, obj)

    def off_table(self, obj):
        return not self.touches(["table"], obj) and self.position(obj)[2] >= REST[obj] + CLEAR

    def _peg_in(self, physics):
        """The peg's end nearer the socket lies in the socket's bore (see INSERT_DEPTH), in
        `physics` (the scene's, or a copy of it)."""
        qpos = physics.data.qpos
        s_at, p_at = self.objects["socket"], self.objects["peg"]
        s, sq = qpos[s_at:s_at + 3], qpos[s_at + 3:s_at + 7]
        p, pq = qpos[p_at:p_at + 3], qpos[p_at + 3:p_at + 7]
        axis = qrot(pq, [1.0, 0, 0])
        end = min((p + axis * k for k in (0.06, -0.06)), key=lambda e: np.linalg.norm(e - s))
        local = qrot(qconj(sq), end - s)
        angle = np.degrees(np.arccos(min(1.0, abs(float(np.dot(axis, qrot(sq, [1.0, 0, 0])))))))
        return (PIN - 0.002 <= abs(local[0]) <= MOUTH - INSERT_DEPTH and abs(local[1]) < BORE
                and abs(local[2]) < BORE and angle <= INSERT_ANGLE)

    def _inserted(self, physics):
        """The peg's end in the socket (`_peg_in`) with both parts off the table, in `physics`:
        an assembly that sagged until the peg rests on the table is not one the arms hold."""
        if not self._peg_in(physics):
            return False
        d, m = physics.data, physics.model
        parts = set(GEOMS["peg"] + GEOMS["socket"])
        for c in d.contact[: d.ncon]:
            pair = {m.id2name(c.geom1, "geom"), m.id2name(c.geom2, "geom")}
            if "table" in pair and pair & parts:
                return False
        qpos = d.qpos
        return all(qpos[self.objects[p] + 2] >= REST[p] + CLEAR for p in ("peg", "socket"))

    def _survives_stop(self, test, steps=STOP_STEPS):
        """`test(physics)` still holds after the robot holds its last command `steps` steps
        from now: the stop, simulated on a copy of the physics (the scene is left as it is)."""
        p = self.physics.copy(share_model=True)
        for _ in range(steps):
            self.env.task.before_step(self.command, p)
            p.step(self.env._n_sub_steps)
        return test(p)

    def _goals(self):
        if self.task == "transfer":
            up = self.off_table("cube")
            return {"pick": up and self.held("right", "cube"),
                    "handover": up and self.held("left", "cube") and not self.gripper_touches("right", "cube")}
        lifted = {p: self.off_table(p) and self.position(p)[2] >= REST[p] + LIFT for p in ("socket", "peg")}
        # The insertion's stop is simulated every STOP_EVERY steps (it costs about 30 ms), and
        # at once where the peg's end just came in or left.
        inside = self._peg_in(self.physics)
        insert = False
        if inside:
            was = self.goals.get("insert", False)
            fresh = not self._inside or self.steps % STOP_EVERY == 0
            insert = (self._inserted(self.physics) and self._survives_stop(self._inserted)) if fresh else was
        self._inside = inside
        return {"socket": lifted["socket"] and self.held("left", "socket"),
                "peg": lifted["peg"] and self.held("right", "peg"),
                "insert": insert}

    def qpos(self):
        """gym-aloha's own observation of the robot, its `agent_pos` (14 values: per arm, six
        joint angles and the gripper's opening as measured, normalised)."""
        return self.env.task.get_qpos(self.physics)

    def gripper_pose(self, k):
        """Gripper `k`'s (0 left, 1 right) pose as a command would put it: its link's pose, less
        the weld's offset from the mocap body the command moves (tracking lags a moving command),
        the quaternion with w >= 0."""
        link = f"vx300s_{ARMS[k]}/gripper_link"
        pos, quat = self.physics.named.data.xpos[link], self.physics.named.data.xquat[link]
        rel = self.physics.model.eq_data[k]
        q = qmul(quat, qconj(rel[6:10]))
        q = q if q[0] >= 0 else -q
        return np.concatenate([pos - qrot(q, rel[3:6]), q])

    def measured(self):
        """The state as the robot measures it (STATE_NAMES): each gripper's pose from its link
        and its measured opening, left then right, then `agent_pos`."""
        q = self.qpos()
        return np.concatenate([self.gripper_pose(0), [q[6]], self.gripper_pose(1), [q[13]], q])

    def went_home(self, arms):
        """The arms (both: the robot as a whole) went home: a stage attempt starts after it."""
        for arm in arms:
            self.arm_homes[arm] += 1
        if len(arms) == len(ARMS):
            self.homes += 1

    def position(self, name):
        at = self.objects[name]
        return self.physics.data.qpos[at:at + 3].copy()

    def cube(self):
        return self.position("cube")

    def render(self, camera, height, width):
        """One camera's image, without shadows or multisampling: with them a software renderer
        takes about 0.1 s a camera, without them about 15 ms (each camera is set up once)."""
        key = (camera, height, width)
        cam = self.cameras.get(key)
        if cam is None:
            cam = Camera(self.physics, height, width, camera_id=camera)
            cam.scene.flags[enums.mjtRndFlag.mjRND_SHADOW] = 0
            cam.scene.flags[enums.mjtRndFlag.mjRND_REFLECTION] = 0
            self.cameras[key] = cam
        return cam.render()

    def picture(self, camera, height, width):
        """A camera's image at full quality (shadows, multisampling), for people to look at."""
        return self.physics.render(height=height, width=width, camera_id=camera)

    def truth(self):
        """The scene's true state, for the expert (which plans from it) and the demo."""
        out = {
            "steps": self.steps,
            "command": self.command.tolist(),
            "reward": self.reward,
            "max_reward": self.max_reward,
            # Times the robot went home: a stage attempt starts after each.
            "homes": self.homes,
            "arm_homes": dict(self.arm_homes),
            "arm_steps": dict(self.arm_steps),
            "goals": dict(self.goals),
        }
        # The geoms in contact now (each pair once, by name), to check a verdict against.
        d, m = self.physics.data, self.physics.model
        out["contacts"] = sorted({tuple(sorted((m.id2name(c.geom1, "geom"), m.id2name(c.geom2, "geom"))))
                                  for c in d.contact[: d.ncon]})
        for k, arm in enumerate(ARMS):
            out[f"{arm}_gripper"] = self.gripper_pose(k).tolist()
        for name, at in self.objects.items():
            out[name] = self.position(name).tolist()
            out[f"{name}_quat"] = self.physics.data.qpos[at + 3:at + 7].tolist()
        return out


def goal_of(prompt):
    """The goal (a key of GOALS) of the stage with this prompt."""
    text = prompt.lower()
    if "socket with the left" in text:
        return "socket"
    if "peg with the right" in text:
        return "peg"
    if "insert" in text:
        return "insert"
    if "pick" in text:
        return "pick"
    return "handover"


def arm_of(prompt):
    """The arm a stage moves (`both` for the handover and the insertion)."""
    text = prompt.lower()
    if "left arm" in text and "hand" not in text:
        return "left"
    if "right arm" in text:
        return "right"
    return "both"


def _interp(waypoints, t):
    if t <= waypoints[0][0]:
        return waypoints[0][1]
    for (t0, p0), (t1, p1) in zip(waypoints, waypoints[1:]):
        if t0 <= t <= t1:
            f = (t - t0) / (t1 - t0)
            return p0 + (p1 - p0) * f
    return waypoints[-1][1]


def pose(xyz, quat, gripper):
    return np.concatenate([xyz, quat, [gripper]])


# How far below a part's centre (as it lies on the table) the gripper goes to grasp it.
GRASP_DEPTH = -0.055
LEFT_BASE = np.array([-0.469, 0.5])


def _grasp(start, part, q, base):
    """An arm's plan to pick `part` up from the table: above it with the gripper open, down,
    closed, lifted; the gripper turned towards the part as seen from the arm's base."""
    yaw = np.degrees(np.arctan2(part[1] - base[1], abs(part[0] - base[0])))
    q = qmul(qaxis([0, 0, 1], yaw if base[0] < 0 else -yaw), q)
    down = part + [0, 0, GRASP_DEPTH]
    return [
        (0, start),
        (90, pose(part + [0, 0, 0.08], q, 1)),
        (130, pose(down, q, 1)),
        (170, pose(down, q, 0)),
        # Lifted slowly: lifted in 30 steps, a part held low in the fingers slides down them
        # and falls when the arm next moves fast.
        (250, pose(part + [0, 0, 0.06], q, 0)),
        (260, pose(part + [0, 0, 0.06], q, 0)),  # let the part settle in the gripper
    ]


# A grasp's hold, checked once the part is lifted (plan step HOLD_CHECK): a part that slid
# down its fingers while they lifted it (its centre more than SLIPPED lower, relative to the
# gripper, than where they closed on it) is held by the fingertips and falls when the arm
# moves fast (the insertion's approach, the way home); the expert puts it down and grasps it
# again, at most REGRASPS times.
HOLD_CHECK, SLIPPED, REGRASPS = 255, 0.012, 2
# Steps a grasp done again takes to put its part down and open before its `_grasp` starts.
PUT_DOWN = 45


def regrasp(arm, cmd, truth):
    """An arm's plan to grasp its part again from where it hangs now in the gripper: down until
    the part is where it lay, open, up and then the grasp of `_grasp` from there."""
    k = ARMS.index(arm)
    part = PART[arm]
    own = np.asarray(cmd[8 * k:8 * k + 8], dtype=float)
    at = np.asarray(truth[part], dtype=float)
    down = own.copy()
    down[2] -= at[2] - REST[part]
    opened = np.concatenate([down[:7], [1.0]])
    lying = np.array([at[0], at[1], REST[part]])
    q, base = (PICK_LEFT_Q, LEFT_BASE) if arm == "left" else (PICK_Q, RIGHT_BASE)
    again = _grasp(opened, lying, q, base)
    waypoints = [(0, own), (30, down), (PUT_DOWN, opened)] + [(PUT_DOWN + u, p) for u, p in again[1:]]
    return waypoints, PUT_DOWN + again[-1][0]


# Per goal: the arm that grasps (0 left, 1 right), the plan step at which its gripper, open at
# the part, starts to close, and the step by which it is closed (timing.py varies around them).
GRASPS = {"pick": (1, 130, 170), "handover": (0, 140, 170), "socket": (0, 130, 170), "peg": (1, 130, 170)}


# The insertion's schedule, in steps: the peg on the socket's axis by ALIGNED, held there
# until SLIDE, in by INSERTED (10 cm in 4 s: slid faster, the grippers turn away from their
# commanded orientation under the load, up to 15 degrees, and turn back for seconds after a
# stop, pulling the peg out), then held in, its path still corrected, until INSERT_END: the
# arms settle meanwhile, so that a stop leaves the peg in (see STOP_STEPS).
ALIGNED, SLIDE, INSERTED, INSERT_END = 70, 120, 320, 430
# Where along the socket's axis the peg's end is brought (from the socket's centre): the pin.
SEAT = 0.04
# Once in (from INSERTED), what the peg's end lacks along the socket's axis is left alone
# within SEATED: the pin stops it about 2 mm short of SEAT, and made up at every inference that
# gap would push the gripper along the peg until the peg slipped out of it.
SEATED = 0.003
# From the slide on, each inference turns each gripper's commanded orientation this fraction
# of the way to the one it has: with a command it cannot reach, a gripper turns back towards it
# for seconds after the robot stops, and the peg's end 10 cm away moves by several millimetres
# (turned from the peg's arrival on, the goal stood about 1 s after it; from the slide on, as
# it arrives); turned at once, the orientation jumps, and the jolt can shake the peg loose.
SETTLE_TURN = 0.3
# Steps in which the insertion makes up what the peg's end lacks of its place.
CORRECT = 10


def _tip(truth, part, along):
    """A point on a part's axis: its centre plus `along` metres along its length (x)."""
    return np.asarray(truth[part]) + qrot(np.asarray(truth[f"{part}_quat"]), [along, 0, 0])


def _turned(commanded, measured):
    """A commanded orientation turned SETTLE_TURN of the way to the measured one."""
    measured = np.asarray(measured, dtype=float)
    measured = measured if np.dot(measured, commanded) >= 0 else -measured
    q = commanded + SETTLE_TURN * (measured - commanded)
    return q / np.linalg.norm(q)


def insertion(left, right, truth, t, aside=(0.0, 0.0)):
    """The insertion's waypoints from step `t` of its plan on, from the scene now: the left arm
    brings the socket in front of the meeting point and holds it; the right arm puts the peg's
    end on the socket's axis, 8 cm out of its mouth, however each part hangs in its gripper,
    holds it there, then slides it in until it touches the pin (4 cm from the socket's centre).
    `aside` (metres across the socket's axis, its y and z) aims the peg beside the mouth
    instead: a peg 2.5 cm off the axis meets the socket's rim (recording: a failed insertion).
    Only positions are commanded (the grippers keep their orientation: the arms track a turn
    poorly), and each waypoint moves the command by what the peg's end lacks of its target, so
    that planned again at every inference (see the expert) it also takes out what the arm
    sags under the load."""
    socket_at = INSERT_AT + [-0.05, 0, 0]
    # The socket is moved while the peg approaches, then stays where it is.
    moved = socket_at - np.asarray(truth["socket"]) if t < ALIGNED else np.zeros(3)
    end = _tip(truth, "peg", -0.06)
    off = qrot(np.asarray(truth["socket_quat"]), [0.0, aside[0], aside[1]])
    # Where along the socket's axis the peg's end is to be, by step.
    depth = [(ALIGNED, 0.14), (SLIDE, 0.14), (INSERTED, SEAT), (INSERT_END, SEAT)]
    # Until ALIGNED the arms go from where they are to their places by then (still until step
    # 20, so that the parts settle after the homing); from then on what the peg's end lacks
    # is made up within CORRECT steps, not over the rest of the plan.
    steps = {k for k, _ in depth if k > t}
    if t >= ALIGNED:
        steps.add(t + CORRECT)
    lw, rw = [(t, left)], [(t, right)]
    if t < 20:
        lw.append((20, left))
        rw.append((20, right))
    for k in sorted(steps):
        if k > INSERT_END:
            continue
        d = float(_interp([(j, np.array([x])) for j, x in depth], k)[0])
        # The socket's way to its place: what is left of it, by ALIGNED.
        lw.append((k, np.concatenate([left[:3] + moved, left[3:]])))
        err = _tip(truth, "socket", d) + off + moved - end
        if t >= INSERTED:
            axis = qrot(np.asarray(truth["socket_quat"]), [1.0, 0, 0])
            along = float(np.dot(err, axis))
            if abs(along) < SEATED:
                err = err - along * axis
        rq = right[3:7]
        if t >= SLIDE:
            rq = _turned(right[3:7], truth["right_gripper"][3:7])
            lw[-1] = (lw[-1][0], np.concatenate([lw[-1][1][:3], _turned(left[3:7], truth["left_gripper"][3:7]),
                                                 lw[-1][1][7:]]))
        rw.append((k, np.concatenate([right[:3] + err, rq, right[7:]])))
    if len(lw) == 1:
        lw.append((t + 1, left))
        rw.append((t + 1, right))
    return lw, rw, INSERT_END


def plan(prompt, truth):
    """The expert's plan for a stage, from the scene's state at its start: (waypoints of the
    left arm, of the right arm, the step at which the plan is done), steps counted from 0."""
    cmd = np.asarray(truth["command"])
    left, right = cmd[:8], cmd[8:]
    text = prompt.lower()
    hold = lambda arm: [(0, arm), (1, arm)]  # noqa: E731
    if "socket with the left" in text:
        grasp = _grasp(left, np.asarray(truth["socket"]), PICK_LEFT_Q, LEFT_BASE)
        return grasp, hold(right), grasp[-1][0]
    if "peg with the right" in text:
        grasp = _grasp(right, np.asarray(truth["peg"]), PICK_Q, RIGHT_BASE)
        return hold(left), grasp, grasp[-1][0]
    if "insert" in text:
        return insertion(left, right, truth, 0)
    cube = np.asarray(truth["cube"])
    if "pick" in text:
        # The right arm picks the cube up and brings it to the meeting point, its gripper
        # turned towards the cube as seen from the arm's base.
        grasp = cube + [0, 0, -0.045]
        yaw = -np.degrees(np.arctan2(cube[1] - RIGHT_BASE[1], RIGHT_BASE[0] - cube[0]))
        q = qmul(qaxis([0, 0, 1], yaw), PICK_Q)
        r = [
            (0, right),
            (90, pose(cube + [0, 0, 0.08], q, 1)),
            (130, pose(grasp, q, 1)),
            (170, pose(grasp, q, 0)),
            (200, pose(MEET + [0.05, 0, 0], PICK_Q, 0)),
            (220, pose(MEET, PICK_Q, 0)),
            (300, pose(MEET, PICK_Q, 0)),  # let the cube settle in the gripper
        ]
        return [(0, left), (300, left)], r, 300
    if "hand" in text:
        # The left arm takes the cube where it hangs in the right gripper; the right lets go.
        # The left gripper comes in 2 cm above the cube's centre: its arm sags under its own
        # weight, and aimed lower its lower finger knocks a cube that has sagged in the right
        # gripper out of it.
        at = cube + [0.05, 0, 0.02]
        lw = [
            (0, left),
            (80, pose(cube + [-0.12, 0, 0.02], MEET_LEFT_Q, 1)),
            (140, pose(at, MEET_LEFT_Q, 1)),
            (170, pose(at, MEET_LEFT_Q, 0)),
            (220, pose(at, MEET_LEFT_Q, 0)),
            (260, pose(cube + [-0.1, 0, 0.06], MEET_LEFT_Q, 0)),
        ]
        rw = [
            (0, right),
            (170, right),
            (200, np.concatenate([right[:7], [1]])),
            (240, np.concatenate([right[:3] + [0.1, 0, 0.05], right[3:7], [1]])),
            (260, np.concatenate([right[:3] + [0.1, 0, 0.05], right[3:7], [1]])),
        ]
        return lw, rw, 260
    return [(0, left), (1, left)], [(0, right), (1, right)], 1


def chunk(waypoints_left, waypoints_right, t, horizon):
    """`horizon` actions of the plan from step `t`, as float32 [horizon, 16]."""
    rows = [np.concatenate([_interp(waypoints_left, k), _interp(waypoints_right, k)]) for k in range(t, t + horizon)]
    return np.asarray(rows, dtype=np.float32)
