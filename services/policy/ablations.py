"""Serve-time ablations of the paper (Sec. 5.3), as pure functions on a backend's planned chunk.

A backend's `infer` returns a `shared.episode.PlannedChunk`; an ablation returns a new one with
the compliance channels (stiffness, displacement) replaced (the motion is never touched):

- ``none``: the policy's own k and d.
- ``no_virtual``: no virtual displacement ("Comp w/o virtual", Table 2): the predicted
  stiffness *in the predicted compliance frames*, but nothing presses on purpose. The frames
  are built from d's directions (`shared.compliance.compliance_frame`, first axis along d), so
  zeroing d would also throw away the predicted soft axis (it would fall on TCP x instead of
  the contact normal). Within the MotionChunk contract, with no controller change, d keeps
  its direction and gets a length of `NO_VIRTUAL_NORM` (1e-6 m, 1e-6 rad): well above the
  frame's `DIRECTION_EPS`, so the frame is the predicted one, and a spring of at most
  3000 N/m * 1e-6 m = 3 mN, i.e. no pressing. A step whose predicted d is (near) zero keeps 0.
- ``fixed_k``: k = (30, 30, 30, 500, 500, 500) Nm/rad, N/m throughout ("Fixed K", Table 3):
  the paper's values, the top of its stiffness heuristic (k_max of App. B) in every
  direction; d is kept as predicted. This is one reading of Table 3: with d kept, the spring
  along d is k_fixed |d|, so the pressing force scales by k_fixed / k_predicted on the contact
  axis (an erase label of 8 N at k = 350 N/m presses 11.4 N at 500 N/m). The other reading,
  which keeps the predicted force and fixes only the stiffness, is ``fixed_k_force``.
  The labels (App. B) keep k_max off the contact axis and k_low <= k_max along it, so this K is
  at least as stiff as every label in every direction: with d kept it presses at least as hard
  at any pose error and cannot lose a contact the predicted k keeps; it fails by pressing too
  hard.
- ``fixed_k_force``: k fixed as in ``fixed_k`` and d rescaled per space so that the spring
  along d keeps the predicted k_1 |d| (d' = d k_1 / k_fixed_1): the same pressing force, the
  stiffness of the fixed gains against any disturbance.
- ``position``: stiff position control, no compliance expert ("Comp w/o K & virtual",
  Table 2; what a kinematic VLA such as pi0 executes): d = 0 and k uniform at
  `POSITION_K` = (300, 300, 300, 3000, 3000, 3000). These are the FR3's Cartesian impedance
  upper limits (libfranka accepts up to 3000 N/m and 300 Nm/rad) and exactly the controller's
  `SafetyLimits.k_max`, so the safety layer passes them unclamped: the stiffest tracking this
  controller can give, 6x the heuristic's k_max translationally and 10x rotationally. With
  c = 2 sqrt(k) it stays stable at 1 kHz on the FR3 (checked in the eval tests' episodes).
  Stiffer gains would only be clipped to k_max by the safety layer.

numpy only: `compvla-policy serve --policy scripted` stays light.
"""

from __future__ import annotations

import numpy as np

from shared import limits
from shared.compliance import DIRECTION_EPS
from shared.episode import PlannedChunk

ABLATIONS = ("none", "no_virtual", "position", "fixed_k", "fixed_k_force")
FIXED_K = np.array(limits.FIXED_K)  # Nm/rad, N/m: the paper's Fixed K
POSITION_K = np.array(limits.POSITION_K)  # FR3 Cartesian impedance limits (= the safety layer's k_max)
NO_VIRTUAL_NORM = 1e3 * DIRECTION_EPS  # m, rad: |d| of `no_virtual`, a direction and no force


def check(name: str) -> str:
    """`name` when it is an ablation, else a ValueError listing the valid ones."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; valid ablations: {', '.join(ABLATIONS)}")
    return name


def _uniform(plan: PlannedChunk, k) -> np.ndarray:
    return np.tile(np.asarray(k, dtype=float), (plan.horizon, 1))


def none(plan: PlannedChunk) -> PlannedChunk:
    return plan


def _per_space(d: np.ndarray, scale) -> np.ndarray:
    """d (T, 6) with each 3-block b multiplied by scale(block, norms (T, 1))."""
    res = np.array(d, dtype=float)
    for block in (slice(0, 3), slice(3, 6)):
        norm = np.linalg.norm(res[:, block], axis=1, keepdims=True)
        res[:, block] *= scale(block, norm)
    return res


def no_virtual(plan: PlannedChunk) -> PlannedChunk:
    def to_direction(block, norm):
        # Directions kept, lengths NO_VIRTUAL_NORM; a (near) zero d has no direction: stays 0.
        return np.where(norm > NO_VIRTUAL_NORM, NO_VIRTUAL_NORM / np.maximum(norm, 1e-300), 0.0)

    return plan.replace(displacement=_per_space(plan.displacement, to_direction))


def fixed_k(plan: PlannedChunk) -> PlannedChunk:
    return plan.replace(stiffness=_uniform(plan, FIXED_K))


def fixed_k_force(plan: PlannedChunk) -> PlannedChunk:
    k = plan.stiffness
    # The spring along d is k_1 |d| (first compliance axis along d): keep it under the fixed k_1.
    d = _per_space(plan.displacement, lambda block, norm: k[:, block.start : block.start + 1] / FIXED_K[block.start])
    return plan.replace(stiffness=_uniform(plan, FIXED_K), displacement=d)


def position(plan: PlannedChunk) -> PlannedChunk:
    return plan.replace(stiffness=_uniform(plan, POSITION_K), displacement=np.zeros((plan.horizon, 6)))


_FUNCS = {
    "none": none,
    "no_virtual": no_virtual,
    "fixed_k": fixed_k,
    "fixed_k_force": fixed_k_force,
    "position": position,
}


def apply(name: str, plan: PlannedChunk) -> PlannedChunk:
    """`plan` under ablation `name` (a new chunk where it changes; `plan` is left as it is)."""
    return _FUNCS[check(name)](plan)
