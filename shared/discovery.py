"""Who is alive: services by their liveliness tokens, with their health answers."""

from __future__ import annotations

import time
from collections.abc import Iterator

import zenoh

from shared.codec import CodecError, decode
from shared.keys import Keys
from shared.messages import ServiceHealth


def wait_connected(session: zenoh.Session, timeout_s: float = 2.0, settle_s: float = 0.3) -> bool:
    """Wait until the session has a peer or router and its peer set has settled.

    A query sent before that reaches nobody; and since peers learn of each other by gossip
    from the first one they meet, the others arrive a little later: wait until no new one has
    appeared for `settle_s` (at most `timeout_s` in all).
    """
    deadline = time.monotonic() + timeout_s
    seen, stable_since = 0, None
    while time.monotonic() < deadline:
        info = session.info
        n = len(list(info.peers_zid())) + len(list(info.routers_zid()))
        now = time.monotonic()
        if n != seen:
            seen, stable_since = n, now
        elif n and now - stable_since >= settle_s:
            return True
        time.sleep(0.02)
    return seen > 0


def health_answers(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> Iterator[ServiceHealth]:
    """Every service's health answer under the prefix; an answer that is an error or does not
    decode is passed over (one bad peer must not hide the others)."""
    for reply in session.get(keys.key("health", "*"), timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            health = decode(reply.ok.payload.to_bytes(), ServiceHealth)
        except CodecError:
            continue
        yield health


def live_services(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> dict[str, dict]:
    """Services with a liveliness token under the prefix, with their health answer if any."""
    services: dict[str, dict] = {}
    for reply in session.liveliness().get(keys.key("alive", "*"), timeout=timeout_s):
        if reply.ok is not None:
            services[str(reply.ok.key_expr).rsplit("/", 1)[-1]] = {"state": "unknown"}
    if services:
        for h in health_answers(session, keys, timeout_s):
            if h.service in services:
                services[h.service] = {
                    "state": h.state,
                    "host": h.host,
                    "pid": h.pid,
                    "uptime_s": round(h.uptime_s, 1),
                    **h.detail,
                }
    return services
