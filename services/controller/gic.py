"""Geometric impedance control law of the paper (Sec. 3, Appendix A.2), as pure functions.

Names follow the paper: reference (R, p) with body twist V_d, virtual displacement d = (d_R, d_p),
virtual target X_v = (R_v, p_v), pose error X_e, twist error V_e, wrench F = -K X_e - C V_e and
tau = J^T F. Everything is in the TCP frame, rotation first. K and C come from
`shared.compliance.stiffness_and_damping`, so the controller and the recorder's labels share
one definition of the compliance frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from shared import se3
from shared.compliance import stiffness_and_damping

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


class ArmState(Protocol):
    """What the law reads from the robot each tick (`FR3Kinematics` after `update`)."""

    q: np.ndarray  # (7,)
    dq: np.ndarray  # (7,)
    T: np.ndarray  # (4, 4) TCP pose in the base frame
    J: np.ndarray  # (6, 7) body Jacobian at the TCP, rotation first
    V: np.ndarray  # (6,) TCP body twist J dq
    Minv: np.ndarray  # (7, 7) inverse joint-space inertia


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
    if d[0] == 0.0 and d[1] == 0.0 and d[2] == 0.0:
        return R, p + R @ d[3:6]  # Exp(0) = I, the common case of a purely translational d
    return R @ se3.exp_so3(d[:3]), p + R @ d[3:6]


def pose_error(T: np.ndarray, T_v: np.ndarray) -> np.ndarray:
    """Decoupled TCP-frame pose error X_e = [Log(R_v^T R); R^T (p - p_v)].

    R is the current TCP rotation, so p_e is expressed in the current TCP frame like the wrench
    that J_b^T maps; it depends only on X_v^-1 X, which makes the law coordinate-free.
    """
    R = T[:3, :3]
    X_e = np.empty(6)
    X_e[:3] = se3.log_so3(T_v[:3, :3].T @ R)
    X_e[3:] = R.T @ (T[:3, 3] - T_v[:3, 3])
    return X_e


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
    twist_error(V_b, V_d, T, T_d), which `GICController` uses (one adjoint instead of two).
    """
    R = T[:3, :3]
    return V_b - se3.adjoint_apply(R.T @ T_v[:3, :3], R.T @ (T_v[:3, 3] - T[:3, 3]), V_v)


def task_wrench(X_e: np.ndarray, V_e: np.ndarray, K: np.ndarray, C: np.ndarray) -> np.ndarray:
    """F = -K X_e - C V_e (TCP frame, (torque, force))."""
    return -(K @ X_e) - C @ V_e


def nullspace_torque(J: np.ndarray, Minv: np.ndarray, tau0: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """N tau0 with the dynamically consistent projector N = I - J^T (J^+)^T, J^+ = M^-1 J^T Lambda.

    Dynamic consistency (Khatib) means the posture torque causes no TCP acceleration, so it
    does not disturb the compliant behaviour or the contact force the chunk asks for; a plain
    pseudo-inverse would only be statically consistent. Lambda^-1 = J M^-1 J^T gets `damping`
    on its diagonal to stay invertible at singularities. Written without forming N:
    N tau0 = tau0 - J^T Lambda (J M^-1 tau0).
    """
    JMinv = J @ Minv
    Lambda_inv = JMinv @ J.T
    Lambda_inv.flat[::7] += damping  # the diagonal of the 6x6
    return tau0 - J.T @ np.linalg.solve(Lambda_inv, JMinv @ tau0)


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


class GICDiagnostics(NamedTuple):
    pose_error: np.ndarray  # X_e (6,)
    twist_error: np.ndarray  # V_e (6,)
    virtual_target: np.ndarray  # X_v (4, 4)
    tau_task: np.ndarray  # J^T F (7,)
    tau_null: np.ndarray  # nullspace posture torque (7,)


class GICController:
    """The per-tick law: reference (X_d, V_d, k, d) and arm state -> joint torque.

    Gravity and the arm's own dynamics are left to the robot (FR3) or the sim, as in the paper.
    """

    def __init__(self, gains: GICGains | None = None):
        self.gains = gains or GICGains()
        self.posture = None if self.gains.posture is None else np.array(self.gains.posture, dtype=float)
        self._kc_key: bytes = b""
        self._KC: tuple[np.ndarray, np.ndarray] = (np.zeros((6, 6)), np.zeros((6, 6)))

    def _stiffness_and_damping(self, k: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K, C for (k, d), reused while both are unchanged (hold, constant-gain chunks)."""
        key = k.tobytes() + d.tobytes()
        if key != self._kc_key:
            self._KC = stiffness_and_damping(k, d)
            self._kc_key = key
        return self._KC

    def compute_torque(
        self, state: ArmState, reference: ReferenceLike
    ) -> tuple[np.ndarray, np.ndarray, GICDiagnostics]:
        """(tau (7,), wrench F (6,) in the TCP frame, diagnostics)."""
        T_d, d = reference.pose, reference.displacement
        R_v, p_v = virtual_target(T_d[:3, :3], T_d[:3, 3], d)
        T_v = np.empty((4, 4))
        T_v[:3, :3] = R_v
        T_v[:3, 3] = p_v
        T_v[3] = _LAST_ROW
        X_e = pose_error(state.T, T_v)
        V_e = twist_error(state.V, reference.twist, state.T, T_d)  # = relative to X_v, see twist_error
        K, C = self._stiffness_and_damping(reference.stiffness, d)
        F = task_wrench(X_e, V_e, K, C)
        tau_task = state.J.T @ F
        g = self.gains
        if self.posture is None:
            self.posture = np.array(state.q, dtype=float)
        tau0 = g.posture_stiffness * (self.posture - state.q) - g.posture_damping * state.dq
        tau_null = nullspace_torque(state.J, state.Minv, tau0, g.singular_damping)
        return tau_task + tau_null, F, GICDiagnostics(X_e, V_e, T_v, tau_task, tau_null)
