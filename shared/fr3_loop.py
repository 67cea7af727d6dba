"""The FR3's 1 kHz loop process, one for every law: the controller's follower and the teleop leader.

pylibfranka's bindings do not release the GIL, so a loop that drives an FR3 (or franky-sim's
libfranka-protocol server) runs in a process of its own (multiprocessing "spawn": no fork of a
process that holds zenoh threads), and its service (which holds the zenoh session) talks to it
through queues. Everything but the per-tick law is written here once, for the controller's
follower (`services/controller/fr3.py`: the GIC law or the teleop follower, through
EdgeController) and the teleoperation leader (`services/recorder/leader.py`: the haptic law); it
lives in `shared/` because those two services may not import each other.

In the loop process (`RobotLoopBody.main`, a subclass gives the law):
- Connection: `pylibfranka.Robot` (RealtimeConfig.kIgnore unless asked to enforce), then
  `start_torque_control()` and per tick `readOnce()` -> the law -> `writeOnce(Torques)`, ticked
  by `shared.tickloop.TickLoop`.
- Clocks: `readOnce` blocks until the robot's next 1 ms state (`FrankaBackend.self_paced`), and a
  tick's time is the robot's own `RobotState.time` offset to the wall clock once at connect (as the
  sim's stamps are), so what the service publishes is on the clock its peers stamp with.
- Reading: `O_T_EE` comes column-major (16 values); `readOnce` reporting more than 1.5 ms since the
  last read counts a late read (lost states). `writeOnce` applies no torque-rate limit: each law
  limits its own rate (1 Nm per tick, FCI's 1000 Nm/s).
- Shutdown: SIGINT / SIGTERM, the service's stop event, the service's death or `max_ticks` end
  the loop; the torque ramps to the law's rest torque at its rate limit, a final command with
  `motion_finished` ends the motion and the connection closes. A libfranka exception
  (ControlException on a reflex, NetworkException) ends the motion at once: it is latched as the
  loop's fault, nothing more is commanded, and it is reported in `LoopEnded`.

Messages, typed (slotted dataclasses, checked when built, picklable), never blocking the tick:
inputs in (the law's own: chunks, follower wrenches), drained once per tick after the write;
telemetry out: `LoopReady` after the connection, `LoopStatus` every 100 ticks (10 Hz), the law's
own (the follower's 100 Hz state), `LoopEnded` when the loop stops. A full telemetry queue drops
telemetry and counts it (`shared.loopqueue.put_or_drop`); only `LoopEnded` waits for room.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import numbers
import os
import queue
import signal
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from shared.loopqueue import drain, put_latest, put_or_drop
from shared.tickloop import JointReading, LoopStats, TickLoop

log = logging.getLogger("compvla.fr3_loop")
STATUS_EVERY = 100  # ticks: 10 Hz
LATE_READ_S = 1.5e-3  # readOnce reports the time since the last read: more than one 1 ms state lost
RAMP_DONE_NM = 0.05  # the stop ramp ends (and the motion finishes at zero torque) below this


def column_major(values, rows: int, cols: int) -> np.ndarray:
    """A libfranka flat column-major array (O_T_EE, Model outputs) as a (rows, cols) matrix."""
    return np.asarray(values, dtype=float).reshape((rows, cols), order="F")


class FrankaBackend:
    """One FR3 in torque control, for `TickLoop`: only ever inside a loop process (it holds the GIL)."""

    name = "fr3"
    lockstep_capable = False
    self_paced = True  # read() blocks until the robot's next state: the robot is the clock

    def __init__(self, robot_ip: str, enforce_realtime: bool = False, coriolis: bool = True):
        import pylibfranka as pf  # lazily: services import without pylibfranka

        self._pf = pf
        config = pf.RealtimeConfig.kEnforce if enforce_realtime else pf.RealtimeConfig.kIgnore
        self.robot = pf.Robot(robot_ip, config)
        self.state = self.robot.read_once()
        # The robot's own dynamic model (identified inertias) for the Coriolis term; without it
        # the law falls back to pinocchio's URDF model (or needs none: the leader).
        self.model = self.robot.load_model() if coriolis else None
        self._time0_ms = self._robot_ms(self.state)
        self._wall0_ns = time.time_ns()
        self.ctl = None
        self._error: str | None = None
        self.late_reads = 0

    @staticmethod
    def _robot_ms(state) -> int:
        return int(round(state.time.to_sec() * 1000.0))

    def start(self) -> None:
        self.ctl = self.robot.start_torque_control()

    def _t_ns(self, state) -> int:
        return self._wall0_ns + (self._robot_ms(state) - self._time0_ms) * 1_000_000

    def read(self) -> JointReading:
        state, duration = self.ctl.readOnce()
        self.state = state
        if duration.to_sec() > LATE_READ_S:
            self.late_reads += 1
        errors = state.current_errors
        if errors and self._error is None:
            self._error = str(errors)
        coriolis = np.array(self.model.coriolis(state)) if self.model is not None else None
        return JointReading(self._t_ns(state), np.array(state.q), np.array(state.dq), coriolis=coriolis)

    def write(self, tau: np.ndarray, gripper: float) -> None:
        self.ctl.writeOnce(self._pf.Torques(tau.tolist()))

    def finish(self, tau: np.ndarray) -> None:
        """The last command of the motion (motion_finished)."""
        cmd = self._pf.Torques(np.asarray(tau, dtype=float).tolist())
        cmd.motion_finished = True
        self.ctl.writeOnce(cmd)

    def now_ns(self) -> int:
        return self._t_ns(self.state)

    def ee_pose(self) -> np.ndarray:
        """O_T_EE as a 4x4 matrix (libfranka sends it column-major)."""
        return column_major(self.state.O_T_EE, 4, 4)

    def ee_disagreement_m(self, T_tcp: np.ndarray) -> float:
        """Distance between a TCP pose from our kinematics and the robot's O_T_EE (the cross-check
        of the URDF and the end effector configured on the robot)."""
        return float(np.linalg.norm(np.asarray(T_tcp)[:3, 3] - self.ee_pose()[:3, 3]))

    def wrench(self) -> np.ndarray | None:
        """O_F_ext_hat_K (force, torque; base frame) in the TCP frame as (torque, force)."""
        f = np.asarray(self.state.O_F_ext_hat_K, dtype=float)
        R = self.ee_pose()[:3, :3]
        return np.concatenate([R.T @ f[3:], R.T @ f[:3]])

    def tau_measured(self) -> np.ndarray | None:
        return np.array(self.state.tau_J)

    def gripper_width(self) -> float:
        return 0.0  # the Franka hand is a separate connection (pylibfranka.Gripper), not driven here

    def error(self) -> str | None:
        """The first error the robot reported in current_errors while its motion went on (latched)."""
        return self._error

    def close(self) -> None:
        self.ctl = None
        self.robot = None  # drops the connection


# --- typed messages between a loop process and its service -----------------------------------------
class LoopMessageError(ValueError):
    """A loop message built with a missing, mistyped or misshapen field."""


class LoopMessage:
    """Checks a message's fields when it is built, so a malformed one fails where it is made.

    `ARRAYS` (field -> shape, -1 any length) become arrays of that shape (float, or the field's
    `DTYPES` entry: integer stamps stay exact); `FIELDS` (field -> type) are of that type (int and
    float fields take numpy scalars and become Python numbers); `OPTIONAL` fields may be None."""

    __slots__ = ()
    ARRAYS: ClassVar[dict[str, tuple[int, ...]]] = {}
    DTYPES: ClassVar[dict[str, type]] = {}
    FIELDS: ClassVar[dict[str, type | tuple[type, ...]]] = {}
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    def __post_init__(self) -> None:
        name = type(self).__name__
        for field_name, shape in self.ARRAYS.items():
            value = getattr(self, field_name)
            if value is None and field_name in self.OPTIONAL:
                continue
            try:
                array = np.asarray(value, dtype=self.DTYPES.get(field_name, float))
            except (TypeError, ValueError) as exc:
                raise LoopMessageError(f"{name}.{field_name}: not an array of numbers ({exc})") from None
            if array.ndim != len(shape) or any(n not in (-1, got) for n, got in zip(shape, array.shape, strict=True)):
                raise LoopMessageError(f"{name}.{field_name}: shape {array.shape}, expected {shape}")
            object.__setattr__(self, field_name, array)
        for field_name, kind in self.FIELDS.items():
            value = getattr(self, field_name)
            if value is None and field_name in self.OPTIONAL:
                continue
            if kind is int:
                ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
                value = int(value) if ok else value
            elif kind is float:
                ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
                value = float(value) if ok else value
            else:
                ok = isinstance(value, kind)
            if not ok:
                want = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
                raise LoopMessageError(f"{name}.{field_name}: expected {want}, got {type(value).__name__}")
            object.__setattr__(self, field_name, value)


@dataclass(slots=True, eq=False)
class LoopReady(LoopMessage):
    """The loop controls the robot: its first joint position and the FK / O_T_EE cross-check."""

    q: np.ndarray
    ee_disagreement_m: float
    ARRAYS: ClassVar = {"q": (7,)}
    FIELDS: ClassVar = {"ee_disagreement_m": float}


@dataclass(slots=True, eq=False)
class LoopStatus(LoopMessage):
    """The loop's 10 Hz status (and its last, in LoopEnded): tick statistics and the law's own status."""

    stamp_ns: int  # the robot's clock, offset to the wall clock
    stats: LoopStats
    late_reads: int = 0
    telemetry_dropped: int = 0
    max_tau_step: float = 0.0  # Nm, the largest change of the command between two ticks so far
    law: LoopMessage | None = None  # the law's status (services/controller/fr3.FollowerStatus, ...)
    FIELDS: ClassVar = {
        "stamp_ns": int,
        "stats": LoopStats,
        "late_reads": int,
        "telemetry_dropped": int,
        "max_tau_step": float,
        "law": LoopMessage,
    }
    OPTIONAL: ClassVar = frozenset({"law"})


@dataclass(slots=True, eq=False)
class LoopEnded(LoopMessage):
    """The loop stopped: its fault (None after a clean stop), last status, last torque, its law's record."""

    fault: str | None
    status: LoopStatus | None = None  # None when it never connected
    final_tau: np.ndarray | None = None  # the torque of the motion's last command
    trace: LoopMessage | None = None  # the law's per-tick record, where it keeps one
    ARRAYS: ClassVar = {"final_tau": (7,)}
    FIELDS: ClassVar = {"fault": str, "status": LoopStatus, "trace": LoopMessage}
    OPTIONAL: ClassVar = frozenset({"fault", "status", "final_tau", "trace"})


# --- the loop process ---------------------------------------------------------------------------
def ramp_out(backend: FrankaBackend, tau: np.ndarray, rest_torque, rate: float, max_ticks: int) -> np.ndarray:
    """Ramp the command from `tau` to `rest_torque(reading)` at `rate` Nm per tick, then end the
    motion (motion_finished); returns the torque of that last command."""
    tau = np.asarray(tau, dtype=float).copy()
    for _ in range(max_ticks):
        reading = backend.read()
        tau = tau + np.clip(rest_torque(reading) - tau, -rate, rate)
        if float(np.abs(tau).max()) < RAMP_DONE_NM:  # this read's command is the last one
            tau = np.zeros(7)
            break
        backend.write(tau, 0.0)
    else:  # out of ticks: the last one goes out at whatever torque the ramp reached
        backend.read()
    backend.finish(tau)
    return tau


class RobotLoopBody(ABC):
    """What runs in the loop process: connect, tick a law until stopped or faulted, ramp out, end.

    Pickled to the process, so it holds only configuration until `main` runs there. A subclass
    gives the law and what is its own: `build` (the TickLoop that runs it, and `self.kinematics`),
    `take` (inputs from the service), `telemetry` (per-tick messages of its own), `law_status`,
    `rest_torque` and `ramp_rate` (where the stop ramp goes, how fast), `on_fault`, `trace`.
    """

    who = "robot"  # the prefix of its faults
    stop_ramp_ticks = 200  # at most this many ticks to ramp the torque out on stop
    coriolis = False  # load the robot's dynamic model (its Coriolis term) for the law

    def __init__(self, robot_ip: str, enforce_realtime: bool = False, max_ticks: int | None = None):
        self.robot_ip = robot_ip
        self.enforce_realtime = enforce_realtime
        self.max_ticks = max_ticks

    # -- the law's part ----------------------------------------------------------------------
    @abstractmethod
    def build(self, backend: FrankaBackend) -> TickLoop:
        """The loop that ticks the law on `backend` (realtime clock); sets `self.kinematics`."""

    def take(self, items: list) -> None:  # noqa: B027 (optional hook)
        """Inputs the service sent since the last tick, oldest first."""

    def telemetry(self, loop: TickLoop, reading: JointReading, out) -> None:  # noqa: B027 (optional hook)
        """The law's own per-tick telemetry (through `emit`)."""

    def law_status(self) -> LoopMessage | None:
        return None

    def rest_torque(self, reading: JointReading) -> np.ndarray:
        """Where the stop ramp goes."""
        return np.zeros(7)

    def ramp_rate(self) -> float:
        """Nm per tick of the stop ramp (the law's own rate limit)."""
        return 1.0

    def on_fault(self, fault: str) -> None:  # noqa: B027 (optional hook)
        """The robot's motion ended on `fault` (the law latches it where it has a fault state)."""

    def trace(self) -> LoopMessage | None:
        """The law's per-tick record for LoopEnded, where it keeps one."""
        return None

    # -- written once ------------------------------------------------------------------------
    def emit(self, message: LoopMessage) -> None:
        """Telemetry that never blocks the tick: dropped (and counted) when the queue is full."""
        if not put_or_drop(self._telemetry, message):
            self.telemetry_dropped += 1

    def status(self) -> LoopStatus:
        return LoopStatus(
            stamp_ns=self.backend.now_ns(),
            stats=self.loop.stats(),
            late_reads=self.backend.late_reads,
            telemetry_dropped=self.telemetry_dropped,
            max_tau_step=self.max_tau_step,
            law=self.law_status(),
        )

    def _after_tick(self, loop: TickLoop, reading: JointReading, out) -> None:
        step = float(np.abs(out.tau - self.last_tau).max())
        if step > self.max_tau_step:
            self.max_tau_step = step
        self.last_tau = out.tau
        try:  # after the write: the command is out before the inputs are handled
            items = drain(self._inputs)
        except (OSError, ValueError, EOFError):  # the service is gone
            items = []
            self._stopping.set()
        if items:
            self.take(items)
        self.telemetry(loop, reading, out)
        if loop.ticks % STATUS_EVERY == 0:
            self.emit(self.status())
            if self._stop.is_set() or os.getppid() != self._parent:
                self._stopping.set()

    def main(self, inputs, telemetry, stop) -> None:
        """Body of the loop process: connect, run the law until stopped or faulted, shut down."""
        self._inputs, self._telemetry, self._stop = inputs, telemetry, stop
        self._stopping = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._stopping.set())
        self._parent = os.getppid()
        self.telemetry_dropped = 0
        self.max_tau_step = 0.0
        self.last_tau = np.zeros(7)
        try:
            self.backend = backend = FrankaBackend(self.robot_ip, self.enforce_realtime, coriolis=self.coriolis)
        except Exception as exc:  # no robot: report it, nothing to stop
            self.emit(LoopEnded(fault=f"{self.who}: cannot connect to {self.robot_ip}: {exc}"))
            return
        fault, self.loop = None, None
        try:
            self.loop = loop = self.build(backend)
            loop.on_tick = self._after_tick
            q0 = np.array(backend.state.q)
            ready = LoopReady(q=q0, ee_disagreement_m=backend.ee_disagreement_m(self.kinematics.forward(q0)))
            backend.start()
            self.emit(ready)
            loop.run(max_ticks=self.max_ticks, stop=self._stopping)
            self.last_tau = ramp_out(backend, self.last_tau, self.rest_torque, self.ramp_rate(), self.stop_ramp_ticks)
        except Exception as exc:  # libfranka: reflex, network; the motion is over, command nothing more
            fault = f"{self.who}: {type(exc).__name__}: {exc}"
            if self.loop is not None:  # a law that never built has no state to latch the fault in
                self.on_fault(fault)
        finally:
            built = self.loop is not None  # else build() failed: no status, no record
            ended = LoopEnded(
                fault=fault,
                status=self.status() if built else None,
                final_tau=self.last_tau,
                trace=self.trace() if built else None,
            )
            backend.close()
            try:
                telemetry.put(ended, timeout=5.0)
            except (queue.Full, OSError, ValueError):  # the service is gone or not reading
                pass


def run_loop_body(body: RobotLoopBody, inputs, telemetry, stop) -> None:
    """The loop process's target, for every law."""
    body.main(inputs, telemetry, stop)


class LoopProcess:
    """Service-side handle of a loop process: start, offer inputs, poll telemetry, stop.

    `poll` keeps the newest message of each type (`ready`, `status`, `ended`, `latest(type)`) and
    refuses, counts and logs anything that is not a loop message."""

    process_name = "compvla-fr3-loop"
    what = "the loop process"  # for errors
    inputs_max = 4
    telemetry_max = 256

    def __init__(self, body: RobotLoopBody) -> None:
        self.body = body
        self.ctx = ctx = mp.get_context("spawn")
        self.inputs = ctx.Queue(maxsize=self.inputs_max)
        self.telemetry = ctx.Queue(maxsize=self.telemetry_max)
        self._stop = ctx.Event()
        self.proc = ctx.Process(
            target=run_loop_body,
            args=(body, self.inputs, self.telemetry, self._stop),
            name=self.process_name,
            daemon=True,
        )
        self.companions: list = []  # helper processes started and stopped with the loop
        self.inputs_dropped = 0
        self.refused = 0
        self._latest: dict[type, LoopMessage] = {}

    @property
    def ready(self) -> LoopReady | None:
        return self._latest.get(LoopReady)

    @property
    def status(self) -> LoopStatus | None:
        return self._latest.get(LoopStatus)

    @property
    def ended(self) -> LoopEnded | None:
        return self._latest.get(LoopEnded)

    def latest(self, kind: type) -> LoopMessage | None:
        return self._latest.get(kind)

    def start(self, timeout_s: float = 30.0) -> LoopReady:
        """Start the process and wait until it controls the robot; RuntimeError (with its fault) if it cannot."""
        self.proc.start()
        for p in self.companions:
            p.start()
        deadline = time.monotonic() + timeout_s
        while self.ready is None and self.ended is None and time.monotonic() < deadline:
            self.poll(0.1)
        if self.ready is None:
            reason = (self.ended.fault if self.ended else None) or f"no answer from {self.what} in {timeout_s} s"
            self.stop()
            raise RuntimeError(reason)
        return self.ready

    def offer(self, item) -> None:
        """Hand an input to the loop (never blocks: when the loop has not taken the last ones, drop the oldest)."""
        self.inputs_dropped += put_latest(self.inputs, item)

    def poll(self, timeout_s: float = 0.0) -> list[LoopMessage]:
        """Telemetry received since the last call (waits up to timeout_s for the first item)."""
        out = []
        for item in drain(self.telemetry, timeout_s):
            if not isinstance(item, LoopMessage):
                self.refused += 1
                if self.refused == 1 or self.refused % 100 == 0:
                    log.error(
                        f"{self.what} sent a {type(item).__name__}, not a loop message: refused",
                        extra={"refused": self.refused},
                    )
                continue
            self._latest[type(item)] = item
            out.append(item)
        return out

    @property
    def alive(self) -> bool:
        return self.proc.is_alive() and self.ended is None

    def stop(self, timeout_s: float = 10.0) -> LoopEnded | None:
        """Stop the loop cleanly (it ramps down and ends the motion); returns its LoopEnded."""
        self._stop.set()
        procs = [self.proc, *self.companions]
        for p in procs:
            if p.pid is not None and p.is_alive():
                os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while self.ended is None and time.monotonic() < deadline and (self.proc.is_alive() or not self._empty()):
            self.poll(0.1)
        for p in procs:
            if p.pid is not None:
                p.join(max(0.1, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()
                    p.join(2.0)
        return self.ended

    def _empty(self) -> bool:
        try:
            return self.telemetry.empty()
        except (OSError, ValueError):
            return True
