"""compvla-sim over zenoh, in its own process: rates, the lockstep exchange, reset and bad input."""

import json
import signal
import time

import numpy as np
import pytest
from compvla_test_support import script, wait_until

from shared.codec import decode, encode
from shared.keys import Keys
from shared.messages import CameraFrame, JointTorqueCommand, RobotState, ServiceHealth, TaskCommand, TaskStatus
from shared.pubsub import subscribe
from shared.session import session_scope

KEYS = Keys.for_robot()


def start_sim(procs, *args):
    return procs.start(script("compvla-sim"), "--task", "erase", *args)


def query(session, key, payload, timeout=10.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert replies, f"no reply on {key}"
    return replies[0]


def test_realtime_sim_publishes_state_and_frames_at_their_rates(procs):
    """State at 100 Hz and each camera at 5 Hz of the sim's own stamps, and close to that in wall
    time (a 2-core host that runs the sim below real time lowers the wall rate, not the stamps')."""
    sim = start_sim(procs, "--clock", "realtime", "--camera-hz", "5")
    states, frames, stamps = [], [], []
    with session_scope() as s:
        subs = [
            subscribe(
                s,
                KEYS.robot_state,
                RobotState,
                lambda m, _: states.append(time.monotonic()) or stamps.append(m.stamp_ns),
            ),
            subscribe(s, KEYS.cameras, CameraFrame, lambda m, _: frames.append((m.name, time.monotonic()))),
        ]
        assert wait_until(lambda: len(states) > 10, 60), sim.stderr.read() if sim.poll() is not None else ""
        states.clear()
        frames.clear()
        stamps.clear()
        time.sleep(3.0)
        for sub in subs:
            sub.undeclare()
    assert np.median(np.diff(stamps)) == pytest.approx(10e6, abs=0.5e6)  # 100 Hz of its clock
    rate = len(states) / 3.0
    assert 60 <= rate <= 110, rate
    for cam in ("front", "side", "wrist"):
        n = sum(1 for name, _ in frames if name == cam)
        assert 3.5 * rate / 100 <= n / 3.0 <= 6.0, (cam, n, rate)  # 5 Hz at the state's pace
    sim.send_signal(signal.SIGTERM)
    _, err = sim.communicate(timeout=20)
    assert sim.returncode == 0, err


def test_lockstep_exchange_reset_and_bad_input(procs):
    sim = start_sim(procs, "--clock", "lockstep", "--cameras", "front")
    with session_scope() as s:

        def ready():
            return [r for r in s.liveliness().get(KEYS.alive("sim"), timeout=0.5) if r.ok]

        assert wait_until(ready, 60)
        cmd = JointTorqueCommand(stamp_ns=0, tau=np.zeros(7), steps=50)
        first = decode(query(s, KEYS.sim("step"), encode(cmd)).ok.payload.to_bytes(), RobotState)
        second = decode(query(s, KEYS.sim("step"), encode(cmd)).ok.payload.to_bytes(), RobotState)
        # Lockstep: exactly 50 ms of sim time per exchange, and zero torque holds the arm.
        assert (second.stamp_ns - first.stamp_ns) == 50_000_000
        assert np.linalg.norm(second.tcp_pose[:3] - first.tcp_pose[:3]) < 1e-4

        # A NaN torque command is refused (the last valid one is kept) and reported in the health.
        from shared.pubsub import MessagePublisher

        raw = MessagePublisher(s, KEYS.sim("command"), first_put_wait_s=5)
        payload = bytearray(encode(JointTorqueCommand(stamp_ns=0, tau=np.full(7, 1.5))))
        at = payload.index(np.full(7, 1.5).tobytes())
        payload[at : at + 8] = np.array([np.nan]).tobytes()
        raw.put_bytes(bytes(payload))

        def refused():
            r = [x.ok for x in s.get(KEYS.health("sim"), timeout=2.0) if x.ok]
            return r and decode(r[0].payload.to_bytes(), ServiceHealth).detail.get("refused_commands", 0) >= 1

        assert wait_until(refused, 10)
        bad = query(s, KEYS.sim("step"), b"\x00garbage")
        assert bad.err is not None and "malformed" in bad.err.payload.to_bytes().decode()
        unknown = query(s, KEYS.sim("reset"), encode(TaskCommand(stamp_ns=0, command="reset", task="wipe")))
        assert unknown.err is not None and "valid tasks: erase" in unknown.err.payload.to_bytes().decode()

        reply = query(
            s, KEYS.sim("reset"), encode(TaskCommand(stamp_ns=0, command="reset", task="erase", seed=7, task_id="ep1"))
        )
        status = decode(reply.ok.payload.to_bytes(), TaskStatus)
        assert status.task == "erase" and status.state == "running" and status.elapsed_s == 0.0
        assert status.task_id == "ep1"
        assert sim.poll() is None  # bad input did not take the service down
    out = procs.start(script("compvla"), "topics", "list", "--json").communicate(timeout=30)[0]
    assert "sim" in json.loads(out)["services"]
    sim.send_signal(signal.SIGINT)
    _, err = sim.communicate(timeout=20)
    assert sim.returncode == 0, err


def test_unknown_task_on_the_command_line(procs):
    p = start_sim(procs, "--task", "wipe")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "valid tasks: erase" in err


def test_task_commands_start_and_stop_episodes(procs):
    sim = start_sim(procs, "--clock", "lockstep", "--cameras", "front")
    statuses = []
    with session_scope() as s:
        assert wait_until(lambda: [r for r in s.liveliness().get(KEYS.alive("sim"), timeout=0.5) if r.ok], 60)
        sub = subscribe(s, KEYS.task_status, TaskStatus, lambda m, _: statuses.append(m))
        from shared.pubsub import MessagePublisher

        cmd = MessagePublisher(s, KEYS.task_command, first_put_wait_s=5)
        cmd.put(TaskCommand(stamp_ns=0, command="start", task="pivot", seed=2, task_id="ep9", instruction="tip it"))
        assert wait_until(lambda: any(st.task_id == "ep9" and st.task == "pivot" for st in statuses), 20)
        assert [st for st in statuses if st.task_id == "ep9"][-1].instruction == "tip it"
        # The scene's tasks are in the health (the gateway refuses others with this list).
        health = [x.ok for x in s.get(KEYS.health("sim"), timeout=2.0) if x.ok]
        assert "pivot" in decode(health[0].payload.to_bytes(), ServiceHealth).detail["tasks"].split(",")
        # A late stop for another task leaves this one running.
        cmd.put(TaskCommand(stamp_ns=0, command="stop", task_id="ep8"))
        time.sleep(1.5)
        assert [st for st in statuses if st.task_id == "ep9"][-1].state == "running"
        cmd.put(TaskCommand(stamp_ns=0, command="stop", task_id="ep9"))
        assert wait_until(lambda: any(st.task_id == "ep9" and st.state == "stopped" for st in statuses), 20)
        cmd.put(TaskCommand(stamp_ns=0, command="start", task="wipe", task_id="bad"))
        time.sleep(1.0)
        assert sim.poll() is None  # an unknown task is refused, the sim goes on
        sub.undeclare()
    sim.send_signal(signal.SIGTERM)
    assert sim.communicate(timeout=20)[0] is not None and sim.returncode == 0
