"""The GIC law of `gic.py`, compiled with numba: what the 1 kHz loop runs.

Each function here has the name of its readable form in `gic.py`, `shared.compliance` or
`shared.se3` and computes the same map on float64 arrays (6-vectors rotation first, TCP frame);
the numpy forms are the oracle the tests hold these to (1e-9 Nm on recorded episodes). At 3x3
and 6-vectors an interpreted call costs more than its arithmetic, so the tick is one call into
`gic_tick`, which writes every output into one buffer.

The entry points carry explicit signatures (any array layout): they are compiled, or loaded
from numba's on-disk cache, when this module is imported, never at a service's first tick.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .numba_cache import entry
from .numba_cache import jit as _jit
from .se3_compiled import exp_so3, log_so3, relative

DIRECTION_EPS = 1e-9  # shared.compliance.DIRECTION_EPS

# Layout of `gic_tick`'s output buffer: the offsets of tau (7), F (6), X_e (6), V_e (6), c (6),
# tau_task (7), tau_null (7) and Lambda (36, row-major).
O_TAU, O_F, O_X_E, O_V_E, O_C, O_TAU_TASK, O_TAU_NULL, O_LAMBDA, OUT_SIZE = 0, 7, 13, 19, 25, 31, 38, 45, 81
# `params`, fixed per controller: error bound, force bound, damping form and the posture gains.
(P_HAS_ERROR_BOUND, P_POS_MAX, P_ROT_MAX, P_HAS_FORCE_BOUND, P_MOMENT_MAX, P_FORCE_MAX, P_CRITICAL, P_XI) = range(8)
(P_SINGULAR_DAMPING, P_POSTURE_K, P_POSTURE_D, P_TWIST_FILTER_S) = range(8, 12)
# The terms `gic_tick`'s callers add (GICController.compute_torque, tick_compiled.edge_tick).
(P_CORIOLIS, P_FEEDFORWARD, P_FEEDFORWARD_TAU) = range(12, 15)
N_PARAMS = 15


@_jit
def compliance_frame(x, y, z, R):
    """R~ whose first axis is along (x, y, z), the shortest rotation from the TCP axes
    (`shared.compliance.compliance_frame`), into the 3x3 R."""
    n = math.sqrt(x * x + y * y + z * z)
    if n < DIRECTION_EPS:
        R[:] = 0.0
        R[0, 0] = R[1, 1] = R[2, 2] = 1.0
        return
    x, y, z = x / n, y / n, z / n
    s2 = y * y + z * z
    if x < 0.0 and s2 < 1e-24:
        R[:] = 0.0
        R[0, 0], R[1, 1], R[2, 2] = -1.0, -1.0, 1.0
        return
    f = 1.0 / (1.0 + x) if x > 0.0 else (1.0 - x) / s2
    R[0, 0], R[0, 1], R[0, 2] = x, -y, -z
    R[1, 0], R[1, 1], R[1, 2] = y, 1.0 - y * y * f, -y * z * f
    R[2, 0], R[2, 1], R[2, 2] = z, -y * z * f, 1.0 - z * z * f


@_jit
def stiffness_damping_apply(k, d, x, v, c, out):
    """out = K x + C v for the K, C of (k, d) in the compliance frames, c the damping coefficients
    (`shared.compliance.stiffness_damping_apply`)."""
    R = np.empty((3, 3))
    for i in (0, 3):
        compliance_frame(d[i], d[i + 1], d[i + 2], R)
        x0, x1, x2, v0, v1, v2 = x[i], x[i + 1], x[i + 2], v[i], v[i + 1], v[i + 2]
        f0 = k[i] * (R[0, 0] * x0 + R[1, 0] * x1 + R[2, 0] * x2) + c[i] * (R[0, 0] * v0 + R[1, 0] * v1 + R[2, 0] * v2)
        f1 = k[i + 1] * (R[0, 1] * x0 + R[1, 1] * x1 + R[2, 1] * x2) + c[i + 1] * (
            R[0, 1] * v0 + R[1, 1] * v1 + R[2, 1] * v2
        )
        f2 = k[i + 2] * (R[0, 2] * x0 + R[1, 2] * x1 + R[2, 2] * x2) + c[i + 2] * (
            R[0, 2] * v0 + R[1, 2] * v1 + R[2, 2] * v2
        )
        out[i] = R[0, 0] * f0 + R[0, 1] * f1 + R[0, 2] * f2
        out[i + 1] = R[1, 0] * f0 + R[1, 1] * f1 + R[1, 2] * f2
        out[i + 2] = R[2, 0] * f0 + R[2, 1] * f1 + R[2, 2] * f2


@_jit
def law_errors(T, V_b, T_d, V_d, d, X_e, V_e):
    """X_e and V_e (`gic.law_errors`) into the 6-vectors X_e, V_e: from E = X^-1 X_d,
    X_e = -[Log(R_G); p_G] for G = E D = X^-1 X_v and V_e = V_b - Ad_E V_d."""
    E = np.empty((3, 4))
    relative(T, T_d, E)
    # G = E D with D = (Exp(d_R), d_p).
    G = np.empty((3, 4))
    px, py, pz = d[3], d[4], d[5]
    for i in range(3):
        G[i, 3] = E[i, 3] + E[i, 0] * px + E[i, 1] * py + E[i, 2] * pz
    if d[0] == 0.0 and d[1] == 0.0 and d[2] == 0.0:
        G[:, :3] = E[:, :3]
    else:
        A = np.empty((3, 3))
        exp_so3(d[0], d[1], d[2], A)
        for i in range(3):
            for j in range(3):
                G[i, j] = E[i, 0] * A[0, j] + E[i, 1] * A[1, j] + E[i, 2] * A[2, j]
    wx, wy, wz = log_so3(G)
    X_e[0], X_e[1], X_e[2] = -wx, -wy, -wz
    X_e[3], X_e[4], X_e[5] = -G[0, 3], -G[1, 3], -G[2, 3]
    # Ad_E V_d = (R_E w, p_E x R_E w + R_E v).
    w0, w1, w2 = V_d[0], V_d[1], V_d[2]
    ax = E[0, 0] * w0 + E[0, 1] * w1 + E[0, 2] * w2
    ay = E[1, 0] * w0 + E[1, 1] * w1 + E[1, 2] * w2
    az = E[2, 0] * w0 + E[2, 1] * w1 + E[2, 2] * w2
    ex, ey, ez = E[0, 3], E[1, 3], E[2, 3]
    v0, v1, v2 = V_d[3], V_d[4], V_d[5]
    V_e[0] = V_b[0] - ax
    V_e[1] = V_b[1] - ay
    V_e[2] = V_b[2] - az
    V_e[3] = V_b[3] - (E[0, 0] * v0 + E[0, 1] * v1 + E[0, 2] * v2 + ey * az - ez * ay)
    V_e[4] = V_b[4] - (E[1, 0] * v0 + E[1, 1] * v1 + E[1, 2] * v2 + ez * ax - ex * az)
    V_e[5] = V_b[5] - (E[2, 0] * v0 + E[2, 1] * v1 + E[2, 2] * v2 + ex * ay - ey * ax)


@_jit
def bound_error(X_e, pos_max, rot_max):
    """Shrink X_e in place to |X_e,R| <= rot_max, |X_e,p| <= pos_max; True when it did (`gic.bound_error`)."""
    hit = False
    for i in (0, 3):
        bound = rot_max if i == 0 else pos_max
        x, y, z = X_e[i], X_e[i + 1], X_e[i + 2]
        n = math.sqrt(x * x + y * y + z * z)
        if n > bound:
            f = bound / n
            X_e[i], X_e[i + 1], X_e[i + 2] = x * f, y * f, z * f
            hit = True
    return hit


@_jit
def _norm3(v, i):
    return math.sqrt(v[i] * v[i] + v[i + 1] * v[i + 1] + v[i + 2] * v[i + 2])


@_jit
def _is_zero3(v, i):
    return v[i] == 0.0 and v[i + 1] == 0.0 and v[i + 2] == 0.0


@_jit
def _pose_error_bounded(T, T_d, d, params, X):
    """X_e for the reference T_d displaced by d, at rest, with the law's error bound."""
    zero = np.zeros(6)
    law_errors(T, zero, T_d, zero, d, X, np.empty(6))
    if params[P_HAS_ERROR_BOUND] != 0.0:
        bound_error(X, params[P_POS_MAX], params[P_ROT_MAX])


@_jit
def press_within_bound(T, T_d, k, d, X_e, params):
    """X_e (in place) with d shortened per space along its own direction so that |K X_e| stays
    within the force bound or what d = 0 asks; True when it shortened d (`_press_within_bound`)."""
    zero = np.zeros(6)
    Kx = np.empty(6)
    stiffness_damping_apply(k, d, X_e, zero, zero, Kx)
    hit = False
    ds = np.empty(6)
    X = np.empty(6)
    KX = np.empty(6)
    X_lo = np.empty(6)
    for i in (0, 3):
        bound = params[P_MOMENT_MAX] if i == 0 else params[P_FORCE_MAX]
        if _norm3(Kx, i) <= bound or _is_zero3(d, i):
            continue
        # |K X_e(s)| grows with s from f0: bisect for the largest s within the limit.
        ds[:] = d
        ds[i] = ds[i + 1] = ds[i + 2] = 0.0
        _pose_error_bounded(T, T_d, ds, params, X_lo)
        stiffness_damping_apply(k, d, X_lo, zero, zero, KX)
        limit = max(bound, _norm3(KX, i))
        lo, hi = 0.0, 1.0
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            ds[i], ds[i + 1], ds[i + 2] = mid * d[i], mid * d[i + 1], mid * d[i + 2]
            _pose_error_bounded(T, T_d, ds, params, X)
            stiffness_damping_apply(k, d, X, zero, zero, KX)
            if _norm3(KX, i) <= limit:
                lo = mid
                X_lo[:] = X
            else:
                hi = mid
        X_e[i], X_e[i + 1], X_e[i + 2] = X_lo[i], X_lo[i + 1], X_lo[i + 2]
        hit = True
    return hit


@_jit
def wrench_within_bound(T, T_d, k, d, V_e, c, F, params):
    """Scale F's moment and force in place to the force bound, or to what the law gives with d = 0
    where that is more, while d presses; True when it did (`_wrench_within_bound`)."""
    hit = False
    d0 = np.empty(6)
    X0 = np.empty(6)
    F0 = np.empty(6)
    for i in (0, 3):
        bound = params[P_MOMENT_MAX] if i == 0 else params[P_FORCE_MAX]
        n = math.sqrt(F[i] ** 2 + F[i + 1] ** 2 + F[i + 2] ** 2)
        if n <= bound or _is_zero3(d, i):
            continue
        d0[:] = d
        d0[i] = d0[i + 1] = d0[i + 2] = 0.0
        _pose_error_bounded(T, T_d, d0, params, X0)
        stiffness_damping_apply(k, d, X0, V_e, c, F0)  # the same gains, no displacement
        limit = max(bound, _norm3(F0, i))
        if n > limit:
            f = limit / n
            F[i] *= f
            F[i + 1] *= f
            F[i + 2] *= f
            hit = True
    return hit


@_jit
def damping_coefficients(k, d, Lambda, critical, xi, c):
    """c (6) in the compliance frames: 2 xi sqrt(k_i a_i^T Lambda a_i) ("critical") or 2 sqrt(k_i)
    ("unit-mass") (`shared.compliance.damping_coefficients`)."""
    if not critical:
        for i in range(6):
            c[i] = 2.0 * math.sqrt(k[i])
        return
    R = np.empty((3, 3))
    for i in (0, 3):
        compliance_frame(d[i], d[i + 1], d[i + 2], R)
        for j in range(3):
            a0, a1, a2 = R[0, j], R[1, j], R[2, j]
            m = (
                a0 * (Lambda[i, i] * a0 + Lambda[i, i + 1] * a1 + Lambda[i, i + 2] * a2)
                + a1 * (Lambda[i + 1, i] * a0 + Lambda[i + 1, i + 1] * a1 + Lambda[i + 1, i + 2] * a2)
                + a2 * (Lambda[i + 2, i] * a0 + Lambda[i + 2, i + 1] * a1 + Lambda[i + 2, i + 2] * a2)
            )
            c[i + j] = 2.0 * xi * math.sqrt(k[i + j] * max(m, 0.0))


@_jit
def operational_inertia(J, Minv, damping, JMinv, Lambda):
    """JMinv = J M^-1 and Lambda = (J M^-1 J^T + damping I)^-1 (`gic.operational_inertia`):
    a Cholesky solve, the pseudo-inverse where Lambda^-1 is not positive definite."""
    for i in range(6):
        for j in range(7):
            s = 0.0
            for m in range(7):
                s += J[i, m] * Minv[m, j]
            JMinv[i, j] = s
    A = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for m in range(7):
                s += JMinv[i, m] * J[j, m]
            A[i, j] = s
        A[i, i] += damping
    # A = L L^T, then L Y = I and L^T Lambda = Y.
    L = np.zeros((6, 6))
    for j in range(6):
        s = A[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not s > 0.0:
            Lambda[:] = np.linalg.pinv(A)
            return
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = A[i, j]
            for m in range(j):
                s -= L[i, m] * L[j, m]
            L[i, j] = s / L[j, j]
    Y = np.zeros((6, 6))
    for col in range(6):
        for i in range(col, 6):
            s = 1.0 if i == col else 0.0
            for m in range(col, i):
                s -= L[i, m] * Y[m, col]
            Y[i, col] = s / L[i, i]
        for i in range(5, -1, -1):
            s = Y[i, col]
            for m in range(i + 1, 6):
                s -= L[m, i] * Lambda[m, col]
            Lambda[i, col] = s / L[i, i]


@_jit
def matvec(A, x, out):
    """out = A x (rows of A; the sums in column order)."""
    for i in range(A.shape[0]):
        s = 0.0
        for m in range(A.shape[1]):
            s += A[i, m] * x[m]
        out[i] = s


@_jit
def matTvec(A, x, out):
    """out = A^T x (the sums in row order): J^T F without forming J^T."""
    for j in range(A.shape[1]):
        s = 0.0
        for i in range(A.shape[0]):
            s += A[i, j] * x[i]
        out[j] = s


@_jit
def nullspace_torque(J, JMinv, Lambda, tau0, out):
    """out = tau0 - J^T Lambda (J M^-1 tau0): the dynamically consistent posture torque (`gic.nullspace_torque`)."""
    a = np.empty(6)
    matvec(JMinv, tau0, a)
    b = np.empty(6)
    matvec(Lambda, a, b)
    matTvec(J, b, out)
    for j in range(7):
        out[j] = tau0[j] - out[j]


# Inputs are typed read-only, any layout: writable arrays convert to that, and a chunk decoded
# from its message arrives read-only.
_A2 = numba.types.Array(numba.float64, 2, "A", readonly=True)
_A1 = numba.types.Array(numba.float64, 1, "A", readonly=True)
_OUT1 = numba.types.Array(numba.float64, 1, "A")


@_jit
def _check_stiffness(k):
    for i in range(6):
        if k[i] < 0.0:
            raise ValueError("stiffness must be non-negative")


@_jit
def _spring_potential(T, T_d, k, d, params):
    X = np.empty(6)
    _pose_error_bounded(T, T_d, d, params, X)
    zero = np.zeros(6)
    Kx = np.empty(6)
    stiffness_damping_apply(k, d, X, zero, zero, Kx)
    s = 0.0
    for i in range(6):
        s += Kx[i] * X[i]
    return 0.5 * s


@entry(numba.float64(_A2, _A2, _A1, _A1, _A1))
def spring_potential(T, T_d, k, d, params):
    """1/2 X_e^T K X_e (J) at the pose T for the reference T_d, k, d, with the law's error bound
    (`gic.spring_potential`): what the energy tank meters."""
    _check_stiffness(k)
    return _spring_potential(T, T_d, k, d, params)


@_jit
def _gic_tick(T, V_b, T_d, V_d, k, d, J, Minv, q, dq, posture, params, dt, V_f, out):
    tau_s = params[P_TWIST_FILTER_S]
    V_r = np.empty(6)  # the reference twist the damper compares against
    if not tau_s > 0.0:  # no filter
        V_r[:] = V_d
    elif V_f[0] == 0.0:
        V_f[0] = 1.0
        V_f[1:] = V_d
        V_r[:] = V_d
    else:
        a = dt / (tau_s + dt)
        for i in range(6):
            V_f[1 + i] = V_f[1 + i] + a * (V_d[i] - V_f[1 + i])
        V_r[:] = V_f[1:]
    X_e, V_e, c, F = out[O_X_E : O_X_E + 6], out[O_V_E : O_V_E + 6], out[O_C : O_C + 6], out[O_F : O_F + 6]
    law_errors(T, V_b, T_d, V_r, d, X_e, V_e)
    bounded = params[P_HAS_ERROR_BOUND] != 0.0 and bound_error(X_e, params[P_POS_MAX], params[P_ROT_MAX])
    has_force_bound = params[P_HAS_FORCE_BOUND] != 0.0
    pressed = False
    if has_force_bound:
        pressed = press_within_bound(T, T_d, k, d, X_e, params)
    JMinv = np.empty((6, 7))
    Lambda = out[O_LAMBDA : O_LAMBDA + 36].reshape((6, 6))
    operational_inertia(J, Minv, params[P_SINGULAR_DAMPING], JMinv, Lambda)
    damping_coefficients(k, d, Lambda, params[P_CRITICAL] != 0.0, params[P_XI], c)
    stiffness_damping_apply(k, d, X_e, V_e, c, F)
    for i in range(6):
        F[i] = -F[i]  # task_wrench: F = -(K X_e + C V_e)
    if has_force_bound:
        pressed = wrench_within_bound(T, T_d, k, d, V_e, c, F, params) or pressed
    zero = np.zeros(6)
    CV = np.empty(6)
    stiffness_damping_apply(zero, d, zero, V_e, c, CV)
    dissipation = 0.0
    for i in range(6):
        dissipation += CV[i] * V_e[i]
    tau_task, tau_null, tau = out[O_TAU_TASK : O_TAU_TASK + 7], out[O_TAU_NULL : O_TAU_NULL + 7], out[O_TAU : O_TAU + 7]
    matTvec(J, F, tau_task)
    tau0 = np.empty(7)
    for j in range(7):
        tau0[j] = params[P_POSTURE_K] * (posture[j] - q[j]) - params[P_POSTURE_D] * dq[j]
    nullspace_torque(J, JMinv, Lambda, tau0, tau_null)
    for j in range(7):
        tau[j] = tau_task[j] + tau_null[j]
    return dissipation, bounded, pressed


@entry(
    numba.types.Tuple((numba.float64, numba.boolean, numba.boolean))(
        _A2, _A1, _A2, _A1, _A1, _A1, _A2, _A2, _A1, _A1, _A1, _A1, numba.float64, _OUT1, numba.float64[::1]
    ),
)
def gic_tick(T, V_b, T_d, V_d, k, d, J, Minv, q, dq, posture, params, dt, V_f, out):
    """One tick of `GICController.compute_torque` without its Python-side terms (Coriolis,
    feed-forward): tau = J^T F + N tau0 and the diagnostics into `out` (layout above);
    returns (dissipation V_e^T C V_e, error bound hit, d shortened by the force bound).

    dt: the tick (s), for the twist low-pass; V_f (7): its state, V_f[0] = 0 before the first
    tick, V_f[1:] the filtered V_d."""
    _check_stiffness(k)
    return _gic_tick(T, V_b, T_d, V_d, k, d, J, Minv, q, dq, posture, params, dt, V_f, out)
