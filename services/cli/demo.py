"""`compvla demo`: one erase episode end to end, on the embedded default (one machine, loopback).

A child process runs `compvla-controller --backend sim-inproc --task erase`: the MuJoCo FR3
with the eraser in hand, the GIC controller at 1 kHz and its safety layer. This process plays
the policy over zenoh, until the learned policy service exists (issue 6): from the observed
TCP pose only (no hidden sim state) it streams MotionChunks at 10 Hz that lower the eraser
onto the board and wipe along it, soft along the TCP z axis (k_p = 200 N/m) with a virtual
displacement of 4 cm into the board, i.e. about 8 N of pressing force: the paper's
directional compliance and force modulation. It stops when the task reports an outcome.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

from shared import se3
from shared.discovery import live_services
from shared.messages import ControllerStatus, MotionChunk, RobotState, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import ZenohSettings, session_scope

HORIZON, DT = 25, 0.1
DESCENT_M, DESCENT_S = 0.05, 2.0  # the task starts the eraser 5 cm above the board
PRESS_S = 0.6  # then the virtual displacement grows: the pressing force ramps in
SWEEP_M, SWEEP_S = 0.24, 7.0  # along base +x, over the letters
K = np.array([30.0, 30.0, 30.0, 200.0, 500.0, 500.0])  # soft along d (the contact axis)
D = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.04])  # 4 cm into the board, along TCP z (down)


def smooth(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


class WipePlan:
    """The reference TCP pose as a function of time since the start, from the first observed pose."""

    def __init__(self, T0: np.ndarray, t0_ns: int) -> None:
        self.T0, self.t0_ns = T0, t0_ns

    def pose(self, t_ns: int) -> np.ndarray:
        t = (t_ns - self.t0_ns) / 1e9
        T = self.T0.copy()
        T[2, 3] -= DESCENT_M * smooth(t / DESCENT_S)
        T[0, 3] += SWEEP_M * smooth((t - DESCENT_S - PRESS_S) / SWEEP_S)
        return T

    def displacement(self, t_ns: int) -> np.ndarray:
        """Zero while the eraser comes down onto the board (touch without impact), then pressing."""
        t = (t_ns - self.t0_ns) / 1e9
        return D * smooth((t - DESCENT_S) / PRESS_S)

    def chunk(self, seq: int, obs_ns: int) -> MotionChunk:
        knots = [self.pose(obs_ns + int(i * DT * 1e9)) for i in range(HORIZON + 1)]
        twists = np.stack([se3.body_twist_between(knots[i], knots[i + 1], DT) for i in range(HORIZON)])
        return MotionChunk(
            seq=seq,
            stamp_ns=time.time_ns(),
            obs_stamp_ns=obs_ns,
            task_id="demo",
            policy="scripted-wipe",
            dt=DT,
            T=HORIZON,
            start_pose=se3.matrix_to_pose(knots[0]),
            twists=twists,
            poses=np.stack([se3.matrix_to_pose(T) for T in knots[1:]]),
            gripper=np.full(HORIZON, 0.04),
            stiffness=np.tile(K, (HORIZON, 1)),
            displacement=np.stack([self.displacement(obs_ns + int(i * DT * 1e9)) for i in range(1, HORIZON + 1)]),
        )


def run_demo(settings: ZenohSettings, seconds: float) -> int:
    env = dict(os.environ, COMPVLA_ROBOT=settings.robot, COMPVLA_ZENOH_PORT=str(settings.port))
    if settings.prefix:
        env["COMPVLA_PREFIX"] = settings.prefix
    keys = settings.keys
    latest: dict[str, object] = {}
    controller = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.controller.cli",
            "--backend",
            "sim-inproc",
            "--task",
            "erase",
            "--seed",
            "0",
            "--clock",
            "realtime",
            "--cameras",
            "",
        ],
        env=env,
    )
    try:
        with session_scope(settings) as session:
            subs = [
                subscribe(session, keys.robot_state, RobotState, lambda m, _: latest.__setitem__("state", m)),
                subscribe(session, keys.task_status, TaskStatus, lambda m, _: latest.__setitem__("task", m)),
                subscribe(
                    session, keys.controller_status, ControllerStatus, lambda m, _: latest.__setitem__("ctrl", m)
                ),
            ]
            pub = MessagePublisher(session, keys.policy_chunk, first_put_wait_s=10.0)
            deadline = time.monotonic() + 60.0
            while "state" not in latest:
                if controller.poll() is not None or time.monotonic() > deadline:
                    print("demo: the controller did not come up", file=sys.stderr)
                    return 1
                time.sleep(0.05)
            print(f"live services: {sorted(live_services(session, keys))}")
            state: RobotState = latest["state"]
            plan = WipePlan(se3.pose_to_matrix(state.tcp_pose), state.stamp_ns)
            print("streaming MotionChunks: lower the eraser onto the board, then wipe (k_p z = 200 N/m, d = 4 cm)")
            seq, next_t, end = 0, time.monotonic(), time.monotonic() + seconds
            outcome: TaskStatus | None = None
            while time.monotonic() < end:
                st: RobotState = latest["state"]
                pub.put(plan.chunk(seq, st.stamp_ns))
                seq += 1
                if seq % 10 == 0:
                    task: TaskStatus | None = latest.get("task")
                    print(
                        f"  t={(st.stamp_ns - plan.t0_ns) / 1e9:4.1f} s  tcp z={st.tcp_pose[2]:.3f} m  "
                        f"force {st.wrench_tcp[5]:5.1f} N  erased {task.metric if task else 0:.0%}"
                    )
                task = latest.get("task")
                if task is not None and task.state != "running":
                    outcome = task
                    break
                next_t += DT
                time.sleep(max(0.0, next_t - time.monotonic()))
            ctrl: ControllerStatus | None = latest.get("ctrl")
            for sub in subs:
                sub.undeclare()
            pub.close()
    finally:
        controller.terminate()
        try:
            controller.wait(15)
        except subprocess.TimeoutExpired:
            controller.kill()
    task = outcome or latest.get("task")
    if ctrl is not None:
        print(
            f"controller: mode {ctrl.mode}, tick p50 {ctrl.tick_p50_us:.0f} us / p99 {ctrl.tick_p99_us:.0f} us, "
            f"period p99 {ctrl.period_p99_us:.0f} us, deadline misses {ctrl.deadline_misses}"
        )
    if task is None:
        print("demo: no task status arrived", file=sys.stderr)
        return 1
    print(
        f"episode: {task.task} -> {task.state} ({task.reason or 'no reason'}), letters erased {task.metric:.0%}, "
        f"{task.elapsed_s:.1f} s"
    )
    return 0 if task.state == "succeeded" else 1
