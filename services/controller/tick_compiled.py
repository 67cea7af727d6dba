"""The controller's tick after the kinematics, compiled with numba: one call per tick.

`edge_tick` runs what `EdgeController.step` runs in Python with `GICGains(compiled=False)`, in
the same order and on the same state: the chunk scheduler's sample and blend (`scheduler`), the
safety layer before the law (dt, hold, k/d clamps and filter, |k d| bound, the energy tank;
`SafetyLayer.reference`), the law (`gic_compiled`, with Coriolis and feed-forward), the tank's
refill, the injected speed damping and its press bound (`SafetyLayer.speed_damping`,
`press_bounded`), and the torque saturation and rate limit (`SafetyLayer.command`). The Python
forms are the readable oracle that the tests hold this to (1e-9 Nm on recorded episodes).

State lives in float64 / int64 arrays that the Python objects own and read (`SafetyLayer`,
`ChunkScheduler`, `GICController`), laid out below; times stay integer nanoseconds. What numba
does not hold is left to Python, off the per-tick path: the clamp counters (a bit per kind in
the returned flags), fault reasons (a tick that would latch a state or tracking fault returns
`BAIL` before it changes anything, and the caller runs the Python forms for it), and the
scheduler's reason strings.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .gic_compiled import (
    N_PARAMS,
    O_F,
    O_LAMBDA,
    O_TAU,
    O_TAU_NULL,
    O_TAU_TASK,
    P_CORIOLIS,
    P_FEEDFORWARD,
    P_FEEDFORWARD_TAU,
    _check_stiffness,
    _gic_tick,
    _spring_potential,
    matTvec,
    matvec,
)
from .gic_compiled import OUT_SIZE as LAW_OUT_SIZE
from .numba_cache import entry
from .numba_cache import jit as _jit
from .se3_compiled import adjoint_inv_apply, compose, exp_se3, log_se3, relative


class _Layout:
    """Consecutive named slots of a state array: `add(n)` returns the offset of the next n."""

    def __init__(self) -> None:
        self.size = 0

    def add(self, n: int = 1) -> int:
        self.size += n
        return self.size - n


# -- the scheduler's state (ChunkScheduler.state, .state_ns) ------------------------------------
_s = _Layout()
SC_HAS_PLAN, SC_DT_NS, SC_T, SC_SEGMENT, SC_XI = _s.add(), _s.add(), _s.add(), _s.add(), _s.add(6)
SC_HAS_BLEND, SC_BLEND_NS, SC_BLEND_XI, SC_BLEND_XI_RATE, SC_BLEND_DV = (
    _s.add(),
    _s.add(),
    _s.add(6),
    _s.add(6),
    _s.add(13),
)
N_SCHED = _s.size
SN_OBS, SN_BLEND_START, N_SCHED_NS = 0, 1, 2

# -- the safety layer's state (SafetyLayer.state, .state_ns) ------------------------------------
_s = _Layout()
SF_K, SF_D, SF_HAS_K, SF_K_OUT, SF_D_OUT, SF_HAS_OUT = _s.add(6), _s.add(6), _s.add(), _s.add(6), _s.add(6), _s.add()
SF_GRIPPER, SF_DT, SF_ENERGY, SF_DRAWN, SF_TAU, SF_RAMP_FROM = (
    _s.add(),
    _s.add(),
    _s.add(),
    _s.add(),
    _s.add(7),
    _s.add(7),
)
SF_MODE, SF_FAULTED, SF_HAS_HOLD, SF_HOLD_POSE, SF_HOLD_GRIPPER = _s.add(), _s.add(), _s.add(), _s.add(16), _s.add()
N_SAFETY = _s.size
SN_HAS_T, SN_T, SN_RAMP_START, N_SAFETY_NS = 0, 1, 2, 3
MODES = ("idle", "hold", "tracking", "fault")
MODE_IDLE, MODE_HOLD, MODE_TRACKING, MODE_FAULT = range(4)

# -- the safety limits (SafetyLayer.limit_array) -----------------------------------------------
_s = _Layout()
LM_K_MIN, LM_K_MAX, LM_D_ROT_MAX, LM_D_POS_MAX, LM_MOMENT_MAX, LM_FORCE_MAX = (
    _s.add(6),
    _s.add(6),
    _s.add(),
    _s.add(),
    _s.add(),
    _s.add(),
)
LM_GRIPPER_MIN, LM_GRIPPER_MAX, LM_TAU_MAX, LM_INV_TAU_MAX, LM_TAU_RATE = (
    _s.add(),
    _s.add(),
    _s.add(7),
    _s.add(7),
    _s.add(),
)
LM_DT_NOMINAL, LM_DT_MAX, LM_STIFFNESS_TAU, LM_HOLD_K, LM_HOLD_RAMP = _s.add(), _s.add(), _s.add(), _s.add(6), _s.add()
LM_TRACKING_POS_MAX, LM_COS_ROT_MAX, LM_Q_MID, LM_Q_HALF, LM_DQ_MAX = (
    _s.add(),
    _s.add(),
    _s.add(7),
    _s.add(7),
    _s.add(7),
)
LM_FAULT_DAMPING, LM_TCP_SPEED_MAX, LM_TCP_ROT_SPEED_MAX, LM_SPEED_SOFT = _s.add(7), _s.add(), _s.add(), _s.add()
LM_SPEED_DAMPING, LM_ROT_SPEED_DAMPING, LM_DRIFT_SPEED_MAX, LM_DRIFT_ROT_SPEED_MAX = (
    _s.add(),
    _s.add(),
    _s.add(),
    _s.add(),
)
LM_DRIFT_DAMPING, LM_DRIFT_ROT_DAMPING, LM_INJECT_TAU, LM_DRIFT_D_FULL = _s.add(), _s.add(), _s.add(), _s.add(2)
LM_ENERGY_TANK, LM_TANK_MAX = _s.add(), _s.add()
N_LIMITS = _s.size

# -- the clamp kinds (bits of the returned flags, counted in SafetyLayer.clamps) ----------------
CLAMPS = (
    "k_min",
    "k_max",
    "d_rot",
    "d_pos",
    "moment",
    "force",
    "gripper",
    "energy_tank",
    "target_distance",
    "press_force",
    "tcp_rot_speed",
    "drift_tcp_rot_speed",
    "tcp_speed",
    "drift_tcp_speed",
    "press_damping_moment",
    "press_damping",
    "tau_limit",
    "tau_rate",
    "nonfinite_reference",
)
(C_K_MIN, C_K_MAX, C_D_ROT, C_D_POS, C_MOMENT, C_FORCE, C_GRIPPER, C_TANK, C_TARGET, C_PRESS) = (
    1 << i for i in range(10)
)
(C_ROT_SPEED, C_DRIFT_ROT_SPEED, C_SPEED, C_DRIFT_SPEED, C_PRESS_MOMENT, C_PRESS_FORCE) = (
    1 << i for i in range(10, 16)
)
C_TAU_LIMIT, C_TAU_RATE, C_NONFINITE_REF = 1 << 16, 1 << 17, 1 << 18
# Events for the caller beyond the clamps.
E_STALE, E_BLEND_DONE, E_NONFINITE_TAU, E_HOLD = 1 << 24, 1 << 25, 1 << 26, 1 << 27
BAIL = -1  # edge_tick's status when the Python forms must run the tick; else the mode after it

# -- the tick's output buffer (after the law's own layout) --------------------------------------
_s = _Layout()
_s.add(LAW_OUT_SIZE)
O_POSE, O_TWIST, O_K, O_D, O_GRIPPER, O_STEP, O_BLEND, O_SPEED = (
    _s.add(16),
    _s.add(6),
    _s.add(6),
    _s.add(6),
    _s.add(),
    _s.add(),
    _s.add(),
    _s.add(2),
)
# The scheduler's own sample, before the safety layer: pose, twist, (k, d, gripper), step, blend, speed,
# in the layout of the block above (`scheduler.reference_in` reads both).
O_S_POSE, O_S_TWIST, O_S_VALUES, O_S_STEP, O_S_BLEND, O_S_SPEED = (
    _s.add(16),
    _s.add(6),
    _s.add(13),
    _s.add(),
    _s.add(),
    _s.add(2),
)
O_WRENCH, O_COMMAND, OUT_SIZE = _s.add(6), _s.add(7), _s.size
# Where a reference comes from.
SRC_NONE, SRC_PLAN, SRC_GIVEN = 0, 1, 2

# -- one chunk's knots as one table (ChunkPlan.table, T + 1 rows; a step's entries on its row) ---
_s = _Layout()
PT_KNOT, PT_TWIST, PT_VALUES, PT_SLOPES, PT_SPEED = _s.add(16), _s.add(6), _s.add(13), _s.add(13), _s.add(2)
N_PLAN = _s.size
# -- a given reference (teleop): pose (4x4), twist, (k, d, gripper), speed ----------------------
G_POSE, G_TWIST, G_VALUES, G_SPEED, N_GIVEN = 0, 16, 22, 35, 37

# -- the controller's state in one float and one int array (EdgeController binds its parts'
# arrays to views of them): one argument each for the compiled call ------------------------------
_s = _Layout()
F_SCHED, F_SAFETY, F_LIMITS, F_PARAMS = _s.add(N_SCHED), _s.add(N_SAFETY), _s.add(N_LIMITS), _s.add(N_PARAMS)
F_POSTURE, F_FILTER, F_FEEDFORWARD = _s.add(7), _s.add(7), _s.add(13)
N_STATE = _s.size
I_SCHED, I_SAFETY, N_STATE_NS = 0, N_SCHED_NS, N_SCHED_NS + N_SAFETY_NS


# -- the scheduler -----------------------------------------------------------------------------


@_jit
def sample_plan(table, sched, sched_ns, t_ns, out):
    """`ChunkPlan.sample` and `speed` into the sample slots of out; False past the horizon.

    Between knots K_i, K_i+1 the pose is K_i Exp(s Log(K_i^-1 K_i+1)), the Log once per segment."""
    T = int(sched[SC_T])
    dt_ns = sched[SC_DT_NS]
    dt_obs = t_ns - sched_ns[SN_OBS]
    if dt_obs > T * dt_ns:
        return False
    x = dt_obs / dt_ns
    pose = out[O_S_POSE : O_S_POSE + 16].reshape((4, 4))
    if x <= 0.0:
        pose[:, :] = table[0, PT_KNOT : PT_KNOT + 16].reshape((4, 4))
        out[O_S_TWIST : O_S_TWIST + 6] = 0.0
        out[O_S_VALUES : O_S_VALUES + 13] = table[0, PT_VALUES : PT_VALUES + 13]
        out[O_S_STEP] = 0.0
        j = 0
    else:
        i = min(int(x), T - 1)
        s = x - i
        xi = sched[SC_XI : SC_XI + 6]
        K = table[i, PT_KNOT : PT_KNOT + 16].reshape((4, 4))
        if i != sched[SC_SEGMENT]:
            E = np.empty((3, 4))
            relative(K, table[i + 1, PT_KNOT : PT_KNOT + 16].reshape((4, 4)), E)
            log_se3(E, xi)
            sched[SC_SEGMENT] = i
        step = np.empty((4, 4))
        exp_se3(xi, s, step)
        compose(K, step, pose)
        out[O_S_TWIST : O_S_TWIST + 6] = table[i, PT_TWIST : PT_TWIST + 6]
        for m in range(13):
            out[O_S_VALUES + m] = table[i, PT_VALUES + m] + s * table[i, PT_SLOPES + m]
        out[O_S_STEP] = x
        j = min(max(int(x), 0), T - 1)
    out[O_S_SPEED], out[O_S_SPEED + 1] = table[j, PT_SPEED], table[j, PT_SPEED + 1]
    return True


@_jit
def blend(sched, sched_ns, t_ns, out):
    """`_Blend.apply` on the sample in out: the previous reference as the body-frame offset
    Exp(w xi) on the new one, w falling from 1 to 0; False (and the blend dropped) once w <= 0."""
    w = 1.0 - max(0.0, (t_ns - sched_ns[SN_BLEND_START]) / sched[SC_BLEND_NS])
    if not w > 0.0:
        sched[SC_HAS_BLEND] = 0.0
        return False
    E = np.empty((4, 4))
    exp_se3(sched[SC_BLEND_XI : SC_BLEND_XI + 6], w, E)
    # Body twist of X_new(t) Exp(w(t) xi): Ad_{E^-1} V_new + (dw/dt) xi, with dw/dt = -1/duration.
    V = np.empty(6)
    adjoint_inv_apply(E, out[O_S_TWIST : O_S_TWIST + 6], V)
    for m in range(6):
        out[O_S_TWIST + m] = V[m] - sched[SC_BLEND_XI_RATE + m]
    pose = out[O_S_POSE : O_S_POSE + 16].reshape((4, 4))
    P = pose.copy()
    compose(P, E, pose)
    for m in range(13):
        out[O_S_VALUES + m] = out[O_S_VALUES + m] + w * sched[SC_BLEND_DV + m]
    out[O_S_BLEND] = 1.0 - w
    return True


# -- the safety layer, before the law ----------------------------------------------------------


@_jit
def _state_within(q, dq, lm):
    """`SafetyLayer._check_state`'s fast path: every joint within its margin and speed (NaN fails)."""
    for j in range(7):
        if not (abs(q[j] - lm[LM_Q_MID + j]) <= lm[LM_Q_HALF + j] and abs(dq[j]) <= lm[LM_DQ_MAX + j]):
            return False
    return True


@_jit
def _tracking_within(P, X, lm):
    """`SafetyLayer._check_tracking` passes: |p - p_d| and the angle of R_d^T R (from its trace) in bounds."""
    e_pos = math.sqrt((X[0, 3] - P[0, 3]) ** 2 + (X[1, 3] - P[1, 3]) ** 2 + (X[2, 3] - P[2, 3]) ** 2)
    if e_pos > lm[LM_TRACKING_POS_MAX]:
        return False
    trace = 0.0
    for i in range(3):
        for j in range(3):
            trace += P[i, j] * X[i, j]
    return not (0.5 * (trace - 1.0) < lm[LM_COS_ROT_MAX])


@_jit
def _scale(d, i, bound, gain):
    """`SafetyLayer._scale`: shrink d[i:i+3] in place so that gain |d[i:i+3]| <= bound; True when it did."""
    x, y, z = d[i], d[i + 1], d[i + 2]
    n = gain * math.sqrt(x * x + y * y + z * z)
    if n > bound:
        f = bound / n
        d[i], d[i + 1], d[i + 2] = x * f, y * f, z * f
        return True
    return False


@_jit
def bounded(sf, lm, k_in, d_in, g, dt, out):
    """`SafetyLayer._bounded`: k into [k_min, k_max], |d| bounded, both low-passed, |k_1 d| bounded,
    the gripper width clamped; (k, d, gripper) into out's reference slots. Returns the clamp bits."""
    flags = 0
    k = k_in.copy()
    d = d_in.copy()
    low = high = False
    for m in range(6):
        low = low or k[m] < lm[LM_K_MIN + m]
    if low:
        flags |= C_K_MIN
        for m in range(6):
            k[m] = max(k[m], lm[LM_K_MIN + m])
    for m in range(6):
        high = high or k[m] > lm[LM_K_MAX + m]
    if high:
        flags |= C_K_MAX
        for m in range(6):
            k[m] = min(k[m], lm[LM_K_MAX + m])
    if _scale(d, 0, lm[LM_D_ROT_MAX], 1.0):
        flags |= C_D_ROT
    if _scale(d, 3, lm[LM_D_POS_MAX], 1.0):
        flags |= C_D_POS
    if sf[SF_HAS_K] == 0.0:
        sf[SF_HAS_K] = 1.0
        sf[SF_K : SF_K + 6] = k
        sf[SF_D : SF_D + 6] = d
    else:
        tau = lm[LM_STIFFNESS_TAU]
        a = dt / (tau + dt) if tau > 0.0 else 1.0
        for m in range(6):
            x = sf[SF_K + m]
            sf[SF_K + m] = x + a * (k[m] - x)
            x = sf[SF_D + m]
            sf[SF_D + m] = x + a * (d[m] - x)
    d = sf[SF_D : SF_D + 6].copy()
    if _scale(d, 0, lm[LM_MOMENT_MAX], sf[SF_K]):
        flags |= C_MOMENT
    if _scale(d, 3, lm[LM_FORCE_MAX], sf[SF_K + 3]):
        flags |= C_FORCE
    if not (lm[LM_GRIPPER_MIN] <= g <= lm[LM_GRIPPER_MAX]):
        flags |= C_GRIPPER
        g = min(max(g, lm[LM_GRIPPER_MIN]), lm[LM_GRIPPER_MAX])
    sf[SF_GRIPPER] = g
    out[O_K : O_K + 6] = sf[SF_K : SF_K + 6]
    out[O_D : O_D + 6] = d
    out[O_GRIPPER] = g
    return flags


@_jit
def metered(sf, lm, T, params, out):
    """`SafetyLayer._metered`: the (k, d) change since the last tick paid from the energy tank, or
    the fraction of it the tank can pay (bisected), on out's reference; returns the clamp bits."""
    k, d = out[O_K : O_K + 6], out[O_D : O_D + 6]
    had = sf[SF_HAS_OUT] != 0.0
    k0, d0 = sf[SF_K_OUT : SF_K_OUT + 6].copy(), sf[SF_D_OUT : SF_D_OUT + 6].copy()
    sf[SF_K_OUT : SF_K_OUT + 6] = k
    sf[SF_D_OUT : SF_D_OUT + 6] = d
    sf[SF_HAS_OUT] = 1.0
    if not had:
        return 0
    same = True
    for m in range(6):
        same = same and k[m] == k0[m] and d[m] == d0[m]
    if same:
        return 0
    P = out[O_POSE : O_POSE + 16].reshape((4, 4))
    V0 = _spring_potential(T, P, k0, d0, params)
    dV = _spring_potential(T, P, k, d, params) - V0
    tank = lm[LM_ENERGY_TANK] != 0.0
    if not tank or dV <= sf[SF_ENERGY]:
        if dV > 0.0:
            sf[SF_DRAWN] += dV
        if tank:
            sf[SF_ENERGY] = min(sf[SF_ENERGY] - dV, lm[LM_TANK_MAX])
        return 0
    lo, hi, dV_lo = 0.0, 1.0, 0.0
    ks, ds = np.empty(6), np.empty(6)
    for _ in range(10):
        s = 0.5 * (lo + hi)
        for m in range(6):
            ks[m] = k0[m] + s * (k[m] - k0[m])
            ds[m] = d0[m] + s * (d[m] - d0[m])
        dV_s = _spring_potential(T, P, ks, ds, params) - V0
        if dV_s <= sf[SF_ENERGY]:
            lo, dV_lo = s, dV_s
        else:
            hi = s
    for m in range(6):
        k[m] = k0[m] + lo * (k[m] - k0[m])
        d[m] = d0[m] + lo * (d[m] - d0[m])
    sf[SF_ENERGY] = max(sf[SF_ENERGY] - dV_lo, 0.0)
    if dV_lo > 0.0:
        sf[SF_DRAWN] += dV_lo
    sf[SF_K_OUT : SF_K_OUT + 6] = k
    sf[SF_D_OUT : SF_D_OUT + 6] = d
    return C_TANK


# -- the safety layer, after the law -----------------------------------------------------------


@_jit
def _norm3(v, i):
    return math.sqrt(v[i] * v[i] + v[i + 1] * v[i + 1] + v[i + 2] * v[i + 2])


@_jit
def speed_damping(lm, V, planned_v, planned_w, Lambda, d, F_inj):
    """`SafetyLayer.speed_damping`: the TCP wrench of the damping injected beyond the speed limit
    into F_inj (zero where none), c capped at the inertia along the motion over `inject_tau_s`;
    returns the clamp bits (0: nothing injected)."""
    flags = 0
    F_inj[:] = 0.0
    for i in (0, 3):
        if i == 0:
            v_max, drift = lm[LM_TCP_ROT_SPEED_MAX], planned_w + lm[LM_DRIFT_ROT_SPEED_MAX]
            c_drift, c_max, d_full = lm[LM_DRIFT_ROT_DAMPING], lm[LM_ROT_SPEED_DAMPING], lm[LM_DRIFT_D_FULL]
        else:
            v_max, drift = lm[LM_TCP_SPEED_MAX], planned_v + lm[LM_DRIFT_SPEED_MAX]
            c_drift, c_max, d_full = lm[LM_DRIFT_DAMPING], lm[LM_SPEED_DAMPING], lm[LM_DRIFT_D_FULL + 1]
        x, y, z = V[i], V[i + 1], V[i + 2]
        n = math.sqrt(x * x + y * y + z * z)
        soft = lm[LM_SPEED_SOFT] * v_max
        pressing = min(_norm3(d, i) / d_full, 1.0)
        lim = soft - pressing * (soft - min(soft, drift))
        if n <= lim:
            continue
        # the inertia along u with the other directions free: 1 / (u^T Lambda^-1 u)
        rhs = np.zeros(6)
        rhs[i], rhs[i + 1], rhs[i + 2] = x / n, y / n, z / n
        sol = np.linalg.solve(Lambda, rhs)
        m_u = 1.0 / (rhs[i] * sol[i] + rhs[i + 1] * sol[i + 1] + rhs[i + 2] * sol[i + 2])
        cap = max(m_u, 0.0) / lm[LM_INJECT_TAU]
        c_drift, c_max = min(c_drift, cap), min(c_max, cap)
        f = (c_drift * (min(n, soft) - lim) if lim < soft else 0.0) + (c_max * (n - soft) if n > soft else 0.0)
        f = -f / n
        F_inj[i], F_inj[i + 1], F_inj[i + 2] = f * x, f * y, f * z
        if i == 0:
            flags |= C_ROT_SPEED if n > soft else C_DRIFT_ROT_SPEED
        else:
            flags |= C_SPEED if n > soft else C_DRIFT_SPEED
    return flags


@_jit
def press_bounded(lm, F_law, F_inj, d, F):
    """`SafetyLayer.press_bounded`: F = F_law + F_inj with its moment and force each scaled to the
    force bound, or the law's own where that is more, where d presses; returns the clamp bits."""
    flags = 0
    for m in range(6):
        F[m] = F_law[m] + F_inj[m]
    for i in (0, 3):
        if d[i] == 0.0 and d[i + 1] == 0.0 and d[i + 2] == 0.0:
            continue
        bound = lm[LM_MOMENT_MAX] if i == 0 else lm[LM_FORCE_MAX]
        n = _norm3(F, i)
        limit = max(bound, _norm3(F_law, i))
        if n > limit:
            f = limit / n
            F[i], F[i + 1], F[i + 2] = F[i] * f, F[i + 1] * f, F[i + 2] * f
            flags |= C_PRESS_MOMENT if i == 0 else C_PRESS_FORCE
    return flags


@_jit
def command(sf, sf_ns, lm, tau, have_tau, dq, t_ns, out):
    """`SafetyLayer.command`: the torque to send into out (7), from the law's tau (have_tau False:
    none, faulted) ramped in on hold, saturated by a common factor and rate-limited; returns the
    clamp bits, with E_NONFINITE_TAU when it latched that fault."""
    flags = 0
    if have_tau:
        s = 0.0
        for j in range(7):
            s += tau[j]
        if not math.isfinite(s):
            sf[SF_FAULTED] = 1.0
            sf[SF_MODE] = MODE_FAULT
            flags |= E_NONFINITE_TAU
    target = np.empty(7)
    if sf[SF_FAULTED] != 0.0 or not have_tau:
        if sf[SF_FAULTED] != 0.0:
            sf[SF_MODE] = MODE_FAULT
        s = 0.0
        for j in range(7):
            s += dq[j]
        for j in range(7):
            target[j] = -lm[LM_FAULT_DAMPING + j] * dq[j] if math.isfinite(s) else 0.0
    else:
        target[:] = tau
        if sf[SF_MODE] == MODE_HOLD:
            ramp = lm[LM_HOLD_RAMP]
            b = (t_ns - sf_ns[SN_RAMP_START]) * 1e-9 / ramp if ramp > 0.0 else 1.0
            if b < 1.0:
                b = max(b, 0.0)
                for j in range(7):
                    r = sf[SF_RAMP_FROM + j]
                    target[j] = r + b * (target[j] - r)
    ratio = 0.0
    for j in range(7):
        ratio = max(ratio, abs(target[j]) * lm[LM_INV_TAU_MAX + j])
    if ratio > 1.0:
        flags |= C_TAU_LIMIT
        f = 1.0 / ratio
        for j in range(7):
            target[j] = target[j] * f
    step = lm[LM_TAU_RATE] * sf[SF_DT]
    delta = np.empty(7)
    big = 0.0
    for j in range(7):
        delta[j] = target[j] - sf[SF_TAU + j]
        big = max(big, abs(delta[j]))
    if big > step:
        flags |= C_TAU_RATE
        for j in range(7):
            delta[j] = min(max(delta[j], -step), step)
    for j in range(7):
        t_max = lm[LM_TAU_MAX + j]
        sf[SF_TAU + j] = min(max(sf[SF_TAU + j] + delta[j], -t_max), t_max)
        out[j] = sf[SF_TAU + j]
    return flags


# -- the tick ----------------------------------------------------------------------------------


@_jit
def _feedforward(ff, V_d, dt, tau_s, Lambda, F):
    """GICController.compute_torque's feed-forward: F += Lambda A_d with A_d the low-passed dV_d/dt."""
    if ff[0] != 0.0 and dt > 0.0:
        a = dt / (tau_s + dt)
        for m in range(6):
            ff[7 + m] += a * ((V_d[m] - ff[1 + m]) / dt - ff[7 + m])
    ff[0] = 1.0
    ff[1:7] = V_d
    LA = np.empty(6)
    matvec(Lambda, ff[7:13], LA)
    for m in range(6):
        F[m] = F[m] + LA[m]


_A2 = numba.types.Array(numba.float64, 2, "A", readonly=True)
_C2 = numba.types.Array(numba.float64, 2, "C", readonly=True)
_A1 = numba.types.Array(numba.float64, 1, "A", readonly=True)
_W1 = numba.float64[::1]
_I1 = numba.int64[::1]


@entry(
    numba.types.UniTuple(numba.int64, 2)(
        _A2, _A1, _A2, _A2, _A1, _A1, _A1, numba.boolean, numba.int64,  # kinematics, coriolis, t_ns
        numba.int64, _C2, _A1, _W1, _I1, _W1,  # the reference's source, the state, out
    ),
)  # fmt: skip
def edge_tick(T, V, J, Minv, q, dq, coriolis, has_coriolis, t_ns, src, table, given, state, state_ns, out):
    """One tick after `FR3Kinematics.update`: returns (status, flags), status the mode after the
    tick (MODE_*) or BAIL.

    src: SRC_PLAN samples the chunk (`table`, PT_* layout), SRC_GIVEN takes `given` (G_* layout:
    teleop), SRC_NONE holds. state / state_ns: the controller's (F_* / I_* layout). out
    (OUT_SIZE, fresh per tick) receives the law's outputs, the reference the law tracked, the
    scheduler's own sample, the wrench and the command. flags: the clamp bits and the E_*
    events. BAIL: the tick would latch a state or tracking fault; nothing but the sampled
    reference has been written, and the caller runs the Python forms."""
    sched, sched_ns = state[F_SCHED : F_SCHED + N_SCHED], state_ns[I_SCHED : I_SCHED + N_SCHED_NS]
    sf, sf_ns = state[F_SAFETY : F_SAFETY + N_SAFETY], state_ns[I_SAFETY : I_SAFETY + N_SAFETY_NS]
    lm, params = state[F_LIMITS : F_LIMITS + N_LIMITS], state[F_PARAMS : F_PARAMS + N_PARAMS]
    posture, law_filter = state[F_POSTURE : F_POSTURE + 7], state[F_FILTER : F_FILTER + 7]
    ff = state[F_FEEDFORWARD : F_FEEDFORWARD + 13]
    flags = 0
    have = False
    if src == SRC_PLAN:
        out[O_S_BLEND] = 1.0
        if not sample_plan(table, sched, sched_ns, t_ns, out):
            sched[SC_HAS_BLEND] = 0.0
            flags |= E_STALE
        else:
            have = True
            if sched[SC_HAS_BLEND] != 0.0 and not blend(sched, sched_ns, t_ns, out):
                flags |= E_BLEND_DONE
    elif src == SRC_GIVEN:
        have = True
        out[O_S_POSE : O_S_POSE + 16] = given[G_POSE : G_POSE + 16]
        out[O_S_TWIST : O_S_TWIST + 6] = given[G_TWIST : G_TWIST + 6]
        out[O_S_VALUES : O_S_VALUES + 13] = given[G_VALUES : G_VALUES + 13]
        out[O_S_STEP], out[O_S_BLEND] = 0.0, 1.0
        out[O_S_SPEED], out[O_S_SPEED + 1] = given[G_SPEED], given[G_SPEED + 1]
    # SafetyLayer.reference: the checks that latch faults come before anything changes.
    if not _state_within(q, dq, lm):
        return BAIL, flags
    faulted = sf[SF_FAULTED] != 0.0
    if have and not faulted:
        s_k, s_d = 0.0, 0.0
        for m in range(6):
            s_k += out[O_S_VALUES + m]
            s_d += out[O_S_VALUES + 6 + m]
        if not math.isfinite(s_k + s_d + out[O_S_VALUES + 12]):
            flags |= C_NONFINITE_REF
            have = False
    pose = out[O_POSE : O_POSE + 16].reshape((4, 4))
    if not faulted:
        if have:
            pose[:, :] = out[O_S_POSE : O_S_POSE + 16].reshape((4, 4))
        elif sf[SF_MODE] == MODE_HOLD:
            pose[:, :] = sf[SF_HOLD_POSE : SF_HOLD_POSE + 16].reshape((4, 4))
        else:
            pose[:, :] = T
        if not _tracking_within(pose, T, lm):
            return BAIL, flags
    dt = lm[LM_DT_NOMINAL] if sf_ns[SN_HAS_T] == 0 else min(max((t_ns - sf_ns[SN_T]) * 1e-9, 0.0), lm[LM_DT_MAX])
    sf[SF_DT] = dt
    sf_ns[SN_HAS_T], sf_ns[SN_T] = 1, t_ns
    tau = out[O_TAU : O_TAU + 7]
    vals = np.empty(13)  # the (k, d, gripper) the safety layer takes in
    if faulted:
        sf[SF_MODE] = MODE_FAULT
        out[O_WRENCH : O_WRENCH + 6] = 0.0
        flags |= command(sf, sf_ns, lm, tau, False, dq, t_ns, out[O_COMMAND : O_COMMAND + 7])
        return int(sf[SF_MODE]), flags
    if have:
        sf[SF_MODE] = MODE_TRACKING
        sf[SF_HAS_HOLD] = 0.0
        out[O_TWIST : O_TWIST + 6] = out[O_S_TWIST : O_S_TWIST + 6]
        out[O_STEP], out[O_BLEND] = out[O_S_STEP], out[O_S_BLEND]
        out[O_SPEED], out[O_SPEED + 1] = out[O_S_SPEED], out[O_S_SPEED + 1]
        vals[:] = out[O_S_VALUES : O_S_VALUES + 13]
    else:
        if sf[SF_MODE] != MODE_HOLD:  # SafetyLayer._enter_hold: hold where the arm is, ramp from the last command
            sf[SF_MODE] = MODE_HOLD
            sf[SF_HAS_HOLD] = 1.0
            sf[SF_HOLD_POSE : SF_HOLD_POSE + 16].reshape((4, 4))[:, :] = T
            sf[SF_HOLD_GRIPPER] = sf[SF_GRIPPER]
            sf_ns[SN_RAMP_START] = t_ns
            sf[SF_RAMP_FROM : SF_RAMP_FROM + 7] = sf[SF_TAU : SF_TAU + 7]
            flags |= E_HOLD
        out[O_TWIST : O_TWIST + 6] = 0.0
        out[O_STEP], out[O_BLEND], out[O_SPEED], out[O_SPEED + 1] = 0.0, 1.0, 0.0, 0.0
        vals[0:6] = lm[LM_HOLD_K : LM_HOLD_K + 6]
        vals[6:12] = 0.0
        vals[12] = sf[SF_HOLD_GRIPPER]
    flags |= bounded(sf, lm, vals[0:6], vals[6:12], vals[12], dt, out)
    flags |= metered(sf, lm, T, params, out)
    # The law (GICController.compute_torque).
    T_d, V_d, k, d = pose, out[O_TWIST : O_TWIST + 6], out[O_K : O_K + 6], out[O_D : O_D + 6]
    _check_stiffness(k)
    dissipation, hit_bound, pressed = _gic_tick(
        T, V, T_d, V_d, k, d, J, Minv, q, dq, posture, params, dt, law_filter, out
    )
    F = out[O_F : O_F + 6]
    Lambda = out[O_LAMBDA : O_LAMBDA + 36].reshape((6, 6))
    if params[P_FEEDFORWARD] != 0.0:
        _feedforward(ff, V_d, dt, params[P_FEEDFORWARD_TAU], Lambda, F)
        matTvec(J, F, out[O_TAU_TASK : O_TAU_TASK + 7])
        for j in range(7):
            tau[j] = out[O_TAU_TASK + j] + out[O_TAU_NULL + j]
    if params[P_CORIOLIS] != 0.0 and has_coriolis:
        for j in range(7):
            tau[j] = tau[j] + coriolis[j]
    if hit_bound:
        flags |= C_TARGET
    if pressed:
        flags |= C_PRESS
    # SafetyLayer.refill: the damper's dissipation back into the tank.
    if dissipation > 0.0 and sf[SF_ENERGY] < lm[LM_TANK_MAX]:
        sf[SF_ENERGY] = min(sf[SF_ENERGY] + dissipation * dt, lm[LM_TANK_MAX])
    wrench = out[O_WRENCH : O_WRENCH + 6]
    F_inj = np.empty(6)
    inj = speed_damping(lm, V, out[O_SPEED], out[O_SPEED + 1], Lambda, d, F_inj)
    if inj:
        flags |= inj
        flags |= press_bounded(lm, F, F_inj, d, wrench)
        dF = np.empty(6)
        for m in range(6):
            dF[m] = wrench[m] - F[m]
        dtau = np.empty(7)
        matTvec(J, dF, dtau)
        for j in range(7):
            tau[j] = tau[j] + dtau[j]
    else:
        wrench[:] = F
    flags |= command(sf, sf_ns, lm, tau, True, dq, t_ns, out[O_COMMAND : O_COMMAND + 7])
    return int(sf[SF_MODE]), flags
