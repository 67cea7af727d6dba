"""The `sim` backend: the MuJoCo sim service (`compvla-sim`) over zenoh.

Clocks (match the sim's `--clock`):
- `lockstep`: each tick's `write` is one `…/sim/step` query (a JointTorqueCommand of one 1 ms
  step in, the RobotState after it out); the reply is the next tick's `read`. Deterministic and
  as fast as the round trip (about 0.3 ms on loopback).
- `realtime`: the loop paces itself at 1 kHz, publishes a JointTorqueCommand on `…/sim/command`
  per tick (the sim holds the last one) and reads the newest RobotState the sim publishes on
  `…/sim/state`, its per-step (1 kHz) state key, which it fills only while a subscriber matches.
  (`…/robot/state` stays at the sim's `--state-hz`, 100 Hz by default: too slow to control from.)

Deadlines: the tick never waits on the network longer than `deadline_s` (lockstep: for the step
reply, default 20 ms; realtime: a tick whose newest state is older than that counts). A late or missing reply degrades
to hold: the tick re-uses the last state, so the controller repeats (zero-order hold) what it
commanded, and counts a miss (`misses`). With no fresh state for `stale_fault_s` (default 0.5 s)
`error()` reports it and the controller faults (it ramps to joint damping and latches).

Time is the sim's (RobotState.stamp_ns: its reset's wall time plus sim time), the clock chunks are
stamped in. With this backend the sim is the robot: it publishes RobotState on `…/robot/state`
itself (its FK and F/T wrench), and the controller publishes only ControllerStatus.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from shared.codec import CodecError, decode, encode
from shared.keys import Keys
from shared.messages import JointTorqueCommand, RobotState
from shared.pubsub import MessagePublisher, subscribe

from .backends import JointReading

LOCKSTEP_DEADLINE_S = 0.02
REALTIME_DEADLINE_S = 0.003
STALE_FAULT_S = 0.5
# The error reply zenoh itself gives a query that no queryable answered in time (not the sim's).
ZENOH_TIMEOUT = "Timeout"


class SimZenohBackend:
    name = "sim"
    self_paced = False

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        clock: str = "lockstep",
        deadline_s: float | None = None,
        stale_fault_s: float = STALE_FAULT_S,
        connect_timeout_s: float = 30.0,
    ):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {clock!r}")
        self.session, self.keys, self.clock = session, keys, clock
        self.lockstep_capable = clock == "lockstep"
        self.deadline_s = deadline_s or (LOCKSTEP_DEADLINE_S if clock == "lockstep" else REALTIME_DEADLINE_S)
        self.stale_fault_s = stale_fault_s
        self.misses = 0
        self.exchanges = 0
        self.seq = 0
        self._state: RobotState | None = None
        self._fresh_at = 0.0  # monotonic time of the last fresh state
        self._latest: RobotState | None = None  # realtime: newest from the subscription
        self._latest_at = 0.0
        self._lock = threading.Lock()
        self._error: str | None = None
        self._pub = None
        self._sub = None
        if clock == "realtime":
            self._pub = MessagePublisher(session, keys.sim("command"), first_put_wait_s=0, express=True)
            self._sub = subscribe(session, keys.sim("state"), RobotState, self._on_state)
        self._connect(connect_timeout_s)

    # -- connection ------------------------------------------------------------------------
    def _connect(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.clock == "lockstep":
                state = self._step(np.zeros(7), None, timeout_s=1.0)
                if state is not None:
                    self._accept(state)
                    return
            else:
                with self._lock:
                    state = self._latest
                if state is not None:
                    self._accept(state)
                    return
                time.sleep(0.01)
        raise ValueError(
            f"no sim answered on {self.keys.sim('step' if self.clock == 'lockstep' else 'state')} within "
            f"{timeout_s:.0f} s (is compvla-sim running with --clock {self.clock}?)"
        )

    def _on_state(self, state: RobotState, _sample) -> None:
        with self._lock:
            self._latest, self._latest_at = state, time.monotonic()

    def _accept(self, state: RobotState) -> None:
        self._state = state
        self._fresh_at = time.monotonic()

    def _step(self, tau: np.ndarray, gripper: float | None, timeout_s: float) -> RobotState | None:
        self.seq += 1
        cmd = JointTorqueCommand(stamp_ns=time.time_ns(), seq=self.seq, tau=tau, gripper=gripper, steps=1)
        try:
            for reply in self.session.get(self.keys.sim("step"), payload=encode(cmd), timeout=timeout_s):
                if reply.ok is not None:
                    return decode(reply.ok.payload.to_bytes(), RobotState)
                reason = reply.err.payload.to_bytes().decode(errors="replace")
                if reason == ZENOH_TIMEOUT:
                    return None  # late, not wrong: the tick holds and counts a miss; a sim gone stays stale
                self._error = f"sim: {reason[:200]}"
        except CodecError as exc:
            self._error = f"sim: bad state reply: {exc}"
        return None

    # -- Backend ---------------------------------------------------------------------------
    def read(self) -> JointReading:
        if self.clock == "realtime":
            with self._lock:
                latest, at = self._latest, self._latest_at
            if latest is not self._state:
                self._state, self._fresh_at = latest, at
            if time.monotonic() - self._fresh_at > self.deadline_s:
                self.misses += 1  # no state for longer than the deadline: this tick holds on an old one
        s = self._state
        if self._error is None and time.monotonic() - self._fresh_at > self.stale_fault_s:
            self._error = f"sim: no state for {time.monotonic() - self._fresh_at:.2f} s"
        return JointReading(s.stamp_ns, s.q, s.dq, s.wrench_tcp)

    def write(self, tau: np.ndarray, gripper: float) -> None:
        self.exchanges += 1
        if self.clock == "realtime":
            self.seq += 1
            self._pub.put(JointTorqueCommand(stamp_ns=time.time_ns(), seq=self.seq, tau=tau, gripper=gripper))
            return
        state = self._step(tau, gripper, self.deadline_s)
        if state is None:
            self.misses += 1
        else:
            self._accept(state)

    def now_ns(self) -> int:
        return self._state.stamp_ns

    def state(self) -> RobotState:
        """The last RobotState the sim sent (its own FK: ground truth for tests)."""
        return self._state

    def wrench(self) -> np.ndarray | None:
        return self._state.wrench_tcp

    def tau_measured(self) -> np.ndarray | None:
        return self._state.tau_measured

    def gripper_width(self) -> float:
        return self._state.gripper_width

    def error(self) -> str | None:
        if self._error is None and self._state.mode == "safety_stop":
            return "sim: safety stop"
        return self._error

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._pub is not None:
            self._pub.close()
            self._pub = None
