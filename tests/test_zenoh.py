"""Zenoh plumbing between real processes on loopback: pub/sub, query, liveliness, shutdown, router."""

import signal
import threading
import time

import numpy as np
import pytest
import zenoh
from compvla_test_support import PUBLISHER, ROOT, free_port, script, wait_until

from shared.codec import decode, encode
from shared.keys import Keys
from shared.messages import CameraFrame, RobotState, ServiceHealth, TaskStatus
from shared.pubsub import MessagePublisher, OnChange, WorkerSubscriber, subscribe, task_summary, undeclare
from shared.session import ConfigError, ZenohSettings, session_scope, settings_from_env


def test_pubsub_between_processes_drops_bad_payloads(procs):
    got: list[RobotState] = []
    errors: list[Exception] = []
    with session_scope() as s:
        sub = subscribe(s, Keys.for_robot().robot_state, RobotState, lambda m, _: got.append(m), on_error=errors.append)
        p = procs.python(PUBLISHER, "--rate", "200", "--count", "40", "--bad-every", "10")
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert wait_until(lambda: len(got) + len(errors) >= 40, 5)
        sub.undeclare()
    # Every valid message arrived decoded and in order; every garbage one was reported, none raised.
    assert len(got) == 36 and len(errors) == 4
    assert [int(m.q[0]) for m in got] == [i for i in range(40) if i % 10 != 9]
    assert all("malformed" in str(e) for e in errors)


def test_query_liveliness_and_clean_sigterm(procs):
    p = procs.python(PUBLISHER, "--rate", "10", "--seconds", "60", "--service", "svc1")
    keys = Keys.for_robot()
    with session_scope() as s:

        def alive():
            return [str(r.ok.key_expr) for r in s.liveliness().get(keys.key("alive", "*"), timeout=0.5) if r.ok]

        assert wait_until(lambda: keys.alive("svc1") in alive(), 15)
        replies = [r.ok for r in s.get(keys.health("svc1"), timeout=2.0) if r.ok]
        health = decode(replies[0].payload.to_bytes(), ServiceHealth)
        assert health.service == "svc1" and health.state == "ok" and health.pid == p.pid
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=10)
        # A clean stop: exit code 0, promptly (no zenoh exit hang), token withdrawn.
        assert p.returncode == 0, err
        assert time.monotonic() - t0 < 5
        assert "msg=stopped" in err
        assert wait_until(lambda: keys.alive("svc1") not in alive(), 5)


def test_worker_subscriber_keeps_the_newest_heavy_samples():
    keys = Keys.for_robot()
    seen: list[int] = []
    release = threading.Event()

    def slow(frame: CameraFrame, _sample):
        release.wait(5)
        seen.append(frame.stamp_ns)

    with session_scope() as a, session_scope() as b:
        worker = WorkerSubscriber(b, keys.camera("front"), CameraFrame, slow, capacity=2)
        pub = MessagePublisher(
            a, keys.camera("front"), first_put_wait_s=10, congestion_control=zenoh.CongestionControl.BLOCK
        )
        img = np.zeros((224, 224, 3), np.uint8)
        for i in range(20):
            pub.put(CameraFrame(stamp_ns=i, name="front", width=224, height=224, data=img))
        time.sleep(0.5)
        release.set()
        assert wait_until(lambda: 19 in seen, 5)
        worker.close()
        pub.close()
    # The worker was blocked on the first frame; the ring kept only the newest ones meanwhile.
    assert len(seen) <= 4 and seen[-1] == 19
    assert worker.received == len(seen)


def test_publisher_waits_for_a_subscriber_before_its_first_put(procs):
    # The subscriber process starts after the publisher declared: the first sample still arrives.
    keys = Keys.for_robot()
    with session_scope() as s:
        pub = MessagePublisher(s, keys.task_status, first_put_wait_s=20)
        p = procs.start(script("compvla"), "topics", "echo", "task/status", "-n", "1", "--timeout", "20")
        from shared.messages import TaskStatus

        pub.put(TaskStatus(stamp_ns=1, state="running", task="erase", source="test"))
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert '"state": "running"' in out


def test_settings_from_env_and_errors(tmp_path):
    s = settings_from_env(
        {
            "COMPVLA_ZENOH_MODE": "client",
            "COMPVLA_ZENOH_CONNECT": "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447",
            "COMPVLA_ROBOT": "left",
        }
    )
    assert s.mode == "client" and s.connect == ("tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447")
    assert s.keys.robot_state == "compvla/left/robot/state"
    with pytest.raises(ConfigError, match="mode"):
        ZenohSettings(mode="bogus").to_config()
    with pytest.raises(ConfigError, match="does not exist"):
        ZenohSettings(config_file=str(tmp_path / "missing.json5")).to_config()
    with pytest.raises(ConfigError, match="COMPVLA_ZENOH_PORT"):
        settings_from_env({"COMPVLA_ZENOH_PORT": "x"})
    with pytest.raises(ValueError, match="robot name"):
        Keys.for_robot("a/b")
    assert Keys.for_robot().resolve("robot/state") == "compvla/fr3/robot/state"
    assert Keys.for_robot().resolve("compvla/fr3/robot/state") == "compvla/fr3/robot/state"


def test_deploy_configs_parse():
    for path in sorted((ROOT / "deploy" / "zenoh").glob("*.json5")):
        zenoh.Config.from_file(str(path))


def test_router_joins_two_clients(procs, tmp_path):
    port = free_port()
    router = procs.start(
        script("compvla-router"),
        "--config",
        str(ROOT / "deploy/zenoh/router.json5"),
        "--listen",
        f"tcp/127.0.0.1:{port}",
    )
    client_env = {
        "COMPVLA_ZENOH_MODE": "client",
        "COMPVLA_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}",
        "COMPVLA_ZENOH_PORT": str(free_port()),
    }  # nobody at the loopback rendezvous
    got = []
    settings = settings_from_env(client_env)
    with session_scope(settings) as s:
        sub = subscribe(s, settings.keys.robot_state, RobotState, lambda m, _: got.append(m))
        p = procs.python(PUBLISHER, "--rate", "50", "--count", "20", env=client_env)
        out, err = p.communicate(timeout=40)
        assert p.returncode == 0, err
        assert wait_until(lambda: len(got) == 20, 5)
        sub.undeclare()
        keys = settings.keys
        assert [r for r in s.liveliness().get(keys.alive("router"), timeout=2.0) if r.ok]
    router.send_signal(signal.SIGINT)
    _, err = router.communicate(timeout=10)
    assert router.returncode == 0, err


def test_encode_payload_over_session_is_bytes_exact():
    # The payload zenoh hands over is exactly what was encoded (no re-framing).
    with session_scope() as a, session_scope() as b:
        got = []
        sub = b.declare_subscriber("compvla/fr3/raw", lambda s: got.append(s.payload.to_bytes()))
        msg = RobotState(
            stamp_ns=1,
            q=np.arange(7.0),
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp_pose=[0, 0, 0, 1, 0, 0, 0],
            tcp_twist=np.zeros(6),
            wrench_tcp=np.zeros(6),
        )
        pub = MessagePublisher(a, "compvla/fr3/raw", first_put_wait_s=10)
        pub.put(msg)
        assert wait_until(lambda: got, 5)
        sub.undeclare()
    assert got[0] == encode(msg)


def test_credentials_from_env(tmp_path):
    secret = tmp_path / "policy.password"
    secret.write_text("s3cret:with:colons\n")
    env = {"COMPVLA_ZENOH_USER": "policy", "COMPVLA_ZENOH_PASSWORD_FILE": str(secret)}
    s = settings_from_env(env)
    assert (s.user, s.password_file) == ("policy", str(secret))
    conf = s.to_config()
    assert conf.get_json("transport/auth/usrpwd/user") == '"policy"'
    assert conf.get_json("transport/auth/usrpwd/password") == '"s3cret:with:colons"'  # without the newline
    # On top of a config file too; none of it without the variables.
    with_file = settings_from_env({**env, "COMPVLA_ZENOH_CONFIG": str(ROOT / "deploy/zenoh/client-edge.json5")})
    assert with_file.to_config().get_json("transport/auth/usrpwd/user") == '"policy"'
    assert settings_from_env({}).to_config().get_json("transport/auth/usrpwd/user") == "null"
    with pytest.raises(ConfigError, match="go together"):
        settings_from_env({"COMPVLA_ZENOH_USER": "policy"}).to_config()
    with pytest.raises(ConfigError, match="go together"):
        settings_from_env({"COMPVLA_ZENOH_PASSWORD_FILE": str(secret)}).to_config()
    with pytest.raises(ConfigError, match="missing.password"):
        settings_from_env({**env, "COMPVLA_ZENOH_PASSWORD_FILE": str(tmp_path / "missing.password")}).to_config()
    (tmp_path / "empty.password").write_text("\n")
    with pytest.raises(ConfigError, match="is empty"):
        settings_from_env({**env, "COMPVLA_ZENOH_PASSWORD_FILE": str(tmp_path / "empty.password")}).to_config()


def test_a_client_waiting_for_its_router_still_stops_on_sigterm(tmp_path):
    """zenoh.open blocks the main thread, where signal handlers run: a service client whose
    router is not up yet must still stop on SIGTERM (it waits for the router in slices)."""
    import subprocess

    nobody = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen(
        [script("compvla-recorder"), "record", "--out", str(tmp_path), "--mode", "client", "--connect", nobody],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        while "waiting for the zenoh router" not in line:
            line = p.stderr.readline()
            assert line, "the recorder exited before waiting for its router"
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=2 * 1.0 + 5)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 2 and "stopped while waiting for the zenoh router" in err


def test_oversized_chunk_payloads_are_refused_by_length_and_the_largest_valid_chunk_passes():
    from shared import chunks
    from shared.messages import MAX_HORIZON, MotionChunk

    T = MAX_HORIZON
    twists = np.zeros((T, 6))
    twists[:, 3] = 0.01
    largest = chunks.from_twists(
        np.eye(4),
        twists,
        0.1,
        seq=1,
        stamp_ns=1,
        obs_stamp_ns=1,
        task_id="t" * 256,
        policy="p" * 4096,
        gripper=np.zeros(T),
        stiffness=np.ones((T, 6)),
        displacement=np.zeros((T, 6)),
    )
    assert len(encode(largest)) < MotionChunk.MAX_WIRE_BYTES
    got, errors = [], []
    with session_scope() as a, session_scope() as b:
        sub = subscribe(b, "compvla/fr3/policy/chunk", MotionChunk, lambda m, _s: got.append(m), on_error=errors.append)
        pub = MessagePublisher(
            a, "compvla/fr3/policy/chunk", first_put_wait_s=10, congestion_control=zenoh.CongestionControl.BLOCK
        )
        pub.put_bytes(b"\x00" * (4 * 1024 * 1024))  # 4 MB: under the codec's general limit, not a chunk
        pub.put(largest)
        assert wait_until(lambda: got and errors, 20)
        sub.undeclare()
        pub.close()
    assert "exceeds the limit" in str(errors[0]) and got[0].T == T


def test_a_status_goes_out_on_change_and_on_its_heartbeat_and_every_handle_is_undeclared():
    keys = Keys.for_robot()
    heard: list[TaskStatus] = []
    with session_scope() as a, session_scope() as b:
        sub = subscribe(b, keys.task_status, TaskStatus, lambda m, _: heard.append(m))
        pub = MessagePublisher(a, keys.task_status, first_put_wait_s=5)
        news = OnChange(pub, task_summary, heartbeat_s=0.3)

        def status(state="running", metric=0.5, stamp=0):
            return TaskStatus(stamp_ns=stamp, task_id="t1", state=state, metric=metric)

        sent = [news.put(status(stamp=i)) for i in range(50)]  # the same news, at tick rate
        assert sent[0] and not any(sent[1:])
        assert news.put(status(metric=0.5 + 2e-5)) is False  # below the metric's resolution
        assert news.put(status(metric=0.51)) and news.put(status(state="succeeded", metric=0.51))
        assert news.put(status(state="succeeded", metric=0.51), force=True)
        time.sleep(0.35)
        assert news.put(status(state="succeeded", metric=0.51, stamp=99))  # the heartbeat
        assert wait_until(lambda: len(heard) == 5, 5), heard
        assert [m.state for m in heard] == ["running", "running", "succeeded", "succeeded", "succeeded"]
        assert heard[-1].stamp_ns == 99
        undeclare([sub], None, pub)
        with pytest.raises(zenoh.ZError):
            pub.put(status(state="failed"))
        other = MessagePublisher(a, keys.task_status, first_put_wait_s=0)
        other.put(status(state="failed"))  # the undeclared subscriber hears no more
        time.sleep(0.3)
        other.close()
        assert len(heard) == 5
