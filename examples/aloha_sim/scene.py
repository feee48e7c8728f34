"""gym-aloha's MuJoCo ALOHA with end-effector control, its transfer-cube and insertion scenes,
as the driver and the expert share them.

Action space (16 values, the one `transfer.yaml` describes): for the left arm then the right,
the gripper's target position (x, y, z in metres), its orientation (a unit quaternion w, x, y,
z) and the gripper (0 closed, 1 open) — gym-aloha's end-effector (mocap) scene. The state the
driver reports is the same 16 values as last commanded, so the engine's safety rules measure
each step from it; with `driver.py --measured-state` they are followed by the 14 values a real
ALOHA reports (`Scene.measured`: the two grippers' measured openings, then per arm six joint
angles), which the rules leave alone (a gripper closed on a part stops short of closed).

The expert's plans are time-indexed waypoints (50 Hz steps) from the state at a stage's start,
which the expert reads from the driver: a privileged oracle, not a model.

Each stage's work is done when the scene says so (`Scene.achieved`): for transfer, gym-aloha's
staged reward at the stage's level (2 lifted, 4 handed over); for insertion, whose stages run
in parallel (each arm grasps its part), each arm's part of the env's own contact test — the
socket held by the left gripper off the table, the peg held by the right gripper off the table
(together: the env's reward 2) — and the env's reward 4 (the peg touches the pin) for the
insertion itself.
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
HELD_STEPS = 10
ARMS = ("left", "right")
# The part each arm picks up in the insertion.
PART = {"left": "socket", "right": "peg"}


class Scene:
    """The physics, the last command, the objects, the staged reward (0 to 4)."""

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
        # Each part's height as it lies on the table.
        self.rest = {name: self.position(name)[2] for name in self.objects}
        self.command = np.concatenate([START_LEFT, START_RIGHT]).astype(np.float64)
        self.steps = 0
        self.reward = 0
        self.max_reward = 0
        self.homes = 0
        # The highest staged reward since the robot last went home as a whole.
        self.best = 0
        # Times each arm went home (a whole-robot homing counts for both).
        self.arm_homes = {arm: 0 for arm in ARMS}
        self.held = {arm: False for arm in ARMS}
        # The last step at which each arm's gripper held its part.
        self.held_at = {arm: None for arm in ARMS}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        ts = self.env.step(a)
        self.command = a.copy()
        self.steps += 1
        self.reward = int(ts.reward or 0)
        self.max_reward = max(self.max_reward, self.reward)
        self.best = max(self.best, self.reward)
        if self.task == "insertion":
            # Held: at one of the last HELD_STEPS steps (a grasp's contacts come and go).
            for arm, now in self._held().items():
                if now:
                    self.held_at[arm] = self.steps
            self.held = {arm: k is not None and self.steps - k < HELD_STEPS for arm, k in self.held_at.items()}
        return self.reward

    def _held(self):
        """Each arm's part of gym-aloha's insertion reward 2: its gripper touches its part and
        the part does not touch the table (the same contact pairs the env's reward reads)."""
        pairs = set()
        for c in self.physics.data.contact[: self.physics.data.ncon]:
            pairs.add((self.physics.model.id2name(c.geom1, "geom"), self.physics.model.id2name(c.geom2, "geom")))
        left = any((g, "vx300s_left/10_left_gripper_finger") in pairs for g in SOCKET)
        socket_on_table = any((g, "table") in pairs for g in SOCKET)
        right = ("red_peg", "vx300s_right/10_right_gripper_finger") in pairs
        return {"left": left and not socket_on_table, "right": right and ("red_peg", "table") not in pairs}

    def qpos(self):
        """gym-aloha's own observation of the robot (14 values: per arm, six joint angles and
        the gripper's opening as measured, normalised)."""
        return self.env.task.get_qpos(self.physics)

    def measured(self):
        """What the driver's `--measured-state` reports after the command: the two grippers'
        measured openings first (left, right), then each arm's six joint angles, so that a
        detector reading the first 18 state values sees what a gripper holds and no joint angle."""
        q = self.qpos()
        return np.concatenate([[q[6], q[13]], q[0:6], q[7:13]])

    def achieved(self, prompt, lift=0.0):
        """Whether the work of the stage with this prompt is done in the scene now (`done`); with
        `lift`, a grasp of the insertion only once its part is also that many metres above where
        it lay (a stricter label for recordings, `driver.py --label-lift`)."""
        if lift and goal_of(prompt) in ARMS:
            arm = goal_of(prompt)
            part = PART[arm]
            return self.held[arm] and self.position(part)[2] >= self.rest[part] + lift
        return done(prompt, {"held": self.held, "best_reward": self.best, "reward": self.reward})

    def went_home(self, arms):
        """The arms (both: the robot as a whole) went home: a stage attempt starts after it."""
        for arm in arms:
            self.arm_homes[arm] += 1
        if len(arms) == len(ARMS):
            self.homes += 1
            self.best = 0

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
        out = {
            "steps": self.steps,
            "command": self.command.tolist(),
            "reward": self.reward,
            "max_reward": self.max_reward,
            # gym-aloha's `is_success`: the staged reward reached its maximum (handed over;
            # inserted).
            "success": self.max_reward == 4,
            # Times the robot went home: a stage attempt starts after each.
            "homes": self.homes,
            "best_reward": self.best,
            "arm_homes": dict(self.arm_homes),
            "held": dict(self.held),
        }
        # Where each gripper is, as a command would put it (the gripper link's pose, less the
        # weld's offset from the mocap body the command moves): tracking lags a moving command.
        for k, arm in enumerate(ARMS):
            link = f"vx300s_{arm}/gripper_link"
            pos, quat = self.physics.named.data.xpos[link], self.physics.named.data.xquat[link]
            rel = self.physics.model.eq_data[k]
            q = qmul(quat, qconj(rel[6:10]))
            out[f"{arm}_gripper"] = np.concatenate([pos - qrot(q, rel[3:6]), q]).tolist()
        for name, at in self.objects.items():
            out[name] = self.position(name).tolist()
            out[f"{name}_quat"] = self.physics.data.qpos[at + 3:at + 7].tolist()
        return out


def goal_of(prompt):
    """What says a stage's work is done: an arm (`left`, `right`: it holds its part off the
    table) or the staged reward's level (transfer: the cube lifted, 2, for the pick, handed
    over, 4, for the handover; insertion: 4, inserted)."""
    text = prompt.lower()
    if "socket with the left" in text:
        return "left"
    if "peg with the right" in text:
        return "right"
    if "pick" in text:
        return 2
    return 4


def done(prompt, truth):
    """Whether the scene, as the driver reports it (`Scene.truth`), says the stage's work is
    done (see `Scene.achieved`)."""
    goal = goal_of(prompt)
    if goal in ARMS:
        return truth["held"][goal]
    if "insert" in prompt.lower():
        return truth["best_reward"] >= goal
    return truth["reward"] >= goal


def arm_of(prompt):
    """The arm a stage moves (`both` for the handover and the insertion)."""
    text = prompt.lower()
    if "left arm" in text and "hand" not in text:
        return "left"
    if "right arm" in text:
        return "right"
    return "both"


def _interp(waypoints, t):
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


def _grasp(start, part, q, base, pause=None):
    """An arm's plan to pick `part` up from the table: above it with the gripper open, down,
    closed, lifted; the gripper turned towards the part as seen from the arm's base. `pause`
    (steps, opening) stops the close that long at that opening (1: still open), the part
    between the fingers (recording: views of a grasp not yet made)."""
    yaw = np.degrees(np.arctan2(part[1] - base[1], abs(part[0] - base[0])))
    q = qmul(qaxis([0, 0, 1], yaw if base[0] < 0 else -yaw), q)
    down = part + [0, 0, GRASP_DEPTH]
    close = [(130, pose(down, q, 1)), (170, pose(down, q, 0))]
    if pause:
        steps, opening = pause
        at = 130 + int(round(40 * (1 - opening)))
        close = [(130, pose(down, q, 1)), (at, pose(down, q, opening)), (at + steps, pose(down, q, opening)),
                 (170 + steps, pose(down, q, 0))]
    late = close[-1][0] - 170
    return [
        (0, start),
        (90, pose(part + [0, 0, 0.08], q, 1)),
        *close,
        (200 + late, pose(part + [0, 0, 0.06], q, 0)),
        (210 + late, pose(part + [0, 0, 0.06], q, 0)),  # let the part settle in the gripper
    ]


# The insertion's schedule, in steps: the peg on the socket's axis by ALIGNED, held there
# until SLIDE, in by INSERTED.
ALIGNED, SLIDE, INSERTED, INSERT_END = 70, 120, 220, 230
# How far past touching the pin the peg is pushed (the grasps give a little).
INSERT_PUSH = 0.01
# Steps in which the insertion makes up what the peg's end lacks of its place.
CORRECT = 10


def _tip(truth, part, along):
    """A point on a part's axis: its centre plus `along` metres along its length (x)."""
    return np.asarray(truth[part]) + qrot(np.asarray(truth[f"{part}_quat"]), [along, 0, 0])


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
    depth = [(ALIGNED, 0.14), (SLIDE, 0.14), (INSERTED, 0.04 - INSERT_PUSH), (INSERT_END, 0.04 - INSERT_PUSH)]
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
        rw.append((k, np.concatenate([right[:3] + _tip(truth, "socket", d) + off + moved - end, right[3:]])))
    if len(lw) == 1:
        lw.append((t + 1, left))
        rw.append((t + 1, right))
    return lw, rw, INSERT_END


def plan(prompt, truth, pause=None):
    """The expert's plan for a stage, from the scene's state at its start: (waypoints of the
    left arm, of the right arm, the step at which the plan is done), steps counted from 0;
    `pause` (steps, opening) for a grasp of the insertion, as `_grasp` has it."""
    cmd = np.asarray(truth["command"])
    left, right = cmd[:8], cmd[8:]
    text = prompt.lower()
    hold = lambda arm: [(0, arm), (1, arm)]  # noqa: E731
    if "socket with the left" in text:
        grasp = _grasp(left, np.asarray(truth["socket"]), PICK_LEFT_Q, LEFT_BASE, pause)
        return grasp, hold(right), grasp[-1][0]
    if "peg with the right" in text:
        grasp = _grasp(right, np.asarray(truth["peg"]), PICK_Q, RIGHT_BASE, pause)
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
        at = cube + [0.05, 0, 0.01]
        lw = [
            (0, left),
            (80, pose(cube + [-0.12, 0, 0.01], MEET_LEFT_Q, 1)),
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
