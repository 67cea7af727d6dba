"""Serve-time ablations of the paper (Sec. 5.3), as pure functions on a backend's chunk arrays.

A backend's `infer` returns a dict with ``start`` (4x4), ``twists`` (T, 6), ``gripper`` (T,),
``stiffness`` (T, 6), ``displacement`` (T, 6) and ``dt``; an ablation returns a new dict of
the same shape with the compliance channels replaced (the motion is never touched):

- ``none``: the policy's own k and d.
- ``no_virtual``: d = 0 ("Comp w/o virtual", Table 2): the predicted stiffness, but no
  virtual displacement, so nothing presses on purpose.
- ``fixed_k``: k = (30, 30, 30, 500, 500, 500) Nm/rad, N/m throughout ("Fixed K", Table 3):
  the paper's values, the top of its stiffness heuristic (k_max of App. B) in every
  direction; d is kept.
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

from typing import Any

import numpy as np

from shared import limits

ABLATIONS = ("none", "no_virtual", "position", "fixed_k")
FIXED_K = np.array(limits.FIXED_K)  # Nm/rad, N/m: the paper's Fixed K
POSITION_K = np.array(limits.POSITION_K)  # FR3 Cartesian impedance limits (= the safety layer's k_max)


def check(name: str) -> str:
    """`name` when it is an ablation, else a ValueError listing the valid ones."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; valid ablations: {', '.join(ABLATIONS)}")
    return name


def _with(out: dict[str, Any], *, stiffness=None, zero_displacement: bool = False) -> dict[str, Any]:
    res = dict(out)
    horizon = len(np.asarray(out["twists"]))
    if stiffness is not None:
        res["stiffness"] = np.tile(np.asarray(stiffness, dtype=float), (horizon, 1))
    if zero_displacement:
        res["displacement"] = np.zeros((horizon, 6))
    return res


def none(out: dict[str, Any]) -> dict[str, Any]:
    return dict(out)


def no_virtual(out: dict[str, Any]) -> dict[str, Any]:
    return _with(out, zero_displacement=True)


def fixed_k(out: dict[str, Any]) -> dict[str, Any]:
    return _with(out, stiffness=FIXED_K)


def position(out: dict[str, Any]) -> dict[str, Any]:
    return _with(out, stiffness=POSITION_K, zero_displacement=True)


_FUNCS = {"none": none, "no_virtual": no_virtual, "fixed_k": fixed_k, "position": position}


def apply(name: str, out: dict[str, Any]) -> dict[str, Any]:
    """The chunk arrays `out` under ablation `name` (a new dict; `out` is left as it is)."""
    return _FUNCS[check(name)](out)
