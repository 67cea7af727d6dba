"""The FR3-like robot interface of the sim: torque commands, gripper, F/T, safety reflex.

Commands are joint torques without gravity (the model's gravcomp adds it), clipped to the FR3
limits; a non-finite command is refused and the last valid one kept, with the fault
reported. The F/T reading is compensated for the static load below the sensor (hand,
fingers, a held tool: like the FR3's configured end-effector load) and expressed in the TCP
frame as the wrench the robot exerts on its environment, rotation first (torque, force).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.sim.model import GRIPPER_MAX_WIDTH, TORQUE_LIMITS, Ids
from shared import se3
from shared.wrench import GRAVITY, contact_wrench_from_reading, transform_wrench


@dataclass(frozen=True)
class SafetyThresholds:
    """Reflex thresholds of the emulated FR3 safety stop (configurable; FR3-reflex-like defaults)."""

    tcp_force: float = 60.0  # N, external force at the TCP
    tcp_torque: float = 15.0  # Nm
    joint_torque: tuple[float, ...] = (40.0, 40.0, 36.0, 36.0, 24.0, 20.0, 16.0)  # Nm, external, per joint


@dataclass
class CommandLog:
    rejected: int = 0
    clipped: int = 0
    faults: list[str] = field(default_factory=list)


class RobotInterface:
    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, safety: SafetyThresholds) -> None:
        self.model, self.data, self.ids = model, data, Ids.of(model)
        self.safety = safety
        self.tau = np.zeros(7)
        self.gripper_width = GRIPPER_MAX_WIDTH
        self.log = CommandLog()
        self.reflex: str | None = None
        hand = self.ids.hand_body
        # Bodies below the sensor: the hand and everything attached to it (fingers, tool).
        self._load_bodies = np.array([b for b in range(model.nbody) if self._is_below(b, hand)], dtype=int)
        self._load_masses = model.body_mass[self._load_bodies].copy()
        self._load_mass = float(self._load_masses.sum())
        # Sensor and TCP are sites of the hand: the TCP in the sensor frame is the model's constant.
        if model.site_bodyid[self.ids.ft_site] != model.site_bodyid[self.ids.tcp_site]:
            raise ValueError("the F/T sensor and the TCP must be sites of one body (the hand)")
        self._T_s_tcp = se3.inverse(_site_in_body(model, self.ids.ft_site)) @ _site_in_body(model, self.ids.tcp_site)
        self._T_s_tcp.flags.writeable = False
        # For the reflex's cheap bound (tcp_wrench_bounds).
        self._load_weight = self._load_mass * float(np.linalg.norm(GRAVITY))
        self._tcp_offset = float(np.linalg.norm(self._T_s_tcp[:3, 3]))
        self._com_radius: float | None = None
        self._joint_torque_limits = np.asarray(safety.joint_torque, dtype=float)
        self._joint_limits = np.array(TORQUE_LIMITS)
        self._neg_joint_limits = -self._joint_limits

    def _is_below(self, body: int, ancestor: int) -> bool:
        while body > 0:
            if body == ancestor:
                return True
            body = self.model.body_parentid[body]
        return False

    # --- commands ---------------------------------------------------------------------
    def command(self, torque: np.ndarray, gripper: float | None = None) -> None:
        torque = np.asarray(torque, dtype=float)
        if torque.shape != (7,) or not np.isfinite(torque).all():
            self.log.rejected += 1
            reason = "torque_shape" if torque.shape != (7,) else "non_finite_torque"
            if reason not in self.log.faults:
                self.log.faults.append(reason)
        else:
            # np.clip's dispatch costs more than the two ufuncs on a 7-vector at 1 kHz.
            clipped = np.minimum(np.maximum(torque, self._neg_joint_limits), self._joint_limits)
            if (clipped != torque).any():
                self.log.clipped += 1
            self.tau = clipped
        if gripper is not None and math.isfinite(gripper):
            self.gripper_width = min(max(float(gripper), 0.0), GRIPPER_MAX_WIDTH)
        self.apply()

    def apply(self) -> None:
        """Write the held command into the model controls (zero-order hold between commands)."""
        d = self.data
        d.ctrl[self.ids.arm_act] = 0.0 if self.reflex else self.tau
        d.ctrl[self.ids.hand_act] = self.gripper_width / GRIPPER_MAX_WIDTH * 255.0

    # --- measurements -----------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.ids.tcp_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.ids.tcp_site]
        return T

    def tcp_twist(self) -> np.ndarray:
        """Body twist (omega, v) of the TCP, in the TCP frame."""
        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.ids.tcp_site, v, 1)
        return v  # MuJoCo's object velocity is (rot, lin): our order already

    def ft_raw(self) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """The wrist sensor's raw reading (torque, force; sensor frame, load included), the load's
        mass and centre of mass (sensor frame), and the TCP pose in the sensor frame."""
        d, ids = self.data, self.ids
        reading = np.concatenate(
            [
                d.sensordata[ids.ft_torque_adr : ids.ft_torque_adr + 3],
                d.sensordata[ids.ft_force_adr : ids.ft_force_adr + 3],
            ]
        )
        R_s = d.site_xmat[ids.ft_site].reshape(3, 3)
        p_s = d.site_xpos[ids.ft_site]
        # The load below the sensor: hand, fingers, a mounted tool (the fingers move, so its
        # centre of mass is read every call; the masses are the model's).
        com_w = self._load_masses @ d.xipos[self._load_bodies] / self._load_mass
        return reading, self._load_mass, R_s.T @ (com_w - p_s), self._T_s_tcp

    def wrench_tcp(self) -> np.ndarray:
        """Compensated wrench the robot exerts on the environment, at the TCP, in the TCP frame."""
        reading, mass, com_s, T_s_tcp = self.ft_raw()
        R_s = self.data.site_xmat[self.ids.ft_site].reshape(3, 3)
        wrench_s = contact_wrench_from_reading(reading, R_s, mass, com_s)  # static compensation
        return transform_wrench(wrench_s, T_s_tcp)

    def external_joint_torque(self) -> np.ndarray:
        """Joint torques caused by contacts and limits (what the FR3's collision detection sees)."""
        return self.data.qfrc_constraint[self.ids.arm_dof].copy()

    def measured_torque(self) -> np.ndarray:
        """Link-side joint torque as the FR3 reports it: command + gravity."""
        d = self.data
        return d.actuator_force[self.ids.arm_act] + d.qfrc_gravcomp[self.ids.arm_dof]

    def measured_gripper_width(self) -> float:
        return float(self.data.qpos[self.ids.finger_qpos].sum())

    def check_reflex(self) -> str | None:
        """The emulated safety stop: latches, and from then on the arm gets no torque."""
        if self.reflex:
            return self.reflex
        if self.data.nefc == 0:  # no contact and no limit active: nothing external acts on the arm
            return None
        force = torque = 0.0
        f_bound, t_bound = self.tcp_wrench_bounds()
        if f_bound > self.safety.tcp_force or t_bound > self.safety.tcp_torque:  # else it cannot trip
            tx, ty, tz, fx, fy, fz = self.wrench_tcp().tolist()
            force, torque = math.sqrt(fx * fx + fy * fy + fz * fz), math.sqrt(tx * tx + ty * ty + tz * tz)
        if force > self.safety.tcp_force:
            self.reflex = f"tcp force {force:.1f} N > {self.safety.tcp_force:g} N"
        elif torque > self.safety.tcp_torque:
            self.reflex = f"tcp torque {torque:.1f} Nm > {self.safety.tcp_torque:g} Nm"
        else:
            ext = np.abs(self.data.qfrc_constraint[self.ids.arm_dof])
            over = np.flatnonzero(ext > self._joint_torque_limits)
            if len(over):
                j = int(over[0])
                self.reflex = f"joint {j + 1} external torque {ext[j]:.1f} Nm > {self.safety.joint_torque[j]:g} Nm"
        return self.reflex

    def tcp_wrench_bounds(self) -> tuple[float, float]:
        """Bounds on the compensated TCP force and torque from the raw reading alone (two norms;
        the wrench itself costs some twenty numpy calls, every tick of the reflex check):
        |f_tcp| <= |f_s| + m g and |tau_tcp| <= |tau_s| + r m g + |p| (|f_s| + m g), for a load of
        weight m g whose centre of mass lies within r of the sensor, and the TCP at p from it."""
        d, ids = self.data, self.ids
        if self._com_radius is None:
            # Each load body's centre of mass keeps its distance from the sensor, but for the
            # fingers, which slide by less than the hand's opening.
            p_s = d.site_xpos[ids.ft_site]
            self._com_radius = float(np.linalg.norm(d.xipos[self._load_bodies] - p_s, axis=1).max()) + GRIPPER_MAX_WIDTH
        tx, ty, tz = d.sensordata[ids.ft_torque_adr : ids.ft_torque_adr + 3].tolist()
        fx, fy, fz = d.sensordata[ids.ft_force_adr : ids.ft_force_adr + 3].tolist()
        f_bound = math.sqrt(fx * fx + fy * fy + fz * fz) + self._load_weight
        t_bound = math.sqrt(tx * tx + ty * ty + tz * tz) + self._com_radius * self._load_weight
        return f_bound, t_bound + self._tcp_offset * f_bound

    # --- reset helpers ----------------------------------------------------------------
    def solve_ik(self, target: np.ndarray, seed: np.ndarray, iters: int = 200) -> np.ndarray:
        """Damped least-squares IK of the TCP (reset only: placing the arm, not controlling it)."""
        m, d, ids = self.model, self.data, self.ids
        q = seed.copy()
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        lo = m.jnt_range[[m.joint(f"fr3_joint{i}").id for i in range(1, 8)], 0]
        hi = m.jnt_range[[m.joint(f"fr3_joint{i}").id for i in range(1, 8)], 1]
        for _ in range(iters):
            d.qpos[ids.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            T = self.tcp_pose()
            err = np.concatenate([T[:3, :3] @ se3.log_so3(T[:3, :3].T @ target[:3, :3]), target[:3, 3] - T[:3, 3]])
            if np.linalg.norm(err) < 1e-6:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, ids.tcp_site)
            J = np.vstack([jacr[:, ids.arm_dof], jacp[:, ids.arm_dof]])
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
            q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
        return q


def _site_in_body(model: mujoco.MjModel, site: int) -> np.ndarray:
    """A site's pose in its body's frame (the model's constant)."""
    T = np.eye(4)
    T[:3, :3] = se3.quat_to_rot(model.site_quat[site])
    T[:3, 3] = model.site_pos[site]
    return T
