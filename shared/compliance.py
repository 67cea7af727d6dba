"""Compliance frames and the stiffness / damping matrices of the paper (Sec. 4.1, App. A.2).

One place for these formulas: the controller builds K and C from a chunk's (k, d), and the
recorder's label extraction builds the same frames from the measured wrench direction.
"""

from __future__ import annotations

import math

import numpy as np

# A direction shorter than this carries no axis: the compliance frame is the TCP frame itself.
DIRECTION_EPS = 1e-9


def compliance_frame(direction: np.ndarray, eps: float = DIRECTION_EPS) -> np.ndarray:
    """Rotation R~ (compliance frame in the TCP frame) whose first axis is along `direction`.

    The remaining freedom, a spin about that axis, is fixed by taking the rotation closest to
    the TCP frame: the shortest geodesic that turns e1 onto n, about the axis e1 x n by the
    angle between them. With e1 x n = a and e1 . n = c, Rodrigues gives
    R~ = I + hat(a) + hat(a)^2 / (1 + c). Opposite to e1 every half turn about an axis normal
    to e1 is equally close; the one about the TCP z axis is taken. A (near) zero direction
    gives the identity.
    """
    x, y, z = float(direction[0]), float(direction[1]), float(direction[2])
    n = math.sqrt(x * x + y * y + z * z)
    if n < eps:
        return np.eye(3)
    x, y, z = x / n, y / n, z / n
    s2 = y * y + z * z  # = (1 - x)(1 + x), accurate where 1 + x is not
    if x < 0.0 and s2 < 1e-24:
        return np.diag([-1.0, -1.0, 1.0])
    # a = e1 x n = (0, -z, y); hat(a)^2 / (1 + c) written out.
    f = 1.0 / (1.0 + x) if x > 0.0 else (1.0 - x) / s2
    return np.array(
        [
            [x, -y, -z],
            [y, 1.0 - y * y * f, -y * z * f],
            [z, -y * z * f, 1.0 - z * z * f],
        ]
    )


def in_frame(R: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """R diag(diagonal) R^T: a diagonal gain given in frame R, expressed in the parent frame."""
    return (R * np.asarray(diagonal, dtype=float)) @ R.T


def stiffness_and_damping(k: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K and C (6x6, TCP frame) from the diagonal stiffness k = (k_R, k_p) and displacement d.

    The rotational and translational compliance frames are aligned with d_R and d_p. Damping
    follows the paper, c_i = 2 sqrt(k_i), in the same frames.
    """
    k = np.asarray(k, dtype=float)
    if np.any(k < 0.0):
        raise ValueError(f"stiffness must be non-negative, got {k.tolist()}")
    c = 2.0 * np.sqrt(k)
    K = np.zeros((6, 6))
    C = np.zeros((6, 6))
    for block in (slice(0, 3), slice(3, 6)):
        R = compliance_frame(d[block])
        K[block, block] = in_frame(R, k[block])
        C[block, block] = in_frame(R, c[block])
    return K, C
