"""Pick and Place: grasp a small cube with the Franka hand's fingers and set it down on a target square.

The cube is a free body on the table; it is held only by the finger contacts and their
friction (no weld, no attachment): the hand's width servo squeezes a 4 cm cube with about
1 N per finger, the rubbery cube (friction 1.2, torsional friction, condim 4) holds at
about three times its weight. The target is a square marked on the table (visual only: it
has no collision). The cube and target positions and the cube's yaw are seeded.

Success: after the cube has been picked up (its bottom at least `LIFT_HEIGHT` above the
table), it rests on the table with its centre inside the square, still (low linear and
angular velocity) and touched by no finger, for `settle_s`: placed and released. Pushing it
there without lifting does not count. Failure: the cube falls off the table ("object
dropped off the table"), or, after it has been lifted, it comes to rest on the table outside
the square with no finger touching it ("object dropped outside the target"); else the
time limit.
"""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT
from services.sim.tasks.base import TCP_DOWN, Task

CUBE_HALF = 0.02  # m: a 4 cm cube, a comfortable fit for the hand's 8 cm stroke
CUBE_MASS = 0.08  # kg
CUBE_FRICTION = (1.2, 0.01, 0.0002)  # sliding, torsional, rolling: a rubbery block
TARGET_HALF = 0.05  # m: half edge of the target square
WORKSPACE = ((0.42, 0.64), (-0.2, 0.2))  # m: x and y ranges where both the cube and the target may lie
MIN_SEPARATION = 0.16  # m, cube to target centre at reset
LIFT_HEIGHT = 0.02  # m: the cube counts as lifted once its bottom is this far above the table
REST_SPEED = 0.01  # m/s
REST_SPIN = 0.2  # rad/s


class PickPlaceTask(Task):
    name = "pick_place"
    instruction = "put the cube on the target square"
    time_limit_s = 40.0
    visible = ("cube", "target")
    settle_s = 0.3

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        (x0, x1), (y0, y1) = WORKSPACE
        while True:  # seeded rejection sampling: cube and target apart, both inside the workspace
            cube = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            target = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if np.linalg.norm(target - cube) >= MIN_SEPARATION:
                break
        self.cube_xy0, self.target_xy = cube, target
        self.cube_yaw0 = rng.uniform(-0.4, 0.4)  # rad about the vertical; the cube is 90-degree symmetric
        self.lifted = False
        self._rest = 0.0

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        world.add_geom(
            name="target",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[TARGET_HALF, TARGET_HALF, 0.0005],
            pos=[*self.target_xy, TABLE_HEIGHT + 0.0005],
            rgba=[0.2, 0.7, 0.3, 1],
            contype=0,
            conaffinity=0,
        )
        half = self.cube_yaw0 / 2
        cube = world.add_body(
            name="cube",
            pos=[*self.cube_xy0, TABLE_HEIGHT + CUBE_HALF],
            quat=[np.cos(half), 0.0, 0.0, np.sin(half)],
        )
        cube.add_freejoint(name="cube")
        cube.add_geom(
            name="cube",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[CUBE_HALF] * 3,
            mass=CUBE_MASS,
            rgba=[0.85, 0.2, 0.15, 1],
            friction=list(CUBE_FRICTION),
            condim=4,  # torsional friction too: the grasp resists the cube turning about the finger axis
        )

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = TCP_DOWN
        T[:3, 3] = [
            self.cube_xy0[0] + self.rng.uniform(-0.01, 0.01),
            self.cube_xy0[1] + self.rng.uniform(-0.01, 0.01),
            TABLE_HEIGHT + 2 * CUBE_HALF + 0.08,
        ]
        return T

    def start_gripper_width(self) -> float:
        return 0.08

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.cube_body = model.body("cube").id
        self.cube_geom = model.geom("cube").id
        fingers = {model.body(n).id for n in ("left_finger", "right_finger")}
        self.finger_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] in fingers}
        self._vel = np.zeros(6)

    def cube_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.xpos[self.cube_body].copy(), data.xmat[self.cube_body].reshape(3, 3).copy()

    def touching_fingers(self, data: mujoco.MjData) -> bool:
        for i in range(data.ncon):
            con = data.contact[i]
            if con.geom1 == self.cube_geom and con.geom2 in self.finger_geoms:
                return True
            if con.geom2 == self.cube_geom and con.geom1 in self.finger_geoms:
                return True
        return False

    def in_target(self, data: mujoco.MjData) -> bool:
        p = data.xpos[self.cube_body]
        return bool(np.all(np.abs(p[:2] - self.target_xy) <= TARGET_HALF))

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        p = data.xpos[self.cube_body]
        if p[2] < TABLE_HEIGHT - 0.05:
            self.finish(False, "object dropped off the table")
            return
        if p[2] - CUBE_HALF > TABLE_HEIGHT + LIFT_HEIGHT:
            self.lifted = True
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self.cube_body, self._vel, 0)
        resting = (
            p[2] < TABLE_HEIGHT + CUBE_HALF + 0.003
            and np.linalg.norm(self._vel[3:]) < REST_SPEED
            and np.linalg.norm(self._vel[:3]) < REST_SPIN
            and not self.touching_fingers(data)
        )
        self._rest = self._rest + model.opt.timestep if resting else 0.0
        if self._rest < self.settle_s:
            return
        if self.in_target(data) and self.lifted:
            self.outcome.metric = 1.0
            self.finish(True, "object placed on the target")
        elif self.lifted:
            self.finish(False, "object dropped outside the target")
