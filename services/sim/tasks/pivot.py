"""Pivot: tip a flat box up onto its end about its bottom edge, which rests against a low fixture.

The box lies flat with its -x end against a low lip, a fixture clamped to the base plate.
Pushing its +x end face toward the lip above the table makes a torque about the bottom edge
at the lip and lifts the far end; as the box turns, the pushed face turns with it, so the
contact direction changes continuously over the motion and the push must follow it. Success:
the box stands (tilted by at least `success_angle`) for `hold_s`. Failure: the pivot edge
slides away from the lip ("box slipped off the fixture"); the fixture's clamp slips, which it
does under more than `FIXTURE_HOLD_N` along x, a little above what a demonstration puts on
it ("pressed too hard: the fixture's clamp slipped"); the robot's safety stop; timeout.

The paper's regime for this task is a *continuously varying compliance direction*: the push
must follow the face's normal as it turns, giving along it and holding across it, and its
failure is the drift: the fingers leave the face as it turns. Declared randomisation
(`randomisation`): where the fixture stands along x, the height of the base plate that box
and fixture stand on, and the box's length (all `uncertain`: `--perturb` re-draws them, so a
replayed push meets the face off its demonstrated arc, by an offset along the face normal of
dx cos(tilt) + dz sin(tilt) + 2 dhalf (the edge moved by dx, dz; the face, perpendicular to the
box's long axis, moved by the length's change at every tilt), up to +-5 cm); the box's
y and its mass (a heavier box takes a harder push). A push that yields along the normal
(the demonstrations' own k and d: 200 N/m over 8-9 cm) absorbs that offset within the
clamp's hold; the same push with a stiff 500 N/m spring slips the clamp when d is kept
(up to the controller's 40 N spring bound) and leaves the face when the force is kept and
the face stands farther than its 3 cm of d (`benchmarks/pivot_offset.py` measures both against
the face's offset, set exactly with `compvla eval --shift box_half_x=...`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT
from services.sim.tasks.base import TCP_DOWN, Task

BOX_HALF = (0.05, 0.04, 0.025)  # m: nominal half length along base x, half width, half height
LIP_HALF = (0.004, 0.08, 0.003)  # m: a low, narrow stop
PLATE_HALF = (0.12, 0.12)  # m: the base plate under box and fixture
NOMINAL_LIP_X = 0.50  # m: where the arm's start assumes the fixture
# N along x that the clamp holds: 1.13x the most a demonstration put on it (21.6-29.3 N over
# the scripted operator's seeds 2000-2019), so a push must give along the face to stay under it.
FIXTURE_HOLD_N = 33.0
FIXTURE_CLAMP_K = 2.0e4  # N/m: the clamp's stiffness (it moves 1.65 mm under its hold force)
FIXTURE_MASS = 0.5  # kg


class PivotTask(Task):
    name = "pivot"
    instruction = "pivot the box up against the fixture"
    time_limit_s = 30.0
    visible = ("pivot_box", "pivot_lip")
    success_angle = math.radians(80.0)
    hold_s = 0.5
    slip_limit = 0.02  # m

    randomisation = {
        # The operator comes down 6 cm clear of the face it sees, so a replayed approach meets the
        # face of a box up to 6 cm longer (or nearer) than its demonstration's, not its top.
        "lip_x": (NOMINAL_LIP_X - 0.005, NOMINAL_LIP_X + 0.005),  # m: the fixture's +x face
        "plate": (0.0, 0.012),  # m: base plate thickness (box and fixture stand on it)
        "box_y": (-0.04, 0.04),  # m
        "box_mass": (0.15, 0.35),  # kg
        "box_half_x": (0.04, 0.06),  # m: half the box's length (8-12 cm)
    }
    uncertain = ("lip_x", "plate", "box_half_x")

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.box_y = self.params["box_y"]
        self.box_mass = self.params["box_mass"]
        self.start_dx = rng.uniform(-0.005, 0.005)
        self._held = 0.0
        self.angle = 0.0
        self.fixture_force = self.fixture_peak = 0.0  # N on the clamp, now and at most
        self.derive()

    def derive(self) -> None:
        # The lip's +x face is where the box's -x end rests; both stand on the plate.
        self.lip_x = self.params["lip_x"]
        self.base_z = TABLE_HEIGHT + self.params["plate"]
        self.half = (self.params["box_half_x"], BOX_HALF[1], BOX_HALF[2])
        self.box_center0 = np.array([self.lip_x + self.half[0], self.box_y, self.base_z + self.half[2]])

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
        # The clamp is a stiff, critically damped spring along x (the fixture moves 1.5 mm under its
        # hold force), so the force on it is read off the joint; the fixture touches only the box.
        pos = [self.lip_x - LIP_HALF[0], self.box_y, self.base_z + LIP_HALF[2]]
        fixture = world.add_body(name="pivot_fixture", pos=pos)
        fixture.add_joint(
            name="pivot_fixture",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[1.0, 0.0, 0.0],
            stiffness=FIXTURE_CLAMP_K,
            damping=2.0 * math.sqrt(FIXTURE_CLAMP_K * FIXTURE_MASS),
        )
        fixture.add_geom(
            name="pivot_lip",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(LIP_HALF),
            mass=FIXTURE_MASS,
            rgba=[0.3, 0.3, 0.3, 1],
            friction=[1.0, 0.005, 0.0001],
        )
        spec.add_exclude(bodyname1="world", bodyname2="pivot_fixture")
        box = world.add_body(name="pivot_box", pos=list(self.box_center0))
        box.add_freejoint(name="pivot_box")
        box.add_geom(
            name="pivot_box",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(self.half),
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
            NOMINAL_LIP_X + 2 * BOX_HALF[0] + 0.04 + 0.02 + self.start_dx,
            self.box_y,
            TABLE_HEIGHT + 0.02 + 2 * BOX_HALF[2] + 0.04,
        ]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.box_body = model.body("pivot_box").id
        self.fixture_qpos = model.jnt_qposadr[model.joint("pivot_fixture").id]

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        R = data.xmat[self.box_body].reshape(3, 3)
        # Tilt: how far the box's long axis has turned up out of the table plane (+x end up).
        self.angle = math.asin(max(-1.0, min(1.0, R[2, 0])))
        self.fixture_force = FIXTURE_CLAMP_K * abs(float(data.qpos[self.fixture_qpos]))
        self.fixture_peak = max(self.fixture_peak, self.fixture_force)
        if self.fixture_force > FIXTURE_HOLD_N:
            self.finish(False, "pressed too hard: the fixture's clamp slipped")
            return
        corner = data.xpos[self.box_body] + R @ np.array([-self.half[0], 0.0, -self.half[2]])
        slip = math.hypot(corner[0] - self.lip_x, corner[2] - self.base_z)
        if slip > self.slip_limit or abs(corner[1] - self.box_y) > self.slip_limit:
            self.finish(False, "box slipped off the fixture")
            return
        self._held = self._held + model.opt.timestep if self.angle >= self.success_angle else 0.0
        self.outcome.metric = min(1.0, self.angle / self.success_angle)
        if self._held >= self.hold_s:
            self.outcome.metric = 1.0
            self.finish(True, "box pivoted upright")
