"""FR3 kinematics and mass matrix from franky-sim's URDF through pinocchio: the one definition of the
TCP that the controller (control law) and the recorder (TCP poses of a demonstration) share.
Needs pinocchio and franky-sim (the `edge` or `recorder` extra), so `shared` does not import it.

TCP frame (docs/architecture.md "Conventions"): the Franka hand frame, i.e. the flange (link8,
0.107 m along link7 z) turned by -pi/4 about its z axis, shifted 0.1034 m along that z. This is
`fr3_hand_tcp` of franky-sim's `fr3.urdf` and agrees with its MuJoCo model (body "hand" at
pos 0 0 0.107, quat (0.9238795, 0, 0, -0.3826834) = Rz(-pi/4) in link7). The hand's rotation
matters: it fixes which TCP axes a chunk's stiffness and displacement refer to, and the policy
and recorder see the same axes through FK on the same frame.

`fr3.urdf` is used rather than `fr3_clean.urdf` because it carries the hand's inertia and the
TCP frame itself; its two finger joints are locked (they do not belong to the arm's dynamics
here), leaving the 7 arm joints. No geometry is loaded: meshes are not needed.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from shared.fr3 import ARMATURE, HOME_Q, JOINT_NAMES

URDF_PACKAGE = "franky_sim"
URDF_RESOURCE = "assets/fr3.urdf"
TCP_FRAME = "fr3_hand_tcp"


_ZERO7 = np.zeros(7)


def _symmetric(A: np.ndarray) -> np.ndarray:
    """The symmetric matrix whose upper triangle is A's."""
    return np.triu(A) + np.triu(A, 1).T


def urdf_path() -> Path:
    """The FR3 URDF shipped by the installed franky-sim package."""
    return Path(str(importlib.resources.files(URDF_PACKAGE).joinpath(URDF_RESOURCE)))


def build_arm_model(urdf: str | Path | None = None, armature=ARMATURE) -> pin.Model:
    """The 7-joint FR3 arm model: URDF loaded, every non-arm joint locked at zero."""
    full = pin.buildModelFromUrdf(str(urdf or urdf_path()))
    lock = [full.getJointId(name) for name in full.names[1:] if name not in JOINT_NAMES]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    if model.nq != 7 or tuple(model.names[1:]) != JOINT_NAMES:
        raise ValueError(f"expected the FR3 arm joints {JOINT_NAMES}, got {tuple(model.names[1:])}")
    model.armature = np.asarray(armature, dtype=float)
    return model


class FR3Kinematics:
    """Per-tick kinematic state of the arm at the TCP: pose T, body Jacobian J, body twist V, M^-1.

    Call `update(q, dq)` once per tick, then read the attributes. The Jacobian is rotation first,
    in the TCP frame (pinocchio's LOCAL Jacobian, reordered from its (v, w) to (w, v)), so
    V = J dq and tau = J^T F for a TCP-frame wrench F = (torque, force). The law needs only
    M^-1 (nullspace projector); M itself is computed on demand (`mass_matrix`). The next
    `update` overwrites the attributes (J in place): copy what must outlive a tick.
    """

    def __init__(self, urdf: str | Path | None = None, tcp_frame: str = TCP_FRAME, armature=ARMATURE):
        self.model = build_arm_model(urdf, armature)
        self.data = self.model.createData()
        # C(q, dq) dq is RNEA at zero acceleration on a model without gravity (one pass); off until
        # a user asks (`with_coriolis`): the recorder needs poses only.
        self._model_no_gravity = self.model.copy()
        self._model_no_gravity.gravity.setZero()
        self._data_no_gravity = self._model_no_gravity.createData()
        self.with_coriolis = False
        self.coriolis: np.ndarray | None = None
        if not self.model.existFrame(tcp_frame):
            raise ValueError(f"frame {tcp_frame!r} not in the URDF")
        self.tcp_id = self.model.getFrameId(tcp_frame)
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.tau_max = self.model.effortLimit.copy()
        self.dq_max = self.model.velocityLimit.copy()
        self.q = np.zeros(7)
        self.dq = np.zeros(7)
        self.T = np.eye(4)
        self.J = np.zeros((6, 7))
        self.V = np.zeros(6)
        self.Minv = np.eye(7)
        # Some pinocchio versions fill only the upper triangle of M and M^-1: find out once.
        probe = np.array(HOME_Q)
        Minv = pin.computeMinverse(self.model, self.data, probe)
        self._mirror = not np.allclose(Minv, Minv.T)

    def update(self, q, dq, coriolis=None) -> FR3Kinematics:
        """Recompute everything for joint positions q and velocities dq (7 each).

        `coriolis`: C(q, dq) dq as the robot's own model gives it (libfranka); otherwise, with
        `with_coriolis`, pinocchio computes it from the URDF."""
        model, data = self.model, self.data
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        # computeJointJacobians runs the forward kinematics it needs.
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, self.tcp_id)
        J6 = pin.getFrameJacobian(model, data, self.tcp_id, pin.LOCAL)
        J = self.J
        J[:3] = J6[3:]
        J[3:] = J6[:3]
        self.T = data.oMf[self.tcp_id].homogeneous
        self.V = J @ dq
        Minv = pin.computeMinverse(model, data, q)
        self.Minv = _symmetric(Minv) if self._mirror else Minv
        self.q = q
        self.dq = dq
        if coriolis is not None:
            self.coriolis = np.asarray(coriolis, dtype=float)
        elif self.with_coriolis:
            self.coriolis = pin.rnea(self._model_no_gravity, self._data_no_gravity, q, dq, _ZERO7)
        else:
            self.coriolis = None
        return self

    def mass_matrix(self) -> np.ndarray:
        """Joint-space inertia M (7x7, armature included) at the last `update`."""
        M = pin.crba(self.model, self.data, self.q).copy()
        return _symmetric(M) if not np.allclose(M, M.T) else M

    def forward(self, q) -> np.ndarray:
        """TCP pose (4x4, base frame) at q, without touching the per-tick state."""
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return data.oMf[self.tcp_id].homogeneous.copy()
