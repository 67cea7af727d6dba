"""`compvla up`: the whole stack on this machine, one child process per service.

controller (sim-inproc: the MuJoCo FR3 and the GIC loop), policy, gateway and, with
`--record DIR`, the recorder. They meet on the embedded loopback zenoh; `compvla up` waits
until each one holds its liveliness token, prints where the gateway listens, restarts a
service that dies (at most 3 times a minute), and stops them all (SIGTERM, then SIGKILL after
a grace period) on Ctrl-C.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time

from shared.discovery import live_services
from shared.session import ZenohSettings, session_scope

MAX_RESTARTS_PER_MINUTE = 3


def _command(name: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"services.{name}.cli", *args]


def plan(task: str, policy: str, http_port: int, cameras: str, record: str | None) -> dict[str, list[str]]:
    procs = {
        "controller": _command(
            "controller", "--backend", "sim-inproc", "--task", task, "--clock", "realtime", "--cameras", cameras
        ),
        # The in-process sim stamps sim time (it lags the wall clock when the host is loaded):
        # the policy measures observation age on that clock, as for any simulator.
        "policy": _command("policy", "serve", "--policy", policy, "--clock", "robot"),
        "gateway": _command("gateway", "--http-port", str(http_port)),
    }
    if record:
        procs["recorder"] = _command("recorder", "record", "--out", record)
    return procs


def run_up(
    settings: ZenohSettings,
    task: str,
    policy: str,
    http_port: int,
    cameras: str,
    record: str | None,
    stop: threading.Event,
    ready_timeout_s: float = 90.0,
) -> int:
    token = os.environ.get("COMPVLA_GATEWAY_TOKEN") or secrets.token_urlsafe(16)
    env = dict(
        os.environ, COMPVLA_ROBOT=settings.robot, COMPVLA_ZENOH_PORT=str(settings.port), COMPVLA_GATEWAY_TOKEN=token
    )
    if settings.prefix:
        env["COMPVLA_PREFIX"] = settings.prefix
    children: dict[str, subprocess.Popen] = {}
    procs = plan(task, policy, http_port, cameras, record)
    try:
        for name, cmd in procs.items():
            children[name] = subprocess.Popen(cmd, env=env)
        with session_scope(settings) as session:
            deadline = time.monotonic() + ready_timeout_s
            alive: dict = {}
            while set(children) - set(alive):
                dead = [n for n, p in children.items() if p.poll() is not None]
                if dead or time.monotonic() > deadline or stop.is_set():
                    why = f"{', '.join(dead)} exited" if dead else "not ready in time"
                    print(f"compvla up: {why}; waiting for: {sorted(set(children) - set(alive))}", file=sys.stderr)
                    return 1
                alive = live_services(session, settings.keys, timeout_s=0.5)
            print(f"compvla up: {', '.join(sorted(children))} are up under {settings.keys.prefix}")
            print(f"  gateway: http://127.0.0.1:{http_port} (docs: /docs), bearer token: {token}")
            print(f"  console: http://127.0.0.1:{http_port}/ (log in with the token)")
            print(
                f"  start a task: curl -X POST localhost:{http_port}/v1/tasks -H 'Authorization: Bearer {token}'"
                f" -H 'content-type: application/json' -d '{{\"task\": \"{task}\"}}'"
            )
            print(f"  follow it:    curl -H 'Authorization: Bearer {token}' localhost:{http_port}/v1/tasks/<task_id>")
            print("  Ctrl-C stops the stack", flush=True)
            restarts: dict[str, list[float]] = {}
            while not stop.wait(0.5):
                for name, p in list(children.items()):
                    if p.poll() is None:
                        continue
                    # Supervision: restart a service that died, unless it keeps dying.
                    recent = [t for t in restarts.get(name, []) if time.monotonic() - t < 60.0]
                    if len(recent) >= MAX_RESTARTS_PER_MINUTE:
                        print(f"compvla up: {name} keeps exiting; stopping the stack", file=sys.stderr)
                        return 1
                    print(f"compvla up: {name} exited ({p.returncode}); restarting it", file=sys.stderr, flush=True)
                    restarts[name] = [*recent, time.monotonic()]
                    children[name] = subprocess.Popen(procs[name], env=env)
        return 0
    finally:
        for p in children.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15.0
        for p in children.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
