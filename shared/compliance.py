"""Compliance frames and the stiffness / damping matrices of the paper (Sec. 4.1, App. A.2).

One place for these formulas: the controller builds K and C from a chunk's (k, d), and the
recorder's label extraction builds the same frames from the measured wrench direction.
"""

from __future__ import annotations

import math

import numpy as np

# A direction shorter than this carries no axis: the compliance frame is the TCP frame itself.
DIRECTION_EPS = 1e-9


def _frame_rows(x: float, y: float, z: float, eps: float = DIRECTION_EPS) -> list[list[float]]:
    """`compliance_frame` of the direction (x, y, z), as rows of floats."""
    n = math.sqrt(x * x + y * y + z * z)
    if n < eps:
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    x, y, z = x / n, y / n, z / n
    s2 = y * y + z * z  # = (1 - x)(1 + x), accurate where 1 + x is not
    if x < 0.0 and s2 < 1e-24:
        return [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
    # a = e1 x n = (0, -z, y); hat(a)^2 / (1 + c) written out.
    f = 1.0 / (1.0 + x) if x > 0.0 else (1.0 - x) / s2
    return [
        [x, -y, -z],
        [y, 1.0 - y * y * f, -y * z * f],
        [z, -y * z * f, 1.0 - z * z * f],
    ]


def compliance_frame(direction: np.ndarray, eps: float = DIRECTION_EPS) -> np.ndarray:
    """Rotation R~ (compliance frame in the TCP frame) whose first axis is along `direction`.

    The remaining freedom, a spin about that axis, is fixed by taking the rotation closest to
    the TCP frame: the shortest geodesic that turns e1 onto n, about the axis e1 x n by the
    angle between them. With e1 x n = a and e1 . n = c, Rodrigues gives
    R~ = I + hat(a) + hat(a)^2 / (1 + c). Opposite to e1 every half turn about an axis normal
    to e1 is equally close; the one about the TCP z axis is taken. A (near) zero direction
    gives the identity.
    """
    return np.array(_frame_rows(float(direction[0]), float(direction[1]), float(direction[2]), eps))


def in_frame(R: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """R diag(diagonal) R^T: a diagonal gain given in frame R, expressed in the parent frame."""
    return (R * np.asarray(diagonal, dtype=float)) @ R.T


def _in_frame_rows(R: list[list[float]], a: float, b: float, c: float) -> tuple[tuple[float, ...], ...]:
    """R diag(a, b, c) R^T on rows of floats: entry (i, j) = a R_i0 R_j0 + b R_i1 R_j1 + c R_i2 R_j2."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    m01 = a * r00 * r10 + b * r01 * r11 + c * r02 * r12
    m02 = a * r00 * r20 + b * r01 * r21 + c * r02 * r22
    m12 = a * r10 * r20 + b * r11 * r21 + c * r12 * r22
    return (
        (a * r00 * r00 + b * r01 * r01 + c * r02 * r02, m01, m02),
        (m01, a * r10 * r10 + b * r11 * r11 + c * r12 * r12, m12),
        (m02, m12, a * r20 * r20 + b * r21 * r21 + c * r22 * r22),
    )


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
        R = _frame_rows(float(d[i]), float(d[i + 1]), float(d[i + 2]))
        L = Lambda[i : i + 3, i : i + 3].tolist()
        for j in range(3):
            a0, a1, a2 = R[0][j], R[1][j], R[2][j]
            m = (
                a0 * (L[0][0] * a0 + L[0][1] * a1 + L[0][2] * a2)
                + a1 * (L[1][0] * a0 + L[1][1] * a1 + L[1][2] * a2)
                + a2 * (L[2][0] * a0 + L[2][1] * a1 + L[2][2] * a2)
            )
            c.append(2.0 * xi * math.sqrt(k[i + j] * max(m, 0.0)))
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
    R_rot, R_pos = _frame_rows(*d[0:3]), _frame_rows(*d[3:6])
    flat = []  # K's 36 entries, then C's, row by row: one array built at the end
    for g in (k, c):
        (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = _in_frame_rows(R_rot, *g[0:3])
        (b0, b1, b2), (b3, b4, b5), (b6, b7, b8) = _in_frame_rows(R_pos, *g[3:6])
        flat += (a0, a1, a2, 0.0, 0.0, 0.0, a3, a4, a5, 0.0, 0.0, 0.0, a6, a7, a8, 0.0, 0.0, 0.0)
        flat += (0.0, 0.0, 0.0, b0, b1, b2, 0.0, 0.0, 0.0, b3, b4, b5, 0.0, 0.0, 0.0, b6, b7, b8)
    KC = np.array(flat).reshape(2, 6, 6)
    return KC[0], KC[1]


def _block_apply(R: list[list[float]], k: list[float], c: list[float], x: list[float], v: list[float], i: int):
    """R (k . (R^T x) + c . (R^T v)) on the 3-block starting at i: R diag(k) R^T x + R diag(c) R^T v."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    x0, x1, x2, v0, v1, v2 = x[i], x[i + 1], x[i + 2], v[i], v[i + 1], v[i + 2]
    f0 = k[i] * (r00 * x0 + r10 * x1 + r20 * x2) + c[i] * (r00 * v0 + r10 * v1 + r20 * v2)
    f1 = k[i + 1] * (r01 * x0 + r11 * x1 + r21 * x2) + c[i + 1] * (r01 * v0 + r11 * v1 + r21 * v2)
    f2 = k[i + 2] * (r02 * x0 + r12 * x1 + r22 * x2) + c[i + 2] * (r02 * v0 + r12 * v1 + r22 * v2)
    return r00 * f0 + r01 * f1 + r02 * f2, r10 * f0 + r11 * f1 + r12 * f2, r20 * f0 + r21 * f1 + r22 * f2


def stiffness_damping_apply(k, d, x, v, c=None) -> list[float]:
    """K x + C v (6 floats) for the K, C of `stiffness_and_damping(k, d)`, without forming them.

    The controller's per-tick form: k and d change every tick, and applying the gains in the
    compliance frames (R~^T, scale, R~) costs a third of building the two 6x6 matrices.
    Arguments are 6-sequences of floats (lists are fastest); `c` the damping coefficients in the
    compliance frames (`damping_coefficients`), by default the unit-mass form 2 sqrt(k).
    """
    if min(k) < 0.0:
        raise ValueError(f"stiffness must be non-negative, got {list(k)}")
    if c is None:
        c = [2.0 * math.sqrt(g) for g in k]
    return [
        *_block_apply(_frame_rows(d[0], d[1], d[2]), k, c, x, v, 0),
        *_block_apply(_frame_rows(d[3], d[4], d[5]), k, c, x, v, 3),
    ]


def spring_energy(k, d, x) -> float:
    """The spring's potential 1/2 x^T K x (J) for the pose error x and the K of (k, d)."""
    Kx = stiffness_damping_apply(k, d, x, _ZERO6, _ZERO6)
    return 0.5 * sum(a * b for a, b in zip(Kx, x, strict=True))


_ZERO6 = (0.0,) * 6
