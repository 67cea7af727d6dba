"""Erase Whiteboard: wipe letters drawn as ink cells with an eraser held in the gripper.

The paper's regime for this task is surface tracking under *pose uncertainty*: the board
stands on a riser whose height and tilt vary per episode (`randomisation`: height +-20 mm
about NOMINAL_TOP, pitch and roll +-5 deg each), while the arm always starts at the same
height above the *nominal* board, so nothing but the cameras (the noisy …/scene/objects
estimate, `base.PERCEPTION_POS_M`) and the felt contact tells where the surface is. Height and
tilt are `uncertain`: `--perturb` re-draws them, so a replayed trajectory meets the board
where its demonstration did not.

A cell is wiped once the eraser has covered its centre (in the board's plane) while pressing on
the board with a normal force inside the band [`force_min`, `force_max`] for `wipe_s` in all:
hovering erases nothing, a bump in passing (an edge knocking the board) neither, and
pressing much harder trips the robot's safety stop. A letter counts as erased
when `letter_done` of its cells are wiped; the metric is the fraction of letters erased.

The eraser is mounted rigidly below the fingertips (a firm grasp; slip in the hand is not
modelled), its wiping face 1 cm below the TCP so that the fingers never touch the board.
"""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT, TCP_OFFSET
from services.sim.tasks.base import TCP_DOWN, Task, contact_normal_force
from shared import se3
from shared.fr3 import ERASER_FACE_BELOW_TCP_M

# 3 x 5 bitmaps, row 0 at the top.
FONT = {
    "C": ["111", "100", "100", "100", "111"],
    "O": ["111", "101", "101", "101", "111"],
    "L": ["100", "100", "100", "100", "111"],
    "T": ["111", "010", "010", "010", "010"],
    "H": ["101", "101", "111", "101", "101"],
    "E": ["111", "100", "111", "100", "111"],
    "I": ["111", "010", "010", "010", "111"],
    "U": ["101", "101", "101", "101", "111"],
}
CELL = 0.012  # m, edge of one ink cell
BOARD_HALF = (0.16, 0.11, 0.005)  # m
ERASER_HALF = (0.04, 0.02, 0.015)  # m, along the hand's x, y, z
FACE_BELOW_TCP = ERASER_FACE_BELOW_TCP_M
NOMINAL_TOP = TABLE_HEIGHT + 0.035  # m: the board's top on its riser at zero height offset and tilt
START_ABOVE = 0.05  # m: the eraser face starts this far above the nominal board top
# The eraser's felt pad on the board: low sliding friction, and a soft contact (a few mm of
# give at 10-15 N). With a rigid face and friction 0.3 the sliding contact chattered
# (stick-slip), the normal force jumping between 0 and 35 N at a steady 12 N push.
PAD_FRICTION = [0.15, 0.005, 0.0001]
PAD_SOLREF = [0.03, 1.0]
PAD_SOLIMP = [0.8, 0.9, 0.003, 0.5, 2.0]


def _rot_xy(roll: float, pitch: float) -> np.ndarray:
    """R_y(pitch) R_x(roll): the board's tilt (it has no yaw)."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return Ry @ Rx


class EraseTask(Task):
    name = "erase"
    instruction = "erase the whiteboard"
    time_limit_s = 60.0
    visible = ("board",)
    force_min = 4.0  # N: an eraser needs some pressure...
    force_max = 30.0  # N: ...and smears, chatters and wears above this
    letter_done = 0.9
    wipe_s = 0.15  # s of pressing in the band over a cell (the eraser passes a cell in about 1.5 s)
    randomisation = {
        "center_x": (0.52, 0.58),  # m, base frame
        "center_y": (-0.03, 0.03),
        "height": (-0.02, 0.02),  # m, board top above NOMINAL_TOP
        "pitch": (np.radians(-5.0), np.radians(5.0)),  # rad about base y: slope along the wipe
        "roll": (np.radians(-5.0), np.radians(5.0)),  # rad about base x: slope across it
    }
    uncertain = ("height", "pitch", "roll")

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.letters = "".join(rng.choice(list(FONT), size=3, replace=False))
        local, owner = [], []
        for k, letter in enumerate(self.letters):
            x0 = (k - 1) * 5 * CELL  # letters in a row along the board's x (base x when level)
            for r, row in enumerate(FONT[letter]):
                for c, bit in enumerate(row):
                    if bit == "1":
                        local.append([x0 + (c - 1) * CELL, (2 - r) * CELL])
                        owner.append(k)
        self.cells_local = np.array(local)  # (n, 2) on the board's top face, from its centre
        self.owner = np.array(owner)
        self.wiped = np.zeros(len(local), dtype=bool)
        self.pressed_s = np.zeros(len(local))  # time each cell was pressed on in the band
        self.contact_force = 0.0
        # The start is fixed by the seen facts only (board centre, nominal height), never by the
        # uncertain ones: a perturbed scene starts the arm exactly where its seed does.
        self.start_xy = np.array(
            [
                self.params["center_x"] + self.cells_local[:, 0].min() - 0.03 + rng.uniform(-0.01, 0.01),
                self.params["center_y"] + rng.uniform(-0.01, 0.01),
            ]
        )
        self.derive()

    def derive(self) -> None:
        p = self.params
        self.board_R = _rot_xy(p["roll"], p["pitch"])
        top_center = np.array([p["center_x"], p["center_y"], NOMINAL_TOP + p["height"]])
        self.board_pos = top_center - self.board_R[:, 2] * BOARD_HALF[2]  # the box's centre
        self.top_center = top_center
        self.board_center = top_center[:2]
        c = self.cells_local
        self.cells_world = top_center + c[:, :1] * self.board_R[:, 0] + c[:, 1:] * self.board_R[:, 1]
        self.cells = self.cells_world[:, :2]

    def surface_z(self, x: float, y: float) -> float:
        """Height of the board's top plane at base (x, y)."""
        n = self.board_R[:, 2]
        t = self.top_center
        return float(t[2] - (n[0] * (x - t[0]) + n[1] * (y - t[1])) / n[2])

    @property
    def board_top(self) -> float:
        """The board's top height under the arm's start position (where the eraser comes down)."""
        return self.surface_z(*self.start_xy)

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        riser_h = max(0.002, float(self.board_pos[2] - BOARD_HALF[2] - TABLE_HEIGHT))
        world.add_geom(  # the stand under the board: seen, never touched
            name="board_riser",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[BOARD_HALF[0] * 0.8, BOARD_HALF[1] * 0.8, riser_h / 2],
            pos=[*self.board_center, TABLE_HEIGHT + riser_h / 2],
            rgba=[0.45, 0.4, 0.35, 1],
            contype=0,
            conaffinity=0,
        )
        board = world.add_body(name="board", pos=self.board_pos.tolist(), quat=se3.rot_to_quat(self.board_R).tolist())
        board.add_geom(
            name="board",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(BOARD_HALF),
            rgba=[0.97, 0.97, 0.97, 1],
            friction=PAD_FRICTION,
            solref=PAD_SOLREF,
            solimp=PAD_SOLIMP,
        )
        for i, (x, y) in enumerate(self.cells_local):
            board.add_geom(
                name=f"ink{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[CELL / 2 * 0.95, CELL / 2 * 0.95, 0.0004],
                pos=[x, y, BOARD_HALF[2] + 0.0004],
                rgba=[0.1, 0.2, 0.8, 1],
                contype=0,
                conaffinity=0,
            )
        eraser = spec.body("hand").add_body(name="eraser", pos=[0, 0, TCP_OFFSET + FACE_BELOW_TCP - ERASER_HALF[2]])
        eraser.gravcomp = 1.0  # a held tool is part of the FR3's configured load
        eraser.add_geom(
            name="eraser",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(ERASER_HALF),
            mass=0.05,
            rgba=[0.2, 0.2, 0.2, 1],
            friction=PAD_FRICTION,
            solref=PAD_SOLREF,
            solimp=PAD_SOLIMP,
        )

    def start_gripper_width(self) -> float:
        return 2 * ERASER_HALF[1]

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        # TCP z down, hand x along base y (the home orientation of the FR3 hand).
        T[:3, :3] = TCP_DOWN
        T[:3, 3] = [*self.start_xy, NOMINAL_TOP + FACE_BELOW_TCP + START_ABOVE]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.board_geom = model.geom("board").id
        self.eraser_geom = model.geom("eraser").id
        self.eraser_body = model.body("eraser").id
        self.ink_geoms = np.array([model.geom(f"ink{i}").id for i in range(len(self.cells_local))])
        self._force = np.zeros(6)

    def normal_force(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        return contact_normal_force(model, data, self.board_geom, self.eraser_geom, self._force)

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.contact_force = self.normal_force(model, data)
        if self.force_min <= self.contact_force <= self.force_max:
            R = data.xmat[self.eraser_body].reshape(3, 3)
            p = data.xpos[self.eraser_body]
            # Cell centres in the board's plane, seen along its normal: the eraser's footprint
            # projected onto the board (its x, y axes are in that plane up to the tilt).
            local = (self.cells_world - p) @ R[:, :2]
            under = (np.abs(local[:, 0]) <= ERASER_HALF[0]) & (np.abs(local[:, 1]) <= ERASER_HALF[1])
            self.pressed_s[under] += model.opt.timestep
            fresh = under & ~self.wiped & (self.pressed_s >= self.wipe_s)
            if fresh.any():
                self.wiped |= fresh
                model.geom_rgba[self.ink_geoms[fresh]] = [0.97, 0.97, 0.97, 1]
                self._score()

    def _score(self) -> None:
        done = np.array([self.wiped[self.owner == k].mean() >= self.letter_done for k in range(len(self.letters))])
        self.outcome.metric = float(done.mean())
        if done.all():
            self.finish(True, "all letters erased")
