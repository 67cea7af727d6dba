"""`compvla demo`: one erase episode end to end, on the embedded default (one machine, loopback).

Two child processes: `compvla-controller --backend sim-inproc --task erase` (the MuJoCo FR3 with
the eraser in hand, the GIC controller at 1 kHz and its safety layer) and
`compvla-policy serve --policy scripted --task erase` (the erase task's scripted operator,
services/policy/scripted.py: from the observed TCP pose only it streams MotionChunks at 10 Hz
that lower the eraser onto the board and wipe along it, soft along the TCP z axis with a
virtual displacement into the board: the paper's directional compliance and force
modulation). The policy measures observation age on the robot's clock (`--clock robot`): the
in-process sim stamps sim time. This process only watches, until the task reports an outcome.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

from shared.codec import CodecError, decode
from shared.discovery import live_services
from shared.messages import ControllerStatus, RobotState, ServiceHealth, TaskStatus
from shared.pubsub import subscribe
from shared.session import ZenohSettings, session_scope


def _health(session, keys, service: str) -> dict:
    """One service's health detail (asked by its own key: a wildcard query keeps one answer only)."""
    for reply in session.get(keys.health(service), timeout=2.0):
        if reply.ok is not None:
            with contextlib.suppress(CodecError):
                return decode(reply.ok.payload.to_bytes(), ServiceHealth).detail
    return {}


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_demo(settings: ZenohSettings, seconds: float) -> int:
    env = dict(os.environ, COMPVLA_ROBOT=settings.robot, COMPVLA_ZENOH_PORT=str(settings.port))
    if settings.prefix:
        env["COMPVLA_PREFIX"] = settings.prefix
    keys = settings.keys
    latest: dict[str, object] = {}

    def on_task(msg: TaskStatus, _sample) -> None:
        # The episode's outcome comes from the sim; the policy reports its own view as source "policy".
        latest["policy_task" if msg.source == "policy" else "task"] = msg

    controller = subprocess.Popen(
        [sys.executable, "-m", "services.controller.cli", "--backend", "sim-inproc", "--task", "erase"]
        + ["--seed", "0", "--clock", "realtime", "--cameras", ""],
        env=env,
    )
    policy = subprocess.Popen(
        [sys.executable, "-m", "services.policy.cli", "serve", "--policy", "scripted", "--task", "erase"]
        + ["--clock", "robot"],
        env=env,
    )
    ctrl: ControllerStatus | None = None
    outcome: TaskStatus | None = None
    policy_health: dict = {}
    try:
        with session_scope(settings) as session:
            subs = [
                subscribe(session, keys.robot_state, RobotState, lambda m, _: latest.__setitem__("state", m)),
                subscribe(session, keys.task_status, TaskStatus, on_task),
                subscribe(
                    session, keys.controller_status, ControllerStatus, lambda m, _: latest.__setitem__("ctrl", m)
                ),
            ]
            deadline = time.monotonic() + 60.0
            while "state" not in latest:
                if controller.poll() is not None or policy.poll() is not None or time.monotonic() > deadline:
                    print("demo: the controller or the policy did not come up", file=sys.stderr)
                    return 1
                time.sleep(0.05)
            print(f"live services: {sorted(live_services(session, keys))}")
            t0 = latest["state"].stamp_ns
            print("scripted policy: lower the eraser onto the board, then wipe (k_p z = 200 N/m, d = 4 cm)")
            end = time.monotonic() + seconds
            next_print = time.monotonic() + 1.0
            while time.monotonic() < end:
                task: TaskStatus | None = latest.get("task")
                if task is not None and task.state != "running":
                    outcome = task
                    break
                if policy.poll() is not None:
                    print("demo: the policy service exited", file=sys.stderr)
                    break
                if time.monotonic() >= next_print:
                    next_print += 1.0
                    st: RobotState = latest["state"]
                    pt: TaskStatus | None = latest.get("policy_task")
                    note = f"  ({pt.reason})" if pt is not None and pt.reason else ""
                    print(
                        f"  t={(st.stamp_ns - t0) / 1e9:4.1f} s  tcp z={st.tcp_pose[2]:.3f} m  "
                        f"force {st.wrench_tcp[5]:5.1f} N  erased {task.metric if task else 0:.0%}{note}"
                    )
                time.sleep(0.05)
            ctrl = latest.get("ctrl")
            policy_health = _health(session, keys, "policy")
            for sub in subs:
                sub.undeclare()
    finally:
        _stop(policy)
        _stop(controller)
    task = outcome or latest.get("task")
    if policy_health:
        print(
            f"policy: {policy_health.get('chunks', 0)} chunks, latency p50 {policy_health.get('latency_p50_ms', 0)} ms"
            f" / p99 {policy_health.get('latency_p99_ms', 0)} ms, observation age p50 "
            f"{policy_health.get('obs_age_p50_ms', 0)} ms, refused {policy_health.get('refused', 0)}"
        )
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
