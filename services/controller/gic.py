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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg.lapack import dposv

from shared import se3
from shared.compliance import DAMPING_FORMS, damping_coefficients, spring_energy, stiffness_damping_apply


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


def virtual_target(R: np.ndarray, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X_v: R_v = R Exp(d_R), p_v = p + R d_p, i.e. X_v = X_d D with D = (Exp(d_R), d_p).

    d lives in the reference's TCP frame, hence R d_p for the base-frame offset.
    """
    rows = [[*r, t] for r, t in zip(np.asarray(R).tolist(), np.asarray(p).tolist(), strict=True)]
    X_v = np.array(_compose_displacement(rows, np.asarray(d, dtype=float).tolist()))
    return X_v[:, :3], X_v[:, 3]


def _compose_displacement(E: list[list[float]], d: list[float]) -> list[list[float]]:
    """E D for E as 3 rows of 4 and D = (Exp(d_R), d_p): rows of the product (3 of 4).

    With E = X_d this is the virtual target; the law uses it with E = X^-1 X_d."""
    (e00, e01, e02, ex), (e10, e11, e12, ey), (e20, e21, e22, ez) = E
    px, py, pz = d[3], d[4], d[5]
    t = (ex + e00 * px + e01 * py + e02 * pz, ey + e10 * px + e11 * py + e12 * pz, ez + e20 * px + e21 * py + e22 * pz)
    if d[0] == 0.0 and d[1] == 0.0 and d[2] == 0.0:
        return [[e00, e01, e02, t[0]], [e10, e11, e12, t[1]], [e20, e21, e22, t[2]]]
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = se3.exp_so3_rows(d[0], d[1], d[2])
    return [
        [e00 * a00 + e01 * a10 + e02 * a20, e00 * a01 + e01 * a11 + e02 * a21, e00 * a02 + e01 * a12 + e02 * a22, t[0]],
        [e10 * a00 + e11 * a10 + e12 * a20, e10 * a01 + e11 * a11 + e12 * a21, e10 * a02 + e11 * a12 + e12 * a22, t[1]],
        [e20 * a00 + e21 * a10 + e22 * a20, e20 * a01 + e21 * a11 + e22 * a21, e20 * a02 + e21 * a12 + e22 * a22, t[2]],
    ]


def law_errors(T, V_b, T_d, V_d, d) -> tuple[list[float], list[float]]:
    """Pose error X_e to the virtual target X_v = X_d D and twist error V_e, 6 floats each.

    T, T_d: current and reference TCP poses as rows (`.tolist()` of the 4x4); V_b, V_d, d:
    6 floats. Both errors come out of one relative transform E = X^-1 X_d:
    - X_e = [Log(R_v^T R); R^T (p - p_v)] is minus the decoupled Log of X^-1 X_v = E D
      (Log(R^T) = -Log(R)), see `pose_error`;
    - V_e = V_b - Ad_E V_d, see `twist_error` (relative to the virtual target, through
      Ad_{X^-1 X_v} Ad_{D^-1} V_d = Ad_E V_d).
    """
    E = se3.relative_rows(T, T_d)
    G = _compose_displacement(E, d)  # X^-1 X_v
    wx, wy, wz = se3.log_so3_rows(G)
    X_e = [-wx, -wy, -wz, -G[0][3], -G[1][3], -G[2][3]]
    AdV = se3.adjoint_apply_rows(E, (E[0][3], E[1][3], E[2][3]), V_d)
    V_e = [V_b[0] - AdV[0], V_b[1] - AdV[1], V_b[2] - AdV[2], V_b[3] - AdV[3], V_b[4] - AdV[4], V_b[5] - AdV[5]]
    return X_e, V_e


_NO_DISPLACEMENT = [0.0] * 6
_NO_TWIST = [0.0] * 6


def _norm3(v, i: int = 0) -> float:
    return math.sqrt(v[i] * v[i] + v[i + 1] * v[i + 1] + v[i + 2] * v[i + 2])


def pose_error(T: np.ndarray, T_v: np.ndarray) -> np.ndarray:
    """Decoupled TCP-frame pose error X_e = [Log(R_v^T R); R^T (p - p_v)].

    R is the current TCP rotation, so p_e is expressed in the current TCP frame like the wrench
    that J_b^T maps; it depends only on X_v^-1 X, which makes the law coordinate-free.
    """
    return np.array(law_errors(T.tolist(), _NO_TWIST, T_v.tolist(), _NO_TWIST, _NO_DISPLACEMENT)[0])


def virtual_target_twist(V_d: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Body twist V_v of the virtual target X_v = X_d D for a slowly varying d: Ad_{D^-1} V_d.

    d is interpolated linearly between knots 0.1 s apart and smoothed by the safety layer, so
    its rate is neglected (differentiating it would only inject the knots' corners).
    """
    return se3.adjoint_inv_apply(se3.exp_so3(d[:3]), d[3:6], V_d)


def twist_error(V_b: np.ndarray, V_v: np.ndarray, T: np.ndarray, T_v: np.ndarray) -> np.ndarray:
    """V_e = V_b - Ad_{X^-1 X_v} V_v: Eq. (se3-error) of the paper, relative to the virtual target.

    V_v is the virtual target's body twist (`virtual_target_twist`); the adjoint carries it from
    the virtual target's frame into the current TCP frame, where V_b lives. Because
    X_v = X_d D, Ad_{X^-1 X_v} Ad_{D^-1} V_d = Ad_{X^-1 X_d} V_d: the same error comes out of
    twist_error(V_b, V_d, T, T_d), which `law_errors` uses (one adjoint instead of two).
    """
    return np.array(law_errors(T.tolist(), V_b.tolist(), T_v.tolist(), V_v.tolist(), _NO_DISPLACEMENT)[1])


def task_wrench(k, d, X_e, V_e, c=None) -> np.ndarray:
    """F = -K X_e - C V_e (TCP frame, (torque, force)), K and C of (k, d) as in
    `shared.compliance.stiffness_and_damping`; `c` the damping coefficients (default 2 sqrt(k)).
    k, d, X_e, V_e are 6-sequences of floats."""
    return -np.array(stiffness_damping_apply(k, d, X_e, V_e, c))


def bound_error(X_e: list[float], pos_max: float, rot_max: float) -> bool:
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
    """The spring's potential 1/2 X_e^T K X_e (J) at pose T (rows) for the reference T_d (rows),
    k and d (6 floats each), with the law's bound on X_e: what the energy tank meters."""
    X_e, _ = law_errors(T, _NO_TWIST, T_d, _NO_TWIST, d)
    if error_bound is not None:
        bound_error(X_e, *error_bound)
    return spring_energy(k, d, X_e)


def operational_inertia(J: np.ndarray, Minv: np.ndarray, damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(J M^-1, Lambda): the operational-space inertia Lambda = (J M^-1 J^T)^-1 at the TCP.

    Lambda^-1 gets `damping` on its diagonal to stay invertible at singularities; it is symmetric
    positive definite, so LAPACK's Cholesky solve (dposv) inverts it at a fifth of
    np.linalg.inv's call overhead at 6x6, with a least-squares fallback when exactly singular.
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
        self._V_f: list[float] | None = None  # low-passed V_d (the damper's reference twist)

    def _press_within_bound(self, T, T_d, k, d, X_e) -> tuple[list[float], bool]:
        """X_e with d shortened (per space, along its own direction) so that the spring's moment and
        force |K X_e| stay within `force_bound`, or within what the reference alone already asks
        (d = 0) where that is more; (X_e, whether it shortened d).

        The safety layer bounds |k_1 d| (the spring along d at the reference); at the arm the
        spring also carries the reference's own error, e.g. a stiff transverse axis lagging a
        sliding tool. d exists to press: it adds force only up to the bound. Position control
        (d = 0) is untouched. The compliance frames stay those of the predicted d."""
        Kx = stiffness_damping_apply(k, d, X_e, _NO_TWIST, _NO_TWIST)
        out, hit = X_e, False
        for i, bound in ((0, self.force_bound[0]), (3, self.force_bound[1])):
            if _norm3(Kx, i) <= bound or (d[i] == 0.0 and d[i + 1] == 0.0 and d[i + 2] == 0.0):
                continue

            def spring(s: float, i=i) -> tuple[list[float], float]:
                ds = list(d)
                ds[i], ds[i + 1], ds[i + 2] = s * d[i], s * d[i + 1], s * d[i + 2]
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
            out = [*X_lo[:3], *out[3:]] if i == 0 else [*out[:3], *X_lo[3:]]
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
            d0 = list(d)
            d0[i] = d0[i + 1] = d0[i + 2] = 0.0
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
        """(tau (7,), wrench F (6,) in the TCP frame, diagnostics); `dt` the tick (feed-forward only).

        The errors and the wrench are computed on Python floats (`law_errors`, `task_wrench`):
        at 3x3 and 6-vectors a numpy call costs more than its arithmetic, and this runs at 1 kHz.
        """
        g = self.gains
        T_d = reference.pose
        k = reference.stiffness.tolist()
        d = reference.displacement.tolist()
        V_d = reference.twist.tolist()
        if g.twist_filter_s > 0.0:
            if self._V_f is None:
                self._V_f = V_d
            else:
                a = dt / (g.twist_filter_s + dt)
                self._V_f = V_d = [x + a * (v - x) for x, v in zip(self._V_f, V_d, strict=True)]
        T_rows, T_d_rows = state.T.tolist(), T_d.tolist()
        X_e, V_e = law_errors(T_rows, state.V.tolist(), T_d_rows, V_d, d)
        bounded = self.error_bound is not None and bound_error(X_e, *self.error_bound)
        pressed = False
        if self.force_bound is not None:
            X_e, pressed = self._press_within_bound(T_rows, T_d_rows, k, d, X_e)
        inertia = operational_inertia(state.J, state.Minv, g.singular_damping)
        Lambda = inertia[1]
        c = damping_coefficients(k, d, Lambda if g.damping == "critical" else None, g.xi)
        F = task_wrench(k, d, X_e, V_e, c)
        if self.force_bound is not None:
            pressed = self._wrench_within_bound(T_rows, T_d_rows, k, d, V_e, c, F) or pressed
        # Power the damper dissipates: V_e^T C V_e, with C applied in the compliance frames.
        CV = stiffness_damping_apply(_NO_TWIST, d, _NO_TWIST, V_e, c)
        dissipation = sum(a * b for a, b in zip(CV, V_e, strict=True))
        tau_dyn = None
        if g.feedforward:
            V_d = reference.twist
            if self._V_d_prev is not None and dt > 0.0:
                a = dt / (g.feedforward_tau_s + dt)
                self._A_d += a * ((V_d - self._V_d_prev) / dt - self._A_d)
            self._V_d_prev = np.array(V_d, dtype=float)
            F = F + Lambda @ self._A_d
        tau_task = state.J.T @ F
        if g.coriolis and getattr(state, "coriolis", None) is not None:
            tau_dyn = state.coriolis
        if self.posture is None:
            self.posture = np.array(state.q, dtype=float)
        tau0 = g.posture_stiffness * (self.posture - state.q) - g.posture_damping * state.dq
        tau_null = nullspace_torque(state.J, state.Minv, tau0, inertia=inertia)
        tau = tau_task + tau_null if tau_dyn is None else tau_task + tau_null + tau_dyn
        return (
            tau,
            F,
            GICDiagnostics(X_e, V_e, T_d, d, tau_task, tau_null, tau_dyn, c, dissipation, bounded, pressed, Lambda),
        )
