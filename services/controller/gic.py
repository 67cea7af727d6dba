"""Geometric impedance control law of the paper (Sec. 3, Appendix A.2), as pure functions.

Names follow the paper: reference (R, p) with body twist V_d, virtual displacement d = (d_R, d_p),
virtual target X_v = (R_v, p_v), pose error X_e, twist error V_e, wrench F = -K X_e - C V_e and
tau = J^T F. Everything is in the TCP frame, rotation first. K and C are applied by
`shared.compliance.stiffness_damping_apply` (the per-tick form of `stiffness_and_damping`), so
the controller and the recorder's labels share one definition of the compliance frames.

Beyond App. A.2's tau = J^T F, the law has the terms of Sec. 3's Eq. (imp-law) that the FR3 does
not provide itself (it compensates gravity only):
- damping D = 2 xi sqrt(Lambda K) with the operational-space inertia Lambda = (J M^-1 J^T)^-1,
  critically damped by default; App. A.2's c_i = 2 sqrt(k_i) stays as `damping="unit-mass"`;
- the Coriolis/centrifugal torque C(q, dq) dq (eta without gravity), from the robot's model
  when the backend has one (libfranka) and from pinocchio otherwise;
- optionally the feed-forward Lambda dV_d/dt.
The stretch of the spring, the virtual target's distance from the measured pose, is bounded
(`error_bound`): a reference walked away from the arm cannot make the spring pull harder.

The functions here are the readable numpy forms; the loop runs their compiled twins of the same
names in `gic_compiled` (`GICGains.compiled`), which the tests hold to these to 1e-9 Nm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg.lapack import dposv

from shared import se3
from shared.compliance import DAMPING_FORMS, damping_coefficients, spring_energy, stiffness_damping_apply

from . import gic_compiled


class ArmState(Protocol):
    """What the law reads from the robot each tick (`FR3Kinematics` after `update`)."""

    q: np.ndarray  # (7,)
    dq: np.ndarray  # (7,)
    T: np.ndarray  # (4, 4) TCP pose in the base frame
    J: np.ndarray  # (6, 7) body Jacobian at the TCP, rotation first
    V: np.ndarray  # (6,) TCP body twist J dq
    Minv: np.ndarray  # (7, 7) inverse joint-space inertia
    coriolis: np.ndarray | None  # (7,) C(q, dq) dq, when computed


class ReferenceLike(Protocol):
    """What the law reads from the reference (`scheduler.Reference`)."""

    pose: np.ndarray  # (4, 4) reference TCP pose X_d
    twist: np.ndarray  # (6,) reference body twist V_d
    stiffness: np.ndarray  # (6,) k = (k_R, k_p), diagonal in the compliance frames
    displacement: np.ndarray  # (6,) d = (d_R, d_p) in the TCP frame


def displacement_transform(d: np.ndarray) -> np.ndarray:
    """D = (Exp(d_R), d_p) as a 4x4: the virtual target is X_v = X_d D."""
    d = np.asarray(d, dtype=float)
    D = np.eye(4)
    D[:3, :3] = se3.exp_so3(d[:3])
    D[:3, 3] = d[3:6]
    return D


def virtual_target(R: np.ndarray, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X_v: R_v = R Exp(d_R), p_v = p + R d_p, i.e. X_v = X_d D with D = (Exp(d_R), d_p).

    d lives in the reference's TCP frame, hence R d_p for the base-frame offset.
    """
    R, d = np.asarray(R, dtype=float), np.asarray(d, dtype=float)
    return R @ se3.exp_so3(d[:3]), np.asarray(p, dtype=float) + R @ d[3:6]


def law_errors(T, V_b, T_d, V_d, d) -> tuple[np.ndarray, np.ndarray]:
    """Pose error X_e to the virtual target X_v = X_d D and twist error V_e, (6,) each.

    T, T_d: current and reference TCP poses (4x4); V_b, V_d, d: 6-vectors. Both errors come out
    of one relative transform E = X^-1 X_d:
    - X_e = [Log(R_v^T R); R^T (p - p_v)] is minus the decoupled Log of G = X^-1 X_v = E D
      (Log(R^T) = -Log(R));
    - V_e = V_b - Ad_E V_d, the paper's V_b - Ad_{X^-1 X_v} V_v relative to the virtual target
      (V_v = Ad_{D^-1} V_d for a slowly varying d), since Ad_{X^-1 X_v} Ad_{D^-1} = Ad_E.
    The paper's separate forms are the tests' oracle (tests/fixtures/gic_paper.py).
    """
    E = se3.inverse(np.asarray(T, dtype=float)) @ np.asarray(T_d, dtype=float)
    G = E @ displacement_transform(d)
    X_e = -np.concatenate([se3.log_so3(G[:3, :3]), G[:3, 3]])
    V_e = np.asarray(V_b, dtype=float) - se3.adjoint_apply(E[:3, :3], E[:3, 3], np.asarray(V_d, dtype=float))
    return X_e, V_e


_NO_TWIST = np.zeros(6)


def _norm3(v, i: int = 0) -> float:
    return math.sqrt(v[i] * v[i] + v[i + 1] * v[i + 1] + v[i + 2] * v[i + 2])


def task_wrench(k, d, X_e, V_e, c=None) -> np.ndarray:
    """F = -K X_e - C V_e (TCP frame, (torque, force)), K and C of (k, d) as in
    `shared.compliance.stiffness_and_damping`; `c` the damping coefficients (default 2 sqrt(k)).
    k, d, X_e, V_e are 6-sequences of floats."""
    return -np.array(stiffness_damping_apply(k, d, X_e, V_e, c))


def bound_error(X_e: np.ndarray, pos_max: float, rot_max: float) -> bool:
    """Shrink X_e in place to |X_e,R| <= rot_max, |X_e,p| <= pos_max; True when it did.

    |X_e,p| = |p - p_v| is the virtual target's distance from the measured TCP, so this bounds
    how far the spring is stretched however the reference and d place the target."""
    hit = False
    for i, bound in ((0, rot_max), (3, pos_max)):
        x, y, z = X_e[i], X_e[i + 1], X_e[i + 2]
        n = math.sqrt(x * x + y * y + z * z)
        if n > bound:
            f = bound / n
            X_e[i], X_e[i + 1], X_e[i + 2] = x * f, y * f, z * f
            hit = True
    return hit


def spring_potential(T, T_d, k, d, error_bound: tuple[float, float] | None = None) -> float:
    """The spring's potential 1/2 X_e^T K X_e (J) at pose T (4x4) for the reference T_d (4x4),
    k and d (6-vectors), with the law's bound on X_e: what the energy tank meters."""
    X_e, _ = law_errors(T, _NO_TWIST, T_d, _NO_TWIST, d)
    if error_bound is not None:
        bound_error(X_e, *error_bound)
    return spring_energy(k, d, X_e)


def law_params(error_bound=None, force_bound=None, gains: GICGains | None = None) -> np.ndarray:
    """The constant `params` vector of the compiled law (`gic_compiled.P_*`)."""
    g = gains or GICGains()
    p = np.zeros(gic_compiled.N_PARAMS)
    if error_bound is not None:
        p[gic_compiled.P_HAS_ERROR_BOUND] = 1.0
        p[gic_compiled.P_POS_MAX], p[gic_compiled.P_ROT_MAX] = error_bound
    if force_bound is not None:
        p[gic_compiled.P_HAS_FORCE_BOUND] = 1.0
        p[gic_compiled.P_MOMENT_MAX], p[gic_compiled.P_FORCE_MAX] = force_bound
    p[gic_compiled.P_CRITICAL] = 1.0 if g.damping == "critical" else 0.0
    p[gic_compiled.P_XI] = g.xi
    p[gic_compiled.P_SINGULAR_DAMPING] = g.singular_damping
    p[gic_compiled.P_POSTURE_K] = g.posture_stiffness
    p[gic_compiled.P_POSTURE_D] = g.posture_damping
    p[gic_compiled.P_TWIST_FILTER_S] = g.twist_filter_s
    p[gic_compiled.P_CORIOLIS] = 1.0 if g.coriolis else 0.0
    p[gic_compiled.P_FEEDFORWARD] = 1.0 if g.feedforward else 0.0
    p[gic_compiled.P_FEEDFORWARD_TAU] = g.feedforward_tau_s
    return p


def operational_inertia(J: np.ndarray, Minv: np.ndarray, damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(J M^-1, Lambda): the operational-space inertia Lambda = (J M^-1 J^T)^-1 at the TCP.

    Lambda^-1 gets `damping` on its diagonal to stay invertible at singularities; it is symmetric
    positive definite, so LAPACK's Cholesky solve (dposv) inverts it at a fifth of
    np.linalg.inv's call overhead at 6x6, with a least-squares fallback when exactly singular.
    (`gic_compiled.operational_inertia` writes the Cholesky solve out.)
    """
    JMinv = J @ Minv
    Lambda_inv = JMinv @ J.T
    Lambda_inv.flat[::7] += damping  # the diagonal of the 6x6
    _, Lambda, info = dposv(Lambda_inv, _EYE6)
    if info != 0:  # not positive definite: exactly singular without damping
        Lambda = np.linalg.pinv(Lambda_inv)
    return JMinv, Lambda


_EYE6 = np.eye(6)


def nullspace_torque(
    J: np.ndarray, Minv: np.ndarray, tau0: np.ndarray, damping: float = 1e-3, inertia=None
) -> np.ndarray:
    """N tau0 with the dynamically consistent projector N = I - J^T (J^+)^T, J^+ = M^-1 J^T Lambda.

    Dynamic consistency (Khatib) means the posture torque causes no TCP acceleration, so it
    does not disturb the compliant behaviour or the contact force the chunk asks for; a plain
    pseudo-inverse would only be statically consistent. Written without forming N:
    N tau0 = tau0 - J^T Lambda (J M^-1 tau0). `inertia`: `operational_inertia(J, Minv, damping)`
    when the caller has it already.
    """
    JMinv, Lambda = inertia if inertia is not None else operational_inertia(J, Minv, damping)
    return tau0 - J.T @ (Lambda @ (JMinv @ tau0))


@dataclass
class GICGains:
    """Gains the paper fixes outside the learned k: the nullspace posture spring and damper.

    Small on purpose: the posture term only keeps the redundant elbow from drifting. `posture`
    None (the default) holds the elbow where the first tick found it: a fixed home posture far
    from a task's start would swing the elbow at start-up and disturb the TCP.
    """

    posture: np.ndarray | None = None
    posture_stiffness: float = 5.0  # Nm/rad
    posture_damping: float = 1.0  # Nm s/rad
    singular_damping: float = 1e-3  # added to Lambda^-1's diagonal
    damping: str = "critical"  # "critical": D = 2 xi sqrt(Lambda K) (Sec. 3); "unit-mass": c = 2 sqrt(k) (A.2)
    xi: float = 1.0  # damping ratio of the "critical" form
    coriolis: bool = True  # add C(q, dq) dq (the robot compensates gravity only)
    feedforward: bool = False  # add Lambda dV_d/dt (V_d differentiated per tick, low-passed)
    feedforward_tau_s: float = 0.02  # s, the low-pass on dV_d/dt
    # s: low-pass on the reference twist the damper compares against. A chunk's twist is constant
    # per step and jumps at its knots; a critically damped law (c ~ 2 sqrt(10 kg k)) would turn
    # each jump into a torque step beyond the FCI's 1 Nm/ms.
    twist_filter_s: float = 0.01
    # Run the compiled law (`gic_compiled`); False runs the numpy forms here, the oracle it is tested against.
    compiled: bool = True

    def __post_init__(self) -> None:
        if self.damping not in DAMPING_FORMS:
            raise ValueError(f"damping must be one of {', '.join(DAMPING_FORMS)}, got {self.damping!r}")
        if not (math.isfinite(self.xi) and self.xi > 0.0):
            raise ValueError(f"xi must be positive, got {self.xi}")


class GICDiagnostics:
    """What the law computed on one tick, as arrays built on first access (the tick never reads them)."""

    __slots__ = (
        "_X_e",
        "_V_e",
        "_T_d",
        "_d",
        "tau_task",
        "tau_null",
        "tau_dyn",
        "damping",
        "dissipation",
        "bounded",
        "pressed",
        "Lambda",
    )

    def __init__(
        self,
        X_e,
        V_e,
        T_d,
        d,
        tau_task,
        tau_null,
        tau_dyn=None,
        damping=(),
        dissipation=0.0,
        bounded=False,
        pressed=False,
        Lambda=None,
    ):
        self._X_e, self._V_e, self._T_d, self._d = X_e, V_e, T_d, d
        self.tau_task = tau_task  # J^T F (7,)
        self.tau_null = tau_null  # nullspace posture torque (7,)
        self.tau_dyn = tau_dyn  # Coriolis (+ feed-forward) torque (7,), None when off
        self.damping = damping  # c, 6 floats in the compliance frames
        self.dissipation = dissipation  # W: V_e^T C V_e, the power the damper takes out (tank refill)
        self.bounded = bounded  # True when the spring's stretch hit the error bound
        self.pressed = pressed  # True when d was shortened to keep the spring within the force bound
        self.Lambda = Lambda  # (6, 6) operational-space inertia at the TCP this tick

    @property
    def pose_error(self) -> np.ndarray:
        """X_e (6,)."""
        return np.array(self._X_e)

    @property
    def twist_error(self) -> np.ndarray:
        """V_e (6,)."""
        return np.array(self._V_e)

    @property
    def virtual_target(self) -> np.ndarray:
        """X_v (4, 4)."""
        T_v = np.eye(4)
        T_v[:3, :3], T_v[:3, 3] = virtual_target(self._T_d[:3, :3], self._T_d[:3, 3], np.asarray(self._d))
        return T_v


class GICController:
    """The per-tick law: reference (X_d, V_d, k, d) and arm state -> joint torque.

    Gravity is left to the robot (FR3) or the sim, as in the paper; the Coriolis term and the
    damping's inertia come from the arm state (`ArmState.coriolis`, `J`, `Minv`).
    `error_bound` (m, rad): the largest spring stretch |X_e| (None: unbounded).
    `force_bound` (Nm, N): what the spring may exert while d presses, see `_press_within_bound`.
    `gains.compiled` (default) runs `gic_compiled.gic_tick`; otherwise the numpy forms below.
    Here the Coriolis torque and the feed-forward are added in Python; the controller's compiled
    tick (`tick_compiled.edge_tick`) adds both inside its one call.
    """

    def __init__(
        self,
        gains: GICGains | None = None,
        error_bound: tuple[float, float] | None = None,
        force_bound: tuple[float, float] | None = None,
    ):
        self.gains = gains or GICGains()
        self.error_bound = error_bound
        self.force_bound = force_bound
        self.posture = None if self.gains.posture is None else np.array(self.gains.posture, dtype=float)
        self._V_d_prev: np.ndarray | None = None
        self._A_d = np.zeros(6)  # low-passed dV_d/dt (feed-forward)
        self._V_f: np.ndarray | None = None  # low-passed V_d (the damper's reference twist), oracle
        self._filter = np.zeros(7)  # the compiled law's: [started, V_f]
        self._feedforward = np.zeros(13)  # the compiled tick's: [started, V_d of the last tick, A_d]
        self._params = law_params(error_bound, force_bound, self.gains)

    def _press_within_bound(self, T, T_d, k, d, X_e) -> tuple[np.ndarray, bool]:
        """X_e with d shortened (per space, along its own direction) so that the spring's moment and
        force |K X_e| stay within `force_bound`, or within what the reference alone already asks
        (d = 0) where that is more; (X_e, whether it shortened d).

        The safety layer bounds |k_1 d| (the spring along d at the reference); at the arm the
        spring also carries the reference's own error, e.g. a stiff transverse axis lagging a
        sliding tool. d exists to press: it adds force only up to the bound. Position control
        (d = 0) is untouched. The compliance frames stay those of the predicted d."""
        Kx = stiffness_damping_apply(k, d, X_e, _NO_TWIST, _NO_TWIST)
        out, hit = np.array(X_e, dtype=float), False
        for i, bound in ((0, self.force_bound[0]), (3, self.force_bound[1])):
            if _norm3(Kx, i) <= bound or (d[i] == 0.0 and d[i + 1] == 0.0 and d[i + 2] == 0.0):
                continue

            def spring(s: float, i=i) -> tuple[np.ndarray, float]:
                ds = np.array(d, dtype=float)
                ds[i : i + 3] = s * ds[i : i + 3]
                X, _ = law_errors(T, _NO_TWIST, T_d, _NO_TWIST, ds)
                if self.error_bound is not None:
                    bound_error(X, *self.error_bound)
                return X, _norm3(stiffness_damping_apply(k, d, X, _NO_TWIST, _NO_TWIST), i)

            X0, f0 = spring(0.0)
            limit = max(bound, f0)
            lo, X_lo = 0.0, X0
            hi = 1.0
            for _ in range(8):  # |K X_e(s)| grows with s from f0: bisect for the largest s within limit
                mid = 0.5 * (lo + hi)
                X_mid, f_mid = spring(mid)
                if f_mid <= limit:
                    lo, X_lo = mid, X_mid
                else:
                    hi = mid
            out[i : i + 3] = X_lo[i : i + 3]
            hit = True
        return out, hit

    def _wrench_within_bound(self, T, T_d, k, d, V_e, c, F: np.ndarray) -> bool:
        """Scale F's moment and force in place to the force bound, or to what the law would give
        with d = 0 where that is more, while d presses; True when it did.

        `_press_within_bound` holds the spring there; this holds the spring and the damper
        together, so a tool sliding under a pressing d does not add its damping on top."""
        hit = False
        for i, bound in ((0, self.force_bound[0]), (3, self.force_bound[1])):
            n = math.sqrt(F[i] ** 2 + F[i + 1] ** 2 + F[i + 2] ** 2)
            if n <= bound or (d[i] == 0.0 and d[i + 1] == 0.0 and d[i + 2] == 0.0):
                continue
            d0 = np.array(d, dtype=float)
            d0[i : i + 3] = 0.0
            X0, _ = law_errors(T, _NO_TWIST, T_d, _NO_TWIST, d0)
            if self.error_bound is not None:
                bound_error(X0, *self.error_bound)
            F0 = stiffness_damping_apply(k, d, X0, V_e, c)  # the same gains, no displacement
            limit = max(bound, _norm3(F0, i))
            if n > limit:
                F[i : i + 3] *= limit / n
                hit = True
        return hit

    def compute_torque(
        self, state: ArmState, reference: ReferenceLike, dt: float = 1e-3
    ) -> tuple[np.ndarray, np.ndarray, GICDiagnostics]:
        """(tau (7,), wrench F (6,) in the TCP frame, diagnostics); `dt` the tick (twist filter, feed-forward)."""
        if self.posture is None:
            self.posture = np.array(state.q, dtype=float)
        if self.gains.compiled:
            tau, F, diag = self._compiled(state, reference, dt)
        else:
            tau, F, diag = self._oracle(state, reference, dt)
        g = self.gains
        if g.feedforward:
            V_d = reference.twist
            if self._V_d_prev is not None and dt > 0.0:
                a = dt / (g.feedforward_tau_s + dt)
                self._A_d += a * ((V_d - self._V_d_prev) / dt - self._A_d)
            self._V_d_prev = np.array(V_d, dtype=float)
            F = F + diag.Lambda @ self._A_d
            diag.tau_task = state.J.T @ F
            tau = diag.tau_task + diag.tau_null
        if g.coriolis and getattr(state, "coriolis", None) is not None:
            diag.tau_dyn = state.coriolis
            tau = tau + diag.tau_dyn
        return tau, F, diag

    def _compiled(self, state: ArmState, reference: ReferenceLike, dt: float):
        out = np.empty(gic_compiled.OUT_SIZE)  # fresh per tick: the outputs below are views of it
        d = reference.displacement
        dissipation, bounded, pressed = gic_compiled.gic_tick(
            state.T,
            state.V,
            reference.pose,
            reference.twist,
            reference.stiffness,
            d,
            state.J,
            state.Minv,
            state.q,
            state.dq,
            self.posture,
            self._params,
            dt,
            self._filter,
            out,
        )
        o = gic_compiled
        F = out[o.O_F : o.O_F + 6]
        diag = GICDiagnostics(
            out[o.O_X_E : o.O_X_E + 6],
            out[o.O_V_E : o.O_V_E + 6],
            reference.pose,
            d,
            out[o.O_TAU_TASK : o.O_TAU_TASK + 7],
            out[o.O_TAU_NULL : o.O_TAU_NULL + 7],
            None,
            out[o.O_C : o.O_C + 6],
            dissipation,
            bounded,
            pressed,
            out[o.O_LAMBDA : o.O_LAMBDA + 36].reshape(6, 6),
        )
        return out[o.O_TAU : o.O_TAU + 7], F, diag

    def _oracle(self, state: ArmState, reference: ReferenceLike, dt: float):
        """The law in its numpy forms, the paper's symbols one to one."""
        g = self.gains
        T_d = reference.pose
        k = reference.stiffness
        d = reference.displacement
        V_d = reference.twist
        if g.twist_filter_s > 0.0:
            if self._V_f is None:
                self._V_f = np.array(V_d, dtype=float)
            else:
                a = dt / (g.twist_filter_s + dt)
                self._V_f = V_d = self._V_f + a * (V_d - self._V_f)
        X_e, V_e = law_errors(state.T, state.V, T_d, V_d, d)
        bounded = self.error_bound is not None and bound_error(X_e, *self.error_bound)
        pressed = False
        if self.force_bound is not None:
            X_e, pressed = self._press_within_bound(state.T, T_d, k, d, X_e)
        inertia = operational_inertia(state.J, state.Minv, g.singular_damping)
        Lambda = inertia[1]
        c = np.array(damping_coefficients(k, d, Lambda if g.damping == "critical" else None, g.xi))
        F = task_wrench(k, d, X_e, V_e, c)
        if self.force_bound is not None:
            pressed = self._wrench_within_bound(state.T, T_d, k, d, V_e, c, F) or pressed
        # Power the damper dissipates: V_e^T C V_e, with C applied in the compliance frames.
        CV = stiffness_damping_apply(_NO_TWIST, d, _NO_TWIST, V_e, c)
        dissipation = float(np.dot(CV, V_e))
        tau_task = state.J.T @ F
        tau0 = g.posture_stiffness * (self.posture - state.q) - g.posture_damping * state.dq
        tau_null = nullspace_torque(state.J, state.Minv, tau0, inertia=inertia)
        tau = tau_task + tau_null
        return (
            tau,
            F,
            GICDiagnostics(X_e, V_e, T_d, d, tau_task, tau_null, None, c, dissipation, bounded, pressed, Lambda),
        )
