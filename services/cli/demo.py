"""`compvla demo`: one erase episode end to end, on the embedded default (one machine, loopback).

Exactly the product path: `compvla up` (the controller with the MuJoCo FR3 in its process, the
policy service, the gateway) and then `compvla run "erase the whiteboard" --task erase`
through the gateway's REST API, followed to its outcome; then the stack is stopped. The policy
is the erase task's scripted policy (services/policy/plans.py): the shipped learned checkpoints
succeed on fewer than 90% of the demo's scenes (docs/performance.md; `compvla up --policy
compvla:DIR` runs them on this path). From the observed TCP pose and the scene's board it
lowers the eraser onto the board, presses with a virtual displacement along the soft TCP z axis
and wipes the letters.
"""

from __future__ import annotations

import secrets
import socket
import sys
import threading
import time

from services.cli.run import GatewayClient, GatewayError, run_task
from services.cli.up import run_up
from shared.session import ZenohSettings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_demo(settings: ZenohSettings, seconds: float, stop: threading.Event, policy: str = "scripted") -> int:
    import os

    port = _free_port()
    token = secrets.token_urlsafe(16)
    os.environ["COMPVLA_GATEWAY_TOKEN"] = token  # handed to the gateway child by compvla up
    if policy == "scripted":
        print("policy: the erase task's scripted policy (no checkpoint given)", flush=True)
    stack_stop = threading.Event()
    result: dict[str, int] = {}
    stack = threading.Thread(
        target=lambda: result.setdefault("up", run_up(settings, "erase", policy, port, "", None, stack_stop)),
        name="compvla-up",
    )
    stack.start()
    client = GatewayClient(f"http://127.0.0.1:{port}", token)
    try:
        deadline = time.monotonic() + 120.0
        while True:
            if not stack.is_alive() or stop.is_set():
                print("demo: the stack did not come up", file=sys.stderr)
                return 1
            try:
                services = client.call("GET", "/v1/health")["services"]
                if {"controller", "policy", "gateway"} <= set(services):
                    break
            except GatewayError:
                pass
            if time.monotonic() > deadline:
                print("demo: the stack did not come up in time", file=sys.stderr)
                return 1
            time.sleep(0.5)
        return run_task(client, "erase the whiteboard", "erase", 0, seconds, stop)
    finally:
        stack_stop.set()
        stack.join(60)
