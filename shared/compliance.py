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
    return np.array([[x, -y, -z], [y, 1.0 - y * y * f, -y * z * f], [z, -y * z * f, 1.0 - z * z * f]])


def in_frame(R: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """R diag(diagonal) R^T: a diagonal gain given in frame R, expressed in the parent frame."""
    return (R * np.asarray(diagonal, dtype=float)) @ R.T


DAMPING_FORMS = ("critical", "unit-mass")


def damping_coefficients(k, d, Lambda=None, xi: float = 1.0) -> list[float]:
    """The diagonal damping c (6 floats) in the compliance frames of (k, d).

    - `Lambda` None: App. A.2's form, c_i = 2 sqrt(k_i) ("unit-mass"): critical only for a unit
      mass. On the FR3 the operational-space inertia is 5-14 kg translationally, so this leaves
      the arm underdamped (ratios 0.27-0.42 at its home pose).
    - `Lambda` (6x6 operational-space inertia in the TCP frame, rotation first): Sec. 3's
      D = 2 xi sqrt(Lambda K), per compliance axis a_i: c_i = 2 xi sqrt(k_i m_i) with
      m_i = a_i^T Lambda a_i, the inertia the arm shows along that axis ("critical" for xi = 1).
      The mass along a_i with the other directions held is a_i^T Lambda a_i; with them free it is
      1 / (a_i^T Lambda^-1 a_i), smaller. Taking the larger errs towards overdamping, so a step
      response does not overshoot whichever way the other axes are loaded.
    """
    if Lambda is None:
        return [2.0 * math.sqrt(v) for v in k]  # NaN stays NaN, as np.sqrt would give
    c = []
    for i in (0, 3):
        R = compliance_frame(d[i : i + 3])
        m = np.diag(R.T @ np.asarray(Lambda)[i : i + 3, i : i + 3] @ R).tolist()  # a_j^T Lambda a_j
        c += [2.0 * xi * math.sqrt(k[i + j] * max(m[j], 0.0)) for j in range(3)]
    return c


def stiffness_and_damping(k: np.ndarray, d: np.ndarray, Lambda=None, xi: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """K and C (6x6, TCP frame) from the diagonal stiffness k = (k_R, k_p) and displacement d.

    The rotational and translational compliance frames are aligned with d_R and d_p. Damping is
    `damping_coefficients` (the paper's c_i = 2 sqrt(k_i) without `Lambda`) in the same frames.
    """
    k = np.asarray(k, dtype=float).tolist()
    if any(v < 0.0 for v in k):
        raise ValueError(f"stiffness must be non-negative, got {k}")
    d = np.asarray(d, dtype=float).tolist()
    c = damping_coefficients(k, d, Lambda, xi)
    K, C = np.zeros((6, 6)), np.zeros((6, 6))
    for i in (0, 3):
        R = compliance_frame(d[i : i + 3])
        K[i : i + 3, i : i + 3] = in_frame(R, k[i : i + 3])
        C[i : i + 3, i : i + 3] = in_frame(R, c[i : i + 3])
    return K, C


def stiffness_damping_apply(k, d, x, v, c=None) -> np.ndarray:
    """K x + C v (6,) for the K, C of `stiffness_and_damping(k, d)`, without forming them: per
    space R~ (k . (R~^T x) + c . (R~^T v)).

    The law's per-tick form: k and d change every tick. `c` the damping coefficients in the
    compliance frames (`damping_coefficients`), by default the unit-mass form 2 sqrt(k).
    """
    if min(k) < 0.0:
        raise ValueError(f"stiffness must be non-negative, got {list(k)}")
    k, d, x, v = (np.asarray(a, dtype=float) for a in (k, d, x, v))
    c = 2.0 * np.sqrt(k) if c is None else np.asarray(c, dtype=float)
    out = np.empty(6)
    for i in (0, 3):
        R, b = compliance_frame(d[i : i + 3]), slice(i, i + 3)
        out[b] = R @ (k[b] * (R.T @ x[b]) + c[b] * (R.T @ v[b]))
    return out


def spring_energy(k, d, x) -> float:
    """The spring's potential 1/2 x^T K x (J) for the pose error x and the K of (k, d)."""
    return 0.5 * float(stiffness_damping_apply(k, d, x, _ZERO6, _ZERO6) @ np.asarray(x, dtype=float))


_ZERO6 = np.zeros(6)
