"""One controller tick, backend-independent: kinematics -> scheduler -> safety -> GIC -> safety.

Backends own the clock and the I/O; they call `offer_chunk` when a chunk arrives and `step`
once per tick with the measured joint state, and send the returned torque and gripper width.

After pinocchio's kinematics the tick is one compiled call (`tick_compiled.edge_tick`) on the
state arrays of the scheduler, the safety layer and the law. `GICGains(compiled=False)` runs
the same tick in the Python forms instead (scheduler, safety layer and the law's numpy oracle):
the readable oracle the compiled tick is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.kinematics import FR3Kinematics
from shared.messages import MotionChunk, TeleopTarget

from . import tick_compiled as tc
from .gic import GICController, GICGains
from .safety import SafetyLayer, SafetyLimits, validate_chunk
from .scheduler import DEFAULT_BLEND_S, ChunkPlan, ChunkScheduler, Reference, reference_in
from .teleop import TeleopFollower, TeleopGains

_NO_PLAN = np.zeros((1, tc.N_PLAN))
_NO_GIVEN = np.zeros(tc.N_GIVEN)
_ZERO7 = np.zeros(7)
# The per-tick names, bound once.
_SRC_PLAN, _BAIL, _E_STALE, _E_BLEND_DONE = tc.SRC_PLAN, tc.BAIL, tc.E_STALE, tc.E_BLEND_DONE
_O_COMMAND, _O_GRIPPER, _O_WRENCH, _OUT_SIZE = tc.O_COMMAND, tc.O_GRIPPER, tc.O_WRENCH, tc.OUT_SIZE
_MODES, _MODE_FAULT, _MODE_TRACKING, _edge_tick = tc.MODES, tc.MODE_FAULT, tc.MODE_TRACKING, tc.edge_tick


@dataclass(slots=True)
class TickOutput:
    tau: np.ndarray  # (7,) joint torque to command, Nm (gravity excluded)
    gripper: float  # commanded gripper width, m
    mode: str  # "hold" | "tracking" | "fault"
    _reference: Reference | tuple | None  # see `reference`
    wrench: np.ndarray  # (6,) commanded TCP wrench (torque, force): law plus injected damping, before torque limits

    @property
    def reference(self) -> Reference | None:
        """What the law tracked (None when faulted); from a compiled tick, built when first read
        (the loop does not read it)."""
        ref = self._reference
        if isinstance(ref, tuple):
            self._reference = ref = _tracked(*ref)
        return ref


def _tracked(out: np.ndarray, seq: int) -> Reference:
    """The reference a compiled tick tracked, from its output buffer."""
    return reference_in(out, tc.O_POSE, seq)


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
        self.last_reference = None
        self._bind_state()

    def _bind_state(self) -> None:
        """Move the state arrays of the safety layer, the scheduler and the law into one float and
        one int array (`tick_compiled.F_*`, `I_*`), each part's attribute a view of its slice: the
        compiled tick takes two arguments for all of it."""
        F, I = np.zeros(tc.N_STATE), np.zeros(tc.N_STATE_NS, dtype=np.int64)

        def bind(arr, offset, whole):
            view = whole[offset : offset + len(arr)]
            view[:] = arr
            return view

        safety, sched, law = self.safety, self.scheduler, self.law
        safety.state, safety.state_ns = bind(safety.state, tc.F_SAFETY, F), bind(safety.state_ns, tc.I_SAFETY, I)
        sched.state, sched.state_ns = bind(sched.state, tc.F_SCHED, F), bind(sched.state_ns, tc.I_SCHED, I)
        bind(safety.limit_array, tc.F_LIMITS, F)
        bind(law._params, tc.F_PARAMS, F)
        law._filter, law._feedforward = bind(law._filter, tc.F_FILTER, F), bind(law._feedforward, tc.F_FEEDFORWARD, F)
        if law.posture is not None:
            law.posture = bind(law.posture, tc.F_POSTURE, F)
        self._state, self._state_ns = F, I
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
    def last_reference(self) -> Reference | None:
        """The reference the law tracked last tick (None before the first and when faulted)."""
        ref = self._last_reference
        if isinstance(ref, tuple):
            self._last_reference = ref = _tracked(*ref)
        return ref

    @last_reference.setter
    def last_reference(self, ref: Reference | tuple | None) -> None:
        self._last_reference = ref

    @property
    def source(self) -> ChunkScheduler | TeleopFollower:
        """Where the reference comes from: `seq`, `obs_stamp_ns`, `reason` and `sample(t_ns)`."""
        return self.teleop if self.teleop is not None else self.scheduler

    def step(self, q, dq, t_ns: int, coriolis=None) -> TickOutput:
        """One tick; `coriolis` C(q, dq) dq from the robot's own model when the backend has one."""
        kin = self.kinematics.update(q, dq, coriolis)
        self._have_state = True
        if not self.law.gains.compiled:
            return self._step_python(kin, self.source.sample(t_ns), t_ns)
        law, safety, sched = self.law, self.safety, self.scheduler
        if law.posture is None:  # the elbow is held where the first tick finds it
            law.posture = self._state[tc.F_POSTURE : tc.F_POSTURE + 7]
            law.posture[:] = kin.q
        table, given, src = _NO_PLAN, _NO_GIVEN, tc.SRC_NONE
        if self.teleop is not None:
            ref = self.teleop.sample(t_ns)
            if ref is not None:
                src = tc.SRC_GIVEN
                given = np.concatenate(
                    [ref.pose.reshape(16), ref.twist, ref.stiffness, ref.displacement, [ref.gripper], ref.speed]
                )
        elif sched._plan is not None:
            table, src = sched._plan.table, _SRC_PLAN
        out = np.empty(_OUT_SIZE)  # fresh per tick: the outputs are views of it
        kc = kin.coriolis
        status, flags = _edge_tick(
            kin.T, kin.V, kin.J, kin.Minv, kin.q, kin.dq, _ZERO7 if kc is None else kc, kc is not None, t_ns,
            src, table, given, self._state, self._state_ns, out,
        )  # fmt: skip
        if src == _SRC_PLAN:
            if flags & _E_STALE:
                sched.stale()
            else:
                sched._last = out  # its sample slots, read only when a switch needs them
                if flags & _E_BLEND_DONE:
                    sched._blend = None
        if status == _BAIL:  # a fault to latch: the Python forms name it
            sample = None
            if src == _SRC_PLAN and not flags & _E_STALE:
                sample = sched.last_sample()
            elif src == tc.SRC_GIVEN:
                sample = ref
            return self._step_python(kin, sample, t_ns)
        if flags:
            _count(safety, flags)
        tau = out[_O_COMMAND : _O_COMMAND + 7]
        if status == _MODE_FAULT:
            self._last_reference = None
            return TickOutput(tau, safety.hold_gripper, "fault", None, np.zeros(6))
        seq = -1 if status != _MODE_TRACKING else (sched._plan.seq if src == _SRC_PLAN else ref.seq)
        self._last_reference = tracked = (out, seq)
        return TickOutput(tau, float(out[_O_GRIPPER]), _MODES[status], tracked, out[_O_WRENCH : _O_WRENCH + 6])

    def _step_python(self, kin, ref: Reference | None, t_ns: int) -> TickOutput:
        """The tick in the Python forms, from the scheduler's sample `ref` (the oracle path)."""
        safety = self.safety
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
        tau = safety.command(tau, kin.dq, t_ns)
        gripper = ref.gripper if ref is not None else safety.hold_gripper
        return TickOutput(tau, gripper, safety.mode, ref, wrench)


def _count(safety: SafetyLayer, flags: int) -> None:
    """Count the clamps of a compiled tick's flags; latch the fault it reports."""
    clamps = safety.clamps
    bits = flags & ((1 << len(tc.CLAMPS)) - 1)
    while bits:
        low = bits & -bits
        clamps[tc.CLAMPS[low.bit_length() - 1]] += 1
        bits ^= low
    if flags & tc.E_NONFINITE_TAU:
        safety.fault("non-finite torque from the control law")
