"""`compvla demo`: the end-to-end path that exists today, until the episode demo lands (issue 7).

A second process plays the policy: it integrates a smooth twist sequence into a reference
trajectory with the SE(3) toolkit, attaches a contact-style compliance profile (soft and
pressing along the TCP z axis) and streams MotionChunks at 10 Hz over zenoh. This process
finds it by liveliness, echoes a chunk, measures the rate and latency, and rebuilds the
stiffness matrix K the controller will use from the received (k, d).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

from shared import se3
from shared.compliance import stiffness_and_damping
from shared.discovery import live_services
from shared.messages import MotionChunk
from shared.pubsub import MessagePublisher, subscribe
from shared.service import ServiceRuntime
from shared.session import ZenohSettings, session_scope, settings_from_env

HORIZON, DT = 25, 0.1
START_POSE = np.array([0.45, 0.0, 0.35, 0.0, 1.0, 0.0, 0.0])  # TCP pointing down, as at the FR3 home


def synthetic_chunk(seq: int, obs_stamp_ns: int) -> MotionChunk:
    """A wiping motion: sideways sweep in the TCP frame, soft and pressing along TCP z."""
    t = (seq * DT + DT * np.arange(HORIZON))[:, None]
    twists = np.zeros((HORIZON, 6))
    twists[:, 4:5] = 0.05 * np.cos(2 * np.pi * 0.25 * t)  # v_y, m/s
    poses_T = se3.integrate_body_twists(se3.pose_to_matrix(START_POSE), twists, DT)
    poses = np.stack([se3.matrix_to_pose(T) for T in poses_T])
    k = np.tile([30.0, 30.0, 30.0, 200.0, 500.0, 500.0], (HORIZON, 1))
    d = np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.05], (HORIZON, 1))  # 5 cm into the surface
    return MotionChunk(
        seq=seq,
        stamp_ns=time.time_ns(),
        obs_stamp_ns=obs_stamp_ns,
        task_id="demo",
        policy="synthetic",
        dt=DT,
        T=HORIZON,
        start_pose=START_POSE,
        twists=twists,
        poses=poses,
        gripper=np.full(HORIZON, 0.04),
        stiffness=k,
        displacement=d,
    )


def publisher_main(seconds: float) -> int:
    settings = settings_from_env()
    with ServiceRuntime("demo-policy", settings) as rt:
        pub = MessagePublisher(rt.session, rt.keys.policy_chunk, first_put_wait_s=5.0, stop_event=rt.stop_event)
        rt.set_health("ok", policy="synthetic")
        seq, next_t = 0, time.monotonic()
        end = next_t + seconds
        while not rt.stop_event.is_set() and time.monotonic() < end:
            pub.put(synthetic_chunk(seq, time.time_ns()))
            seq += 1
            next_t += DT
            rt.stop_event.wait(max(0.0, next_t - time.monotonic()))
        pub.close()
    return 0


def run_demo(settings: ZenohSettings, seconds: float) -> int:
    env = dict(os.environ)
    if settings.prefix:
        env["COMPVLA_PREFIX"] = settings.prefix
    env["COMPVLA_ROBOT"] = settings.robot
    env["COMPVLA_ZENOH_PORT"] = str(settings.port)
    keys = settings.keys
    received: list[tuple[MotionChunk, int]] = []
    with session_scope(settings) as session:
        sub = subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _s: received.append((m, time.time_ns())))
        child = subprocess.Popen([sys.executable, "-m", "services.cli.demo", "--publish", str(seconds)], env=env)
        try:
            deadline = time.monotonic() + 10.0
            services = {}
            while "demo-policy" not in services and time.monotonic() < deadline:
                services = live_services(session, keys, timeout_s=0.5)
            print(f"live services under {keys.prefix}: {services}")
            child.wait(timeout=seconds + 15.0)
        finally:
            if child.poll() is None:
                child.terminate()
                child.wait(5)
            sub.undeclare()
    if not received:
        print("demo: no motion chunk arrived", file=sys.stderr)
        return 1
    chunk = received[-1][0]
    latencies_us = [(t - m.stamp_ns) / 1e3 for m, t in received]
    K, C = stiffness_and_damping(chunk.stiffness[0], chunk.displacement[0])
    end_pose = chunk.poses[-1]
    print(
        f"received {len(received)} MotionChunks on {keys.policy_chunk} "
        f"({len(received) / seconds:.1f} Hz), latency p50 {np.percentile(latencies_us, 50):.0f} us, "
        f"max {max(latencies_us):.0f} us"
    )
    print(
        f"last chunk seq {chunk.seq}: T={chunk.T}, dt={chunk.dt}, reference ends at "
        f"p={np.round(end_pose[:3], 4).tolist()} q={np.round(end_pose[3:], 4).tolist()}"
    )
    print("translational stiffness K_p in the TCP frame (soft along the pressing axis z):")
    print(np.array2string(K[3:, 3:], precision=1, suppress_small=True))
    print(f"expected contact force |k d| along z: {K[5, 5] * chunk.displacement[0, 5]:.1f} N")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--publish":
        from shared.logs import setup_logging

        setup_logging("demo-policy")
        sys.exit(publisher_main(float(sys.argv[2])))
    print("run it as: compvla demo", file=sys.stderr)
    sys.exit(2)
