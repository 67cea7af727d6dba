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
