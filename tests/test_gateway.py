"""The gateway: REST in (bearer token, validation, one task per robot), TaskCommands out over a real
zenoh session, TaskStatus and RobotState followed."""

import json
import signal
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from compvla_test_support import free_port, script, wait_until
from fastapi.testclient import TestClient

from services.gateway.app import Gateway, create_app
from shared.keys import Keys
from shared.messages import RobotState, TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

KEYS = Keys.for_robot()
TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def stack():
    with session_scope() as gw_session, session_scope() as peer:
        gateway = Gateway(gw_session, settings_from_env())
        commands = []
        sub = subscribe(peer, KEYS.task_command, TaskCommand, lambda m, _: commands.append(m))
        status = MessagePublisher(peer, KEYS.task_status, first_put_wait_s=5)
        state = MessagePublisher(peer, KEYS.robot_state, first_put_wait_s=5)
        yield TestClient(create_app(gateway, TOKEN), headers=AUTH), commands, status, state
        sub.undeclare()
        gateway.close()


def robot_state(force_z):
    return RobotState(
        stamp_ns=time.time_ns(),
        q=np.zeros(7),
        dq=np.zeros(7),
        tau_measured=np.zeros(7),
        tcp_pose=[0.4, 0, 0.3, 1, 0, 0, 0],
        tcp_twist=np.zeros(6),
        wrench_tcp=[0, 0, 0, 0, 0, force_z],
    )


def test_start_follow_and_stop_a_task(stack):
    client, commands, status, state = stack
    r = client.post("/v1/tasks", json={"task": "erase", "instruction": "erase the whiteboard", "seed": 4})
    assert r.status_code == 202
    task = r.json()
    assert task["state"] == "pending" and task["robot"] == "fr3" and len(task["task_id"]) == 12
    assert wait_until(lambda: commands, 10)
    cmd = commands[0]
    assert (cmd.command, cmd.task, cmd.instruction, cmd.seed, cmd.task_id) == (
        "start",
        "erase",
        "erase the whiteboard",
        4,
        task["task_id"],
    )
    url = f"/v1/tasks/{task['task_id']}"
    status.put(
        TaskStatus(
            stamp_ns=time.time_ns(), task_id=task["task_id"], task="erase", state="running", metric=0.5, source="sim"
        )
    )
    status.put(TaskStatus(stamp_ns=time.time_ns(), task_id="someone-else", task="erase", state="failed"))
    assert wait_until(lambda: client.get(url).json()["state"] == "running", 10)
    for f in (3.0, 12.5, 7.0):
        state.put(robot_state(f))
    assert wait_until(lambda: client.get(url).json()["peak_force_n"] == 12.5, 10)
    # One task at a time per robot.
    busy = client.post("/v1/tasks", json={"task": "pivot"})
    assert busy.status_code == 409 and task["task_id"] in busy.json()["detail"]
    status.put(
        TaskStatus(
            stamp_ns=time.time_ns(),
            task_id=task["task_id"],
            task="erase",
            state="succeeded",
            metric=1.0,
            reason="all letters erased",
            elapsed_s=6.5,
            source="sim",
        )
    )
    assert wait_until(lambda: client.get(url).json()["state"] == "succeeded", 10)
    done = client.get(url).json()
    assert done["success"] is True and done["metric"] == 1.0 and done["reason"] == "all letters erased"
    assert done["finished_at_ns"] >= done["started_at_ns"]
    assert client.get("/v1/robots/fr3/state").json()["wrench_tcp"][5] == 7.0
    # The robot is free again; a started task can be stopped.
    second = client.post("/v1/tasks", json={"task": "pivot"}).json()
    assert client.post(f"/v1/tasks/{second['task_id']}/stop").json()["state"] == "stopped"
    assert wait_until(lambda: commands[-1].command == "stop", 10)


def test_max_duration_stops_the_task(stack):
    client, commands, _, _ = stack
    task = client.post("/v1/tasks", json={"task": "erase", "max_duration_s": 0.5}).json()
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "stopped", 10)
    assert client.get(url).json()["reason"] == "max_duration_s exceeded"
    assert wait_until(lambda: any(c.command == "stop" for c in commands), 10)


@pytest.mark.parametrize(
    "body,field",
    [
        ({}, "task"),
        ({"task": ""}, "task"),
        ({"task": "erase", "seed": -1}, "seed"),
        ({"task": "erase", "max_duration_s": 0}, "max_duration_s"),
        ({"task": "erase", "instruction": "x" * 2000}, "instruction"),
        ({"task": 5}, "task"),
    ],
)
def test_bad_requests_are_clear_422s(stack, body, field):
    client, commands, _, _ = stack
    r = client.post("/v1/tasks", json=body)
    assert r.status_code == 422 and field in json.dumps(r.json()["detail"])
    assert not commands


def test_bad_task_name_and_unknown_task(stack):
    client, _, _, _ = stack
    r = client.post("/v1/tasks", json={"task": "a/b"})
    assert r.status_code == 422 and "task" in r.json()["detail"]
    r = client.get("/v1/tasks/nope")
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    assert client.get("/v1/robots/ur5/state").status_code == 404


def test_no_token_is_401(stack):
    client, commands, _, _ = stack
    for headers in ({"Authorization": ""}, {"Authorization": "Bearer wrong"}):
        r = client.post("/v1/tasks", json={"task": "erase"}, headers=headers)
        assert r.status_code == 401
        assert client.get("/v1/health", headers=headers).status_code == 401
    assert not commands


def test_gateway_service_over_http(procs, tmp_path):
    port = free_port()
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    gw = procs.start(script("compvla-gateway"), "--http-port", str(port), "--token-file", str(token_file))

    def call(method, path, body=None, headers=AUTH):
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}{path}",
            method=method,
            data=json.dumps(body).encode() if body is not None else None,
            headers={"content-type": "application/json", **headers},
        )
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())

    def health():
        try:
            return call("GET", "/v1/health")[1]
        except OSError:
            return None

    assert wait_until(lambda: (h := health()) is not None and "gateway" in h["services"], 30)
    assert health()["services"]["gateway"]["state"] == "ok"
    status, task = call("POST", "/v1/tasks", {"task": "pivot"})
    assert status == 202 and task["task"] == "pivot"
    with pytest.raises(urllib.error.HTTPError) as err:
        call("GET", "/v1/health", headers={})
    assert err.value.code == 401
    gw.send_signal(signal.SIGTERM)
    _, stderr = gw.communicate(timeout=20)
    assert gw.returncode == 0, stderr


def test_gateway_refuses_to_start_without_a_token(procs):
    p = procs.start(script("compvla-gateway"), "--http-port", str(free_port()))
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "no bearer token" in err
