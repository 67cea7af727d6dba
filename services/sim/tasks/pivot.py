"""Pivot: tip a flat box up onto its end about its bottom edge, which rests against a low fixture.

The box lies flat with its -x end against a low lip fixed to the table. Pushing its +x end
face toward the lip above the table makes a torque about the bottom edge at the lip and
lifts the far end; as the box turns, the pushed face turns with it, so the contact
direction changes continuously over the motion and the push must follow it. Success: the
box stands (tilted by at least `success_angle`) for `hold_s`. Failure: the pivot edge
slides away from the lip ("box slipped off the fixture"), the robot's safety stop, timeout.

The paper's regime for this task is a *continuously varying compliance direction*: the push
must follow the face's normal as it turns. Declared randomisation (`randomisation`): where
the fixture stands along x and the height of the base plate that box and fixture stand on
(both `uncertain`: `--perturb` re-draws them, so a replayed push meets the face off its
demonstrated arc, by an offset that changes as the face turns: dx cos(tilt) + dz sin(tilt)
along the face normal), the box's y and its mass (a heavier box takes a harder push).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT
from services.sim.tasks.base import TCP_DOWN, Task

BOX_HALF = (0.05, 0.04, 0.025)  # m: length along base x, width, height
LIP_HALF = (0.004, 0.08, 0.003)  # m: a low, narrow stop
PLATE_HALF = (0.12, 0.12)  # m: the base plate under box and fixture
NOMINAL_LIP_X = 0.50  # m: where the arm's start assumes the fixture


class PivotTask(Task):
    name = "pivot"
    instruction = "pivot the box up against the fixture"
    time_limit_s = 30.0
    visible = ("pivot_box", "pivot_lip")
    success_angle = math.radians(80.0)
    hold_s = 0.5
    slip_limit = 0.02  # m

    randomisation = {
        # A replayed approach lands on the box's top when the fixture stands more than ~1 cm nearer
        # than in its demonstration: the uncertainty is what the push must absorb, not the approach.
        "lip_x": (NOMINAL_LIP_X - 0.005, NOMINAL_LIP_X + 0.005),  # m: the fixture's +x face
        "plate": (0.0, 0.012),  # m: base plate thickness (box and fixture stand on it)
        "box_y": (-0.04, 0.04),  # m
        "box_mass": (0.15, 0.35),  # kg
    }
    uncertain = ("lip_x", "plate")

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.box_y = self.params["box_y"]
        self.box_mass = self.params["box_mass"]
        self.start_dx = rng.uniform(-0.005, 0.005)
        self._held = 0.0
        self.angle = 0.0
        self.derive()

    def derive(self) -> None:
        # The lip's +x face is where the box's -x end rests; both stand on the plate.
        self.lip_x = self.params["lip_x"]
        self.base_z = TABLE_HEIGHT + self.params["plate"]
        self.box_center0 = np.array([self.lip_x + BOX_HALF[0], self.box_y, self.base_z + BOX_HALF[2]])

    @property
    def pivot_edge(self) -> np.ndarray:
        """The bottom edge at the lip (x, z), about which the box turns."""
        return np.array([self.lip_x, self.base_z])

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        if self.params["plate"] > 1e-4:
            world.add_geom(
                name="pivot_plate",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[PLATE_HALF[0], PLATE_HALF[1], self.params["plate"] / 2],
                pos=[self.lip_x, self.box_y, TABLE_HEIGHT + self.params["plate"] / 2],
                rgba=[0.5, 0.55, 0.6, 1],
                friction=[1.0, 0.005, 0.0001],
            )
        world.add_geom(
            name="pivot_lip",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(LIP_HALF),
            pos=[self.lip_x - LIP_HALF[0], self.box_y, self.base_z + LIP_HALF[2]],
            rgba=[0.3, 0.3, 0.3, 1],
            friction=[1.0, 0.005, 0.0001],
        )
        box = world.add_body(name="pivot_box", pos=list(self.box_center0))
        box.add_freejoint(name="pivot_box")
        box.add_geom(
            name="pivot_box",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(BOX_HALF),
            mass=self.box_mass,
            rgba=[0.8, 0.5, 0.2, 1],
            friction=[0.8, 0.005, 0.0001],
        )

    def start_gripper_width(self) -> float:
        return 0.0  # closed fingers push like one rigid fingertip

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = TCP_DOWN
        # From the seen facts only (the nominal fixture and plate): a perturbed scene starts the same.
        T[:3, 3] = [
            NOMINAL_LIP_X + 2 * BOX_HALF[0] + 0.04 + self.start_dx,
            self.box_y,
            TABLE_HEIGHT + 0.02 + 2 * BOX_HALF[2] + 0.04,
        ]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.box_body = model.body("pivot_box").id

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        R = data.xmat[self.box_body].reshape(3, 3)
        # Tilt: how far the box's long axis has turned up out of the table plane (+x end up).
        self.angle = math.asin(max(-1.0, min(1.0, R[2, 0])))
        corner = data.xpos[self.box_body] + R @ np.array([-BOX_HALF[0], 0.0, -BOX_HALF[2]])
        slip = math.hypot(corner[0] - self.lip_x, corner[2] - self.base_z)
        if slip > self.slip_limit or abs(corner[1] - self.box_y) > self.slip_limit:
            self.finish(False, "box slipped off the fixture")
            return
        self._held = self._held + model.opt.timestep if self.angle >= self.success_angle else 0.0
        self.outcome.metric = min(1.0, self.angle / self.success_angle)
        if self._held >= self.hold_s:
            self.outcome.metric = 1.0
            self.finish(True, "box pivoted upright")
