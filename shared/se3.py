"""Lie-group toolkit for SO(3) and SE(3), named as in the paper and in Lynch & Park.

Conventions (docs/architecture.md): 6-vectors are rotation first, twist = (omega, v),
wrench = (torque, force). Poses are 4x4 homogeneous matrices here and position (3) +
unit quaternion (w, x, y, z) (4) on the wire (`pose_to_matrix`, `matrix_to_pose`).

Everything is a small closed form on plain floats: at this size generic numpy calls
(np.cross, np.linalg.*) cost more than the arithmetic. These are the readable forms and the
oracle of the compiled ones the controller's 1 kHz tick runs
(`services/controller/se3_compiled.py`, tested against these).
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
    ax, ay, az = _vals(a)[:3]
    bx, by, bz = _vals(b)[:3]
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def _vals(a) -> list:
    """The entries of a short vector as Python floats (ndarray.tolist is the cheapest way out)."""
    if isinstance(a, np.ndarray):
        return a.reshape(-1).tolist()
    return [float(v) for v in a]


def _so3_coefficients(theta: float) -> tuple[float, float]:
    """A = sin(t)/t and B = (1 - cos(t))/t^2, with Taylor series near 0."""
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    return math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)


def _exp_coefficients(theta: float) -> tuple[float, float, float]:
    """A = sin(t)/t, B = (1 - cos t)/t^2, C = (t - sin t)/t^3 (Exp and its left Jacobian), Taylor near 0."""
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    s = math.sin(theta)
    return s / theta, (1.0 - math.cos(theta)) / (theta * theta), (theta - s) / (theta**3)


def _rodrigues(x: float, y: float, z: float, a: float, b: float) -> np.ndarray:
    """I + a hat(w) + b hat(w)^2 for w = (x, y, z), with hat(w)^2 = w w^T - |w|^2 I written out."""
    bx, by, bz = b * x, b * y, b * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    ax, ay, az = a * x, a * y, a * z
    return np.array(
        [
            [1.0 - by * y - bz * z, bxy - az, bxz + ay],
            [bxy + az, 1.0 - bx * x - bz * z, byz - ax],
            [bxz - ay, byz + ax, 1.0 - bx * x - by * y],
        ]
    )


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Exp: R^3 -> SO(3), Rodrigues' formula."""
    x, y, z = _vals(w)[:3]
    A, B = _so3_coefficients(math.sqrt(x * x + y * y + z * z))
    return _rodrigues(x, y, z, A, B)


def _entries(M) -> list:
    """M's entries as nested lists of Python floats (ndarray.tolist is the cheapest way out)."""
    return np.asarray(M, dtype=float).tolist()


def log_so3(R: np.ndarray) -> np.ndarray:
    """Log: SO(3) -> R^3 with |w| <= pi. Stable near the identity and near a half turn.

    R may be a transform: only its top-left 3x3 is read."""
    E = _entries(R)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = E[0][:3], E[1][:3], E[2][:3]
    cos_theta = 0.5 * (r00 + r11 + r22 - 1.0)
    cos_theta = min(1.0, max(-1.0, cos_theta))
    sx, sy, sz = r21 - r12, r02 - r20, r10 - r01
    # atan2 of (sin, cos) keeps full precision at both ends, where acos(cos) loses half the digits.
    sin_theta = 0.5 * math.sqrt(sx * sx + sy * sy + sz * sz)
    theta = math.atan2(sin_theta, cos_theta)
    if theta < _SMALL_ANGLE:
        # R ~ I + hat(w): w = vee(R - R^T) / 2 to first order, (1 + t^2/6) corrects the rest.
        f = 0.5 * (1.0 + theta * theta / 6.0)
        return np.array([f * sx, f * sy, f * sz])
    if math.pi - theta > _NEAR_PI:
        f = 0.5 * theta / sin_theta
        return np.array([f * sx, f * sy, f * sz])
    # Near pi sin(theta) -> 0: the axis comes from R + R^T = 2 cos(t) I + 2 (1 - cos(t)) n n^T.
    # Take the column of n n^T with the largest diagonal, then fix its sign with the skew part.
    M = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
    B = (M + M.T - 2.0 * cos_theta * np.eye(3)) / (2.0 * (1.0 - cos_theta))
    i = int(np.argmax(np.diag(B)))
    n = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    if float(n[0] * sx + n[1] * sy + n[2] * sz) < 0.0:
        n = -n
    return theta * n


def left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """J_l(w) = I + B hat(w) + C hat(w)^2, the V matrix of Exp on SE(3)."""
    x, y, z = _vals(w)[:3]
    _, B, C = _exp_coefficients(math.sqrt(x * x + y * y + z * z))
    return _rodrigues(x, y, z, B, C)


def _jinv_coefficient(theta: float) -> float:
    """D = 1/t^2 - (1 + cos t) / (2 t sin t) of J_l^-1, Taylor near 0."""
    if theta < _SMALL_ANGLE:
        return 1.0 / 12.0 + theta * theta / 720.0
    return 1.0 / (theta * theta) - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))


def left_jacobian_inv_so3(w: np.ndarray) -> np.ndarray:
    """J_l(w)^-1 = I - hat(w)/2 + D hat(w)^2, with D = 1/t^2 - (1 + cos t) / (2 t sin t)."""
    x, y, z = _vals(w)[:3]
    return _rodrigues(x, y, z, -0.5, _jinv_coefficient(math.sqrt(x * x + y * y + z * z)))


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Exp: R^6 -> SE(3) for a twist (omega, v): R = Exp(w), t = J_l(w) v."""
    xi = np.asarray(xi, dtype=float)
    T = np.eye(4)
    T[:3, :3] = exp_so3(xi[:3])
    T[:3, 3] = left_jacobian_so3(xi[:3]) @ xi[3:6]
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """Log: SE(3) -> R^6, the twist (omega, v) with Exp(twist) == T and |omega| <= pi: w = Log(R),
    v = J_l(w)^-1 p."""
    T = np.asarray(T, dtype=float)
    w = log_so3(T)
    return np.concatenate([w, left_jacobian_inv_so3(w) @ T[:3, 3]])


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a homogeneous transform without a general matrix inverse."""
    (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz) = _entries(T)[:3]
    return np.array(
        [
            [r00, r10, r20, -(r00 * px + r10 * py + r20 * pz)],
            [r01, r11, r21, -(r01 * px + r11 * py + r21 * pz)],
            [r02, r12, r22, -(r02 * px + r12 * py + r22 * pz)],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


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
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (row[:3] for row in _entries(R)[:3])
    px, py, pz = _vals(p)[:3]
    wx, wy, wz, vx, vy, vz = _vals(V)[:6]
    ax, ay, az = r00 * wx + r01 * wy + r02 * wz, r10 * wx + r11 * wy + r12 * wz, r20 * wx + r21 * wy + r22 * wz
    return np.array(
        [
            ax,
            ay,
            az,
            r00 * vx + r01 * vy + r02 * vz + py * az - pz * ay,
            r10 * vx + r11 * vy + r12 * vz + pz * ax - px * az,
            r20 * vx + r21 * vy + r22 * vz + px * ay - py * ax,
        ]
    )


def adjoint_inv_apply(R: np.ndarray, p: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Ad_{T^-1} V for T = (R, p): (R^T w, R^T (v - p x w)), with no inverse formed."""
    R = np.asarray(R, dtype=float)[:3, :3]
    w, v = np.asarray(V, dtype=float)[:3], np.asarray(V, dtype=float)[3:6]
    return np.concatenate([R.T @ w, R.T @ (v - cross(p, w))])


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


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """(N, 7) wire poses -> (N, 4, 4) transforms in one vectorised pass (a chunk's 26 knots)."""
    poses = np.asarray(poses, dtype=float)
    q = poses[:, 3:7] / np.linalg.norm(poses[:, 3:7], axis=1, keepdims=True)
    w, x, y, z = q.T
    out = np.zeros((len(poses), 4, 4))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - w * z)
    out[:, 0, 2] = 2 * (x * z + w * y)
    out[:, 1, 0] = 2 * (x * y + w * z)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - w * x)
    out[:, 2, 0] = 2 * (x * z - w * y)
    out[:, 2, 1] = 2 * (y * z + w * x)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    out[:, :3, 3] = poses[:, :3]
    out[:, 3, 3] = 1.0
    return out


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
    T0 = np.asarray(T0, dtype=float)
    return T0 @ exp_se3(float(s) * log_se3(inverse(T0) @ T1))
