"""gym-aloha's MuJoCo ALOHA, the transfer-cube scene with end-effector control, as the driver
and the expert share it.

Action space (16 values, the one `transfer.yaml` describes): for the left arm then the right,
the gripper's target position (x, y, z in metres), its orientation (a unit quaternion w, x, y,
z) and the gripper (0 closed, 1 open) — gym-aloha's end-effector (mocap) scene. The state the
driver reports is the same 16 values as last commanded, so the engine's safety rules measure
each step from it.

The expert's plans are time-indexed waypoints (50 Hz steps) from the state at a stage's start,
which the expert reads from the driver: a privileged oracle, not a model.
"""

import collections

import numpy as np
from dm_control import mujoco
from dm_control.mujoco.engine import Camera
from dm_control.mujoco.wrapper.mjbindings import enums
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR
from gym_aloha.tasks.sim_end_effector import TransferCubeEndEffectorTask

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


def qaxis(axis, degrees):
    half = np.radians(degrees) / 2
    axis = np.asarray(axis, dtype=float)
    return np.concatenate([[np.cos(half)], np.sin(half) * axis / np.linalg.norm(axis)])


PICK_Q = qmul(START_RIGHT[3:7], qaxis([0, 1, 0], -60))  # the right gripper, tilted down
MEET_LEFT_Q = qaxis([1, 0, 0], 90)  # the left gripper, fingers closing vertically


class _Task(TransferCubeEndEffectorTask):
    """gym-aloha's task, without rendering three 480×640 images at every physics step."""

    def get_observation(self, physics):
        return collections.OrderedDict(qpos=self.get_qpos(physics))


class Scene:
    """The physics, the last command, the cube, the staged reward (0 to 4)."""

    def __init__(self, seed):
        self.physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_end_effector_transfer_cube.xml"))
        self.env = control.Environment(
            self.physics, _Task(random=seed), time_limit=1e9, control_timestep=0.02, n_sub_steps=None, flat_observation=False
        )
        self.env.reset()
        # The observation cameras render without multisampling (see `render`).
        self.physics.model.vis.quality.offsamples = 0
        self.cameras = {}
        # The cube where this seed puts it (gym-aloha's own draw is not seeded).
        rng = np.random.RandomState(seed)
        cube = rng.uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05])
        self.physics.data.qpos[16:23] = np.concatenate([cube, [1, 0, 0, 0]])
        self.physics.forward()
        self.command = np.concatenate([START_LEFT, START_RIGHT]).astype(np.float64)
        self.steps = 0
        self.reward = 0
        self.max_reward = 0
        self.homes = 0

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        ts = self.env.step(a)
        self.command = a.copy()
        self.steps += 1
        self.reward = int(ts.reward or 0)
        self.max_reward = max(self.max_reward, self.reward)
        return self.reward

    def cube(self):
        return self.physics.data.qpos[16:19].copy()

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
        return {
            "steps": self.steps,
            "command": self.command.tolist(),
            "cube": self.cube().tolist(),
            "reward": self.reward,
            "max_reward": self.max_reward,
            # gym-aloha's `is_success`: the staged reward reached its maximum (handed over).
            "success": self.max_reward == 4,
            # Times the robot went home: a stage attempt starts after each.
            "homes": self.homes,
        }


def level(prompt):
    """The staged reward at which a stage's work is done: the cube lifted (2) for the pick,
    handed over (4) for the handover."""
    text = prompt.lower()
    if "pick" in text:
        return 2
    if "hand" in text:
        return 4
    return 4


def _interp(waypoints, t):
    for (t0, p0), (t1, p1) in zip(waypoints, waypoints[1:]):
        if t0 <= t <= t1:
            f = (t - t0) / (t1 - t0)
            return p0 + (p1 - p0) * f
    return waypoints[-1][1]


def pose(xyz, quat, gripper):
    return np.concatenate([xyz, quat, [gripper]])


def plan(prompt, truth):
    """The expert's plan for a stage, from the scene's state at its start: (waypoints of the
    left arm, of the right arm, the step at which the plan is done), steps counted from 0."""
    cmd = np.asarray(truth["command"])
    left, right = cmd[:8], cmd[8:]
    cube = np.asarray(truth["cube"])
    text = prompt.lower()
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
