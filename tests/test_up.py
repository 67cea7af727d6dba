"""`compvla up`: the whole stack on one machine; a REST call starts an episode that the scripted
policy, the controller and the sim carry out to success."""

import json
import os
import signal
import subprocess
import time
import urllib.error
import urllib.request

from compvla_test_support import free_port, script, wait_until

from shared.messages import ControllerStatus, MotionChunk
from shared.pubsub import subscribe
from shared.session import session_scope, settings_from_env

TOKEN = "up-test-token"


def http(method, url, body=None):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(
        url, data=data, method=method, headers={"content-type": "application/json", "Authorization": f"Bearer {TOKEN}"}
    )
    with urllib.request.urlopen(req, timeout=5) as r:
        return r.status, json.loads(r.read())


def http_status(method, url, body=None):
    """(status, decoded body) for any answer, errors included."""
    try:
        return http(method, url, body)
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_rest_episode_through_the_whole_stack(procs):
    port = free_port()
    up = procs.start(
        script("compvla"), "up", "--http-port", str(port), "--cameras", "", env={"COMPVLA_GATEWAY_TOKEN": TOKEN}
    )
    base = f"http://127.0.0.1:{port}"

    def healthy():
        try:
            services = http("GET", f"{base}/v1/health")[1]["services"]
        except OSError:
            return False
        return {"controller", "policy", "gateway"} <= set(services)

    assert wait_until(healthy, 120, step=0.5), "the stack did not come up"
    services = http("GET", f"{base}/v1/health")[1]["services"]
    assert all(services[s]["state"] != "error" for s in ("controller", "policy", "gateway")), services
    status, ep = http("POST", f"{base}/v1/tasks", {"task": "erase", "seed": 2})
    assert status == 202
    url = f"{base}/v1/tasks/{ep['task_id']}"
    done = wait_until(lambda: http("GET", url)[1]["state"] not in ("pending", "running"), 90, step=0.5)
    assert done, json.dumps([http("GET", url)[1], http("GET", f"{base}/v1/health")[1]])
    final = http("GET", url)[1]
    assert final["state"] == "succeeded" and final["success"] is True and final["metric"] == 1.0, json.dumps(final)
    assert 2.0 < final["peak_force_n"] < 60.0  # it pressed, and below the safety stop
    # The same through `compvla run`: a second task on the now idle robot, followed to its end.
    run = subprocess.run(
        [
            script("compvla"),
            "run",
            "erase the whiteboard",
            "--task",
            "erase",
            "--seed",
            "3",
            "--gateway",
            base,
            "--token",
            TOKEN,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "episode: erase -> succeeded" in run.stdout and "metric 100%" in run.stdout
    # Kill the policy mid-task, while the eraser presses on the board: the task fails saying why,
    # the controller holds without a torque step above the FCI's 1 Nm per 1 ms tick (its status
    # reports the largest step of the episode), the stack restarts the policy, and the next task runs.
    statuses: list[ControllerStatus] = []
    settings = settings_from_env()
    with session_scope(settings) as session:
        sub = subscribe(session, settings.keys.controller_status, ControllerStatus, lambda m, _: statuses.append(m))
        _, third = http("POST", f"{base}/v1/tasks", {"task": "erase", "seed": 4})
        url = f"{base}/v1/tasks/{third['task_id']}"
        assert wait_until(lambda: http("GET", url)[1]["state"] == "running", 30, step=0.2)
        time.sleep(3.5)
        os.kill(http("GET", f"{base}/v1/health")[1]["services"]["policy"]["pid"], signal.SIGKILL)
        assert wait_until(lambda: http("GET", url)[1]["state"] == "failed", 30, step=0.2)
        assert "policy service went away" in http("GET", url)[1]["reason"]
        n = len(statuses)
        assert wait_until(lambda: len(statuses) >= n + 5, 10, step=0.1), "no controller status"
        sub.undeclare()
    final = http("GET", url)[1]
    assert final["peak_force_n"] > 2.0, final  # it was pressing when the policy died
    status = statuses[-1]
    print("controller after the policy was killed:", status.mode, status.clamps)
    assert status.mode == "hold" and not status.faults, status
    assert status.clamps["max_torque_step_mNm_per_ms"] <= 1000, status.clamps
    assert wait_until(healthy, 90, step=0.5), "the policy was not restarted"
    time.sleep(1.0)
    run = subprocess.run(
        [script("compvla"), "run", "--task", "erase", "--seed", "5", "--gateway", base, "--token", TOKEN],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    # The controller restart race: SIGKILL the controller mid-task and post a task at once. The
    # running task fails saying why; the new one is refused (503: no live controller) or, if the
    # gateway has not seen the kill yet, fails within the acknowledgement timeout with that reason;
    # the policy streams no chunk for it; once the controller is back the next task succeeds.
    chunk_tasks: set[str] = set()
    with session_scope(settings) as session:
        sub = subscribe(session, settings.keys.policy_chunk, MotionChunk, lambda m, _: chunk_tasks.add(m.task_id))
        _, fifth = http("POST", f"{base}/v1/tasks", {"task": "erase", "seed": 6})
        url = f"{base}/v1/tasks/{fifth['task_id']}"
        assert wait_until(lambda: http("GET", url)[1]["state"] == "running", 30, step=0.2)
        time.sleep(1.0)
        os.kill(http("GET", f"{base}/v1/health")[1]["services"]["controller"]["pid"], signal.SIGKILL)
        t_kill = time.monotonic()
        code, raced = http_status("POST", f"{base}/v1/tasks", {"task": "erase", "seed": 7})
        assert code in (202, 409, 503), (code, raced)  # 409: the kill not seen yet, the robot still busy
        assert wait_until(lambda: http("GET", url)[1]["state"] == "failed", 10, step=0.1)
        assert "controller service went away" in http("GET", url)[1]["reason"]
        if code == 409:  # again, right after the failure, while the controller restarts
            code, raced = http_status("POST", f"{base}/v1/tasks", {"task": "erase", "seed": 7})
        if code == 202:
            raced_url = f"{base}/v1/tasks/{raced['task_id']}"
            assert wait_until(lambda: http("GET", raced_url)[1]["state"] == "failed", 10, step=0.1)
            assert time.monotonic() - t_kill < 6.0
            reason = http("GET", raced_url)[1]["reason"]
            assert "not acknowledged" in reason or "went away" in reason, reason
            time.sleep(1.0)
            assert raced["task_id"] not in chunk_tasks, "the policy ran a task no controller acknowledged"
        else:
            assert code == 503 and "no live controller" in raced["detail"], (code, raced)
        print(f"posted right after the controller was killed: HTTP {code}: {raced}")
        sub.undeclare()
    assert wait_until(healthy, 90, step=0.5), "the controller was not restarted"
    run = subprocess.run(
        [script("compvla"), "run", "--task", "erase", "--seed", "8", "--gateway", base, "--token", TOKEN],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr + json.dumps(http("GET", f"{base}/v1/health")[1], indent=1)
    up.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    up.communicate(timeout=40)
    assert up.returncode == 0 and time.monotonic() - t0 < 30
