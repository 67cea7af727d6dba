"""The gateway: REST in, TaskCommands out over a real zenoh session, TaskStatus followed."""

import json
import signal
import time
import urllib.request

import pytest
from compvla_test_support import free_port, script, wait_until
from fastapi.testclient import TestClient

from services.gateway.app import Gateway, create_app
from shared.keys import Keys
from shared.messages import TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope

KEYS = Keys.for_robot()


@pytest.fixture
def stack():
    with session_scope() as gw_session, session_scope() as peer:
        gateway = Gateway(gw_session, KEYS)
        commands = []
        sub = subscribe(peer, KEYS.task_command, TaskCommand, lambda m, _: commands.append(m))
        status = MessagePublisher(peer, KEYS.task_status, first_put_wait_s=5)
        yield TestClient(create_app(gateway)), commands, status
        sub.undeclare()
        gateway.close()


def test_start_follow_and_stop_an_episode(stack):
    client, commands, status = stack
    r = client.post("/episodes", json={"task": "erase", "instruction": "erase the whiteboard", "seed": 4})
    assert r.status_code == 202
    ep = r.json()
    assert ep["state"] == "pending" and len(ep["task_id"]) == 12
    assert wait_until(lambda: commands, 10)
    cmd = commands[0]
    assert (cmd.command, cmd.task, cmd.instruction, cmd.seed, cmd.task_id) == (
        "start",
        "erase",
        "erase the whiteboard",
        4,
        ep["task_id"],
    )
    # An episode runner reports; the gateway follows its task id and ignores others.
    status.put(
        TaskStatus(
            stamp_ns=time.time_ns(), task_id=ep["task_id"], task="erase", state="running", metric=0.5, source="sim"
        )
    )
    status.put(TaskStatus(stamp_ns=time.time_ns(), task_id="someone-else", task="erase", state="failed"))
    assert wait_until(lambda: client.get(f"/episodes/{ep['task_id']}").json()["state"] == "running", 10)
    assert client.get(f"/episodes/{ep['task_id']}").json()["metric"] == 0.5
    assert [e["task_id"] for e in client.get("/episodes").json()] == [ep["task_id"]]
    assert client.post(f"/episodes/{ep['task_id']}/stop").status_code == 200
    assert wait_until(lambda: len(commands) == 2, 10) and commands[1].command == "stop"


@pytest.mark.parametrize(
    "body",
    [
        {},
        {"task": ""},
        {"task": "erase", "seed": -1},
        {"task": "a/b"},
        {"task": "erase", "instruction": "x" * 2000},
        {"task": 5},
    ],
)
def test_bad_requests_are_clear_422s(stack, body):
    client, commands, _ = stack
    r = client.post("/episodes", json=body)
    assert r.status_code == 422 and r.json()["detail"]
    assert not commands


def test_unknown_episode_is_404(stack):
    client, _, _ = stack
    r = client.get("/episodes/nope")
    assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_gateway_service_over_http(procs):
    port = free_port()
    gw = procs.start(script("compvla-gateway"), "--http-port", str(port))

    def health():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                return json.loads(r.read())
        except OSError:
            return None

    assert wait_until(lambda: (h := health()) is not None and "gateway" in h["services"], 30)
    assert health()["services"]["gateway"]["state"] == "ok"
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/episodes",
        data=json.dumps({"task": "pivot"}).encode(),
        headers={"content-type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(req, timeout=5) as r:
        assert r.status == 202 and json.loads(r.read())["task"] == "pivot"
    gw.send_signal(signal.SIGTERM)
    _, err = gw.communicate(timeout=20)
    assert gw.returncode == 0, err
