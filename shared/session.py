"""Zenoh session factory: from a config file, the environment or command-line flags.

The embedded default is a peer on loopback with multicast scouting off. Peers meet on one
rendezvous port (default 7447): each tries to listen on it, also listens on an ephemeral
port, and connects to it. Whoever holds the port introduces the others (gossip), who then
connect directly; if it exits, the next peer to start takes the port over. Across hosts use
client mode behind routers (`compvla-router`, deploy/), since peers do not relay.

Precedence: explicit arguments > environment > config file > defaults.
Environment: COMPVLA_ZENOH_CONFIG (json5 file), COMPVLA_ZENOH_MODE (peer|client|router),
COMPVLA_ZENOH_CONNECT / COMPVLA_ZENOH_LISTEN (comma-separated endpoints),
COMPVLA_ZENOH_PORT (loopback rendezvous port), COMPVLA_ROBOT, COMPVLA_PREFIX,
COMPVLA_ZENOH_USER + COMPVLA_ZENOH_PASSWORD_FILE (log in to a router with user/password
authentication: the file holds the password, so that no secret sits in a config file or the
environment; see deploy/README.md).
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import json
import logging
import os
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import zenoh

from shared.keys import DEFAULT_ROBOT, Keys
from shared.logs import add_logging_arguments

log = logging.getLogger("compvla.zenoh")
DEFAULT_PORT = 7447
MODES = ("peer", "client", "router")


class ConfigError(ValueError):
    """A zenoh setting that cannot work (bad mode, missing file, malformed endpoint)."""


@dataclass(frozen=True)
class ZenohSettings:
    mode: str | None = None  # None: the config file's mode, else peer
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    port: int = DEFAULT_PORT
    robot: str = DEFAULT_ROBOT
    prefix: str | None = None
    multicast: bool = False
    extra: Mapping[str, object] = field(default_factory=dict)  # json5 path -> value overrides
    user: str | None = None  # transport/auth/usrpwd/user
    password_file: str | None = None  # its password: the file's content without the final newline

    @property
    def keys(self) -> Keys:
        return Keys(self.prefix) if self.prefix else Keys.for_robot(self.robot)

    def loopback_defaults(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(connect, listen) used when neither a file nor the caller names endpoints."""
        rendezvous = f"tcp/127.0.0.1:{self.port}"
        mode = self.mode or "peer"
        if mode == "peer":
            return (rendezvous,), (rendezvous, "tcp/127.0.0.1:0")
        if mode == "client":
            return (rendezvous,), ()
        return (), (rendezvous,)

    def to_config(self) -> zenoh.Config:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r} is not one of {MODES}")
        if self.config_file:
            path = Path(self.config_file)
            if not path.is_file():
                raise ConfigError(f"zenoh config file {path} does not exist")
            try:
                conf = zenoh.Config.from_file(str(path))
            except Exception as exc:
                raise ConfigError(f"zenoh config file {path}: {exc}") from None
        else:
            conf = zenoh.Config()
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        default_connect, default_listen = self.loopback_defaults()
        connect = self.connect or (() if self.config_file else default_connect)
        listen = self.listen or (() if self.config_file else default_listen)
        credentials = self.credentials()
        try:
            if self.mode or not self.config_file:
                conf.insert_json5("mode", json.dumps(self.mode or "peer"))
            if connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
                # Keep retrying: a service may start before the peer or router it connects to.
                conf.insert_json5("connect/exit_on_failure", "false")
                conf.insert_json5("connect/timeout_ms", "-1")
            if listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
                # The rendezvous port may be taken by another peer: that is the normal case.
                conf.insert_json5("listen/exit_on_failure", json.dumps(self.mode == "router"))
            for path, value in credentials.items():
                conf.insert_json5(path, json.dumps(value))
            for path, value in self.extra.items():
                conf.insert_json5(path, json.dumps(value))
        except Exception as exc:
            raise ConfigError(f"invalid zenoh setting: {exc}") from None
        return conf

    def credentials(self) -> dict[str, str]:
        """The usrpwd settings for `user` and `password_file` (none if neither is set)."""
        if not self.user and not self.password_file:
            return {}
        if not (self.user and self.password_file):
            raise ConfigError("COMPVLA_ZENOH_USER and COMPVLA_ZENOH_PASSWORD_FILE go together: set both or neither")
        try:
            password = Path(self.password_file).read_text().rstrip("\r\n")
        except OSError as exc:
            raise ConfigError(f"zenoh password file {self.password_file}: {exc.strerror or exc}") from None
        if not password:
            raise ConfigError(f"zenoh password file {self.password_file} is empty")
        return {"transport/auth/usrpwd/user": self.user, "transport/auth/usrpwd/password": password}


def _split(value: str | None) -> tuple[str, ...]:
    return tuple(v.strip() for v in (value or "").split(",") if v.strip())


def settings_from_env(env: Mapping[str, str] | None = None, **overrides) -> ZenohSettings:
    """Settings from COMPVLA_* variables, then non-None keyword overrides on top."""
    env = os.environ if env is None else env
    try:
        port = int(env.get("COMPVLA_ZENOH_PORT", DEFAULT_PORT))
    except ValueError:
        raise ConfigError(f"COMPVLA_ZENOH_PORT must be an integer, got {env['COMPVLA_ZENOH_PORT']!r}") from None
    base = ZenohSettings(
        mode=env.get("COMPVLA_ZENOH_MODE") or None,
        connect=_split(env.get("COMPVLA_ZENOH_CONNECT")),
        listen=_split(env.get("COMPVLA_ZENOH_LISTEN")),
        config_file=env.get("COMPVLA_ZENOH_CONFIG") or None,
        port=port,
        robot=env.get("COMPVLA_ROBOT", DEFAULT_ROBOT),
        prefix=env.get("COMPVLA_PREFIX") or None,
        user=env.get("COMPVLA_ZENOH_USER") or None,
        password_file=env.get("COMPVLA_ZENOH_PASSWORD_FILE") or None,
    )
    return replace(base, **{k: v for k, v in overrides.items() if v not in (None, ())})


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh", "defaults come from COMPVLA_* environment variables")
    g.add_argument("--zenoh-config", metavar="FILE", help="zenoh json5 config file (deploy/zenoh/*.json5)")
    g.add_argument("--mode", choices=MODES, help="zenoh mode (default: peer on loopback)")
    g.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/10.0.0.2:7447"
    )
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    g.add_argument("--port", type=int, help=f"loopback rendezvous port (default {DEFAULT_PORT})")
    g.add_argument("--robot", help=f"robot name in the key prefix compvla/<robot> (default {DEFAULT_ROBOT})")
    g.add_argument("--prefix", help="whole key prefix, overrides --robot")


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every zenoh service takes: its session (defaults from COMPVLA_*) and its log format."""
    add_zenoh_arguments(parser)
    add_logging_arguments(parser)


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    return settings_from_env(
        config_file=args.zenoh_config,
        mode=args.mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        port=args.port,
        robot=args.robot,
        prefix=args.prefix,
    )


_open_sessions: set[zenoh.Session] = set()
_open_lock = threading.Lock()


def _close_all_at_exit() -> None:
    # A session left open with a callback subscriber hangs the interpreter at exit.
    with _open_lock:
        sessions = list(_open_sessions)
        _open_sessions.clear()
    for s in sessions:
        with contextlib.suppress(Exception):
            s.close()


atexit.register(_close_all_at_exit)


CONNECT_SLICE_MS = 1000


def _json(conf: zenoh.Config, key: str):
    try:
        return json.loads(conf.get_json(key))
    except Exception:
        return None


def open_session(settings: ZenohSettings | None = None, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session; it is also closed at interpreter exit if the caller forgets to.

    With `stop`, a client that waits for its router without a time limit (connect/timeout_ms
    -1) waits in slices of CONNECT_SLICE_MS and gives up when `stop` is set: zenoh.open blocks
    the main thread, where Python runs signal handlers, so an endless open would make the
    service deaf to SIGINT/SIGTERM."""
    settings = settings or settings_from_env()
    conf = settings.to_config()
    sliced = stop is not None and _json(conf, "mode") == "client" and _json(conf, "connect/timeout_ms") in (-1, None)
    if sliced:
        conf.insert_json5("connect/timeout_ms", str(CONNECT_SLICE_MS))
    warned = False
    while True:
        try:
            session = zenoh.open(conf)
            break
        except Exception as exc:
            if sliced and "Unable to connect" in str(exc):
                if stop.is_set():
                    raise ConfigError("stopped while waiting for the zenoh router") from None
                if not warned:
                    endpoints = _json(conf, "connect/endpoints")
                    log.warning("waiting for the zenoh router", extra={"endpoints": str(endpoints)})
                    warned = True
                continue
            raise ConfigError(f"cannot open zenoh session ({settings.mode or 'peer'}): {exc}") from None
    with _open_lock:
        _open_sessions.add(session)
    return session


def close_session(session: zenoh.Session) -> None:
    with _open_lock:
        _open_sessions.discard(session)
    with contextlib.suppress(Exception):
        session.close()


@contextlib.contextmanager
def session_scope(settings: ZenohSettings | None = None) -> Iterator[zenoh.Session]:
    """`with session_scope() as s:` closes the session however the block ends."""
    session = open_session(settings)
    try:
        yield session
    finally:
        close_session(session)
