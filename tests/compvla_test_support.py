"""Helpers shared by the tests (a unique module name: lerobot's dependency draccus ships a `tests` package)."""

import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PUBLISHER = str(ROOT / "tests" / "helpers" / "publisher.py")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def script(name: str) -> str:
    """A console script of this environment."""
    return str(BIN / name)


def wait_until(pred, timeout=10.0, step=0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def chunk_towards(seq: int, obs_ns: int, start, desired, k=(30.0, 30.0, 30.0, 500.0, 500.0, 500.0), dt=0.1, steps=25):
    """A chunk from `start` (4x4) whose knot i + 1 is desired(obs_ns + (i + 1) dt) (times in ns)."""
    from fixtures.chunks import chunk_of_knots

    knots = [start] + [desired(obs_ns + int((i + 1) * dt * 1e9)) for i in range(steps)]
    return chunk_of_knots(seq, obs_ns, knots, dt=dt, k=k)


def stream_states(pub, stop, pose, gripper: float = 0.04, period_s: float = 0.02):
    """A started thread that puts a resting RobotState at `pose` (7) on `pub` until `stop` is set."""
    import threading

    from fixtures.messages import robot_state

    def run() -> None:
        while not stop.wait(period_s):
            pub.put(robot_state(time.time_ns(), tcp_pose=pose, gripper=gripper))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread
