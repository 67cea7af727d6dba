"""compvla-controller --backend sim-inproc in its own process: telemetry, chunks, and garbage on the chunk key."""

import signal
import subprocess

import numpy as np
from compvla_test_support import script, wait_until

from shared.keys import Keys
from shared.messages import ControllerStatus, MotionChunk, RobotState
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope

KEYS = Keys.for_robot()
T = 25


def hold_chunk(seq, state: RobotState) -> MotionChunk:
    """A chunk that holds the observed TCP pose (zero twists), stamped with the observation."""
    return MotionChunk(
        seq=seq,
        stamp_ns=state.stamp_ns,
        obs_stamp_ns=state.stamp_ns,
        T=T,
        start_pose=state.tcp_pose,
        twists=np.zeros((T, 6)),
        poses=np.tile(state.tcp_pose, (T, 1)),
        gripper=np.full(T, 0.04),
        stiffness=np.tile([30.0, 30.0, 30.0, 500.0, 500.0, 500.0], (T, 1)),
        displacement=np.zeros((T, 6)),
    )


def test_sim_inproc_service_tracks_chunks_reports_status_and_survives_garbage(procs):
    ctl = procs.start(script("compvla-controller"), "--backend", "sim-inproc", "--clock", "lockstep", "--cameras", "")
    states: list[RobotState] = []
    statuses: list[ControllerStatus] = []
    with session_scope() as s:
        subs = [
            subscribe(s, KEYS.robot_state, RobotState, lambda m, _: states.append(m)),
            subscribe(s, KEYS.controller_status, ControllerStatus, lambda m, _: statuses.append(m)),
        ]
        assert wait_until(lambda: len(states) > 5 and len(statuses) > 1, 60), (
            ctl.stderr.read() if ctl.poll() is not None else "no telemetry"
        )
        pub = MessagePublisher(s, KEYS.policy_chunk, first_put_wait_s=5.0)
        seq = 0
        for seq in range(3):
            pub.put(hold_chunk(seq, states[-1]))
            assert wait_until(lambda n=seq: statuses and statuses[-1].chunk_seq == n, 20), statuses[-1]
        pub.put_bytes(b"\x00garbage, not msgpack")
        pub.put(hold_chunk(seq + 1, states[-1]))
        assert wait_until(lambda: statuses[-1].chunk_seq == seq + 1, 20), statuses[-1]
        assert wait_until(lambda: statuses[-1].clamps.get("payloads_dropped", 0) == 1, 20), statuses[-1]
        last = statuses[-1]
        assert last.backend == "sim-inproc" and last.mode in ("tracking", "hold") and not last.faults
        assert last.ticks > 0 and last.tick_p50_us > 0.0
        n = len(states)
        assert wait_until(lambda: len(states) > n + 5, 20)  # still alive and publishing after the garbage
        assert ctl.poll() is None
        assert np.isfinite(states[-1].tcp_pose).all() and states[-1].mode != "safety_stop"
        for sub in subs:
            sub.undeclare()
        pub.close()
    ctl.send_signal(signal.SIGINT)
    try:
        _, err = ctl.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        ctl.kill()
        raise
    assert ctl.returncode == 0, err


def test_backends_without_a_robot_say_so():
    cases = [
        (["--backend", "fr3"], "needs --robot-ip"),
        (["--backend", "fr3", "--robot-ip", "127.0.0.1"], "cannot connect to 127.0.0.1"),
    ]
    for args, message in cases:
        r = subprocess.run([script("compvla-controller"), *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and message in r.stderr, r.stderr


def test_task_commands_reset_the_in_process_scene(procs):
    import time as _time

    from compvla_test_support import script as _script
    from compvla_test_support import wait_until as _wait

    from shared.keys import Keys
    from shared.messages import TaskCommand, TaskStatus
    from shared.pubsub import MessagePublisher, subscribe
    from shared.session import session_scope

    keys = Keys.for_robot()
    ctrl = procs.start(_script("compvla-controller"), "--backend", "sim-inproc", "--clock", "lockstep", "--cameras", "")
    statuses = []
    with session_scope() as s:
        sub = subscribe(s, keys.task_status, TaskStatus, lambda m, _: statuses.append(m))
        assert _wait(lambda: statuses, 60)
        cmd = MessagePublisher(s, keys.task_command, first_put_wait_s=5)
        cmd.put(TaskCommand(stamp_ns=_time.time_ns(), command="start", task="cup_dispense", seed=1, task_id="e1"))
        assert _wait(lambda: any(st.task_id == "e1" and st.task == "cup_dispense" for st in statuses), 20)
        cmd.put(TaskCommand(stamp_ns=_time.time_ns(), command="stop", task_id="e1"))
        assert _wait(lambda: any(st.task_id == "e1" and st.state == "stopped" for st in statuses), 20)
        cmd.put(TaskCommand(stamp_ns=_time.time_ns(), command="start", task="nope", task_id="e2"))
        assert _wait(
            lambda: any(st.task_id == "e2" and st.state == "failed" and "valid tasks" in st.reason for st in statuses),
            20,
        )
        sub.undeclare()
    assert ctrl.poll() is None


def test_in_process_sim_cameras_are_published(procs):
    from compvla_test_support import script as _script
    from compvla_test_support import wait_until as _wait

    from shared.keys import Keys
    from shared.messages import CameraFrame
    from shared.pubsub import WorkerSubscriber
    from shared.session import session_scope

    keys = Keys.for_robot()
    procs.start(
        _script("compvla-controller"),
        "--backend",
        "sim-inproc",
        "--clock",
        "realtime",
        "--cameras",
        "front",
        "--camera-hz",
        "5",
    )
    frames = []
    with session_scope() as s, WorkerSubscriber(s, keys.camera("front"), CameraFrame, lambda m, _: frames.append(m)):
        assert _wait(lambda: len(frames) >= 3, 60)
    assert frames[0].data.shape == (224, 224, 3) and frames[-1].stamp_ns > frames[0].stamp_ns
