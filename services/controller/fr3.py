"""The `fr3` backend: a Franka FR3 (or franky-sim's libfranka-protocol server) through pylibfranka.

The 1 kHz loop runs in a process of its own: `shared.fr3_loop` (connection, the robot clock, late
reads, the stop ramp and `motion_finished`, shutdown, the process handle, the typed messages; the
teleoperation leader runs in the same loop). This module gives it the controller's law,
`FollowerLoop`: per tick `readOnce()` -> `EdgeController.step` (q, dq of the robot state; the GIC
law on chunks, or the teleop follower with `--teleop`) -> `writeOnce(Torques)`, through
`loop.ControlLoop`, so chunks align to the robot clock the published RobotState carries.

`writeOnce` applies no torque-rate limit: the controller's safety layer saturates the torque and
limits its rate to 1 Nm per tick (FCI's 1000 Nm/s) on every path, including hold and fault.

Service <-> loop process (never blocking the loop): MotionChunks (or TeleopTargets) in, the newest
offered once per tick (latest chunk wins); out `LoopReady`, `FollowerState` every 10 ticks (100 Hz),
`LoopStatus` with a `FollowerStatus` every 100 ticks (10 Hz), `LoopEnded` when the loop stops.

TCP pose: the controller's pinocchio FK on franky-sim's URDF is the primary source; `O_T_EE`
(16 values, column-major) is read for a cross-check and its disagreement reported
(`ee_disagreement_m`; about 1e-9 m against franky-sim, whose server computes O_T_EE from the same
URDF; on a real FR3 it depends on the end effector configured in Desk). Pinocchio gives the
Jacobian and mass; the pylibfranka Model gives only the Coriolis term (`coriolis`, on by
default in the follower). Measured against franky-sim, `zero_jacobian`
(flat, column-major) equals pinocchio's world-aligned TCP Jacobian, and `mass` equals pinocchio's
M without the rotor armature (shared.fr3.ARMATURE) that the controller adds.

Wrench: libfranka's `O_F_ext_hat_K` (force, torque; base frame, at the stiffness frame K = EE
by default) rotated into the TCP frame and reordered to (torque, force). franky-sim reports zeros.

Faults: a libfranka exception (ControlException on a reflex, NetworkException) ends the robot's
motion; the loop latches it as a controller fault, stops commanding and reports it in the last
status and in `LoopEnded`. Errors the robot reports in `current_errors` while the motion goes
on fault the controller through `Backend.error`, which ramps the torque to joint damping. A
loop process that is alive but reports nothing for `LOOP_SILENT_S` (blocked in `readOnce` on a
robot that stopped sending states, or starved of the CPU) is said as a fault in the status and
the health (error) until it reports again or ends.
SIGINT / SIGTERM (or `Fr3LoopProcess.stop`) stop the loop: the torque ramps to joint damping at
the rate limit, a final command with `motion_finished` ends the motion and the connection closes.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from shared.fr3_loop import LoopEnded, LoopMessage, LoopProcess, LoopStatus, RobotLoopBody
from shared.tickloop import PERIOD_S

log = logging.getLogger("compvla.controller.fr3")
STATE_EVERY = 10  # ticks: 100 Hz telemetry
# s without any telemetry from a loop process that is alive: 50 state periods, a blocked loop
# (a robot that stopped sending states, a starved process), said as a fault in the status.
LOOP_SILENT_S = 0.5


@dataclass
class Fr3LoopConfig:
    robot_ip: str
    enforce_realtime: bool = False
    record: bool = False  # keep per-tick (t, tau, tcp position) and return them in LoopEnded.trace
    max_ticks: int | None = None
    gains: object | None = None  # gic.GICGains
    limits: object | None = None  # safety.SafetyLimits
    teleop: object | None = None  # teleop.TeleopGains: follow TeleopTargets instead of chunks
    extra: dict = field(default_factory=dict)


# --- the follower's messages ---------------------------------------------------------------------
@dataclass(slots=True, eq=False)
class FollowerState(LoopMessage):
    """The robot's state as the controller sees it (100 Hz): the RobotState of `state_message`."""

    stamp_ns: int
    q: np.ndarray
    dq: np.ndarray
    tau_measured: np.ndarray
    tcp: np.ndarray  # 4x4, base frame (pinocchio's FK)
    twist: np.ndarray  # TCP body twist (omega, v)
    wrench: np.ndarray  # TCP frame (torque, force)
    mode: str
    energy_tank_j: float
    ee_disagreement_m: float  # FK against O_T_EE
    ARRAYS: ClassVar = {"q": (7,), "dq": (7,), "tau_measured": (7,), "tcp": (4, 4), "twist": (6,), "wrench": (6,)}
    FIELDS: ClassVar = {"stamp_ns": int, "mode": str, "energy_tank_j": float, "ee_disagreement_m": float}


@dataclass(slots=True, eq=False)
class FollowerStatus(LoopMessage):
    """The controller's part of the 10 Hz status (LoopStatus.law): the ControllerStatus of `status_message`."""

    mode: str
    chunk_seq: int
    obs_stamp_ns: int
    clamps: dict
    faults: list
    reason: str
    energy_tank_j: float
    energy_tank_max_j: float
    FIELDS: ClassVar = {
        "mode": str,
        "chunk_seq": int,
        "obs_stamp_ns": int,
        "clamps": dict,
        "faults": list,
        "reason": str,
        "energy_tank_j": float,
        "energy_tank_max_j": float,
    }


@dataclass(slots=True, eq=False)
class FollowerTrace(LoopMessage):
    """Per tick (with Fr3LoopConfig.record): robot-clock stamp, commanded torque, TCP position."""

    t_ns: np.ndarray  # (N,) int64
    tau: np.ndarray  # (N, 7)
    pos: np.ndarray  # (N, 3)
    ARRAYS: ClassVar = {"t_ns": (-1,), "tau": (-1, 7), "pos": (-1, 3)}
    DTYPES: ClassVar = {"t_ns": np.int64}


# --- the law in the loop process -------------------------------------------------------------------
class FollowerLoop(RobotLoopBody):
    """The controller's law in the FR3 loop: EdgeController through `loop.ControlLoop`."""

    def __init__(self, cfg: Fr3LoopConfig) -> None:
        super().__init__(cfg.robot_ip, cfg.enforce_realtime, cfg.max_ticks)
        self.cfg = cfg
        self.coriolis = getattr(cfg.gains, "coriolis", True)

    def build(self, backend):
        from .core import EdgeController
        from .loop import ControlLoop

        cfg = self.cfg
        self.controller = EdgeController(gains=cfg.gains, limits=cfg.limits, teleop=cfg.teleop)
        self.kinematics = self.controller.kinematics
        self._trace: list[tuple] = []
        return ControlLoop(backend, self.controller, clock="realtime")

    def take(self, items: list) -> None:
        self.loop.offer_chunk(items[-1])  # the newest wins; scheduled at the start of the next tick

    def telemetry(self, loop, reading, out) -> None:
        kin = self.kinematics
        if self.cfg.record:
            self._trace.append((reading.t_ns, out.tau, kin.T[:3, 3].copy()))
        if loop.ticks % STATE_EVERY == 0:
            backend = self.backend
            self.emit(
                FollowerState(
                    stamp_ns=reading.t_ns,
                    q=reading.q,
                    dq=reading.dq,
                    tau_measured=backend.tau_measured(),
                    tcp=kin.T.copy(),
                    twist=kin.V.copy(),
                    wrench=backend.wrench(),
                    mode="safety_stop" if backend.error() else out.mode,
                    energy_tank_j=self.controller.safety.energy_level_j,
                    ee_disagreement_m=backend.ee_disagreement_m(kin.T),
                )
            )

    def law_status(self) -> FollowerStatus:
        ctrl = self.controller
        safety = ctrl.safety
        return FollowerStatus(
            mode=safety.mode,
            chunk_seq=ctrl.source.seq,
            obs_stamp_ns=ctrl.source.obs_stamp_ns,
            clamps=dict(safety.clamps),
            faults=list(safety.faults),
            reason=ctrl.last_rejection or ctrl.source.reason,
            energy_tank_j=safety.energy_level_j,
            energy_tank_max_j=safety.limits.tank_max_j if safety.limits.energy_tank else 0.0,
        )

    def rest_torque(self, reading) -> np.ndarray:
        return -self.controller.safety.limits.fault_damping * reading.dq  # joint damping

    def ramp_rate(self) -> float:
        return self.controller.safety.limits.tau_rate * PERIOD_S  # Nm per tick

    def on_fault(self, fault: str) -> None:
        self.controller.safety.fault(fault)

    def trace(self) -> FollowerTrace | None:
        if not (self.cfg.record and self._trace):
            return None
        return FollowerTrace(
            t_ns=np.array([t for t, _, _ in self._trace], dtype=np.int64),
            tau=np.array([tau for _, tau, _ in self._trace]),
            pos=np.array([p for _, _, p in self._trace]),
        )


class Fr3LoopProcess(LoopProcess):
    """Service-side handle of the follower's loop process: start, feed chunks, read telemetry, stop."""

    def __init__(self, cfg: Fr3LoopConfig) -> None:
        self.cfg = cfg
        super().__init__(FollowerLoop(cfg))

    @property
    def state(self) -> FollowerState | None:
        return self.latest(FollowerState)

    def offer_chunk(self, chunk) -> None:
        """Hand a chunk (or a TeleopTarget) to the loop; never blocks (drops the oldest)."""
        self.offer(chunk)


def state_message(state: FollowerState):
    """The RobotState message of one FollowerState."""
    from shared import se3
    from shared.messages import RobotState

    wrench = state.wrench
    return RobotState(
        stamp_ns=state.stamp_ns,
        q=state.q,
        dq=state.dq,
        tau_measured=state.tau_measured,
        tcp_pose=se3.matrix_to_pose(state.tcp),
        tcp_twist=state.twist,
        wrench_tcp=wrench if math.isfinite(float(np.sum(wrench))) else np.zeros(6),
        gripper_width=0.0,
        mode=state.mode,
        energy_tank_j=state.energy_tank_j,
    )


def status_message(status: LoopStatus | None, fault: str | None = None, stopped: bool = False):
    """The ControllerStatus message of a LoopStatus (None: the loop never reported one), with
    `fault` added; `stopped`: the loop ended cleanly."""
    from shared.messages import ControllerStatus

    law: FollowerStatus | None = status.law if status is not None else None
    st = status.stats if status is not None else None
    faults = list(law.faults) if law is not None else []
    if fault and fault not in faults:
        faults.append(fault)
    mode = law.mode if law is not None else "idle"
    if faults:
        mode = "fault"
    elif stopped:
        mode = "stopped"
    now = status.stamp_ns if status is not None else time.time_ns()
    obs = law.obs_stamp_ns if law is not None else -1
    return ControllerStatus(
        stamp_ns=max(now, 0),
        mode=mode if mode in ("idle", "hold", "tracking", "fault", "stopped") else "idle",
        backend="fr3",
        chunk_seq=law.chunk_seq if law is not None else -1,
        chunk_age_ms=(now - obs) / 1e6 if obs >= 0 else 0.0,
        **(st.timing() if st else {}),
        clamps={
            **(law.clamps if law is not None else {}),
            "late_reads": status.late_reads if status is not None else 0,
            "telemetry_dropped": status.telemetry_dropped if status is not None else 0,
        },
        faults=faults,
        reason=(law.reason if law is not None else "")[:1000],
        energy_tank_j=law.energy_tank_j if law is not None else 0.0,
        energy_tank_max_j=law.energy_tank_max_j if law is not None else 0.0,
    )


class Fr3Service:
    """`compvla-controller --backend fr3`: zenoh in this process, the 1 kHz loop in its own.

    Chunks from `…/policy/chunk` go to the loop process (latest wins); its telemetry comes back
    as RobotState (100 Hz) and ControllerStatus (10 Hz). When the loop ends on a robot error, the
    service keeps publishing ControllerStatus with the fault at 10 Hz until it is stopped.
    """

    def __init__(self, cfg: Fr3LoopConfig, rt) -> None:
        from shared.messages import MotionChunk, TeleopTarget
        from shared.pubsub import MessagePublisher, subscribe

        self.cfg, self.rt = cfg, rt
        s = rt.session
        self.proc = Fr3LoopProcess(cfg)
        self.state_pub = MessagePublisher(s, rt.keys.robot_state, first_put_wait_s=0, express=True)
        self.status_pub = MessagePublisher(s, rt.keys.controller_status, first_put_wait_s=0)
        self.dropped = 0
        self._sub = subscribe(
            s, rt.keys.policy_chunk, MotionChunk, lambda chunk, _: self.proc.offer_chunk(chunk), on_error=self._bad
        )
        self._teleop_sub = (
            subscribe(s, rt.keys.teleop_target, TeleopTarget, lambda t, _: self.proc.offer_chunk(t), on_error=self._bad)
            if cfg.teleop is not None
            else None
        )
        # No scene of its own: the FR3 controller acknowledges task starts itself, so the gateway
        # and the policy run them (the operator judges the outcome and stops the task).
        from .service import TaskAcknowledger

        self._acknowledger = TaskAcknowledger(s, rt.keys)

    def _bad(self, exc: Exception) -> None:
        self.dropped += 1
        if self.dropped == 1 or self.dropped % 100 == 0:
            log.warning("dropped invalid chunk payload", extra={"error": str(exc), "dropped": self.dropped})

    def run(self) -> None:
        info = self.proc.start()
        log.info(
            "serving",
            extra={"backend": "fr3", "robot_ip": self.cfg.robot_ip, "ee_disagreement_m": info.ee_disagreement_m},
        )
        self.rt.set_health("ok", backend="fr3", robot_ip=self.cfg.robot_ip)
        next_fault_status = 0.0
        last_heard, last_status = time.monotonic(), None
        while not self.rt.stop_event.is_set():
            messages = self.proc.poll(0.05)
            now = time.monotonic()
            silent = self.proc.ended is None and now - last_heard > LOOP_SILENT_S
            if messages:
                if silent:
                    log.warning("the loop reports again", extra={"silent_s": round(now - last_heard, 2)})
                    self.rt.set_health("ok", backend="fr3", robot_ip=self.cfg.robot_ip)
                last_heard = now
            elif silent and now >= next_fault_status:
                # Alive but silent: blocked (a robot that stopped sending states, a starved
                # process). Said as a fault; the loop's own end, if it comes, is reported after.
                next_fault_status = now + 0.1
                fault = f"robot: the loop has reported nothing for {now - last_heard:.1f} s"
                self.status_pub.put(status_message(last_status, fault=fault))
                self.rt.set_health("error", backend="fr3", fault=fault)
            for msg in messages:
                if isinstance(msg, FollowerState):
                    self.state_pub.put(state_message(msg))
                elif isinstance(msg, LoopStatus):
                    last_status = msg
                    self.status_pub.put(status_message(msg))
                elif isinstance(msg, LoopEnded):
                    self.status_pub.put(status_message(msg.status, fault=msg.fault))
            if self.proc.ended is not None or not self.proc.proc.is_alive():
                ended = self.proc.ended or LoopEnded(fault="robot: the loop process died")
                if time.monotonic() >= next_fault_status:
                    next_fault_status = time.monotonic() + 0.1
                    if ended.fault:
                        self.status_pub.put(status_message(ended.status, fault=ended.fault))
                        self.rt.set_health("error", backend="fr3", fault=ended.fault[:200])
                    else:  # a clean end (--max-ticks): stopped, not faulted
                        self.status_pub.put(status_message(ended.status, stopped=True))
                        self.rt.set_health("stopped", backend="fr3")

    def close(self) -> None:
        self._acknowledger.close()
        self._sub.undeclare()
        if self._teleop_sub is not None:
            self._teleop_sub.undeclare()
        ended = self.proc.stop()
        if ended is not None:
            self.status_pub.put(status_message(ended.status, fault=ended.fault))
        self.state_pub.close()
        self.status_pub.close()
