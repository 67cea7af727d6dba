"""Who is alive: services by their liveliness tokens, with their health answers."""

from __future__ import annotations

import time

import zenoh

from shared.codec import CodecError, decode
from shared.keys import Keys
from shared.messages import ServiceHealth


def wait_connected(session: zenoh.Session, timeout_s: float = 2.0) -> bool:
    """Wait until the session has a peer or router: a query sent before that reaches nobody."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        time.sleep(0.02)
    return False


def live_services(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> dict[str, dict]:
    """Services with a liveliness token under the prefix, with their health answer if any."""
    services: dict[str, dict] = {}
    for reply in session.liveliness().get(keys.key("alive", "*"), timeout=timeout_s):
        if reply.ok is not None:
            services[str(reply.ok.key_expr).rsplit("/", 1)[-1]] = {"state": "unknown"}
    if services:
        for reply in session.get(keys.key("health", "*"), timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                h = decode(reply.ok.payload.to_bytes(), ServiceHealth)
            except CodecError:
                continue
            if h.service in services:
                services[h.service] = {
                    "state": h.state,
                    "host": h.host,
                    "pid": h.pid,
                    "uptime_s": round(h.uptime_s, 1),
                    **h.detail,
                }
    return services
