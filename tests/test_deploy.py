"""The multi-host layout of deploy/: `compvla-router` with user/password (or mTLS) and access control,
every service a separate client process behind it, connected only through the router.

Credentials are made per run in temporary directories (deploy/zenoh/make-passwords.sh,
deploy/tls/make-certs.sh); the router runs the committed configs with only their secret paths
pointed there.
"""

import configparser
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from compvla_test_support import ROOT, free_port, script, wait_until

from shared.codec import decode
from shared.discovery import live_services, wait_connected
from shared.keys import Keys
from shared.messages import RobotState
from shared.session import ConfigError, ZenohSettings, session_scope

DEPLOY = ROOT / "deploy"
ROUTER_SECURE = DEPLOY / "zenoh" / "router-secure.json5"
ROUTER_MTLS = DEPLOY / "zenoh" / "router-mtls.json5"
CLIENT_EDGE = DEPLOY / "zenoh" / "client-edge.json5"
MAKE_PASSWORDS = DEPLOY / "zenoh" / "make-passwords.sh"
MAKE_CERTS = DEPLOY / "tls" / "make-certs.sh"
ROLE_CLIENT = str(ROOT / "tests" / "helpers" / "role_client.py")
DICTIONARY = "/etc/compvla/zenoh/users.txt"  # the path router-secure.json5 names
TLS_DIR = "/etc/compvla/tls"  # the directory router-mtls.json5 and client-mtls.json5 name
IDENTITIES = ("controller", "sim", "policy", "gateway", "recorder", "teleop", "monitor")
SERVICES = ("router", "controller", "sim", "policy", "gateway", "recorder")
KEYS = Keys.for_robot()


def acl_section(path: Path) -> str:
    text = path.read_text()
    return text[text.index("// --- ACL-BEGIN") : text.index("// --- ACL-END")]


def access_control(path: Path) -> dict:
    return json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))


def base_env() -> dict[str, str]:
    """Like conftest's zenoh_env, for processes that outlive one test."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPVLA_")}
    env.update(COMPVLA_ZENOH_PORT=str(free_port()), PYTHONUNBUFFERED="1")
    return env


def wait_listening(proc: subprocess.Popen, port: int, timeout: float = 30.0) -> None:
    def up() -> bool:
        assert proc.poll() is None, proc.communicate()[1]
        with socket.socket() as s:
            s.settimeout(0.5)
            return s.connect_ex(("127.0.0.1", port)) == 0

    assert wait_until(up, timeout, 0.05), "the router does not listen"


def stop(proc: subprocess.Popen) -> tuple[int | None, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


@dataclass
class Router:
    proc: subprocess.Popen
    endpoint: str
    secrets: Path

    def client_env(self, role: str) -> dict[str, str]:
        """A service's environment on the edge host: client-edge.json5, its identity, the test's port."""
        return {
            "COMPVLA_ZENOH_CONFIG": str(CLIENT_EDGE),
            "COMPVLA_ZENOH_CONNECT": self.endpoint,
            "COMPVLA_ZENOH_USER": role,
            "COMPVLA_ZENOH_PASSWORD_FILE": str(self.secrets / f"{role}.password"),
        }

    def settings(self, role: str | None, password_file: Path | None = None, timeout_ms: int = 20000):
        """An in-process client that gives up after timeout_ms instead of retrying for ever."""
        return ZenohSettings(
            mode="client",
            connect=(self.endpoint,),
            config_file=str(CLIENT_EDGE),
            user=role,
            password_file=str(password_file or self.secrets / f"{role}.password") if role else None,
            extra={"connect/timeout_ms": timeout_ms, "connect/exit_on_failure": True},
        )


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    """compvla-router with router-secure.json5 (user/password + ACL) on a free loopback port."""
    d = tmp_path_factory.mktemp("secure-router")
    made = subprocess.run(["bash", str(MAKE_PASSWORDS), str(d / "secrets")], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    text = ROUTER_SECURE.read_text()
    assert DICTIONARY in text
    config = d / "router.json5"
    config.write_text(text.replace(DICTIONARY, str(d / "secrets" / "users.txt")))
    port = free_port()
    proc = subprocess.Popen(
        [script("compvla-router"), "--config", str(config), "--listen", f"tcp/127.0.0.1:{port}"],
        env=base_env(),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_listening(proc, port)
        yield Router(proc, f"tcp/127.0.0.1:{port}", d / "secrets")
    finally:
        rc, err = stop(proc)
    assert rc == 0, err


def collect(session: zenoh.Session, got: list[str]):
    """Every sample under the prefix, as its payload text (role_client payloads: role:key:i)."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            got.append(sample.payload.to_bytes().decode())
        except UnicodeDecodeError:
            got.append(f"binary:{KEYS.relative(str(sample.key_expr))}")

    return session.declare_subscriber(KEYS.everything, on_sample)


def put_as(procs, role: str, env: dict[str, str], n: int, *keys: str):
    """role_client.py putting n rounds on keys, its payloads labelled with the identity it logs in as."""
    return procs.python(ROLE_CLIENT, "--label", role, "--count", str(n), "--rate", "25", *keys, env=env)


def expect(role: str, key: str, n: int) -> set[str]:
    return {f"{role}:{key}:{i}" for i in range(n)}


def finish(clients: dict[str, subprocess.Popen]) -> None:
    for role, p in clients.items():
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, f"{role}: {out}{err}"


# --- the files ---------------------------------------------------------------------------------


def test_deploy_files_agree():
    secure, mtls = access_control(ROUTER_SECURE), access_control(ROUTER_MTLS)
    assert acl_section(ROUTER_SECURE) == acl_section(ROUTER_MTLS)  # one ACL, two ways to log in
    assert secure == mtls and secure["enabled"] and secure["default_permission"] == "deny"
    rules = {r["id"] for r in secure["rules"]}
    subjects = {s["id"]: s for s in secure["subjects"]}
    for policy in secure["policies"]:
        assert set(policy["rules"]) <= rules and set(policy["subjects"]) <= set(subjects), policy["id"]
    # Every identity is known by its user name and by its certificate's common name.
    assert {n for s in subjects.values() for n in s["usernames"] or []} == set(IDENTITIES)
    assert {n for s in subjects.values() for n in s["cert_common_names"] or []} == set(IDENTITIES)
    # The scripts make credentials for exactly these identities.
    for path, var in ((MAKE_PASSWORDS, "COMPVLA_ZENOH_ROLES"), (MAKE_CERTS, "COMPVLA_TLS_ROLES")):
        roles = re.search(r"\$\{" + var + r":-([^}]*)\}", path.read_text()).group(1).split()
        assert tuple(roles) == IDENTITIES, path
    assert [line.split(":")[0] for line in (DEPLOY / "zenoh" / "users.example.txt").read_text().split()] == list(
        IDENTITIES
    )
    assert DICTIONARY in ROUTER_SECURE.read_text() and TLS_DIR in ROUTER_MTLS.read_text()
    assert json.loads(zenoh.Config.from_file(str(ROUTER_MTLS)).get_json("transport/link/protocols")) == ["tls"]


def test_systemd_units_and_compose_file(tmp_path):
    units = {}
    for name in SERVICES:
        path = DEPLOY / "systemd" / f"compvla-{name}.service"
        unit = configparser.ConfigParser(strict=False, interpolation=None)
        unit.optionxform = str
        unit.read(path)
        svc = unit["Service"]
        assert svc["Restart"] == "on-failure" and svc["KillSignal"] in ("SIGINT", "SIGTERM"), name
        assert svc["ExecStart"].startswith(f"/opt/compvla/.venv/bin/compvla-{name} "), name
        assert Path(script(f"compvla-{name}")).exists()
        assert f"/etc/compvla/{name}.env" in path.read_text()
        units[name] = path
    for role in SERVICES[1:]:
        env = (DEPLOY / "systemd" / "env" / f"{role}.env").read_text()
        assert f"COMPVLA_ZENOH_USER={role}\n" in env and f"/etc/compvla/secrets/{role}.password" in env
    if shutil.which("systemd-analyze"):
        # The units as systemd reads them, with the checkout where this one is.
        for path in units.values():
            (tmp_path / path.name).write_text(path.read_text().replace("/opt/compvla", str(ROOT)))
        out = subprocess.run(
            ["systemd-analyze", "verify", *sorted(str(p) for p in tmp_path.glob("*.service"))],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0 and not out.stderr.strip(), out.stderr
    yaml = pytest.importorskip("yaml")
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    assert set(compose["services"]) == set(SERVICES)
    for name, svc in compose["services"].items():
        assert svc["command"][0] == f"compvla-{name}" and svc["stop_signal"] in ("SIGINT", "SIGTERM")
        if name == "router":
            assert "router-secure.json5" in " ".join(svc["command"])
            continue
        env = svc["environment"]
        assert env["COMPVLA_ZENOH_USER"] == name
        secret = env["COMPVLA_ZENOH_PASSWORD_FILE"].removeprefix("/run/secrets/")
        assert secret in svc["secrets"] and compose["secrets"][secret]["file"] == f"./secrets/{name}.password"


# --- user/password + ACL -----------------------------------------------------------------------


def test_acl_lets_only_the_policy_publish_chunks_and_only_the_controller_command_the_robot(secure_router, procs):
    n = 12
    got: list[str] = []
    with session_scope(secure_router.settings("recorder")) as s:
        sub = collect(s, got)
        clients = {
            "policy": put_as(procs, "policy", secure_router.client_env("policy"), n, "policy/chunk"),
            "controller": put_as(procs, "controller", secure_router.client_env("controller"), n, "sim/command"),
            # The gateway's chunk and torque command leave it before its task command, on one link.
            "gateway": put_as(
                procs, "gateway", secure_router.client_env("gateway"), n, "policy/chunk", "sim/command", "task/command"
            ),
        }
        finish(clients)
        everything = expect("policy", "policy/chunk", n) | expect("controller", "sim/command", n)
        everything |= expect("gateway", "task/command", n)
        assert wait_until(lambda: everything <= set(got), 10), sorted(everything - set(got))
        sub.undeclare()
    # The router dropped what the gateway's identity may not publish; the same link carried its task commands.
    assert not [g for g in got if g.startswith(("gateway:policy/chunk", "gateway:sim/command"))]


def test_a_client_with_a_wrong_password_is_refused(secure_router, tmp_path):
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    refused = {
        "wrong password": secure_router.settings("gateway", password_file=wrong, timeout_ms=1500),
        "unknown user": secure_router.settings("intruder", password_file=wrong, timeout_ms=1500),
        "no credentials": secure_router.settings(None, timeout_ms=1500),
    }
    for what, settings in refused.items():
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match="Unable to connect"), session_scope(settings):
            pytest.fail(f"{what}: a session opened")
        assert time.monotonic() - t0 < 20, what
    # The same client with the right password gets in.
    with session_scope(secure_router.settings("gateway")) as s:
        assert wait_connected(s, 10) and list(s.info.routers_zid())


def test_sim_and_controller_run_behind_the_secured_router(secure_router, procs):
    # Lockstep: the sim moves only when the controller's step queries reach it through the router,
    # and every step answers with a RobotState, so its state stream proves the command path.
    sim = procs.start(
        script("compvla-sim"),
        "--task",
        "erase",
        "--cameras",
        "",
        "--clock",
        "lockstep",
        env=secure_router.client_env("sim"),
    )
    controller = procs.start(
        script("compvla-controller"),
        "--backend",
        "sim",
        "--clock",
        "lockstep",
        env=secure_router.client_env("controller"),
    )
    states: list[RobotState] = []
    with session_scope(secure_router.settings("monitor")) as s:
        sub = s.declare_subscriber(
            KEYS.robot_state, lambda smp: states.append(decode(smp.payload.to_bytes(), RobotState))
        )

        def both_ok() -> bool:
            for p in (sim, controller):
                assert p.poll() is None, p.communicate()[1]
            live = live_services(s, KEYS, timeout_s=1.0)
            return all(live.get(name, {}).get("state") == "ok" for name in ("sim", "controller"))

        assert wait_until(both_ok, 60, 0.2)
        assert wait_until(lambda: len(states) >= 20, 30)
        sub.undeclare()
    for p in (controller, sim):
        rc, err = stop(p)
        assert rc == 0, err


# --- mTLS + ACL --------------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_mtls_router_takes_the_identity_from_the_certificate(procs, tmp_path):
    port = free_port()
    tls = tmp_path / "tls"
    made = subprocess.run(
        ["bash", str(MAKE_CERTS), str(tls), "127.0.0.1", "localhost"],
        env={**os.environ, "COMPVLA_TLS_PORT": str(port), "COMPVLA_TLS_ROLES": "policy gateway recorder"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    config = tmp_path / "router.json5"
    config.write_text(ROUTER_MTLS.read_text().replace(TLS_DIR, str(tls)))
    router = procs.start(script("compvla-router"), "--config", str(config), "--listen", f"tls/127.0.0.1:{port}")
    wait_listening(router, port)

    def settings(client_config: Path | None, timeout_ms: int = 20000, **extra) -> ZenohSettings:
        return ZenohSettings(
            config_file=str(client_config) if client_config else None,
            mode="client",
            connect=(f"tls/127.0.0.1:{port}",),
            extra={"connect/timeout_ms": timeout_ms, "connect/exit_on_failure": True, **extra},
        )

    n = 8
    got: list[str] = []
    with session_scope(settings(tls / "recorder.json5")) as s:
        sub = collect(s, got)
        # The identity clients made by make-certs.sh, unchanged: they name the router themselves.
        clients = {
            role: put_as(procs, role, {"COMPVLA_ZENOH_CONFIG": str(tls / f"{role}.json5")}, n, *keys)
            for role, keys in (("policy", ["policy/chunk"]), ("gateway", ["policy/chunk", "task/command"]))
        }
        for role, p in clients.items():
            out, err = p.communicate(timeout=60)
            assert p.returncode == 0, f"{role}: {out}{err}"
        everything = expect("policy", "policy/chunk", n) | expect("gateway", "task/command", n)
        assert wait_until(lambda: everything <= set(got), 10), sorted(everything - set(got))
        sub.undeclare()
    assert not [g for g in got if g.startswith("gateway:policy/chunk")]
    # Without a client certificate (only trusting the CA), the router refuses the link.
    no_cert = settings(None, timeout_ms=1500, **{"transport/link/tls/root_ca_certificate": str(tls / "ca.pem")})
    with pytest.raises(ConfigError, match="Unable to connect"), session_scope(no_cert):
        pytest.fail("a client without a certificate got in")
    rc, err = stop(router)
    assert rc == 0, err
