"""What every task provides to the sim."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

from shared.fr3 import GRIPPER_MAX_M

# The FR3 hand's home orientation: TCP z pointing down, hand x along the base y axis.
TCP_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class SceneShiftError(ValueError):
    """A `Task.shift` that names no declared parameter or lands outside the admissible range."""


@dataclass
class Outcome:
    state: str = "running"  # running | succeeded | failed
    metric: float = 0.0
    reason: str = ""


# What a perception system gets wrong about the scene (…/scene/objects, `SimEnv.scene`): a
# constant error per episode, as a camera calibration error is, on every visible object alike:
# up to PERCEPTION_POS_M per base axis and PERCEPTION_ROT_DEG about each base axis (uniform).
PERCEPTION_POS_M = 0.003
PERCEPTION_ROT_DEG = 1.0


class Task(ABC):
    name: str = ""
    instruction: str = ""
    time_limit_s: float = 60.0
    # Geoms a camera (and an operator) sees, reported on …/scene/objects: poses and sizes only.
    visible: tuple[str, ...] = ()
    # The declared randomisation: parameter -> (low, high), each drawn uniformly per seed, in
    # this order, into `params` (SI units, angles in rad). `uncertain` names those a policy
    # knows only through its sensing (cameras, felt contact): what `SimEnv(perturb=...)` (and
    # `compvla eval --perturb`) re-draws inside the same bounds while the rest of the scene
    # (and the arm's start) stays the seed's.
    randomisation: dict[str, tuple[float, float]] = {}
    uncertain: tuple[str, ...] = ()

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.outcome = Outcome()
        self.params = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in self.randomisation.items()}

    def perturb(self, rng: np.random.Generator) -> dict[str, tuple[float, float]]:
        """Re-draw the uncertain parameters inside their declared bounds (before `build`);
        returns name -> (seed's value, perturbed value)."""
        changed = {}
        for name in self.uncertain:
            lo, hi = self.randomisation[name]
            old, self.params[name] = self.params[name], float(rng.uniform(lo, hi))
            changed[name] = (old, self.params[name])
        self.derive()
        return changed

    @classmethod
    def shift_range(cls, name: str) -> tuple[float, float]:
        """Where `shift` may take parameter `name`: its declared bounds widened by their width."""
        lo, hi = cls.randomisation[name]
        return lo - (hi - lo), hi + (hi - lo)

    def shift(self, deltas: dict[str, float]) -> dict[str, tuple[float, float]]:
        """Displace declared parameters by fixed amounts from the seed's values (before `build`):
        a sweep's deterministic `perturb`. A shifted value may leave the declared bounds by at most
        their width on either side (a sensitivity study looks past the declared uncertainty; a
        box of negative length is no scene); returns name -> (seed's value, shifted value)."""
        changed = {}
        for name, delta in deltas.items():
            if name not in self.randomisation:
                raise SceneShiftError(
                    f"{self.name} has no parameter {name!r}; its declared parameters: {', '.join(self.randomisation)}"
                )
            lo, hi = self.randomisation[name]
            old, new = self.params[name], self.params[name] + float(delta)
            low, high = self.shift_range(name)
            if not (math.isfinite(new) and low - 1e-12 <= new <= high + 1e-12):
                raise SceneShiftError(
                    f"{self.name} {name}: {old:g} shifted by {delta:g} is {new:g}, outside the admissible "
                    f"[{low:g}, {high:g}] (the declared [{lo:g}, {hi:g}] widened by its width)"
                )
            changed[name] = (old, new)
        for name, (_, new) in changed.items():
            self.params[name] = new
        self.derive()
        return changed

    def derive(self) -> None:  # noqa: B027 (optional hook)
        """Recompute what follows from `params` (called after `perturb`)."""

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's (seed-randomised) objects to the scene."""

    @abstractmethod
    def start_tcp_pose(self) -> np.ndarray:
        """Where the arm starts: a 4x4 TCP pose in the base frame."""

    def start_gripper_width(self) -> float:
        return GRIPPER_MAX_M

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:  # noqa: B027 (optional hook)
        """Look up ids after compilation and set initial object states."""

    @abstractmethod
    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Update the metric after one physics step; set `outcome` when the episode is decided."""

    def finish(self, succeeded: bool, reason: str = "") -> None:
        if self.outcome.state == "running":
            self.outcome.state = "succeeded" if succeeded else "failed"
            self.outcome.reason = reason


def contact_normal_force(
    model: mujoco.MjModel, data: mujoco.MjData, geom: int, other: int | None, buf: np.ndarray
) -> float:
    """Total normal force of the contacts between `geom` and `other` (any geom when None), in
    contact order; `buf` a (6,) scratch. The contacts are matched as one array, not one Python
    object each: a task reads this every physics step."""
    if data.ncon == 0:
        return 0.0
    g = data.contact.geom
    hit = (
        (g == geom).any(axis=1)
        if other is None
        else ((g[:, 0] == geom) & (g[:, 1] == other)) | ((g[:, 1] == geom) & (g[:, 0] == other))
    )
    total = 0.0
    for i in np.flatnonzero(hit).tolist():
        mujoco.mj_contactForce(model, data, i, buf)
        total += buf[0]
    return total
