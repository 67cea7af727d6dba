"""Teleoperation: the follower tracks a teleop source's TCP targets with slight compliance.

Started with `compvla-controller --teleop`, the controller follows `TeleopTarget`s on
`…/teleop/target` (a leader arm read through pylibfranka, or a scripted operator) instead of
policy chunks. The follower is an impedance, not a position servo: it yields to contact, so an
operator presses by moving the leader past the surface, and the measured wrench on
`…/robot/state` is what a leader renders back as haptic force.

Targets arrive at 100 Hz to 1 kHz; between two the reference moves along the geodesic from the
previous one to the newest over the measured arrival interval (a first-order hold), so the
target's steps never reach the torque, and never faster than `max_speed` / `max_rot_speed`
(a source that stalled and leaps ahead is approached, not jumped to). A target that jumps too far from the reference is
refused (a leader that is not aligned with the follower must not yank it), and when targets
stop coming the reference is dropped: the safety layer holds where the arm is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared import se3
from shared.messages import TeleopTarget

from . import se3_compiled
from .scheduler import Reference

_ZERO6 = np.zeros(6)
_ZERO6.flags.writeable = False  # shared by every hold's Reference (its arrays are never modified)


def _vec(*v: float) -> np.ndarray:
    return np.array(v, dtype=float)


@dataclass(frozen=True)
class TeleopGains:
    # Slight compliance: stiff enough to track a hand's motion within millimetres in free space,
    # soft enough that 1 cm past a surface is about 8 N.
    stiffness: np.ndarray = field(default_factory=lambda: _vec(40, 40, 40, 800, 800, 800))
    timeout_s: float = 0.1  # no target for this long: hold
    max_jump_m: float = 0.05  # a target farther than this from the reference is refused
    max_jump_rad: float = 0.5
    max_interval_s: float = 0.05  # longest first-order hold between two targets
    max_speed: float = 0.25  # m/s: a target that leaps ahead (a stalled source) is approached at this speed
    max_rot_speed: float = 1.0  # rad/s


class TeleopFollower:
    """The teleop counterpart of `ChunkScheduler`: `offer` a target, `sample` the reference."""

    def __init__(self, gains: TeleopGains | None = None) -> None:
        self.gains = gains or TeleopGains()
        self._from: np.ndarray | None = None
        self._to: np.ndarray | None = None
        self._gripper = 0.08
        self._t_ns = 0  # arrival of the newest target
        self._interval_ns = 0.0
        self._scratch = np.empty((4, 4))
        self.seq = -1
        self.obs_stamp_ns = -1
        self.reason = "no teleop target"
        self.source = ""

    def offer(self, target: TeleopTarget, now_ns: int, current: Reference | None = None) -> str | None:
        """Accept the newest target at now_ns (None), or say why not."""
        if self.seq >= 0 and target.seq <= self.seq and target.source == self.source:
            return f"teleop target seq {target.seq} is not newer than {self.seq}"
        T = se3.pose_to_matrix(target.pose)
        ref = self.sample(now_ns)
        base = ref.pose if ref is not None else (current.pose if current is not None else None)
        travel, jump_m = np.zeros(6), 0.0  # from where the hold starts (base) to the target
        if base is not None:
            travel = se3.log_se3(se3.inverse(base) @ T)
            jump_m, jump_rad = float(np.linalg.norm(base[:3, 3] - T[:3, 3])), float(np.linalg.norm(travel[:3]))
            if jump_m > self.gains.max_jump_m or jump_rad > self.gains.max_jump_rad:
                self.reason = (
                    f"teleop target {jump_m * 100:.1f} cm / {math.degrees(jump_rad):.0f} deg away from the "
                    f"reference (limits {self.gains.max_jump_m * 100:.0f} cm, "
                    f"{math.degrees(self.gains.max_jump_rad):.0f} deg): align the leader first"
                )
                return self.reason
        if ref is not None:
            arrival = min(max(now_ns - self._t_ns, 0), self.gains.max_interval_s * 1e9)
            self._from = ref.pose
        elif base is not None:  # the first target: from where the arm is held
            arrival, self._from = 0.0, base
        else:
            arrival, self._from = 0.0, T
        # Never faster than the speed limits, however far the target leapt.
        g = self.gains
        limit_s = max(jump_m / g.max_speed, float(np.linalg.norm(travel[:3])) / g.max_rot_speed)
        self._interval_ns = max(arrival, limit_s * 1e9)
        # The hold's path and velocity, fixed until the next target: each tick then costs one Exp.
        self._travel = travel
        self._twist = travel / (self._interval_ns * 1e-9) if self._interval_ns > 0 else np.zeros(6)
        self._speed = (float(np.linalg.norm(self._twist[3:])), float(np.linalg.norm(self._twist[:3])))
        self._to, self._t_ns = T, now_ns
        self._gripper = float(target.gripper)
        self.seq, self.obs_stamp_ns, self.source, self.reason = target.seq, target.stamp_ns, target.source, ""
        return None

    def sample(self, t_ns: int) -> Reference | None:
        if self._to is None:
            return None
        if t_ns - self._t_ns > self.gains.timeout_s * 1e9:
            self.reason = f"no teleop target for {(t_ns - self._t_ns) / 1e6:.0f} ms"
            self._from = self._to = None
            return None
        k = self.gains.stiffness
        if self._interval_ns > 0 and t_ns - self._t_ns < self._interval_ns:
            # The geodesic from the previous target to the newest (se3.interpolate_pose, its Log
            # taken once at the offer), at the constant body twist that traces it.
            s = (t_ns - self._t_ns) / self._interval_ns
            pose = np.empty((4, 4))
            se3_compiled.interpolate_pose(self._from, self._travel, s, self._scratch, pose)
            twist, speed = self._twist, self._speed
        else:
            pose, twist, speed = self._to, _ZERO6, (0.0, 0.0)
        return Reference(pose, twist, k, _ZERO6, self._gripper, self.seq, 0.0, 1.0, speed)
