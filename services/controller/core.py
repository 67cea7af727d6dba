"""One controller tick, backend-independent: kinematics -> scheduler -> safety -> GIC -> safety.

Backends own the clock and the I/O; they call `offer_chunk` when a chunk arrives and `step`
once per tick with the measured joint state, and send the returned torque and gripper width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.kinematics import FR3Kinematics
from shared.messages import MotionChunk, TeleopTarget

from .gic import GICController, GICGains
from .safety import SafetyLayer, SafetyLimits, validate_chunk
from .scheduler import DEFAULT_BLEND_S, ChunkPlan, ChunkScheduler, Reference
from .teleop import TeleopFollower, TeleopGains


@dataclass(slots=True)
class TickOutput:
    tau: np.ndarray  # (7,) joint torque to command, Nm (gravity excluded)
    gripper: float  # commanded gripper width, m
    mode: str  # "hold" | "tracking" | "fault"
    reference: Reference | None  # what the law tracked (None when faulted)
    wrench: np.ndarray  # (6,) commanded TCP wrench (torque, force): law plus injected damping, before torque limits


class EdgeController:
    """The control core the backends share. Not thread-safe: call it from the loop's thread."""

    def __init__(
        self,
        kinematics: FR3Kinematics | None = None,
        gains: GICGains | None = None,
        limits: SafetyLimits | None = None,
        blend_s: float = DEFAULT_BLEND_S,
        teleop: TeleopGains | None = None,
    ):
        """`teleop` given: follow TeleopTargets (`offer_teleop`) and refuse policy chunks."""
        self.kinematics = kinematics or FR3Kinematics()
        self._gains, self._limits, self._blend_s, self._teleop = gains, limits, blend_s, teleop
        self.restart()

    def restart(self) -> None:
        """Forget chunks, faults and the posture: a new episode starts from a hold where the arm is."""
        self.safety = SafetyLayer(self._limits)
        L = self.safety.limits
        self.law = GICController(
            self._gains, error_bound=(L.target_pos_max, L.target_rot_max), force_bound=(L.moment_max, L.force_max)
        )
        self.kinematics.with_coriolis = self.law.gains.coriolis
        self._have_state = False
        self.scheduler = ChunkScheduler(self._blend_s)
        self.teleop = TeleopFollower(self._teleop) if self._teleop is not None else None
        self.last_reference: Reference | None = None
        self.last_rejection = ""

    def prepare_chunk(self, chunk: MotionChunk, now_ns: int, between=None) -> ChunkPlan | str:
        """Validate a chunk and unpack it for sampling, or say why not. Touches no state of the
        controller: the loop calls it on the thread that received the chunk, not its own, with
        `between` (called after the validation) handing the GIL to the loop's thread."""
        if self.teleop is not None:
            return "teleop mode: the controller follows the teleop source, not policy chunks"
        reason = validate_chunk(chunk, now_ns, self.safety.limits)
        if reason is not None:
            return reason
        if between is not None:
            between()
        return ChunkPlan(chunk)

    def offer_chunk(self, chunk: MotionChunk | ChunkPlan | str, now_ns: int) -> str | None:
        """Schedule a chunk (or a prepared one); None when accepted, else the reason (also in last_rejection)."""
        prepared = chunk if isinstance(chunk, (ChunkPlan, str)) else self.prepare_chunk(chunk, now_ns)
        if isinstance(prepared, str):
            reason = prepared
        else:
            reason = None
            if self._have_state:  # where the reference would be at the switch, against the arm
                sample = prepared.sample(now_ns)
                if sample is not None:
                    reason = self.safety.check_switch(sample[0], self.kinematics.T)
            if reason is None:
                reason = self.scheduler.offer(prepared, now_ns, current=self.last_reference)
        if reason is not None:
            self.last_rejection = reason
        return reason

    def offer_teleop(self, target: TeleopTarget, now_ns: int) -> str | None:
        """Follow a teleop target; None when accepted, else the reason (also in last_rejection)."""
        if self.teleop is None:
            reason = "not in teleop mode (start the controller with --teleop)"
        else:
            reason = self.teleop.offer(target, now_ns, current=self.last_reference)
        if reason is not None:
            self.last_rejection = reason
        return reason

    @property
    def source(self) -> ChunkScheduler | TeleopFollower:
        """Where the reference comes from: `seq`, `obs_stamp_ns`, `reason` and `sample(t_ns)`."""
        return self.teleop if self.teleop is not None else self.scheduler

    def step(self, q, dq, t_ns: int, coriolis=None) -> TickOutput:
        """One tick; `coriolis` C(q, dq) dq from the robot's own model when the backend has one."""
        kin = self.kinematics.update(q, dq, coriolis)
        self._have_state = True
        safety = self.safety
        ref = self.source.sample(t_ns)
        ref = safety.reference(ref, kin.q, kin.dq, kin.T, t_ns)
        if ref is None:
            tau, wrench = None, np.zeros(6)
        else:
            tau, wrench, diag = self.law.compute_torque(kin, ref, safety.dt)
            if diag.bounded:
                safety.clamps["target_distance"] += 1
            if diag.pressed:
                safety.clamps["press_force"] += 1
            safety.refill(diag.dissipation)
            injected = safety.speed_damping(kin.J, kin.V, ref.speed, diag.Lambda, ref.displacement)
            if injected is not None:
                total = safety.press_bounded(wrench, injected, ref.displacement)
                tau = tau + kin.J.T @ (total - wrench)
                wrench = total
        self.last_reference = ref
        tau = self.safety.command(tau, kin.dq, t_ns)
        gripper = ref.gripper if ref is not None else self.safety.hold_gripper
        return TickOutput(tau, gripper, self.safety.mode, ref, wrench)
