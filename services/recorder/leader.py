"""Leader-follower teleoperation: a leader FR3, read through pylibfranka, is the teleop source.

`compvla-recorder teleop --leader-ip IP` drives the follower (`compvla-controller --teleop`, any
backend) from a second FR3 that an operator moves by hand, as in the paper's demonstration setup:

- The leader runs in torque control at 1 kHz (the robot is the clock). Each tick it reads q, dq,
  computes the TCP pose with `shared.kinematics.FR3Kinematics` (pinocchio on franky-sim's URDF,
  the same TCP the follower uses) and commands the haptic torque below.
- The parent process holds the zenoh session (`ServiceRuntime("teleop")`) and publishes the
  leader's TCP pose as a `TeleopTarget` on `…/teleop/target` (`--rate-hz`, default 1000; source
  `leader:<ip>`, seq = the leader's tick count, stamp = the leader's robot clock offset to the
  wall clock once at connect, as the controller stamps RobotState).
- It subscribes to the follower's `…/robot/state` and hands each `wrench_tcp` to the loop.

Haptic law (`LeaderTorque`), per tick:

    tau = J_l^T W_l - D dq  (+ the emulated hand's torque, tests and demos only)
    W_l = -alpha * Ad(R_l^T R_f) W_f   with deadband and bounds on |force| and |moment|

W_f is the wrench the follower exerts on its environment (RobotState.wrench_tcp: TCP frame,
(torque, force), the project's sign convention), so the environment pushes the follower with
-W_f; the leader's hand feels alpha times that. W_f is rotated from the follower's TCP frame
(its RobotState.tcp_pose) through the base into the leader's TCP frame, where J_l (pinocchio's
body Jacobian at the TCP, rotation first) expects it; both wrenches are taken about the TCP, the
point that the teleop mapping makes correspond. alpha (`--haptic-gain`, default 0.5) below 1
keeps the loop through the operator's hand passive with margin. A light joint damping D (2 Nm s/rad
on joints 1-4, 0.5 on 5-7) keeps the gravity-compensated leader from drifting or swinging without
making it heavy to guide. The command is checked finite, clamped per joint (20 Nm on joints 1-4,
5 Nm on 5-7: a haptic device, not a manipulator) and rate limited to 1 Nm per tick (FCI allows
1000 Nm/s; pylibfranka's writeOnce applies no limit). The haptic wrench is low-passed (10 ms);
with no follower wrench for 100 ms (measured on arrival: the follower's stamps are on its own
clock) it is dropped at once and the rate limit ramps the torque out.

The loop runs in a process of its own (pylibfranka's bindings do not release the GIL), the one
FR3 loop process the controller's follower runs in too (`shared.fr3_loop`: connection, robot
clock, late reads, statistics, stop ramp, shutdown, typed messages); `LeaderLoop` gives it the
haptic law. The loop writes its newest pose into shared memory (a sequence lock: no pickling, no
feeder thread in the loop's process); follower wrenches (`FollowerWrench`) go into it through a
multiprocessing queue that the loop drains without waiting once per tick, after the write;
`LoopStatus` with a `LeaderStatus` comes back at 10 Hz. With `--leader-gripper` a third
small process reads the leader's Franka hand (Gripper.read_once blocks for its next state, GIL
held) and its width is published as the target's gripper width; otherwise `--gripper-width`.

SIGINT / SIGTERM: the loop ramps the torque to zero at the rate limit, sends a last command with
motion_finished and closes the connection; the parent then closes the zenoh session. A libfranka
error (reflex, network) ends the loop; the service reports it (health "error") and exits 1.

`--emulate-hand-path line|circle` is for tests and demos only, off by default: it adds the
torque of a virtual spring (400 N/m, 20 Nm/rad, damped) that pulls the leader's TCP along a
scripted path from where it starts, as an operator's hand would (line: 5 cm along base +y in 3 s
after 1 s; circle: 3 cm radius in the base x-y plane, one turn per 6 s). Never use it with a
person at the leader.

The follower refuses targets more than 5 cm / 0.5 rad from its reference (teleop.TeleopGains):
the two arms must start aligned; its refusal reason is logged and put in this service's health.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from shared import chunks, se3
from shared.fr3 import GRIPPER_MAX_M
from shared.fr3_loop import LoopMessage, LoopProcess, RobotLoopBody
from shared.tickloop import Command, TickLoop

log = logging.getLogger("compvla.teleop")
HAND_PATHS = ("line", "circle")


def _vec(*v: float) -> np.ndarray:
    return np.array(v, dtype=float)


# --- the haptic torque law (pure: no robot, no process) -------------------------------------------
@dataclass(frozen=True)
class HapticGains:
    alpha: float = 0.5  # haptic gain: the leader renders alpha x the follower's contact wrench
    damping: np.ndarray = field(default_factory=lambda: _vec(2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5))  # Nm s/rad
    force_max: float = 20.0  # N, bound on the rendered force
    moment_max: float = 2.0  # Nm, bound on the rendered moment
    force_deadband: float = 1.0  # N: follower force below this renders nothing (sensor bias)
    moment_deadband: float = 0.1  # Nm
    filter_s: float = 0.01  # s, first-order low-pass of the rendered wrench (the wrench comes at 100 Hz)
    stale_s: float = 0.1  # s: no follower wrench for this long renders nothing
    tau_max: np.ndarray = field(default_factory=lambda: _vec(20.0, 20.0, 20.0, 20.0, 5.0, 5.0, 5.0))  # Nm
    tau_step: float = 1.0  # Nm per tick (FCI: 1000 Nm/s at 1 kHz)


def _shrink(v: np.ndarray, deadband: float, bound: float) -> np.ndarray:
    """v shortened by `deadband` (zero inside it), then bounded in norm."""
    n = math.sqrt(float(v @ v))
    if n <= deadband:
        return np.zeros(3)
    scale = min(n - deadband, bound) / n
    return v * scale


def haptic_wrench(
    wrench_follower: np.ndarray, R_follower: np.ndarray, R_leader: np.ndarray, gains: HapticGains
) -> np.ndarray:
    """The wrench to render at the leader's TCP, in the leader's TCP frame, (torque, force).

    `wrench_follower` is what the follower exerts on its environment, in its TCP frame
    (RobotState.wrench_tcp); the environment pushes it with the opposite wrench, and the leader
    renders alpha times that, rotated from the follower's TCP axes into the leader's."""
    w = np.asarray(wrench_follower, dtype=float)
    R = np.asarray(R_leader, dtype=float).T @ np.asarray(R_follower, dtype=float)
    moment = -gains.alpha * (R @ w[:3])
    force = -gains.alpha * (R @ w[3:])
    return np.concatenate(
        [
            _shrink(moment, gains.moment_deadband, gains.moment_max),
            _shrink(force, gains.force_deadband, gains.force_max),
        ]
    )


def haptic_torque(J: np.ndarray, wrench_leader: np.ndarray) -> np.ndarray:
    """Joint torque of a TCP-frame wrench: tau = J^T W (J: body Jacobian at the TCP, rotation first)."""
    return np.asarray(J, dtype=float).T @ np.asarray(wrench_leader, dtype=float)


class LeaderTorque:
    """Per-tick leader torque: haptic wrench + joint damping (+ extra), finite, clamped, rate limited."""

    def __init__(self, gains: HapticGains | None = None) -> None:
        self.gains = gains or HapticGains()
        self.tau = np.zeros(7)  # the last command
        self.rendered = np.zeros(6)  # the filtered wrench rendered at the leader TCP (leader TCP frame)
        self._wrench: np.ndarray | None = None
        self._R_follower = np.eye(3)
        self._wrench_ns = -(2**62)
        self._last_ns: int | None = None
        self.clamps = {"tau_max": 0, "tau_rate": 0, "nonfinite": 0, "bad_wrench": 0, "stale": 0}
        self._stale = True

    def set_wrench(self, wrench_tcp, R_follower, t_ns: int) -> bool:
        """The follower's newest wrench (its TCP frame) and TCP orientation, received at t_ns."""
        w = np.asarray(wrench_tcp, dtype=float)
        R = np.asarray(R_follower, dtype=float)
        if w.shape != (6,) or R.shape != (3, 3) or not (np.isfinite(w).all() and np.isfinite(R).all()):
            self.clamps["bad_wrench"] += 1
            return False
        self._wrench, self._R_follower, self._wrench_ns = w, R, int(t_ns)
        return True

    def wrench_age_s(self, t_ns: int) -> float:
        return (t_ns - self._wrench_ns) * 1e-9

    def step(self, J, R_leader, dq, t_ns: int, extra: np.ndarray | None = None) -> np.ndarray:
        """The torque to command this tick (gravity excluded: the robot compensates it)."""
        g = self.gains
        dt = 1e-3 if self._last_ns is None else min(max((t_ns - self._last_ns) * 1e-9, 0.0), 0.1)
        self._last_ns = t_ns
        stale = self._wrench is None or self.wrench_age_s(t_ns) > g.stale_s
        if stale:
            if not self._stale:
                self.clamps["stale"] += 1
            self.rendered = np.zeros(6)
        else:
            w = haptic_wrench(self._wrench, self._R_follower, R_leader, g)
            a = 1.0 if g.filter_s <= 0 else min(1.0, dt / g.filter_s)
            self.rendered = self.rendered + a * (w - self.rendered)
        self._stale = stale
        dq = np.asarray(dq, dtype=float)
        target = haptic_torque(J, self.rendered) - g.damping * dq
        if extra is not None:
            target = target + extra
        if not np.isfinite(target).all():
            self.clamps["nonfinite"] += 1
            target = np.zeros(7)
            self.rendered = np.zeros(6)
        clipped = np.clip(target, -g.tau_max, g.tau_max)
        if not np.array_equal(clipped, target):
            self.clamps["tau_max"] += 1
        step = np.clip(clipped - self.tau, -g.tau_step, g.tau_step)
        if not np.array_equal(step, clipped - self.tau):
            self.clamps["tau_rate"] += 1
        self.tau = self.tau + step
        return self.tau


# --- the emulated hand (tests and demos only) -----------------------------------------------------
@dataclass(frozen=True)
class HandPath:
    """A scripted TCP path for the emulated hand, from the leader's start pose (base frame)."""

    kind: str  # "line" | "circle"
    delay_s: float = 1.0  # hold where the leader starts first
    line_m: float = 0.05  # line: distance along base +y
    line_s: float = 3.0  # line: duration (smoothstep)
    radius_m: float = 0.03  # circle: radius in the base x-y plane (starts at the start pose)
    period_s: float = 6.0  # circle: one turn
    ramp_s: float = 1.0  # circle: angular speed ramps up over this

    def offset(self, t_s: float) -> np.ndarray:
        """Displacement of the path from the start position at t_s after the start (base frame)."""
        t = t_s - self.delay_s
        if t <= 0.0:
            return np.zeros(3)
        if self.kind == "line":
            return np.array([0.0, self.line_m * chunks.smoothstep(t / self.line_s), 0.0])
        w = 2.0 * math.pi / self.period_s
        phi = w * t * t / (2.0 * self.ramp_s) if t < self.ramp_s else w * (t - 0.5 * self.ramp_s)
        r = self.radius_m
        return np.array([r * (math.cos(phi) - 1.0), r * math.sin(phi), 0.0])


@dataclass(frozen=True)
class HandGains:
    k_pos: float = 400.0  # N/m
    d_pos: float = 40.0  # N s/m
    k_rot: float = 20.0  # Nm/rad
    d_rot: float = 1.0  # Nm s/rad


class EmulatedHand:
    """A virtual spring from the leader's TCP to a point moving along `path` (orientation held)."""

    def __init__(self, path: HandPath, T0: np.ndarray, t0_s: float, gains: HandGains | None = None):
        self.path, self.gains = path, gains or HandGains()
        self.p0 = np.asarray(T0, dtype=float)[:3, 3].copy()
        self.R0 = np.asarray(T0, dtype=float)[:3, :3].copy()
        self.t0_s = t0_s
        self.error_m = 0.0

    def target(self, t_s: float) -> np.ndarray:
        return self.p0 + self.path.offset(t_s - self.t0_s)

    def wrench(self, T: np.ndarray, V: np.ndarray, t_s: float) -> np.ndarray:
        """The hand's wrench on the TCP, in the TCP frame (torque, force); V is the TCP body twist."""
        g = self.gains
        R, p = T[:3, :3], T[:3, 3]
        e = self.target(t_s) - p
        self.error_m = math.sqrt(float(e @ e))
        force = g.k_pos * (R.T @ e) - g.d_pos * V[3:]
        moment = g.k_rot * se3.log_so3(R.T @ self.R0) - g.d_rot * V[:3]
        return np.concatenate([moment, force])


# --- shared memory between the loop and the parent ------------------------------------------------
class PoseSlot:
    """The loop's newest sample (tick, stamp, TCP pose) behind a sequence lock: the writer never waits."""

    def __init__(self, ints=None, doubles=None) -> None:
        ctx = mp.get_context("spawn")
        self._ints = ints if ints is not None else ctx.RawArray("q", 3)  # lock sequence, tick, stamp_ns
        self._doubles = doubles if doubles is not None else ctx.RawArray("d", 7)
        self._i = np.frombuffer(self._ints, dtype=np.int64)
        self._d = np.frombuffer(self._doubles, dtype=np.float64)

    def __reduce__(self):
        return (PoseSlot, (self._ints, self._doubles))

    def write(self, tick: int, stamp_ns: int, pose: np.ndarray) -> None:
        i = self._i
        i[0] += 1  # odd: being written
        i[1], i[2] = tick, stamp_ns
        self._d[:] = pose
        i[0] += 1

    def read(self) -> tuple[int, int, np.ndarray] | None:
        """(tick, stamp_ns, pose) or None before the first sample (retries while a write is under way)."""
        i = self._i
        for _ in range(1000):
            s0 = int(i[0])
            if s0 & 1:
                continue
            tick, stamp, pose = int(i[1]), int(i[2]), self._d.copy()
            if int(i[0]) == s0:
                return None if s0 == 0 else (tick, stamp, pose)
        return None


# --- the loop process (shared.fr3_loop, with the haptic law) ------------------------------------------
@dataclass
class LeaderLoopConfig:
    leader_ip: str
    enforce_realtime: bool = False
    gains: HapticGains = field(default_factory=HapticGains)
    hand_path: str | None = None  # tests and demos only
    max_ticks: int | None = None


@dataclass(slots=True, eq=False)
class FollowerWrench(LoopMessage):
    """The follower's newest contact wrench and TCP orientation, stamped on arrival (monotonic clock:
    the follower's stamps are on its own clock)."""

    t_rx_ns: int
    wrench: np.ndarray  # (6,) RobotState.wrench_tcp: the follower's TCP frame, (torque, force)
    tcp_quat: np.ndarray  # (4,) the follower's TCP orientation (w, x, y, z)
    ARRAYS: ClassVar = {"wrench": (6,), "tcp_quat": (4,)}
    FIELDS: ClassVar = {"t_rx_ns": int}


@dataclass(slots=True, eq=False)
class LeaderStatus(LoopMessage):
    """The haptic law's part of the 10 Hz status (LoopStatus.law)."""

    wrenches: int  # follower wrenches taken
    wrench_age_ms: float
    haptic_force_n: float
    haptic_moment_nm: float
    tau: np.ndarray
    clamps: dict
    hand_error_m: float
    ARRAYS: ClassVar = {"tau": (7,)}
    FIELDS: ClassVar = {
        "wrenches": int,
        "wrench_age_ms": float,
        "haptic_force_n": float,
        "haptic_moment_nm": float,
        "clamps": dict,
        "hand_error_m": float,
    }


class LeaderLoop(RobotLoopBody):
    """The haptic law in the FR3 loop: per tick the leader's TCP (pinocchio), `LeaderTorque`, and its
    pose into the shared-memory slot; follower wrenches are taken after the write."""

    who = "leader"
    stop_ramp_ticks = 100  # at most 100 Nm of torque to ramp out at 1 Nm per tick
    coriolis = False  # a haptic device: no Coriolis compensation, no dynamic model

    def __init__(self, cfg: LeaderLoopConfig, slot: PoseSlot) -> None:
        super().__init__(cfg.leader_ip, cfg.enforce_realtime, cfg.max_ticks)
        self.cfg, self.slot = cfg, slot

    def build(self, backend) -> TickLoop:
        from shared.kinematics import FR3Kinematics

        cfg = self.cfg
        self.kinematics = FR3Kinematics()
        self.torque = LeaderTorque(cfg.gains)
        self.hand = None
        if cfg.hand_path:
            T0 = self.kinematics.forward(np.array(backend.state.q))
            self.hand = EmulatedHand(HandPath(cfg.hand_path), T0, backend.now_ns() * 1e-9)
        self.wrenches_in = 0
        return TickLoop(backend, self._step, clock="realtime")

    def _step(self, reading) -> Command:
        kin = self.kinematics.update(reading.q, reading.dq)
        extra = None
        if self.hand is not None:
            extra = kin.J.T @ self.hand.wrench(kin.T, kin.V, reading.t_ns * 1e-9)
        # The wrenches are stamped on arrival with the monotonic clock: age them on it too.
        return Command(self.torque.step(kin.J, kin.T[:3, :3], kin.dq, time.monotonic_ns(), extra))

    def take(self, items: list) -> None:
        law = self.torque
        for item in items:
            if not isinstance(item, FollowerWrench):
                law.clamps["bad_wrench"] += 1
            elif law.set_wrench(item.wrench, se3.quat_to_rot(item.tcp_quat), item.t_rx_ns):
                self.wrenches_in += 1

    def telemetry(self, loop, reading, out) -> None:
        # seq = the tick's index (the count before it), stamp = the robot clock.
        self.slot.write(loop.ticks - 1, reading.t_ns, se3.matrix_to_pose(self.kinematics.T))

    def law_status(self) -> LeaderStatus:
        law = self.torque
        return LeaderStatus(
            wrenches=self.wrenches_in,
            wrench_age_ms=min(law.wrench_age_s(time.monotonic_ns()) * 1e3, 1e9),
            haptic_force_n=float(np.linalg.norm(law.rendered[3:])),
            haptic_moment_nm=float(np.linalg.norm(law.rendered[:3])),
            tau=law.tau.copy(),
            clamps=dict(law.clamps),
            hand_error_m=self.hand.error_m if self.hand is not None else 0.0,
        )

    def ramp_rate(self) -> float:
        return self.cfg.gains.tau_step  # to zero torque: the robot compensates gravity


def gripper_main(ip: str, width, stop) -> None:
    """Reads the leader's Franka hand into `width` (m; -1 when it cannot be read)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        import pylibfranka as pf

        gripper = pf.Gripper(ip)
        while not stop.is_set() and os.getppid() > 1:
            width.value = float(gripper.read_once().width)
            time.sleep(0.02)
    except Exception as exc:  # no hand, or it stopped answering: the follower keeps its gripper
        width.value = -1.0
        log.warning("leader gripper unreadable", extra={"leader_ip": ip, "error": str(exc)[:200]})


class LeaderLoopProcess(LoopProcess):
    """Service-side handle: start the loop, feed follower wrenches, read the pose and the status."""

    process_name = "compvla-leader-loop"
    what = "the leader's loop process"
    inputs_max = 8
    telemetry_max = 64

    def __init__(self, cfg: LeaderLoopConfig, read_gripper: bool = False) -> None:
        self.cfg = cfg
        self.slot = PoseSlot()
        super().__init__(LeaderLoop(cfg, self.slot))
        self.gripper_width = self.ctx.RawValue("d", -1.0)
        if read_gripper:
            self.companions.append(
                self.ctx.Process(
                    target=gripper_main,
                    args=(cfg.leader_ip, self.gripper_width, self._stop),
                    name="compvla-leader-gripper",
                    daemon=True,
                )
            )

    def offer_wrench(self, wrench_tcp: np.ndarray, tcp_quat: np.ndarray) -> None:
        """The follower's wrench and TCP orientation, stamped on arrival; never blocks (drops the oldest)."""
        self.offer(FollowerWrench(time.monotonic_ns(), wrench_tcp, tcp_quat))

    def gripper(self) -> float | None:
        w = self.gripper_width.value
        return min(max(w, 0.0), GRIPPER_MAX_M) if w >= 0.0 else None


# --- the service (parent process) -------------------------------------------------------------------
class TeleopService:
    """Publishes the leader's TCP as TeleopTargets and feeds the follower's wrench back to it."""

    def __init__(
        self,
        cfg: LeaderLoopConfig,
        rt,
        rate_hz: float = 1000.0,
        gripper_width: float = GRIPPER_MAX_M,
        read_gripper: bool = False,
    ) -> None:
        from shared.messages import ControllerStatus, RobotState
        from shared.pubsub import MessagePublisher, subscribe

        self.cfg, self.rt = cfg, rt
        self.period_s = 1.0 / rate_hz
        self.default_gripper = gripper_width
        self.source = f"leader:{cfg.leader_ip}"
        self.proc = LeaderLoopProcess(cfg, read_gripper=read_gripper)
        s = rt.session
        self.pub = MessagePublisher(s, rt.keys.teleop_target, first_put_wait_s=0, express=True)
        self.follower_reason = ""
        self._reason_logged = 0.0
        self.states_in = 0
        self._subs = [
            subscribe(s, rt.keys.robot_state, RobotState, self._on_state),
            subscribe(s, rt.keys.controller_status, ControllerStatus, self._on_status),
        ]

    def _on_state(self, st, _sample) -> None:  # zenoh's thread: keep it tiny
        self.states_in += 1
        self.proc.offer_wrench(st.wrench_tcp, st.tcp_pose[3:7])

    def _on_status(self, status, _sample) -> None:
        reason = status.reason
        self.follower_reason = reason
        now = time.monotonic()
        if "teleop target" in reason and "no teleop target" not in reason and now - self._reason_logged > 2.0:
            self._reason_logged = now
            log.warning("the follower refuses the leader's targets", extra={"reason": reason})

    def run(self) -> int:
        from shared.messages import TeleopTarget

        info = self.proc.start()
        log.info(
            "leading",
            extra={
                "leader_ip": self.cfg.leader_ip,
                "haptic_gain": self.cfg.gains.alpha,
                "rate_hz": round(1.0 / self.period_s),
                "emulated_hand": self.cfg.hand_path or "off",
                "ee_disagreement_m": info.ee_disagreement_m,
            },
        )
        if self.cfg.hand_path:
            log.warning("emulated hand on: a scripted spring moves the leader (tests and demos only)")
        self.rt.set_health("ok", leader_ip=self.cfg.leader_ip)
        last_tick, published = -1, 0
        next_t = time.monotonic()
        next_health = next_poll = next_t
        while not self.rt.stop_event.is_set():
            sample = self.proc.slot.read()
            if sample is not None and sample[0] != last_tick:
                last_tick, stamp_ns, pose = sample
                gripper = self.proc.gripper()
                self.pub.put(
                    TeleopTarget(
                        stamp_ns=stamp_ns,
                        seq=last_tick,
                        source=self.source,
                        pose=pose,
                        gripper=self.default_gripper if gripper is None else gripper,
                    )
                )
                published += 1
            now = time.monotonic()
            if now >= next_poll:
                next_poll = now + 0.1
                self.proc.poll()
                if self.proc.ended is not None or not self.proc.proc.is_alive():
                    break
            if now >= next_health:
                next_health = now + 1.0
                st = self.proc.status
                self.rt.set_health(
                    "ok",
                    published=published,
                    follower_states=self.states_in,
                    wrench_age_ms=round(st.law.wrench_age_ms, 1) if st else -1.0,
                    haptic_force_n=round(st.law.haptic_force_n, 2) if st else 0.0,
                    period_p99_us=round(st.stats.period_p99_us, 1) if st else 0.0,
                    follower=self.follower_reason[:200],
                )
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -20 * self.period_s:
                next_t = time.monotonic()  # far behind: drop the lost time, no burst
        ended = self.proc.stop()
        if ended is None or ended.status is None:
            self.rt.set_health("error", fault="the leader's loop process died")
            log.error("the leader's loop process died")
            return 1
        fault = ended.fault
        status, stats = ended.status, ended.status.stats
        extra = {
            "published": published,
            "ticks": stats.ticks,
            "period_p50_us": round(stats.period_p50_us, 1),
            "period_p99_us": round(stats.period_p99_us, 1),
            "compute_p50_us": round(stats.tick_p50_us, 1),
            "compute_p99_us": round(stats.tick_p99_us, 1),
            "late_reads": status.late_reads,
            "max_tau_step": round(status.max_tau_step, 4),
            "final_tau_max": float(np.abs(ended.final_tau).max()) if ended.final_tau is not None else 0.0,
            "clamps": status.law.clamps,
        }
        if fault:
            self.rt.set_health("error", fault=str(fault)[:200])
            log.error("leader stopped", extra={"fault": fault, **extra})
            return 1
        log.info("leader stopped", extra=extra)
        return 0

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        if self.proc.ended is None:
            self.proc.stop()
        self.pub.close()


# --- command line -------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """`compvla-recorder teleop` arguments (the caller adds the zenoh and logging groups)."""
    p.add_argument("--leader-ip", required=True, help="the leader FR3's (or franky-sim's) address")
    p.add_argument(
        "--haptic-gain",
        type=float,
        default=HapticGains.alpha,
        help="alpha: the leader renders alpha x the follower's contact wrench (0 disables haptics; default 0.5)",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=1000.0,
        help="TeleopTarget publishing rate, 200-1000 (the leader's torque loop always runs at 1 kHz)",
    )
    p.add_argument(
        "--gripper-width", type=float, default=GRIPPER_MAX_M, help=f"target gripper width, m (0-{GRIPPER_MAX_M})"
    )
    p.add_argument(
        "--leader-gripper",
        action="store_true",
        help="publish the leader's Franka hand width instead of --gripper-width",
    )
    p.add_argument(
        "--enforce-realtime",
        action="store_true",
        help="libfranka RealtimeConfig.kEnforce (needs a realtime kernel); default kIgnore",
    )
    p.add_argument(
        "--emulate-hand-path",
        choices=HAND_PATHS,
        default=None,
        help="TESTS AND DEMOS ONLY (off by default): a virtual spring pulls the leader's TCP along a scripted "
        "path (line: 5 cm along base +y; circle: 3 cm radius), as an operator's hand would. Never with a "
        "person at the leader.",
    )


def run(args: argparse.Namespace) -> int:
    """`compvla-recorder teleop`."""
    from shared.logs import refuse, setup_logging
    from shared.service import ServiceRuntime
    from shared.session import ConfigError, settings_from_args

    setup_logging("teleop", args.log_level, args.log_format)
    if not (200.0 <= args.rate_hz <= 1000.0):
        print("compvla-recorder teleop: --rate-hz must lie in 200..1000", file=sys.stderr)
        return 2
    if not (0.0 <= args.haptic_gain <= 1.0):
        print("compvla-recorder teleop: --haptic-gain must lie in 0..1", file=sys.stderr)
        return 2
    if not (0.0 <= args.gripper_width <= GRIPPER_MAX_M):
        print(f"compvla-recorder teleop: --gripper-width must lie in 0..{GRIPPER_MAX_M} m", file=sys.stderr)
        return 2
    cfg = LeaderLoopConfig(
        args.leader_ip,
        enforce_realtime=args.enforce_realtime,
        gains=HapticGains(alpha=args.haptic_gain),
        hand_path=args.emulate_hand_path,
    )
    try:
        with ServiceRuntime("teleop", settings_from_args(args)) as rt:
            service = TeleopService(
                cfg, rt, rate_hz=args.rate_hz, gripper_width=args.gripper_width, read_gripper=args.leader_gripper
            )
            try:
                return service.run()
            finally:
                service.close()
    except (ConfigError, RuntimeError) as exc:
        return refuse("compvla-recorder teleop", exc, log)
