"""What every task provides to the sim."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

# The FR3 hand's home orientation: TCP z pointing down, hand x along the base y axis.
TCP_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass
class Outcome:
    state: str = "running"  # running | succeeded | failed
    metric: float = 0.0
    reason: str = ""


class Task(ABC):
    name: str = ""
    instruction: str = ""
    time_limit_s: float = 60.0
    # Geoms a camera (and an operator) sees, reported on …/scene/objects: poses and sizes only.
    visible: tuple[str, ...] = ()

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.outcome = Outcome()

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's (seed-randomised) objects to the scene."""

    @abstractmethod
    def start_tcp_pose(self) -> np.ndarray:
        """Where the arm starts: a 4x4 TCP pose in the base frame."""

    def start_gripper_width(self) -> float:
        return 0.08

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:  # noqa: B027 (optional hook)
        """Look up ids after compilation and set initial object states."""

    @abstractmethod
    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Update the metric after one physics step; set `outcome` when the episode is decided."""

    def finish(self, succeeded: bool, reason: str = "") -> None:
        if self.outcome.state == "running":
            self.outcome.state = "succeeded" if succeeded else "failed"
            self.outcome.reason = reason
