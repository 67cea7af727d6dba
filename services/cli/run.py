"""`compvla run "erase the whiteboard" --task erase`: one task through the gateway's REST API.

Starts the task (POST /v1/tasks), shows its progress (state, metric, peak force) until it
ends, and prints the outcome; the exit status is 0 only for a success. Talks HTTP only (the
standard library), so it runs anywhere the gateway is reachable.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import urllib.error
import urllib.request


class GatewayError(RuntimeError):
    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


RETRY_503_S = 15.0  # a 503 (a service of the robot restarting) is retried this long


class GatewayClient:
    def __init__(self, url: str, token: str | None) -> None:
        self.url, self.token = url.rstrip("/"), token

    def call(self, method: str, path: str, body: dict | None = None) -> dict:
        headers = {"content-type": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(
            self.url + path,
            method=method,
            headers=headers,
            data=json.dumps(body).encode() if body is not None else None,
        )
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as exc:
            try:
                detail = json.loads(exc.read()).get("detail")
            except Exception:
                detail = exc.reason
            raise GatewayError(f"{method} {path}: HTTP {exc.code}: {detail}", exc.code) from None
        except OSError as exc:
            raise GatewayError(f"cannot reach the gateway at {self.url}: {exc}") from None


def run_task(
    client: GatewayClient,
    instruction: str,
    task: str,
    seed: int | None,
    max_duration_s: float,
    stop: threading.Event,
    out=sys.stdout,
) -> int:
    body = {"instruction": instruction, "task": task, "seed": seed, "max_duration_s": max_duration_s}
    deadline = time.monotonic() + RETRY_503_S
    while True:
        try:
            started = client.call("POST", "/v1/tasks", body)
            break
        except GatewayError as exc:
            if exc.status == 503 and time.monotonic() < deadline and not stop.wait(1.0):
                print(f"compvla run: {exc}; retrying", file=sys.stderr, flush=True)
                continue
            print(f"compvla run: {exc}", file=sys.stderr)
            return 2
    task_id = started["task_id"]
    print(f"task {task_id}: {task} - {instruction or '(the task default instruction)'}", file=out, flush=True)
    last_shown, info = None, started
    t0 = time.monotonic()
    while not stop.wait(0.5):
        try:
            info = client.call("GET", f"/v1/tasks/{task_id}")
        except GatewayError as exc:
            print(f"compvla run: {exc}", file=sys.stderr)
            return 2
        shown = f"{info['state']:<9} metric {info['metric']:.0%}  peak force {info['peak_force_n']:.1f} N"
        if shown != last_shown:  # a line when something changed, not every poll
            print(f"  {time.monotonic() - t0:5.1f} s  {shown}", file=out, flush=True)
            last_shown = shown
        if info["state"] in ("succeeded", "failed", "stopped"):
            break
    else:
        client.call("POST", f"/v1/tasks/{task_id}/stop")
        info = client.call("GET", f"/v1/tasks/{task_id}")
    print(
        f"episode: {info['task']} -> {info['state']} ({info['reason'] or 'no reason given'}), "
        f"metric {info['metric']:.0%}, peak force {info['peak_force_n']:.1f} N, {info['elapsed_s']:.1f} s",
        file=out,
        flush=True,
    )
    return 0 if info["state"] == "succeeded" else 1


def token_from_env() -> str | None:
    return os.environ.get("COMPVLA_GATEWAY_TOKEN") or None
