"""The gateway: REST in (bearer token, validation, one task per robot, rate limit), TaskCommands out
over a real zenoh session, acknowledgements, TaskStatus and RobotState followed.

The robot side here is a zenoh peer that plays the controller and the policy as the gateway
sees them (liveliness tokens, a health answer declaring the scene's tasks, TaskStatus
acknowledgements): the gateway talks only to those contracts. tests/test_up.py runs the real
services behind it."""

import json
import signal
import struct
import threading
import time
import urllib.error
import urllib.request
import zlib

import numpy as np
import pytest
from compvla_test_support import free_port, script, wait_until
from fastapi.testclient import TestClient
from fixtures.messages import robot_state as fixture_state

from services.gateway.app import Gateway, create_app
from shared.codec import encode
from shared.keys import Keys
from shared.messages import CameraFrame, ServiceHealth, TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

KEYS = Keys.for_robot()
TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TASKS = "cup_dispense,erase,pick_place,pivot"


class Robot:
    """The services of one robot as the gateway sees them, on their own zenoh session: liveliness
    tokens, the controller's health (with the tasks its scene offers) and, with `ack`, the
    acknowledgements of a started task (the scene's TaskStatus running, the policy's own)."""

    def __init__(self, session, keys=KEYS, services=("controller", "policy"), ack=True):
        self.session, self.keys, self.ack = session, keys, ack
        self.commands: list[TaskCommand] = []
        self.tokens = {s: session.liveliness().declare_token(keys.alive(s)) for s in services}
        self.status = MessagePublisher(session, keys.task_status, first_put_wait_s=5)
        self._health = session.declare_queryable(keys.health("controller"), self._on_health)
        self._sub = subscribe(session, keys.task_command, TaskCommand, self._on_command)

    def _on_health(self, query):
        h = ServiceHealth(stamp_ns=time.time_ns(), service="controller", state="ok", detail={"tasks": TASKS})
        query.reply(self.keys.health("controller"), encode(h))

    def _on_command(self, cmd, _sample):
        self.commands.append(cmd)
        if cmd.command == "start" and self.ack:
            threading.Thread(target=self.acknowledge, args=(cmd,), daemon=True).start()

    def acknowledge(self, cmd, sources=("sim", "policy")):
        for source in sources:
            self.report(cmd.task_id, "running", source=source, task=cmd.task)

    def report(self, task_id, state, source="sim", task="erase", **kw):
        self.status.put(
            TaskStatus(stamp_ns=time.time_ns(), task_id=task_id, task=task, state=state, source=source, **kw)
        )

    def kill(self, service):
        self.tokens.pop(service).undeclare()

    def close(self):
        for t in self.tokens.values():
            t.undeclare()
        self._health.undeclare()
        self._sub.undeclare()
        self.status.close()


@pytest.fixture
def gateway_factory():
    made = []

    def make(session, **kw):
        g = Gateway(session, settings_from_env(), **kw)
        made.append(g)
        return g, TestClient(create_app(g, TOKEN), headers=AUTH)

    yield make
    for g in made:
        g.close()


@pytest.fixture
def stack(gateway_factory):
    with session_scope() as gw_session, session_scope() as peer:
        robot = Robot(peer)
        gateway, client = gateway_factory(gw_session, ack_timeout_s=1.0)
        assert wait_until(lambda: {"controller", "policy"} <= gateway.services_alive("fr3"), 10)
        state = MessagePublisher(peer, KEYS.robot_state, first_put_wait_s=5)
        yield client, robot, state, gateway
        robot.close()


def robot_state(force_z):
    return fixture_state(time.time_ns(), tcp_pose=(0.4, 0, 0.3, 1, 0, 0, 0), wrench=(0, 0, 0, 0, 0, force_z))


def test_start_follow_and_stop_a_task(stack):
    client, robot, state, _ = stack
    r = client.post("/v1/tasks", json={"task": "erase", "instruction": "erase the whiteboard", "seed": 4})
    assert r.status_code == 202
    task = r.json()
    assert task["state"] in ("pending", "running") and task["robot"] == "fr3" and len(task["task_id"]) == 12
    assert wait_until(lambda: robot.commands, 10)
    cmd = robot.commands[0]
    assert (cmd.command, cmd.task, cmd.instruction, cmd.seed, cmd.task_id) == (
        "start",
        "erase",
        "erase the whiteboard",
        4,
        task["task_id"],
    )
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "running", 10)
    assert sorted(client.get(url).json()["acknowledged_by"]) == ["policy", "sim"]
    robot.report(task["task_id"], "running", metric=0.5)
    robot.report("someone-else", "failed")
    for f in (3.0, 12.5, 7.0):
        state.put(robot_state(f))
    assert wait_until(lambda: client.get(url).json()["peak_force_n"] == 12.5, 10)
    # One task at a time per robot.
    busy = client.post("/v1/tasks", json={"task": "pivot"})
    assert busy.status_code == 409 and task["task_id"] in busy.json()["detail"]
    robot.report(task["task_id"], "succeeded", metric=1.0, reason="all letters erased", elapsed_s=6.5)
    assert wait_until(lambda: client.get(url).json()["state"] == "succeeded", 10)
    done = client.get(url).json()
    assert done["success"] is True and done["metric"] == 1.0 and done["reason"] == "all letters erased"
    assert done["finished_at_ns"] >= done["started_at_ns"]
    assert client.get("/v1/robots/fr3/state").json()["wrench_tcp"][5] == 7.0
    tele = client.get("/v1/robots/fr3/telemetry").json()
    assert tele["force"] == [0, 0, 7.0] and tele["force_norm"] == 7.0
    # The robot is free again; a started task can be stopped.
    second = client.post("/v1/tasks", json={"task": "pivot"}).json()
    assert client.post(f"/v1/tasks/{second['task_id']}/stop").json()["state"] == "stopped"
    assert wait_until(lambda: robot.commands[-1].command == "stop", 10)
    assert robot.commands[-1].task_id == second["task_id"]  # a stop names its task


def test_max_duration_stops_the_task(stack):
    client, robot, _, _ = stack
    task = client.post("/v1/tasks", json={"task": "erase", "max_duration_s": 1.5}).json()
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "stopped", 10)
    assert client.get(url).json()["reason"] == "max_duration_s exceeded"
    assert wait_until(lambda: any(c.command == "stop" for c in robot.commands), 10)


@pytest.mark.parametrize(
    "body,field",
    [
        ({}, "task"),
        ({"task": ""}, "task"),
        ({"task": "erase", "seed": -1}, "seed"),
        ({"task": "erase", "max_duration_s": 0}, "max_duration_s"),
        ({"task": "erase", "instruction": "x" * 2000}, "instruction"),
        ({"task": 5}, "task"),
        ({"task": "erase", "colour": "red"}, "colour"),
    ],
)
def test_bad_requests_are_clear_422s(stack, body, field):
    client, robot, _, _ = stack
    r = client.post("/v1/tasks", json=body)
    assert r.status_code == 422 and field in json.dumps(r.json()["detail"])
    assert not robot.commands


@pytest.mark.parametrize(
    "raw,field",
    [
        ('{"task": "erase", "instruction": "x", "max_duration_s": NaN}', "max_duration_s"),
        ('{"task": "erase", "max_duration_s": Infinity}', "max_duration_s"),
        ('{"task": "erase", "max_duration_s": -Infinity}', "max_duration_s"),
        ('{"task": "erase", "seed": 1e400}', "seed"),
        ('{"task": "erase", "seed": 123456789012345678901234567890}', "seed"),
        ('{"task": "erase", "seed": NaN}', "seed"),
        ('{"task": "erase", "instruction": NaN}', "instruction"),
        ('{"task": "erase", "robot": ["a"]}', "robot"),
        ('{"task": "erase"', "body"),
        ("[1, 2]", "body"),
        ('"erase"', "body"),
        ("", "body"),
        ('{"task": "er\\u0000ase"}', "task"),
    ],
)
def test_malformed_bodies_are_4xx_never_500(stack, raw, field):
    """NaN, infinity and numbers JSON allows but the task cannot carry are clear 422s (they were 500s)."""
    client, robot, _, _ = stack
    r = client.post("/v1/tasks", content=raw.encode(), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])
    assert not robot.commands


def test_oversized_body_is_413(stack):
    client, robot, _, _ = stack
    r = client.post(
        "/v1/tasks", content=b'{"task": "' + b"x" * 100_000 + b'"}', headers={"content-type": "application/json"}
    )
    assert r.status_code == 413
    assert not robot.commands


def test_bad_task_name_and_unknown_task_id(stack):
    client, _, _, _ = stack
    r = client.post("/v1/tasks", json={"task": "a/b"})
    assert r.status_code == 422 and "task" in r.json()["detail"]
    r = client.get("/v1/tasks/nope")
    assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_unknown_task_is_refused_with_the_scenes_list(stack):
    client, robot, _, _ = stack
    r = client.post("/v1/tasks", json={"task": "juggle", "instruction": "x"})
    assert r.status_code == 422
    assert "juggle" in r.json()["detail"] and "cup_dispense, erase, pick_place, pivot" in r.json()["detail"]
    assert not robot.commands


def test_unknown_robots_are_404_with_the_list_and_leave_no_link(stack):
    client, robot, _, gateway = stack
    links = len(gateway.robots)
    for i in range(20):
        r = client.post("/v1/tasks", json={"task": "erase", "robot": f"ghost{i}"})
        assert r.status_code == 404 and "serves fr3" in r.json()["detail"], r.text
    assert client.get("/v1/robots/ur5/state").status_code == 404
    assert client.get("/v1/robots/ur5/telemetry").status_code == 404
    assert len(gateway.robots) == links and not robot.commands
    assert list(client.get("/v1/robots").json()["robots"]) == ["fr3"]


def test_a_robot_with_a_live_controller_is_served(stack):
    client, _, _, gateway = stack
    with session_scope() as peer:
        ur5 = Robot(peer, keys=Keys.for_robot("ur5"))
        assert wait_until(lambda: "ur5" in client.get("/v1/robots").json()["robots"], 10)
        r = client.post("/v1/tasks", json={"task": "erase", "robot": "ur5"})
        assert r.status_code == 202, r.text
        assert wait_until(lambda: client.get(f"/v1/tasks/{r.json()['task_id']}").json()["state"] == "running", 10)
        ur5.close()
    # Its controller gone, the robot is no longer served (and its task failed, saying why).
    assert wait_until(lambda: "ur5" not in client.get("/v1/robots").json()["robots"], 10)
    info = client.get(f"/v1/tasks/{r.json()['task_id']}").json()
    assert info["state"] == "failed" and "went away" in info["reason"]


def test_no_live_controller_is_503(gateway_factory):
    with session_scope() as gw_session, session_scope() as peer:
        robot = Robot(peer, services=("policy",))
        gateway, client = gateway_factory(gw_session)
        assert wait_until(lambda: "policy" in gateway.services_alive("fr3"), 10)
        r = client.post("/v1/tasks", json={"task": "erase"})
        assert r.status_code == 503 and "no live controller" in r.json()["detail"], r.text
        assert not robot.commands and not client.get("/v1/tasks").json()
        robot.close()


def test_unacknowledged_start_fails_with_the_reason(stack):
    """A controller alive that never takes the start (it restarts and misses it): the task fails
    within the ack timeout saying so, a stop naming it goes out, and the robot is free again."""
    client, robot, _, _ = stack
    robot.ack = False
    t0 = time.monotonic()
    task = client.post("/v1/tasks", json={"task": "erase"}).json()
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "failed", 10)
    assert time.monotonic() - t0 < 2.5  # ack timeout 1 s here
    reason = client.get(url).json()["reason"]
    assert "not acknowledged" in reason and "controller" in reason and "policy" in reason, reason
    assert wait_until(lambda: any(c.command == "stop" and c.task_id == task["task_id"] for c in robot.commands), 5)
    # Only the scene acknowledging is not enough: the policy must take it too.
    second = client.post("/v1/tasks", json={"task": "erase"}).json()
    robot.acknowledge(robot.commands[-1], sources=("sim",))
    url = f"/v1/tasks/{second['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "failed", 10)
    assert "the policy did not take" in client.get(url).json()["reason"]
    robot.ack = True
    third = client.post("/v1/tasks", json={"task": "erase"}).json()
    assert wait_until(lambda: client.get(f"/v1/tasks/{third['task_id']}").json()["state"] == "running", 10)


def test_refusals_by_the_controller_or_the_policy_fail_the_task(stack):
    client, robot, _, _ = stack
    robot.ack = False
    task = client.post("/v1/tasks", json={"task": "pivot"}).json()
    robot.report(task["task_id"], "failed", source="controller", task="pivot", reason="unknown task 'pivot'")
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "failed", 10)
    assert client.get(url).json()["reason"] == "unknown task 'pivot'"


def test_a_service_going_away_fails_the_task(stack):
    client, robot, _, _ = stack
    task = client.post("/v1/tasks", json={"task": "erase"}).json()
    url = f"/v1/tasks/{task['task_id']}"
    assert wait_until(lambda: client.get(url).json()["state"] == "running", 10)
    robot.kill("policy")
    assert wait_until(lambda: client.get(url).json()["state"] == "failed", 10)
    assert client.get(url).json()["reason"] == "policy service went away during the task"
    assert client.post("/v1/tasks", json={"task": "erase"}).status_code == 503


def test_post_rate_limit_per_token(gateway_factory):
    with session_scope() as gw_session, session_scope() as peer:
        robot = Robot(peer)
        gateway, client = gateway_factory(gw_session, post_rate_per_s=1.0, post_burst=3)
        codes = [client.post("/v1/tasks", json={"task": "juggle"}).status_code for _ in range(5)]
        assert codes[:3] == [422, 422, 422] and codes[3:] == [429, 429], codes
        r = client.post("/v1/tasks", json={"task": "erase"})
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1 and "per token" in r.json()["detail"]
        # An unauthenticated flood is refused (401) and does not use up the token's budget.
        time.sleep(1.1)
        for _ in range(10):
            assert (
                client.post("/v1/tasks", json={"task": "erase"}, headers={"Authorization": "Bearer x"}).status_code
                == 401
            )
        assert client.get("/v1/tasks").status_code == 200  # reads are not limited
        assert client.post("/v1/tasks", json={"task": "erase"}).status_code == 202
        robot.close()


def test_task_table_is_bounded_and_keeps_the_running_task(gateway_factory):
    with session_scope() as gw_session, session_scope() as peer:
        robot = Robot(peer)
        gateway, client = gateway_factory(gw_session, max_tasks=5, post_burst=100)
        ids = []
        for _ in range(8):
            t = client.post("/v1/tasks", json={"task": "erase"}).json()
            ids.append(t["task_id"])
            if len(ids) < 8:
                assert client.post(f"/v1/tasks/{t['task_id']}/stop").status_code == 200
        listed = [t["task_id"] for t in client.get("/v1/tasks").json()]
        assert len(listed) == 5 and listed == ids[-5:]
        # Finished tasks go first: fill the table with one running task at its start.
        for _ in range(5):
            client.post(f"/v1/tasks/{ids[-1]}/stop")
            ids.append(client.post("/v1/tasks", json={"task": "erase"}).json()["task_id"])
        assert client.get(f"/v1/tasks/{ids[-1]}").status_code == 200
        assert len(client.get("/v1/tasks").json()) == 5
        robot.close()


def test_gateway_restarted_mid_task_adopts_it(gateway_factory):
    """A task that runs while the gateway restarts is adopted: the robot reads busy, it can be stopped."""
    with session_scope() as gw_session, session_scope() as peer:
        robot = Robot(peer)
        gateway, client = gateway_factory(gw_session)
        robot.report("earlier-task", "running", task="erase", elapsed_s=2.0)
        assert wait_until(lambda: client.get("/v1/tasks/earlier-task").status_code == 200, 10)
        info = client.get("/v1/tasks/earlier-task").json()
        assert info["state"] == "running" and "adopted" in info["reason"]
        assert client.post("/v1/tasks", json={"task": "erase"}).status_code == 409
        assert client.post("/v1/tasks/earlier-task/stop").json()["state"] == "stopped"
        assert client.post("/v1/tasks", json={"task": "erase"}).status_code == 202
        robot.close()


def test_camera_frames_as_png(stack):
    client, _, _, _ = stack
    with session_scope() as peer:
        pub = MessagePublisher(peer, KEYS.camera("front"), first_put_wait_s=0)
        img = np.zeros((4, 6, 3), np.uint8)
        img[1, 2] = (255, 10, 20)
        assert client.get("/v1/robots/fr3/cameras/front.png").status_code == 404  # subscribes from now on

        def frame():
            pub.put(CameraFrame(stamp_ns=time.time_ns(), name="front", width=6, height=4, data=img))
            return client.get("/v1/robots/fr3/cameras/front.png")

        assert wait_until(lambda: frame().status_code == 200, 10)
        r = frame()
        assert r.headers["content-type"] == "image/png" and r.content[:8] == b"\x89PNG\r\n\x1a\n"
        i = r.content.index(b"IDAT")
        (n,) = struct.unpack(">I", r.content[i - 4 : i])
        raw = zlib.decompress(r.content[i + 4 : i + 4 + n])  # rows of a filter byte + 6 pixels
        assert len(raw) == 4 * (1 + 18) and raw[19 + 1 + 6 : 19 + 1 + 9] == bytes((255, 10, 20))
        pub.close()


def test_no_token_is_401(stack):
    client, robot, _, _ = stack
    for headers in ({"Authorization": ""}, {"Authorization": "Bearer wrong"}):
        r = client.post("/v1/tasks", json={"task": "erase"}, headers=headers)
        assert r.status_code == 401
        assert client.get("/v1/health", headers=headers).status_code == 401
        assert client.get("/v1/robots", headers=headers).status_code == 401
    assert not robot.commands
    # The console page itself is public (it asks for the token).
    page = client.get("/", headers={"Authorization": ""})
    assert page.status_code == 200 and "CompVLA operator console" in page.text
    assert client.get("/console.js", headers={"Authorization": ""}).status_code == 200


def _http(port, method, path, body=None, headers=AUTH, timeout=5):
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}",
        method=method,
        data=body if isinstance(body, bytes) else json.dumps(body).encode() if body is not None else None,
        headers={"content-type": "application/json", **headers},
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_gateway_service_over_http(procs, tmp_path):
    port = free_port()
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    gw = procs.start(script("compvla-gateway"), "--http-port", str(port), "--token-file", str(token_file))

    def health():
        try:
            code, body = _http(port, "GET", "/v1/health")
        except OSError:
            return None
        return json.loads(body) if code == 200 else None

    assert wait_until(lambda: (h := health()) is not None and "gateway" in h["services"], 30)
    assert health()["services"]["gateway"]["state"] == "ok"
    with session_scope() as peer:
        robot = Robot(peer)
        assert wait_until(lambda: _http(port, "POST", "/v1/tasks", {"task": "pivot"})[0] == 202, 10)
        robot.close()
    assert _http(port, "GET", "/v1/health", headers={})[0] == 401
    gw.send_signal(signal.SIGTERM)
    _, stderr = gw.communicate(timeout=20)
    assert gw.returncode == 0, stderr


def _threads_and_rss(pid):
    fields = dict(line.split(":", 1) for line in open(f"/proc/{pid}/status"))
    return int(fields["Threads"]), int(fields["VmRSS"].split()[0]) * 1024


def test_burst_of_mixed_requests_leaves_threads_and_memory_flat(procs, tmp_path):
    """1000 requests, good and bad (unknown robots, NaN, bad JSON, wrong token, unknown tasks,
    starts and stops, state and telemetry reads) against the real gateway process: its thread
    count and memory stay flat (a new robot name used to cost a link with its threads)."""
    port = free_port()
    gw = procs.python(
        "-m",
        "services.gateway.cli",
        "--http-port",
        str(port),
        "--post-burst",
        "100000",
        env={"COMPVLA_GATEWAY_TOKEN": TOKEN},
    )
    assert wait_until(lambda: _up(port), 30), gw.stderr.read() if gw.poll() is not None else ""
    with session_scope() as peer:
        robot = Robot(peer)
        mixed = [
            ("POST", "/v1/tasks", {"task": "erase", "robot": "ghost-{i}"}),
            ("POST", "/v1/tasks", b'{"task": "erase", "max_duration_s": NaN}'),
            ("POST", "/v1/tasks", b'{"task": '),
            ("POST", "/v1/tasks", {"task": "juggle"}),
            ("GET", "/v1/robots/ghost-{i}/state", None),
            ("GET", "/v1/robots/fr3/telemetry", None),
            ("GET", "/v1/tasks/nope-{i}", None),
            ("POST", "/v1/tasks", {"task": "erase"}),
            ("POST", "/v1/tasks/{last}/stop", None),
            ("GET", "/v1/tasks", None),
        ]

        def burst(n, offset):
            last = "none"
            for i in range(offset, offset + n):
                method, path, body = mixed[i % len(mixed)]
                if isinstance(body, dict):
                    body = {k: v.format(i=i) for k, v in body.items()}
                headers = AUTH if i % 17 else {"Authorization": "Bearer wrong"}
                code, out = _http(port, method, path.format(i=i, last=last), body, headers=headers)
                assert code < 500, (method, path, body, code, out)
                if path == "/v1/tasks" and body == {"task": "erase"} and code == 202:
                    last = json.loads(out)["task_id"]

        burst(200, 0)  # warm: the server's thread pool, zenoh's buffers, the first caches
        time.sleep(0.5)
        threads0, rss0 = _threads_and_rss(gw.pid)
        burst(1000, 200)
        time.sleep(0.5)
        threads1, rss1 = _threads_and_rss(gw.pid)
        mb0, mb1 = rss0 / 1e6, rss1 / 1e6
        print(f"gateway after 1000 requests: threads {threads0} -> {threads1}, rss {mb0:.1f} -> {mb1:.1f} MB")
        assert threads1 <= threads0 + 2, (threads0, threads1)
        assert rss1 - rss0 < 8e6, (rss0, rss1)
        robot.close()


def _up(port):
    try:
        return _http(port, "GET", "/v1/tasks")[0] == 200
    except OSError:
        return False


def test_gateway_refuses_to_start_without_a_token(procs):
    p = procs.start(script("compvla-gateway"), "--http-port", str(free_port()))
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "no bearer token" in err


def test_a_controller_without_a_scene_acknowledges_with_task_acknowledger(stack):
    """The real FR3 has no scene to reset: `TaskAcknowledger` (the controller's) takes the start."""
    from services.controller.service import TaskAcknowledger

    client, robot, _, _ = stack
    robot.ack = False
    with session_scope() as controller_session:
        ack = TaskAcknowledger(controller_session, KEYS)
        time.sleep(0.5)
        task = client.post("/v1/tasks", json={"task": "erase"}).json()
        assert wait_until(lambda: robot.commands, 5)
        robot.acknowledge(robot.commands[-1], sources=("policy",))
        url = f"/v1/tasks/{task['task_id']}"
        assert wait_until(lambda: client.get(url).json()["state"] == "running", 5)
        assert "controller" in client.get(url).json()["acknowledged_by"]
        time.sleep(1.5)  # past the acknowledgement timeout: still running
        assert client.get(url).json()["state"] == "running"
        assert client.post(f"{url}/stop").json()["state"] == "stopped"
        ack.close()


def test_no_body_or_path_makes_a_500(stack):
    """Property: whatever JSON (or near-JSON) a client sends, and whatever ids and names it puts in
    a path, the answer is never a 5xx (the robot here is alive: bodies that validate start tasks)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    client, _, _, gateway = stack
    gateway.post_burst = 10**9
    gateway._buckets.clear()
    scalars = st.one_of(
        st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=80)
    )
    values = st.one_of(
        scalars, st.lists(scalars, max_size=3), st.dictionaries(st.text(max_size=5), scalars, max_size=2)
    )
    bodies = st.dictionaries(
        st.sampled_from(["task", "instruction", "robot", "max_duration_s", "seed", "other"]), values, max_size=5
    )

    @settings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck))
    @given(body=bodies, cut=st.integers(0, 200), name=st.text(max_size=40))
    def check(body, cut, name):
        raw = json.dumps(body)  # NaN and Infinity as Python's json writes them, which JSON parsers accept
        for payload in (raw, raw[:cut]):
            r = client.post("/v1/tasks", content=payload, headers={"content-type": "application/json"})
            assert r.status_code < 500, (payload, r.status_code, r.text)
            if r.status_code == 202:
                client.post(f"/v1/tasks/{r.json()['task_id']}/stop")
        quoted = urllib.request.quote(name, safe="")
        for path in (f"/v1/tasks/{quoted}", f"/v1/robots/{quoted}/state", f"/v1/robots/fr3/cameras/{quoted}.png"):
            r = client.get(path)
            assert r.status_code < 500, (path, r.status_code, r.text)

    check()
