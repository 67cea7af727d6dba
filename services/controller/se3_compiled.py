"""The SE(3) maps of `shared.se3`, compiled with numba: the forms the controller's tick runs.

`shared.se3` keeps the readable numpy forms (the oracle the tests hold these to); these write
into caller-provided float64 arrays, so a chain of them in the tick builds no objects. Poses are
4x4 (or their top 3x4), twists (omega, v) rotation first, as in `shared.se3`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .numba_cache import entry
from .numba_cache import jit as _jit

# Below this angle the closed forms lose precision and Taylor series take over (as in shared.se3).
_SMALL_ANGLE = 1e-6
_NEAR_PI = 1e-3


@_jit
def _exp_coefficients(theta):
    """A = sin(t)/t, B = (1 - cos t)/t^2, C = (t - sin t)/t^3 (`se3._exp_coefficients`)."""
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    s = math.sin(theta)
    return s / theta, (1.0 - math.cos(theta)) / (theta * theta), (theta - s) / (theta**3)


@_jit
def _rodrigues(x, y, z, a, b, R):
    """R[:3, :3] = I + a hat(w) + b hat(w)^2 for w = (x, y, z) (`se3._rodrigues`)."""
    bx, by, bz = b * x, b * y, b * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    ax, ay, az = a * x, a * y, a * z
    R[0, 0], R[0, 1], R[0, 2] = 1.0 - by * y - bz * z, bxy - az, bxz + ay
    R[1, 0], R[1, 1], R[1, 2] = bxy + az, 1.0 - bx * x - bz * z, byz - ax
    R[2, 0], R[2, 1], R[2, 2] = bxz - ay, byz + ax, 1.0 - bx * x - by * y


@_jit
def exp_so3(x, y, z, R):
    """R = Exp(w) for w = (x, y, z), Rodrigues' formula (`se3.exp_so3`), into the 3x3 R."""
    a, b, _ = _exp_coefficients(math.sqrt(x * x + y * y + z * z))
    _rodrigues(x, y, z, a, b, R)


@_jit
def log_so3(G):
    """Log of the rotation in G's top-left 3x3 as three floats (`se3.log_so3`)."""
    r00, r01, r02 = G[0, 0], G[0, 1], G[0, 2]
    r10, r11, r12 = G[1, 0], G[1, 1], G[1, 2]
    r20, r21, r22 = G[2, 0], G[2, 1], G[2, 2]
    cos_theta = min(1.0, max(-1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    sx, sy, sz = r21 - r12, r02 - r20, r10 - r01
    sin_theta = 0.5 * math.sqrt(sx * sx + sy * sy + sz * sz)
    theta = math.atan2(sin_theta, cos_theta)
    if theta < _SMALL_ANGLE:
        f = 0.5 * (1.0 + theta * theta / 6.0)
        return f * sx, f * sy, f * sz
    if math.pi - theta > _NEAR_PI:
        f = 0.5 * theta / sin_theta
        return f * sx, f * sy, f * sz
    # Near pi: the axis from R + R^T = 2 cos(t) I + 2 (1 - cos(t)) n n^T, its sign from the skew part.
    den = 2.0 * (1.0 - cos_theta)
    B = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            B[i, j] = (G[i, j] + G[j, i] - (2.0 * cos_theta if i == j else 0.0)) / den
    i = 0
    for j in (1, 2):
        if B[j, j] > B[i, i]:
            i = j
    s = math.sqrt(max(B[i, i], 1e-300))
    n0, n1, n2 = B[0, i] / s, B[1, i] / s, B[2, i] / s
    if n0 * sx + n1 * sy + n2 * sz < 0.0:
        n0, n1, n2 = -n0, -n1, -n2
    return theta * n0, theta * n1, theta * n2


@_jit
def exp_se3(xi, s, M):
    """M (4x4) = Exp(s xi) for the twist xi = (w, v) scaled by s (`se3.exp_se3`):
    R = I + A W + B W^2, t = J_l v = v + B w x v + C w x (w x v)."""
    wx, wy, wz, vx, vy, vz = s * xi[0], s * xi[1], s * xi[2], s * xi[3], s * xi[4], s * xi[5]
    t2 = wx * wx + wy * wy + wz * wz
    a, b, c = _exp_coefficients(math.sqrt(t2))
    _rodrigues(wx, wy, wz, a, b, M)
    cx, cy, cz = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx  # w x v
    wv = wx * vx + wy * vy + wz * vz  # w x (w x v) = w (w.v) - v |w|^2
    M[0, 3] = vx + b * cx + c * (wx * wv - vx * t2)
    M[1, 3] = vy + b * cy + c * (wy * wv - vy * t2)
    M[2, 3] = vz + b * cz + c * (wz * wv - vz * t2)
    M[3, 0] = M[3, 1] = M[3, 2] = 0.0
    M[3, 3] = 1.0


@_jit
def _jinv_coefficient(theta):
    """D = 1/t^2 - (1 + cos t) / (2 t sin t) of J_l^-1, Taylor near 0 (`se3._jinv_coefficient`)."""
    if theta < _SMALL_ANGLE:
        return 1.0 / 12.0 + theta * theta / 720.0
    return 1.0 / (theta * theta) - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))


@_jit
def log_se3(M, xi):
    """xi (6) = Log(M) for the transform in M's top 3x4 (`se3.log_se3`): w = Log(R), v = J_l(w)^-1 p."""
    wx, wy, wz = log_so3(M)
    px, py, pz = M[0, 3], M[1, 3], M[2, 3]
    t2 = wx * wx + wy * wy + wz * wz
    D = _jinv_coefficient(math.sqrt(t2))
    cx, cy, cz = wy * pz - wz * py, wz * px - wx * pz, wx * py - wy * px  # w x p
    wp = wx * px + wy * py + wz * pz
    xi[0], xi[1], xi[2] = wx, wy, wz
    xi[3] = px - 0.5 * cx + D * (wx * wp - px * t2)
    xi[4] = py - 0.5 * cy + D * (wy * wp - py * t2)
    xi[5] = pz - 0.5 * cz + D * (wz * wp - pz * t2)


@_jit
def relative(A, B, E):
    """E (top 3x4) = A^-1 B = (R_a^T R_b, R_a^T (p_b - p_a)) (`se3.inverse(A) @ B`)."""
    dx, dy, dz = B[0, 3] - A[0, 3], B[1, 3] - A[1, 3], B[2, 3] - A[2, 3]
    for i in range(3):
        for j in range(3):
            E[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]
        E[i, 3] = A[0, i] * dx + A[1, i] * dy + A[2, i] * dz


@_jit
def compose(A, B, C):
    """C (4x4) = A B for transforms A, B (4x4): the rotation block times B's, plus A's translation."""
    for i in range(3):
        for j in range(4):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] + (A[i, 3] if j == 3 else 0.0)
    C[3, 0] = C[3, 1] = C[3, 2] = 0.0
    C[3, 3] = 1.0


_IN2 = numba.types.Array(numba.float64, 2, "A", readonly=True)
_IN1 = numba.types.Array(numba.float64, 1, "A", readonly=True)
_OUT2 = numba.types.Array(numba.float64, 2, "C")


@entry(numba.void(_IN2, _IN1, numba.float64, _OUT2, _OUT2))
def interpolate_pose(T0, xi, s, E, out):
    """out = T0 Exp(s xi) (`se3.interpolate_pose` with xi = Log(T0^-1 T1) given), E scratch 4x4:
    the teleop follower's hold, its Log taken once per target, sampled every tick."""
    exp_se3(xi, s, E)
    compose(T0, E, out)


@_jit
def adjoint_inv_apply(M, V, out):
    """out = Ad_{M^-1} V = (R^T w, R^T (v - p x w)) for M = (R, p) (`se3.adjoint_inv_apply`)."""
    px, py, pz = M[0, 3], M[1, 3], M[2, 3]
    wx, wy, wz, vx, vy, vz = V[0], V[1], V[2], V[3], V[4], V[5]
    ux, uy, uz = vx - (py * wz - pz * wy), vy - (pz * wx - px * wz), vz - (px * wy - py * wx)
    for j in range(3):
        out[j] = M[0, j] * wx + M[1, j] * wy + M[2, j] * wz
        out[3 + j] = M[0, j] * ux + M[1, j] * uy + M[2, j] * uz
