"""Compliance labels from the measured wrench: the paper's force-dependent heuristic (App. B).

Per space (rotational, translational): the contact axis is the direction of the filtered
torque or force; it gets k_low(|f|), a piecewise-linear fall from k_max to k_min between f_min
and f_max, and the two other axes of its compliance frame keep k_max. The virtual
displacement lies along the contact axis with magnitude |f| / k_low, so that the spring
k_low |d| reproduces the demonstrated force. k is diagonal in the compliance frame (first
axis along d, `shared.compliance.compliance_frame`); d is in the TCP frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared import limits


@dataclass(frozen=True)
class StiffnessRule:
    k_max: float
    k_min: float
    f_min: float
    f_max: float

    def __post_init__(self) -> None:
        if not (self.k_max >= self.k_min > 0 and self.f_max > self.f_min >= 0):
            raise ValueError(f"need k_max >= k_min > 0 and f_max > f_min >= 0, got {self}")

    def k_low(self, f: np.ndarray | float) -> np.ndarray:
        """k_low(|f|): k_max below f_min, k_min above f_max, linear between."""
        f = np.asarray(f, dtype=float)
        s = np.clip((f - self.f_min) / (self.f_max - self.f_min), 0.0, 1.0)
        return self.k_max - (self.k_max - self.k_min) * s


# The paper's parameters: (k_max, k_min, f_min, f_max).
TRANSLATIONAL = StiffnessRule(*limits.LABEL_RULE_P)  # N/m, N
ROTATIONAL = StiffnessRule(*limits.LABEL_RULE_R)  # Nm/rad, Nm


def compliance_labels(
    wrench: np.ndarray, rotational: StiffnessRule = ROTATIONAL, translational: StiffnessRule = TRANSLATIONAL
) -> tuple[np.ndarray, np.ndarray]:
    """(k, d), each (..., 6) rotation first, from TCP-frame wrenches (..., 6) = (torque, force).

    The wrench is the one the robot exerts on its environment, so d points into the contact.
    """
    wrench = np.asarray(wrench, dtype=float)
    k = np.empty(wrench.shape)
    d = np.zeros(wrench.shape)
    for block, rule in ((slice(0, 3), rotational), (slice(3, 6), translational)):
        f = wrench[..., block]
        mag = np.linalg.norm(f, axis=-1)
        k_low = rule.k_low(mag)
        k[..., block.start] = k_low
        k[..., block.start + 1 : block.stop] = rule.k_max
        d[..., block] = f / k_low[..., None]  # along f, |d| = |f| / k_low
    return k, d
