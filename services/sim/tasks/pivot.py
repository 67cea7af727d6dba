"""Pivot: tip a flat box up onto its end about its bottom edge, which rests against a low fixture.

The box lies flat with its -x end against a low lip fixed to the table. Pushing its +x end
face toward the lip above the table makes a torque about the bottom edge at the lip and
lifts the far end; as the box turns, the pushed face turns with it, so the contact
direction changes continuously over the motion and the push must follow it. Success: the
box stands (tilted by at least `success_angle`) for `hold_s`. Failure: the pivot edge
slides away from the lip ("box slipped off the fixture"), the robot's safety stop, timeout.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT
from services.sim.tasks.base import TCP_DOWN, Task

BOX_HALF = (0.05, 0.04, 0.025)  # m: length along base x, width, height
BOX_MASS = 0.15  # kg
LIP_HALF = (0.004, 0.08, 0.003)  # m: a low, narrow stop


class PivotTask(Task):
    name = "pivot"
    instruction = "pivot the box up against the fixture"
    time_limit_s = 30.0
    visible = ("pivot_box", "pivot_lip")
    success_angle = math.radians(80.0)
    hold_s = 0.5
    slip_limit = 0.02  # m

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        # The lip's +x face is where the box's -x end rests.
        self.lip_x = 0.50 + rng.uniform(-0.03, 0.03)
        self.box_y = rng.uniform(-0.04, 0.04)
        self.box_center0 = np.array([self.lip_x + BOX_HALF[0], self.box_y, TABLE_HEIGHT + BOX_HALF[2]])
        self._held = 0.0
        self.angle = 0.0

    @property
    def pivot_edge(self) -> np.ndarray:
        """The bottom edge at the lip (x, z), about which the box turns."""
        return np.array([self.lip_x, TABLE_HEIGHT])

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        world.add_geom(
            name="pivot_lip",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(LIP_HALF),
            pos=[self.lip_x - LIP_HALF[0], self.box_y, TABLE_HEIGHT + LIP_HALF[2]],
            rgba=[0.3, 0.3, 0.3, 1],
            friction=[1.0, 0.005, 0.0001],
        )
        box = world.add_body(name="pivot_box", pos=list(self.box_center0))
        box.add_freejoint(name="pivot_box")
        box.add_geom(
            name="pivot_box",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(BOX_HALF),
            mass=BOX_MASS,
            rgba=[0.8, 0.5, 0.2, 1],
            friction=[0.8, 0.005, 0.0001],
        )

    def start_gripper_width(self) -> float:
        return 0.0  # closed fingers push like one rigid fingertip

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = TCP_DOWN
        T[:3, 3] = [
            self.lip_x + 2 * BOX_HALF[0] + 0.04 + self.rng.uniform(-0.005, 0.005),
            self.box_y,
            TABLE_HEIGHT + 2 * BOX_HALF[2] + 0.04,
        ]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.box_body = model.body("pivot_box").id

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        R = data.xmat[self.box_body].reshape(3, 3)
        # Tilt: how far the box's long axis has turned up out of the table plane (+x end up).
        self.angle = math.asin(max(-1.0, min(1.0, R[2, 0])))
        corner = data.xpos[self.box_body] + R @ np.array([-BOX_HALF[0], 0.0, -BOX_HALF[2]])
        slip = math.hypot(corner[0] - self.lip_x, corner[2] - TABLE_HEIGHT)
        if slip > self.slip_limit or abs(corner[1] - self.box_y) > self.slip_limit:
            self.finish(False, "box slipped off the fixture")
            return
        self._held = self._held + model.opt.timestep if self.angle >= self.success_angle else 0.0
        self.outcome.metric = min(1.0, self.angle / self.success_angle)
        if self._held >= self.hold_s:
            self.outcome.metric = 1.0
            self.finish(True, "box pivoted upright")
