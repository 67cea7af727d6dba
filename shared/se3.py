"""Lie-group toolkit for SO(3) and SE(3), named as in the paper and in Lynch & Park.

Conventions (../ARCHITECTURE.md): 6-vectors are rotation first, twist = (omega, v),
wrench = (torque, force). Poses are 4x4 homogeneous matrices here and position (3) +
unit quaternion (w, x, y, z) (4) on the wire (`pose_to_matrix`, `matrix_to_pose`).

Everything is a small closed form on plain floats: at this size generic numpy calls
(np.cross, np.linalg.*) cost more than the arithmetic, and the controller calls these at 1 kHz.
"""

from __future__ import annotations

import math

import numpy as np

# Below this angle the closed forms lose precision and Taylor series take over.
_SMALL_ANGLE = 1e-6
# Above pi - this, Log(R) recovers the axis from the symmetric part of R.
_NEAR_PI = 1e-3


def hat(w: np.ndarray) -> np.ndarray:
    """so(3) hat: the skew matrix with hat(w) @ x == w x x."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of `hat` (takes the skew part, so it is exact on skew input)."""
    return np.array([0.5 * (W[2, 1] - W[1, 2]), 0.5 * (W[0, 2] - W[2, 0]), 0.5 * (W[1, 0] - W[0, 1])])


def hat_se3(xi: np.ndarray) -> np.ndarray:
    """se(3) hat of a twist (omega, v): the 4x4 matrix [[hat(omega), v], [0, 0]]."""
    M = np.zeros((4, 4))
    M[:3, :3] = hat(xi[:3])
    M[:3, 3] = xi[3:6]
    return M


def vee_se3(M: np.ndarray) -> np.ndarray:
    """Inverse of `hat_se3`."""
    return np.concatenate([vee(M[:3, :3]), M[:3, 3]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross is ~15 us a call at this size)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _so3_coefficients(theta: float) -> tuple[float, float]:
    """A = sin(t)/t and B = (1 - cos(t))/t^2, with Taylor series near 0."""
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    return math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Exp: R^3 -> SO(3), Rodrigues' formula."""
    theta = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    A, B = _so3_coefficients(theta)
    W = hat(w)
    return np.eye(3) + A * W + B * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Log: SO(3) -> R^3 with |w| <= pi. Stable near the identity and near a half turn."""
    cos_theta = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    cos_theta = min(1.0, max(-1.0, cos_theta))
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    # atan2 of (sin, cos) keeps full precision at both ends, where acos(cos) loses half the digits.
    sin_theta = 0.5 * math.sqrt(float(skew @ skew))
    theta = math.atan2(sin_theta, cos_theta)
    if theta < _SMALL_ANGLE:
        # R ~ I + hat(w): w = vee(R - R^T) / 2 to first order, (1 + t^2/6) corrects the rest.
        return 0.5 * (1.0 + theta * theta / 6.0) * skew
    if math.pi - theta > _NEAR_PI:
        return (0.5 * theta / sin_theta) * skew
    # Near pi sin(theta) -> 0: the axis comes from R + R^T = 2 cos(t) I + 2 (1 - cos(t)) n n^T.
    # Take the column of n n^T with the largest diagonal, then fix its sign with the skew part.
    B = (R + R.T - 2.0 * cos_theta * np.eye(3)) / (2.0 * (1.0 - cos_theta))
    i = int(np.argmax(np.diag(B)))
    n = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    if float(n @ skew) < 0.0:
        n = -n
    return theta * n


def left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """J_l(w) = I + B hat(w) + C hat(w)^2, the V matrix of Exp on SE(3)."""
    theta = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    W = hat(w)
    if theta < _SMALL_ANGLE:
        B, C = 0.5 - theta * theta / 24.0, 1.0 / 6.0 - theta * theta / 120.0
    else:
        B = (1.0 - math.cos(theta)) / (theta * theta)
        C = (theta - math.sin(theta)) / (theta**3)
    return np.eye(3) + B * W + C * (W @ W)


def left_jacobian_inv_so3(w: np.ndarray) -> np.ndarray:
    """J_l(w)^-1 = I - hat(w)/2 + D hat(w)^2, with D = 1/t^2 - (1 + cos t) / (2 t sin t)."""
    theta = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    W = hat(w)
    if theta < _SMALL_ANGLE:
        D = 1.0 / 12.0 + theta * theta / 720.0
    else:
        D = 1.0 / (theta * theta) - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    return np.eye(3) - 0.5 * W + D * (W @ W)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Exp: R^6 -> SE(3) for a twist (omega, v)."""
    T = np.eye(4)
    T[:3, :3] = exp_so3(xi[:3])
    T[:3, 3] = left_jacobian_so3(xi[:3]) @ np.asarray(xi[3:6], dtype=float)
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """Log: SE(3) -> R^6, the twist (omega, v) with Exp(twist) == T and |omega| <= pi."""
    w = log_so3(T[:3, :3])
    v = left_jacobian_inv_so3(w) @ T[:3, 3]
    return np.concatenate([w, v])


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a homogeneous transform without a general matrix inverse."""
    Ti = np.eye(4)
    Rt = T[:3, :3].T
    Ti[:3, :3] = Rt
    Ti[:3, 3] = -Rt @ T[:3, 3]
    return Ti


def adjoint(T: np.ndarray) -> np.ndarray:
    """Ad_T for rotation-first twists: V_a = Ad_{T_ab} V_b, Ad = [[R, 0], [hat(p) R, R]]."""
    R = T[:3, :3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = hat(T[:3, 3]) @ R
    return Ad


# Ad applied to a twist without forming the 6x6 matrix: at 1 kHz building Ad_T costs more than
# the action itself, Ad_(R, p) V = (R w, p x R w + R v) for V = (w, v).
def adjoint_apply(R: np.ndarray, p: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Ad_T V for T = (R, p): a body twist at T's child frame, expressed in its parent frame."""
    RwRv = R @ V.reshape(2, 3).T  # columns R w, R v
    out = np.empty(6)
    out[:3] = RwRv[:, 0]
    out[3:] = RwRv[:, 1] + cross(p, RwRv[:, 0])
    return out


def adjoint_inv_apply(R: np.ndarray, p: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Ad_{T^-1} V for T = (R, p): (R^T w, R^T (v - p x w)), with no inverse formed."""
    w = V[:3]
    M = np.empty((3, 2))
    M[:, 0] = w
    M[:, 1] = V[3:] - cross(p, w)
    out = np.empty(6)
    out.reshape(2, 3).T[:] = R.T @ M
    return out


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix. The input is normalised first."""
    w, x, y, z = (float(c) for c in q[:4])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0 or not math.isfinite(n):
        raise ValueError(f"quaternion must be finite and non-zero, got {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= math.sqrt(float(q @ q))
    return -q if q[0] < 0.0 else q


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Wire pose (x, y, z, qw, qx, qy, qz) -> 4x4 homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(pose[3:7])
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform -> wire pose (x, y, z, qw, qx, qy, qz)."""
    return np.concatenate([T[:3, 3], rot_to_quat(T[:3, :3])])


def integrate_body_twists(T0: np.ndarray, twists: np.ndarray, dt: float) -> np.ndarray:
    """Poses reached by holding each body twist for dt: T_{i+1} = T_i Exp(V_i dt).

    Returns an (N, 4, 4) array whose entry i is the pose at the end of step i, i.e. at
    time (i + 1) dt after T0. A twist held constant traces a screw, so this is exact.
    """
    twists = np.asarray(twists, dtype=float)
    out = np.empty((len(twists), 4, 4))
    T = np.asarray(T0, dtype=float)
    for i, V in enumerate(twists):
        T = T @ exp_se3(V * dt)
        out[i] = T
    return out


def body_twist_between(T0: np.ndarray, T1: np.ndarray, dt: float) -> np.ndarray:
    """The constant body twist that moves T0 to T1 in dt (inverse of one integration step)."""
    return log_se3(inverse(T0) @ T1) / dt


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Geodesic (screw) interpolation T0 Exp(s Log(T0^-1 T1)), s in [0, 1].

    This is the path a constant body twist traces between two knots of an integrated
    trajectory, so interpolating the knots reproduces the integrated motion exactly.
    """
    return T0 @ exp_se3(s * log_se3(inverse(T0) @ T1))
