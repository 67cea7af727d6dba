"""The one FR3 loop process (shared/fr3_loop.py): its typed messages, and one loop for every law.

The controller's follower (`services/controller/fr3.py`) and the teleop leader
(`services/recorder/leader.py`) give `RobotLoopBody` their law and nothing else; the test here
gives it a third, a joint-space PD law written in this file, and runs it against franky-sim's
libfranka server: connection, ready, inputs, 10 Hz status, stop ramp and LoopEnded all come from
the shared loop.
"""

from __future__ import annotations

import pickle
import queue
import time
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import pytest

from services.controller.fr3 import (
    FollowerLoop,
    FollowerState,
    FollowerStatus,
    FollowerTrace,
    Fr3LoopConfig,
    Fr3LoopProcess,
)
from services.controller.loop import ControlLoop
from services.recorder.leader import FollowerWrench, LeaderLoop, LeaderLoopConfig, LeaderLoopProcess, LeaderStatus
from shared.fr3_loop import (
    LoopEnded,
    LoopMessage,
    LoopMessageError,
    LoopProcess,
    LoopReady,
    LoopStatus,
    RobotLoopBody,
    ramp_out,
    run_loop_body,
)
from shared.tickloop import Command, JointReading, LoopStats, TickLoop

# --- the stop ramp and the statistics, on a recording backend -----------------------------------


class _Recording:
    """A backend that records the libfranka calls in order (each read must be answered once)."""

    lockstep_capable = True
    self_paced = False

    def __init__(self) -> None:
        self.calls: list[tuple[str, np.ndarray | None]] = []
        self.t_ns = 0

    def read(self) -> JointReading:
        self.calls.append(("read", None))
        self.t_ns += 1_000_000
        return JointReading(self.t_ns, np.zeros(7), np.zeros(7))

    def write(self, tau, gripper) -> None:
        self.calls.append(("write", np.array(tau)))

    def finish(self, tau) -> None:
        self.calls.append(("finish", np.array(tau)))


def _alternates(calls) -> bool:
    return all((a[0] == "read") == (i % 2 == 0) for i, a in enumerate(calls)) and len(calls) % 2 == 0


def test_stop_ramp_answers_every_read_once_and_finishes_at_zero():
    backend = _Recording()
    final = ramp_out(backend, np.full(7, 1.0), lambda r: np.zeros(7), 0.1, 100)
    assert _alternates(backend.calls), [c for c, _ in backend.calls]
    assert backend.calls[-1][0] == "finish" and not final.any() and not backend.calls[-1][1].any()
    taus = [np.abs(t).max() for c, t in backend.calls if c == "write"]
    assert np.allclose(np.diff([1.0, *taus]), -0.1)  # at the rate, down to the last step above the floor
    # Out of ticks: the last command goes out at what the ramp reached, still answering one read.
    backend = _Recording()
    final = ramp_out(backend, np.full(7, 1.0), lambda r: np.zeros(7), 0.1, 3)
    assert _alternates(backend.calls) and np.allclose(final, 0.7) and backend.calls[-1][0] == "finish"


def test_loop_stats_count_every_period_from_the_second_tick():
    class SlowFifth(_Recording):
        def read(self):
            if sum(c == "read" for c, _ in self.calls) == 3:  # in the fourth tick
                time.sleep(0.02)  # so the fifth starts 20 ms late: the newest period is long
            return super().read()

    loop = TickLoop(SlowFifth(), lambda r: Command(np.zeros(7), 0.0), window=8)
    loop.run(max_ticks=5)
    st = loop.stats()
    assert st.ticks == 5 and st.period_p99_us > 15_000, st  # the newest period is in the window


# --- typed messages -----------------------------------------------------------------------------


def _stats(ticks: int = 100) -> LoopStats:
    return LoopStats(ticks, 150.0, 250.0, 1000.0, 1500.0, 30.0, 2, 5, 1)


def _messages() -> list[LoopMessage]:
    follower_status = FollowerStatus(
        mode="tracking",
        chunk_seq=np.int64(3),
        obs_stamp_ns=1_700_000_000_000_000_001,
        clamps={"tau_rate": 2},
        faults=[],
        reason="",
        energy_tank_j=1.5,
        energy_tank_max_j=2.0,
    )
    leader_status = LeaderStatus(
        wrenches=7,
        wrench_age_ms=12.0,
        haptic_force_n=1.0,
        haptic_moment_nm=0.1,
        tau=np.arange(7.0),
        clamps={"stale": 1},
        hand_error_m=0.0,
    )
    stamp = 1_700_000_000_000_000_123  # beyond float64's exact integers: stamps must stay int
    return [
        LoopReady(q=np.linspace(0, 1, 7), ee_disagreement_m=1e-9),
        LoopStatus(
            stamp_ns=stamp, stats=_stats(), late_reads=1, telemetry_dropped=2, max_tau_step=0.5, law=follower_status
        ),
        LoopStatus(stamp_ns=stamp, stats=_stats(), law=leader_status),
        LoopEnded(
            fault=None,
            status=LoopStatus(stamp_ns=stamp, stats=_stats()),
            final_tau=np.zeros(7),
            trace=FollowerTrace(t_ns=[stamp, stamp + 1], tau=np.ones((2, 7)), pos=np.zeros((2, 3))),
        ),
        LoopEnded(fault="robot: cannot connect to 127.0.0.1: refused"),
        FollowerState(
            stamp_ns=stamp,
            q=np.zeros(7),
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp=np.eye(4),
            twist=np.zeros(6),
            wrench=np.zeros(6),
            mode="hold",
            energy_tank_j=0.0,
            ee_disagreement_m=0.0,
        ),
        FollowerWrench(t_rx_ns=5, wrench=np.arange(6.0), tcp_quat=[1.0, 0.0, 0.0, 0.0]),
    ]


def _same(a, b) -> bool:
    if isinstance(a, LoopMessage):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("message", _messages(), ids=lambda m: type(m).__name__)
def test_loop_messages_are_slotted_and_survive_pickling(message):
    assert not hasattr(message, "__dict__")  # slots: no attribute set by a typo
    back = pickle.loads(pickle.dumps(message))
    assert _same(message, back), (message, back)


def test_loop_messages_keep_integer_stamps_exact():
    trace = _messages()[3].trace
    assert trace.t_ns.dtype == np.int64 and int(trace.t_ns[0]) == 1_700_000_000_000_000_123
    status = _messages()[1]
    assert type(status.law.chunk_seq) is int  # numpy scalars become Python numbers


@pytest.mark.parametrize(
    "build, error",
    [
        (lambda: LoopReady(q=np.zeros(6), ee_disagreement_m=0.0), r"LoopReady\.q: shape \(6,\), expected \(7,\)"),
        (lambda: LoopReady(q=["a"] * 7, ee_disagreement_m=0.0), r"LoopReady\.q: not an array of numbers"),
        (lambda: LoopStatus(stamp_ns=1.5, stats=_stats()), r"LoopStatus\.stamp_ns: expected int, got float"),
        (lambda: LoopStatus(stamp_ns=1, stats={"ticks": 1}), r"LoopStatus\.stats: expected LoopStats, got dict"),
        (lambda: LoopStatus(stamp_ns=1, stats=_stats(), law=("state", {})), r"LoopStatus\.law: expected LoopMessage"),
        (lambda: LoopEnded(fault=3), r"LoopEnded\.fault: expected str, got int"),
        (lambda: FollowerWrench(t_rx_ns=0, wrench=np.zeros(3), tcp_quat=np.zeros(4)), r"FollowerWrench\.wrench: shape"),
        (lambda: FollowerTrace(t_ns=[0], tau=np.zeros((1, 6)), pos=np.zeros((1, 3))), r"FollowerTrace\.tau: shape"),
    ],
)
def test_a_malformed_loop_message_is_refused_where_it_is_built(build, error):
    with pytest.raises(LoopMessageError, match=error):
        build()


class _NoLaw(RobotLoopBody):
    def build(self, backend):
        raise AssertionError("the handle's process is never started")


class _Handle(LoopProcess):
    """A LoopProcess whose telemetry queue is fed by the test (no process started)."""

    def __init__(self) -> None:
        super().__init__(_NoLaw("127.0.0.1"))
        self.telemetry = queue.Queue()


def test_poll_keeps_the_newest_of_each_message_and_refuses_what_is_not_one(caplog):
    handle = _Handle()
    ready, status = _messages()[0], _messages()[1]
    for item in (ready, ("state", {"q": [0.0] * 7}), status, "ended"):
        handle.telemetry.put(item)
    with caplog.at_level("ERROR", logger="compvla.fr3_loop"):
        got = handle.poll()
    assert got == [ready, status] and handle.ready is ready and handle.status is status and handle.ended is None
    assert handle.refused == 2
    assert "the loop process sent a tuple, not a loop message: refused" in caplog.text


# --- one loop for every law ---------------------------------------------------------------------


def test_follower_and_leader_are_one_loop_process():
    follower = Fr3LoopProcess(Fr3LoopConfig("127.0.0.1"))
    leader = LeaderLoopProcess(LeaderLoopConfig("127.0.0.1"))
    assert follower.proc._target is run_loop_body and leader.proc._target is run_loop_body
    assert isinstance(follower.body, FollowerLoop) and isinstance(leader.body, LeaderLoop)
    # The bodies give a law, never their own loop: connection, ticking, shutdown are RobotLoopBody's.
    for body in (FollowerLoop, LeaderLoop):
        for written_once in ("main", "_after_tick", "emit", "status"):
            assert getattr(body, written_once) is getattr(RobotLoopBody, written_once), (body, written_once)
    # ... and both laws tick in shared.tickloop.TickLoop (the controller's through ControlLoop).
    assert issubclass(ControlLoop, TickLoop)
    for p in (follower, leader):
        p.inputs.close()
        p.telemetry.close()


@dataclass(slots=True, eq=False)
class JointTarget(LoopMessage):
    """The PD law's input: where the joints should go (a message type of the law's own: the loop
    hands inputs to the law without knowing their type)."""

    q: np.ndarray
    ARRAYS: ClassVar = {"q": (7,)}


@dataclass(slots=True, eq=False)
class PdStatus(LoopMessage):
    """The PD law's status (LoopStatus.law): where the joints are, how many targets it took; the
    loop builds LoopStatus around it."""

    q: np.ndarray
    targets: int
    ARRAYS: ClassVar = {"q": (7,)}
    FIELDS: ClassVar = {"targets": int}


class PdLoop(RobotLoopBody):
    """A third law for the one loop: joint-space PD to a target the service sends (gravity is the
    robot's), clamped to 5 Nm and limited to 0.5 Nm per tick."""

    stop_ramp_ticks = 50
    K, D, TAU_MAX, STEP = 20.0, 0.5, 5.0, 0.5

    def build(self, backend) -> TickLoop:
        from shared.kinematics import FR3Kinematics

        self.kinematics = FR3Kinematics()
        self.q_target = np.array(backend.state.q)
        self.targets = 0
        self.tau = np.zeros(7)
        self.q = self.q_target.copy()
        return TickLoop(backend, self._step, clock="realtime")

    def _step(self, reading) -> Command:
        self.q = reading.q
        target = np.clip(self.K * (self.q_target - reading.q) - self.D * reading.dq, -self.TAU_MAX, self.TAU_MAX)
        self.tau = self.tau + np.clip(target - self.tau, -self.STEP, self.STEP)
        return Command(self.tau)

    def take(self, items: list) -> None:
        self.q_target = items[-1].q
        self.targets += len(items)

    def law_status(self) -> PdStatus:
        return PdStatus(q=self.q, targets=self.targets)

    def rest_torque(self, reading) -> np.ndarray:
        return -self.D * reading.dq

    def ramp_rate(self) -> float:
        return self.STEP


def test_a_pluggable_law_runs_in_the_one_loop_on_franky_sim(franky_sims):
    addr = franky_sims().addr
    handle = LoopProcess(PdLoop(addr, max_ticks=4000))
    ready = handle.start(timeout_s=30.0)
    try:
        assert ready.ee_disagreement_m < 1e-6  # the shared connection's FK / O_T_EE cross-check
        goal = ready.q.copy()
        goal[6] += 0.2  # the wrist: light, little friction
        handle.offer(JointTarget(q=goal))
        statuses: list[LoopStatus] = []
        deadline = time.monotonic() + 30.0
        while handle.ended is None and time.monotonic() < deadline:
            statuses += [m for m in handle.poll(0.1) if isinstance(m, LoopStatus)]
    finally:
        ended = handle.stop()
    assert ended is not None and ended.fault is None, ended
    st = ended.status
    assert st.stats.ticks == 4000 and st.law.targets == 1
    assert {s.stats.ticks % 100 for s in statuses} == {0}  # 10 Hz status, from the shared loop
    assert st.max_tau_step <= PdLoop.STEP + 1e-9
    assert abs(st.law.q[6] - goal[6]) < 0.05, st.law.q - goal  # it moved to the target it was sent
    assert np.abs(st.law.q[:6] - ready.q[:6]).max() < 0.02
    assert np.abs(ended.final_tau).max() < 0.05 + 1e-9  # ramped out before motion_finished
    print(
        f"\nPD law in the one loop: {st.stats.ticks} ticks, period p50 {st.stats.period_p50_us:.0f} us, "
        f"joint 7 {st.law.q[6] - ready.q[6]:+.3f} rad of +0.2, late reads {st.late_reads}"
    )
