"""The `fr3` backend (pylibfranka, loop in its own process) against franky-sim's libfranka server.

The test starts `franky-sim --simulator mujoco --hostname 127.a.b.c` itself: libfranka always
talks to port 1337 (and the gripper to 1338), so each run takes its own loopback address instead
of its own port. franky-sim starts the arm at (0, 0, 0, -1.57, 0, 1.57, 0.785) (its CLI has no
option for another pose) and compensates gravity itself, as the FR3 does; unlike the FR3 it does
not compensate joint friction (fr3.xml: frictionloss 1.14 Nm on joints 1-4), and its physics run
at about 0.8x real time on these 2 cores, which the robot clock (RobotState.time) absorbs.

A scripted policy sends a chunk every 100 ms (wall) from the latest telemetry: hold 0.5 s, then a
3 cm move along base y over 2 s (smoothstep), then hold. Chunks are stamped with the robot clock
the loop reports, as a policy stamping from the published RobotState would.
"""

import time

import numpy as np
import pytest
from compvla_test_support import chunk_towards

pytest.importorskip("pylibfranka")

from services.controller import fr3  # noqa: E402
from services.controller.fr3 import Fr3LoopConfig, Fr3LoopProcess  # noqa: E402
from shared import chunks  # noqa: E402
from shared.fr3_loop import column_major  # noqa: E402

DT = 0.1
HOLD_S, MOVE_S, SETTLE_S, DIST = 0.5, 2.0, 1.0, 0.03


def test_column_major():
    T = np.arange(16.0).reshape(4, 4)
    assert np.array_equal(column_major(T.flatten(order="F"), 4, 4), T)


def test_fr3_backend_tracks_a_move_on_franky_sim(franky_sims):
    addr = franky_sims().addr
    loop = Fr3LoopProcess(Fr3LoopConfig(addr, record=True))
    ready = loop.start(timeout_s=30.0)
    try:
        # pinocchio's FK and the robot's O_T_EE (column-major) agree.
        assert ready.ee_disagreement_m < 1e-6
        assert loop.poll(2.0) and loop.state is not None
        t0 = loop.state.stamp_ns
        P0 = loop.state.tcp
        t_move = t0 + int(HOLD_S * 1e9)

        def desired(t_ns: int) -> np.ndarray:
            P = P0.copy()
            P[1, 3] += DIST * chunks.smoothstep((t_ns - t_move) / (MOVE_S * 1e9))
            return P

        seq = 0
        end_ns = t_move + int((MOVE_S + SETTLE_S) * 1e9)
        wall_deadline = time.monotonic() + 20.0
        while loop.state.stamp_ns < end_ns and time.monotonic() < wall_deadline and loop.alive:
            state = loop.state
            loop.offer_chunk(chunk_towards(seq, state.stamp_ns, state.tcp, desired))
            seq += 1
            next_send = time.monotonic() + DT
            while time.monotonic() < next_send:
                loop.poll(0.01)
        assert loop.alive, loop.ended
    finally:
        summary = loop.stop()
    assert summary is not None and summary.fault is None, summary
    assert not summary.status.law.faults, summary.status.law.faults
    t, tau, pos = summary.trace.t_ns, summary.trace.tau, summary.trace.pos
    steps = np.abs(np.diff(np.vstack([np.zeros(7), tau]), axis=0)).max()
    assert steps <= 1.0 + 1e-9, steps
    st = summary.status.stats
    err = np.array([np.linalg.norm(p - desired(int(ti))[:3, 3]) for ti, p in zip(t, pos, strict=True)])
    moving = (t >= t_move) & (t <= t_move + int(MOVE_S * 1e9))
    final = t >= end_ns - int(0.3 * 1e9)
    print(
        f"\nfr3 vs franky-sim: period p50 {st.period_p50_us:.0f} us p99 {st.period_p99_us:.0f} us, "
        f"misses {st.deadline_misses}/{st.ticks}, late reads {summary.status.late_reads}, "
        f"tick p99 {st.tick_p99_us:.0f} us; tracking error max {err[moving].max() * 1e3:.2f} mm "
        f"(mean {err[moving].mean() * 1e3:.2f} mm) during the move, final {err[final].max() * 1e3:.2f} mm, "
        f"moved {np.linalg.norm(pos[-1] - pos[0]) * 1e3:.1f} mm, max torque step {steps:.3f} Nm"
    )
    assert np.linalg.norm(pos[-1] - P0[:3, 3]) > 0.02  # it moved
    assert err[moving].max() < 0.010
    assert err[final].max() < 0.005


def test_fr3_service_acknowledges_task_starts_itself():
    """The FR3 has no scene: its service acknowledges a start on …/task/status (the gateway and the
    policy wait for that), before and without any connection to the robot."""
    from types import SimpleNamespace

    from compvla_test_support import wait_until

    from shared.keys import Keys
    from shared.messages import TaskCommand, TaskStatus
    from shared.pubsub import MessagePublisher, subscribe
    from shared.session import session_scope

    keys = Keys.for_robot()
    seen: list[TaskStatus] = []
    with session_scope() as a, session_scope() as b:
        service = fr3.Fr3Service(Fr3LoopConfig("127.0.0.1"), SimpleNamespace(session=a, keys=keys))
        sub = subscribe(b, keys.task_status, TaskStatus, lambda m, _s: seen.append(m))
        pub = MessagePublisher(b, keys.task_command, first_put_wait_s=5)
        pub.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="t1", task="erase", instruction="x"))
        try:
            assert wait_until(lambda: any(m.task_id == "t1" and m.state == "running" for m in seen), 5)
            pub.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id="t1"))
            assert wait_until(lambda: any(m.task_id == "t1" and m.state == "stopped" for m in seen), 5)
        finally:
            service.close()
            sub.undeclare()
            pub.close()
    assert seen[0].source == "controller"


def test_a_loop_that_stops_reporting_is_a_fault_in_the_status_and_health(franky_sims):
    """The loop process alive but silent (here stopped with SIGSTOP, as a process blocked or
    starved would be): within LOOP_SILENT_S the service says so in its ControllerStatus faults and
    its health, without waiting for the loop's own end."""
    import os
    import signal
    import threading
    from types import SimpleNamespace

    from compvla_test_support import wait_until

    from shared.keys import Keys
    from shared.messages import ControllerStatus
    from shared.pubsub import subscribe
    from shared.session import session_scope

    addr = franky_sims().addr
    keys = Keys.for_robot()
    statuses: list[ControllerStatus] = []
    health: list[tuple[str, dict]] = []
    with session_scope() as a, session_scope() as b:
        rt = SimpleNamespace(session=a, keys=keys, stop_event=threading.Event())
        rt.set_health = lambda state, **detail: health.append((state, detail))
        service = fr3.Fr3Service(Fr3LoopConfig(addr), rt)
        sub = subscribe(b, keys.controller_status, ControllerStatus, lambda m, _s: statuses.append(m))
        runner = threading.Thread(target=service.run, daemon=True)
        runner.start()
        pid = None
        try:
            assert wait_until(lambda: statuses and statuses[-1].mode == "hold", 30), statuses[-1:]
            assert health[-1][0] == "ok" and not statuses[-1].faults
            pid = service.proc.proc.pid
            os.kill(pid, signal.SIGSTOP)
            stopped_at = time.monotonic()
            silent = lambda: any("has reported nothing" in f for m in statuses[-3:] for f in m.faults)  # noqa: E731
            assert wait_until(silent, 5), statuses[-1:]
            assert time.monotonic() - stopped_at < fr3.LOOP_SILENT_S + 1.0
            assert statuses[-1].mode == "fault" and health[-1][0] == "error", health[-1]
        finally:
            if pid is not None:
                os.kill(pid, signal.SIGCONT)
            rt.stop_event.set()
            runner.join(10)
            service.close()
            sub.undeclare()
