"""Cup Dispense: press a spring-loaded dispenser button to a precise depth with a regulated force.

The dispenser is a fixed housing on the table with a round button on top. The button is a
body on a vertical slide joint (travel 0..`TRAVEL`) with a preloaded spring (joint stiffness
with its rest position above the travel's top) and a dashpot (joint damping): it takes
`k (depth + PRELOAD)` to hold it down, plus `DAMPING` times its speed. The spring stiffness
is randomised per seed, so the force for the band is not known in advance; the depth is.

Success: the button depth stays inside [`band_min`, `band_max`] for `hold_s` while the
contact force stays below `force_max` ("cup dispensed"; a cup appears at the outlet).
Pressing too shallow does nothing (the episode runs into its time limit). Pressing beyond
`jam_depth` fails ("pressed too deep": the mechanism jams and crushes the cup), and a
contact force on the button above `force_max` fails ("pressed too hard"); the latter is
below the robot's safety stop (60 N), so it is the task that decides, not the reflex. A stiff,
fast jab fails that way: the impact and the dashpot (force grows with speed) push the force
past the limit long before the depth gets deep. Coming down at 5-10 cm/s touches with
6-13 N; the band then needs a steady 12-23 N, depending on the seed's spring.

The paper's regime for this task is force-regulated pressing to a *precise depth*: the band
is 6 mm wide and the force bounded, and the force the band takes is not known in advance.
Declared randomisation (`randomisation`): the dispenser's x, y, its spring stiffness (hidden:
no camera sees it) and the height of the stand it is on (`uncertain`: `--perturb` re-draws
it, so a replayed press starts its depth from a different touch height).

The robot presses with its closed fingertips (start width 0, no tool): their lowest point is
about `FINGERTIP_BELOW_TCP` below the TCP, and their ~2 cm footprint fits the 4 cm button.
"""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT
from services.sim.tasks.base import TCP_DOWN, Task, contact_normal_force

HOUSING_HALF = (0.05, 0.05, 0.05)  # m: the dispenser body, a 10 cm cube on the table
BUTTON_RADIUS = 0.02  # m
BUTTON_HALF_HEIGHT = 0.02  # m
TRAVEL = 0.03  # m: at full travel the button top is flush with the housing top
PRELOAD = 0.005  # m: the spring is compressed this much at depth 0 (holds the button up firmly)
DAMPING = 40.0  # N s/m
BUTTON_MASS = 0.02  # kg
FINGERTIP_BELOW_TCP = 0.009  # m: the closed Franka fingertips' lowest point below the TCP


class CupDispenseTask(Task):
    name = "cup_dispense"
    instruction = "press the dispenser button to dispense a cup"
    time_limit_s = 20.0
    visible = ("dispenser_button",)
    band_min = 0.012  # m
    band_max = 0.018  # m
    jam_depth = 0.022  # m
    force_max = 30.0  # N
    hold_s = 0.5

    randomisation = {
        "center_x": (0.52, 0.58),  # m
        "center_y": (-0.05, 0.05),  # m
        "stiffness": (700.0, 1000.0),  # N/m: the button's spring
        "stand": (0.0, 0.01),  # m: the stand under the dispenser
    }
    uncertain = ("stand",)

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.center = np.array([self.params["center_x"], self.params["center_y"]])
        self.stiffness = self.params["stiffness"]
        self.start_offset = np.array([rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005), rng.uniform(0.0, 0.01)])
        self.depth = 0.0
        self.max_depth = 0.0
        self.contact_force = 0.0
        self.max_force = 0.0
        self._held = 0.0
        self.derive()

    def derive(self) -> None:
        self.base_z = TABLE_HEIGHT + self.params["stand"]
        self.housing_top = self.base_z + 2 * HOUSING_HALF[2]
        self.button_top0 = self.housing_top + TRAVEL  # the button top at depth 0

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        x, y = self.center
        if self.params["stand"] > 1e-4:
            world.add_geom(
                name="dispenser_stand",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[HOUSING_HALF[0] + 0.01, HOUSING_HALF[1] + 0.01, self.params["stand"] / 2],
                pos=[x, y, TABLE_HEIGHT + self.params["stand"] / 2],
                rgba=[0.5, 0.5, 0.55, 1],
            )
        housing = world.add_body(name="dispenser", pos=[x, y, self.base_z])
        housing.add_geom(
            name="dispenser",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(HOUSING_HALF),
            pos=[0, 0, HOUSING_HALF[2]],
            rgba=[0.85, 0.85, 0.9, 1],
        )
        # The outlet on the far side (facing the front camera) and the cup that drops into it (shown on success).
        housing.add_geom(
            name="dispenser_outlet",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.02, 0.03, 0.004],
            pos=[HOUSING_HALF[0] + 0.02, 0, 0.08],
            rgba=[0.3, 0.3, 0.35, 1],
            contype=0,
            conaffinity=0,
        )
        housing.add_geom(
            name="cup",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.02, 0.03, 0],
            pos=[HOUSING_HALF[0] + 0.02, 0, 0.035],
            rgba=[0.95, 0.95, 1.0, 1],
            contype=0,
            conaffinity=0,
            group=3,  # hidden (the renderer shows groups 0-2) until the cup is dispensed
        )
        button = housing.add_body(name="dispenser_button", pos=[0, 0, self.housing_top - self.base_z])
        button.add_joint(
            name="dispenser_button",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 0, -1],  # qpos = depth
            range=[0.0, TRAVEL],
            stiffness=self.stiffness,
            springref=-PRELOAD,
            damping=DAMPING,
            armature=0.01,  # kg: the mechanism behind the button
            solref_limit=[0.004, 1.0],  # a stiff stop: the preload must not push the button out of its travel
        )
        button.add_geom(
            name="dispenser_button",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[BUTTON_RADIUS, BUTTON_HALF_HEIGHT, 0],
            pos=[0, 0, TRAVEL - BUTTON_HALF_HEIGHT],
            mass=BUTTON_MASS,
            rgba=[0.9, 0.5, 0.1, 1],
            friction=[1.0, 0.005, 0.0001],
        )
        spec.add_exclude(bodyname1="dispenser", bodyname2="dispenser_button")  # it slides inside the housing

    def start_gripper_width(self) -> float:
        return 0.0  # closed fingers press like one fingertip

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = TCP_DOWN
        # Above the nominal button (no stand, the highest the stand puts it): a perturbed scene starts the same.
        nominal_top = TABLE_HEIGHT + self.randomisation["stand"][1] + 2 * HOUSING_HALF[2] + TRAVEL
        T[:3, 3] = [
            *(self.center + self.start_offset[:2]),
            nominal_top + FINGERTIP_BELOW_TCP + 0.04 + self.start_offset[2],
        ]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        joint = model.joint("dispenser_button")
        self.button_qpos = joint.qposadr[0]
        self.button_geom = model.geom("dispenser_button").id
        self.cup_geom = model.geom("cup").id
        self._force = np.zeros(6)

    def button_force(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Total normal force of the contacts on the button (only the robot can touch it)."""
        return contact_normal_force(model, data, self.button_geom, None, self._force)

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.depth = float(data.qpos[self.button_qpos])
        self.contact_force = self.button_force(model, data)
        self.max_depth = max(self.max_depth, self.depth)
        self.max_force = max(self.max_force, self.contact_force)
        if self.contact_force > self.force_max:
            self._fail("pressed too hard", model)
        elif self.depth > self.jam_depth:
            self._fail("pressed too deep", model)
        else:
            in_band = self.band_min <= self.depth <= self.band_max
            self._held = self._held + model.opt.timestep if in_band else 0.0
            if self._held >= self.hold_s:
                self.outcome.metric = 1.0
                model.geom_group[self.cup_geom] = 0
                model.geom_rgba[self.button_geom] = [0.2, 0.7, 0.3, 1]
                self.finish(True, "cup dispensed")

    def _fail(self, reason: str, model: mujoco.MjModel) -> None:
        model.geom_rgba[self.button_geom] = [0.8, 0.1, 0.1, 1]
        self.finish(False, reason)
