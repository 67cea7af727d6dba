"""The `fr3` backend: a Franka FR3 (or franky-sim's libfranka-protocol server) through pylibfranka.

pylibfranka's bindings do not release the GIL, so the 1 kHz loop runs in its own process
(`Fr3LoopProcess`, multiprocessing "spawn": no fork of a process that holds zenoh threads). That
process owns the `pylibfranka.Robot`: it connects (RealtimeConfig.kIgnore unless asked to
enforce), calls `start_torque_control()` and then per tick `readOnce()` -> `EdgeController.step`
(q, dq of the robot state) -> `writeOnce(Torques)` through the shared `loop.ControlLoop`. The
robot is the clock: `readOnce` blocks until its next 1 ms state (`Fr3Backend.self_paced`), and
the tick's time is the robot's own `RobotState.time`, offset to the wall clock once at connect
(as the sim's stamps are), so chunks align to the same clock the published RobotState carries.

`writeOnce` applies no torque-rate limit: the controller's safety layer saturates the torque and
limits its rate to 1 Nm per tick (FCI's 1000 Nm/s) on every path, including hold and fault.

Parent <-> loop process, through two multiprocessing queues (never blocking the loop):
- chunks in: the parent (which holds the zenoh session) puts MotionChunks; the loop drains the
  queue once per tick and offers only the newest (latest chunk wins).
- telemetry out: ("ready", info) after the connection, ("state", dict) every 10 ticks (100 Hz),
  ("status", dict) every 100 ticks (10 Hz), ("ended", dict) when the loop stops. A full queue
  drops telemetry (counted), it never blocks the tick.

TCP pose: the controller's pinocchio FK on franky-sim's URDF is the primary source; `O_T_EE`
(16 values, column-major) is read for a cross-check and its disagreement reported
(`ee_disagreement_m`; about 1e-9 m against franky-sim, whose server computes O_T_EE from the same
URDF; on a real FR3 it depends on the end effector configured in Desk). The pylibfranka Model is
not needed: pinocchio gives the Jacobian and mass. Measured against franky-sim, `zero_jacobian`
(flat, column-major) equals pinocchio's world-aligned TCP Jacobian, and `mass` equals pinocchio's
M without the rotor armature (shared.fr3.ARMATURE) that the controller adds.

Wrench: libfranka's `O_F_ext_hat_K` (force, torque; base frame, at the stiffness frame K = EE
by default) rotated into the TCP frame and reordered to (torque, force). franky-sim reports zeros.

Faults: a libfranka exception (ControlException on a reflex, NetworkException) ends the robot's
motion; the loop latches it as a controller fault, stops commanding and reports it in the last
status and in ("ended", ...). Errors the robot reports in `current_errors` while the motion goes
on fault the controller through `Backend.error`, which ramps the torque to joint damping.
SIGINT / SIGTERM (or `Fr3LoopProcess.stop`) stop the loop: the torque ramps to damping at the
rate limit, a final command with `motion_finished` ends the motion and the connection closes.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass, field

import numpy as np

from shared.loopqueue import drain, newest, put_latest, put_or_drop, wait_ready

from .backends import JointReading

log = logging.getLogger("compvla.controller.fr3")
STATE_EVERY = 10  # ticks: 100 Hz telemetry
STATUS_EVERY = 100  # ticks: 10 Hz
STOP_RAMP_TICKS = 200  # at most this many ticks to ramp the torque down on stop
TELEMETRY_QUEUE = 256


def column_major(values, rows: int, cols: int) -> np.ndarray:
    """A libfranka flat column-major array (O_T_EE, Model outputs) as a (rows, cols) matrix."""
    return np.asarray(values, dtype=float).reshape((rows, cols), order="F")


class Fr3Backend:
    """The robot, for `loop.ControlLoop`: only ever inside the loop process (it holds the GIL)."""

    name = "fr3"
    lockstep_capable = False
    self_paced = True  # read() blocks until the robot's next state: the robot is the clock

    def __init__(self, robot_ip: str, enforce_realtime: bool = False, coriolis: bool = True):
        import pylibfranka as pf  # lazily: the controller imports without pylibfranka

        self._pf = pf
        config = pf.RealtimeConfig.kEnforce if enforce_realtime else pf.RealtimeConfig.kIgnore
        self.robot = pf.Robot(robot_ip, config)
        self.state = self.robot.read_once()
        # The robot's own dynamic model (identified inertias) for the Coriolis term; the law
        # falls back to pinocchio's URDF model where this is off.
        self.model = self.robot.load_model() if coriolis else None
        self._time0_ms = self._robot_ms(self.state)
        self._wall0_ns = time.time_ns()
        self.ctl = None
        self._error: str | None = None
        self._tau = np.zeros(7)
        self.late_reads = 0  # readOnce reported more than 1 ms since the last read (lost states)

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
        if duration.to_sec() > 1.5e-3:
            self.late_reads += 1
        errors = state.current_errors
        if errors and self._error is None:
            self._error = str(errors)
        coriolis = np.array(self.model.coriolis(state)) if self.model is not None else None
        return JointReading(self._t_ns(state), np.array(state.q), np.array(state.dq), coriolis=coriolis)

    def write(self, tau: np.ndarray, gripper: float) -> None:
        self._tau = tau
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

    def wrench(self) -> np.ndarray | None:
        f = np.asarray(self.state.O_F_ext_hat_K, dtype=float)
        R = self.ee_pose()[:3, :3]
        return np.concatenate([R.T @ f[3:], R.T @ f[:3]])

    def tau_measured(self) -> np.ndarray | None:
        return np.array(self.state.tau_J)

    def gripper_width(self) -> float:
        return 0.0  # the Franka hand is a separate connection (pylibfranka.Gripper), not driven here

    def error(self) -> str | None:
        return self._error

    def close(self) -> None:
        self.ctl = None
        self.robot = None  # drops the connection


@dataclass
class Fr3LoopConfig:
    robot_ip: str
    enforce_realtime: bool = False
    record: bool = False  # keep per-tick (t, tau, tcp position) and return them in ("ended", ...)
    max_ticks: int | None = None
    gains: object | None = None  # gic.GICGains
    limits: object | None = None  # safety.SafetyLimits
    teleop: object | None = None  # teleop.TeleopGains: follow TeleopTargets instead of chunks
    extra: dict = field(default_factory=dict)


def _put(q, item, counter: list[int]) -> None:
    if not put_or_drop(q, item):
        counter[0] += 1


def _status(loop, backend, dropped: int, max_step: float) -> dict:
    ctrl = loop.controller
    st = loop.stats()
    return {
        "stamp_ns": backend.now_ns(),
        "mode": ctrl.safety.mode,
        "chunk_seq": ctrl.source.seq,
        "obs_stamp_ns": ctrl.source.obs_stamp_ns,
        "stats": st,
        "clamps": dict(ctrl.safety.clamps),
        "faults": list(ctrl.safety.faults),
        "reason": ctrl.last_rejection or ctrl.source.reason,
        "energy_tank_j": ctrl.safety.energy_level_j,
        "energy_tank_max_j": ctrl.safety.limits.tank_max_j if ctrl.safety.limits.energy_tank else 0.0,
        "late_reads": backend.late_reads,
        "telemetry_dropped": dropped,
        "max_tau_step": max_step,
    }


def loop_process_main(cfg: Fr3LoopConfig, chunks, telemetry, stop) -> None:
    """Body of the loop process: connect, run the 1 kHz loop until stopped or faulted, shut down."""
    from .core import EdgeController
    from .loop import ControlLoop

    dropped = [0]
    parent = os.getppid()
    try:
        backend = Fr3Backend(cfg.robot_ip, cfg.enforce_realtime, coriolis=getattr(cfg.gains, "coriolis", True))
    except Exception as exc:  # no robot: report it, nothing to stop
        _put(telemetry, ("ended", {"fault": f"robot: cannot connect to {cfg.robot_ip}: {exc}"}), dropped)
        return
    controller = EdgeController(gains=cfg.gains, limits=cfg.limits, teleop=cfg.teleop)
    kin = controller.kinematics
    kin.update(np.array(backend.state.q), np.zeros(7))
    disagreement = float(np.linalg.norm(kin.T[:3, 3] - backend.ee_pose()[:3, 3]))
    trace: list[tuple] = []
    max_step = [0.0]
    last_tau = [np.zeros(7)]

    def on_tick(loop, reading: JointReading, out) -> None:
        step = float(np.abs(out.tau - last_tau[0]).max())
        if step > max_step[0]:
            max_step[0] = step
        last_tau[0] = out.tau
        latest = newest(chunks)
        if latest is not None:
            loop.offer_chunk(latest)  # scheduled at the start of the next tick
        n = loop.ticks
        if cfg.record:
            trace.append((reading.t_ns, out.tau, kin.T[:3, 3].copy()))
        if n % STATE_EVERY == 0:
            state = {
                "stamp_ns": reading.t_ns,
                "q": reading.q,
                "dq": reading.dq,
                "tau_measured": backend.tau_measured(),
                "tcp": kin.T.copy(),
                "twist": kin.V.copy(),
                "wrench": backend.wrench(),
                "mode": "safety_stop" if backend.error() else out.mode,
                "energy_tank_j": controller.safety.energy_level_j,
                "ee_disagreement_m": float(np.linalg.norm(kin.T[:3, 3] - backend.ee_pose()[:3, 3])),
            }
            _put(telemetry, ("state", state), dropped)
        if n % STATUS_EVERY == 0:
            _put(telemetry, ("status", _status(loop, backend, dropped[0], max_step[0])), dropped)
            if stop.is_set() or os.getppid() != parent:
                loop.stop()

    loop = ControlLoop(backend, controller, clock="realtime", on_tick=on_tick)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: loop.stop_event.set())
    fault = None
    try:
        backend.start()
        _put(telemetry, ("ready", {"ee_disagreement_m": disagreement, "q": np.array(backend.state.q)}), dropped)
        loop.run(max_ticks=cfg.max_ticks)
        _stop_motion(backend, controller)
    except Exception as exc:  # libfranka: reflex, network; the motion is over, command nothing more
        fault = f"robot: {type(exc).__name__}: {exc}"
        controller.safety.fault(fault)
    finally:
        summary = _status(loop, backend, dropped[0], max_step[0])
        summary["fault"] = fault
        if cfg.record and trace:
            summary["trace_t_ns"] = np.array([t for t, _, _ in trace], dtype=np.int64)
            summary["trace_tau"] = np.array([tau for _, tau, _ in trace])
            summary["trace_pos"] = np.array([p for _, _, p in trace])
        backend.close()
        telemetry.put(("ended", summary), timeout=5.0)


def _stop_motion(backend: Fr3Backend, controller) -> None:
    """Ramp to joint damping at the rate limit, then end the motion with motion_finished."""
    safety = controller.safety
    damping = safety.limits.fault_damping
    rate = safety.limits.tau_rate * 1e-3
    tau = safety.tau.copy()
    for _ in range(STOP_RAMP_TICKS):
        reading = backend.read()
        target = -damping * reading.dq
        tau = tau + np.clip(target - tau, -rate, rate)
        if float(np.abs(tau).max()) < 0.05:
            break
        backend.write(tau, 0.0)
    backend.read()
    backend.finish(tau if float(np.abs(tau).max()) >= 0.05 else np.zeros(7))


class Fr3LoopProcess:
    """Parent-side handle of the loop process: start, feed chunks, read telemetry, stop."""

    def __init__(self, cfg: Fr3LoopConfig):
        self.cfg = cfg
        ctx = mp.get_context("spawn")
        self.chunks = ctx.Queue(maxsize=4)
        self.telemetry = ctx.Queue(maxsize=TELEMETRY_QUEUE)
        self._stop = ctx.Event()
        self.proc = ctx.Process(
            target=loop_process_main,
            args=(cfg, self.chunks, self.telemetry, self._stop),
            name="compvla-fr3-loop",
            daemon=True,
        )
        self.ready: dict | None = None
        self.state: dict | None = None
        self.status: dict | None = None
        self.ended: dict | None = None
        self.chunks_dropped = 0

    def start(self, timeout_s: float = 30.0) -> dict:
        """Start the process and wait until it controls the robot; raises RuntimeError if it cannot."""
        self.proc.start()
        return wait_ready(self, timeout_s, "the loop process")

    def offer_chunk(self, chunk) -> None:
        """Hand a chunk to the loop (never blocks: when the loop has not taken the last ones, drop the oldest)."""
        self.chunks_dropped += put_latest(self.chunks, chunk)

    def poll(self, timeout_s: float = 0.0) -> list[tuple[str, dict]]:
        """Telemetry received since the last call (waits up to timeout_s for the first item)."""
        out = drain(self.telemetry, timeout_s)
        for kind, body in out:
            if kind == "ready":
                self.ready = body
            elif kind == "state":
                self.state = body
            elif kind == "status":
                self.status = body
            elif kind == "ended":
                self.ended = body
        return out

    @property
    def alive(self) -> bool:
        return self.proc.is_alive() and self.ended is None

    def stop(self, timeout_s: float = 10.0) -> dict | None:
        """Stop the loop cleanly (it ramps down and ends the motion); returns its final summary."""
        self._stop.set()
        if self.proc.pid is not None and self.proc.is_alive():
            os.kill(self.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while self.ended is None and time.monotonic() < deadline and (self.proc.is_alive() or not self._empty()):
            self.poll(0.1)
        if self.proc.pid is not None:
            self.proc.join(max(0.1, deadline - time.monotonic()))
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(2.0)
        return self.ended

    def _empty(self) -> bool:
        try:
            return self.telemetry.empty()
        except (OSError, ValueError):
            return True


def state_message(state: dict):
    """The RobotState message of one ("state", ...) telemetry item."""
    from shared import se3
    from shared.messages import RobotState

    wrench = state["wrench"]
    return RobotState(
        stamp_ns=state["stamp_ns"],
        q=state["q"],
        dq=state["dq"],
        tau_measured=state["tau_measured"],
        tcp_pose=se3.matrix_to_pose(state["tcp"]),
        tcp_twist=state["twist"],
        wrench_tcp=wrench if wrench is not None and math.isfinite(float(np.sum(wrench))) else np.zeros(6),
        gripper_width=0.0,
        mode=state["mode"],
        energy_tank_j=float(state.get("energy_tank_j", 0.0)),
    )


def status_message(status: dict, backend: str = "fr3", fault: str | None = None):
    """The ControllerStatus message of one ("status", ...) or ("ended", ...) telemetry item."""
    from shared.messages import ControllerStatus

    st = status.get("stats")
    faults = list(status.get("faults", []))
    if fault and fault not in faults:
        faults.append(fault)
    mode = status.get("mode", "idle")
    if faults:
        mode = "fault"
    now = int(status.get("stamp_ns", time.time_ns()))
    obs = int(status.get("obs_stamp_ns", -1))
    return ControllerStatus(
        stamp_ns=max(now, 0),
        mode=mode if mode in ("idle", "hold", "tracking", "fault", "stopped") else "idle",
        backend=backend,
        chunk_seq=int(status.get("chunk_seq", -1)),
        chunk_age_ms=(now - obs) / 1e6 if obs >= 0 else 0.0,
        tick_p50_us=st.tick_p50_us if st else 0.0,
        tick_p99_us=st.tick_p99_us if st else 0.0,
        period_p50_us=st.period_p50_us if st else 0.0,
        period_p99_us=st.period_p99_us if st else 0.0,
        jitter_us=st.jitter_us if st else 0.0,
        deadline_misses=st.deadline_misses if st else 0,
        ticks=st.ticks if st else 0,
        clamps={
            **status.get("clamps", {}),
            "late_reads": int(status.get("late_reads", 0)),
            "telemetry_dropped": int(status.get("telemetry_dropped", 0)),
        },
        faults=faults,
        reason=str(status.get("reason", ""))[:1000],
        energy_tank_j=float(status.get("energy_tank_j", 0.0)),
        energy_tank_max_j=float(status.get("energy_tank_max_j", 0.0)),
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
            extra={"backend": "fr3", "robot_ip": self.cfg.robot_ip, "ee_disagreement_m": info["ee_disagreement_m"]},
        )
        self.rt.set_health("ok", backend="fr3", robot_ip=self.cfg.robot_ip)
        next_fault_status = 0.0
        while not self.rt.stop_event.is_set():
            for kind, body in self.proc.poll(0.05):
                if kind == "state":
                    self.state_pub.put(state_message(body))
                elif kind in ("status", "ended"):
                    self.status_pub.put(status_message(body, fault=body.get("fault")))
            if self.proc.ended is not None or not self.proc.proc.is_alive():
                ended = self.proc.ended or {"fault": "robot: the loop process died"}
                if time.monotonic() >= next_fault_status:
                    next_fault_status = time.monotonic() + 0.1
                    self.status_pub.put(status_message(ended, fault=ended.get("fault") or "stopped"))
                    self.rt.set_health("error", backend="fr3", fault=str(ended.get("fault"))[:200])

    def close(self) -> None:
        self._acknowledger.close()
        self._sub.undeclare()
        if self._teleop_sub is not None:
            self._teleop_sub.undeclare()
        summary = self.proc.stop()
        if summary is not None:
            self.status_pub.put(status_message(summary, fault=summary.get("fault")))
        self.state_pub.close()
        self.status_pub.close()
