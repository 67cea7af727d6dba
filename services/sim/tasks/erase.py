"""Erase Whiteboard: wipe letters drawn as ink cells with an eraser held in the gripper.

A cell is wiped only while the eraser covers its centre and presses on the board with a
normal force inside the band [`force_min`, `force_max`]: hovering erases nothing, and
pressing much harder trips the robot's safety stop. A letter counts as erased when
`letter_done` of its cells are wiped; the metric is the fraction of letters erased.

The eraser is mounted rigidly below the fingertips (a firm grasp; slip in the hand is not
modelled), its wiping face 1 cm below the TCP so that the fingers never touch the board.
"""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.model import TABLE_HEIGHT, TCP_OFFSET
from services.sim.tasks.base import TCP_DOWN, Task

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
FACE_BELOW_TCP = 0.01


class EraseTask(Task):
    name = "erase"
    instruction = "erase the whiteboard"
    time_limit_s = 60.0
    visible = ("board",)
    force_min = 2.0  # N
    force_max = 40.0  # N
    letter_done = 0.9

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.board_center = np.array([0.55 + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)])
        self.letters = "".join(rng.choice(list(FONT), size=3, replace=False))
        self.board_top = TABLE_HEIGHT + 2 * BOARD_HALF[2]
        cells, owner = [], []
        for k, letter in enumerate(self.letters):
            x0 = self.board_center[0] + (k - 1) * 5 * CELL  # letters in a row along base x
            for r, row in enumerate(FONT[letter]):
                for c, bit in enumerate(row):
                    if bit == "1":
                        cells.append([x0 + (c - 1) * CELL, self.board_center[1] + (2 - r) * CELL])
                        owner.append(k)
        self.cells = np.array(cells)
        self.owner = np.array(owner)
        self.wiped = np.zeros(len(cells), dtype=bool)
        self.contact_force = 0.0

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        world.add_geom(
            name="board",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(BOARD_HALF),
            pos=[*self.board_center, TABLE_HEIGHT + BOARD_HALF[2]],
            rgba=[0.97, 0.97, 0.97, 1],
            friction=[0.3, 0.005, 0.0001],
        )
        for i, (x, y) in enumerate(self.cells):
            world.add_geom(
                name=f"ink{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[CELL / 2 * 0.95, CELL / 2 * 0.95, 0.0004],
                pos=[x, y, self.board_top + 0.0004],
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
            friction=[0.3, 0.005, 0.0001],
        )

    def start_gripper_width(self) -> float:
        return 2 * ERASER_HALF[1]

    def start_tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        # TCP z down, hand x along base y (the home orientation of the FR3 hand).
        T[:3, :3] = TCP_DOWN
        start = self.cells[:, 0].min() - 0.03 + self.rng.uniform(-0.01, 0.01)
        T[:3, 3] = [start, self.board_center[1] + self.rng.uniform(-0.01, 0.01), self.board_top + FACE_BELOW_TCP + 0.05]
        return T

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.board_geom = model.geom("board").id
        self.eraser_geom = model.geom("eraser").id
        self.eraser_body = model.body("eraser").id
        self.ink_geoms = np.array([model.geom(f"ink{i}").id for i in range(len(self.cells))])
        self._force = np.zeros(6)

    def normal_force(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        total = 0.0
        for i in range(data.ncon):
            con = data.contact[i]
            if {con.geom1, con.geom2} == {self.board_geom, self.eraser_geom}:
                mujoco.mj_contactForce(model, data, i, self._force)
                total += self._force[0]
        return total

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.contact_force = self.normal_force(model, data) if data.ncon else 0.0
        if self.force_min <= self.contact_force <= self.force_max:
            R = data.xmat[self.eraser_body].reshape(3, 3)
            p = data.xpos[self.eraser_body]
            local = (self.cells - p[:2]) @ R[:2, :2]  # cell centres in the eraser's x, y (board is level)
            under = (np.abs(local[:, 0]) <= ERASER_HALF[0]) & (np.abs(local[:, 1]) <= ERASER_HALF[1])
            fresh = under & ~self.wiped
            if fresh.any():
                self.wiped |= fresh
                model.geom_rgba[self.ink_geoms[fresh]] = [0.97, 0.97, 0.97, 1]
                self._score()

    def _score(self) -> None:
        done = np.array([self.wiped[self.owner == k].mean() >= self.letter_done for k in range(len(self.letters))])
        self.outcome.metric = float(done.mean())
        if done.all():
            self.finish(True, "all letters erased")
