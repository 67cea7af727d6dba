"""What every service shares: a zenoh session, a liveliness token, a health queryable and a
clean stop on SIGINT/SIGTERM.

    with ServiceRuntime("sim", settings) as rt:
        ...                                 # subscriptions, publishers
        rt.set_health("ok", task="erase")   # now listed as alive (liveliness token)
        while not rt.stop_event.wait(0.1):
            ...

On leaving the block (normally, by exception or by signal) the token is withdrawn and the
session closed, so the process exits promptly instead of hanging in zenoh's threads.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
from typing import Any

import zenoh

from shared.codec import encode
from shared.messages import ServiceHealth
from shared.session import ZenohSettings, close_session, open_session


class ServiceRuntime:
    def __init__(self, name: str, settings: ZenohSettings, *, handle_signals: bool = True) -> None:
        self.name = name
        self.settings = settings
        self.keys = settings.keys
        self.log = logging.getLogger(f"compvla.{name}")
        self.stop_event = threading.Event()
        self.session: zenoh.Session | None = None
        self._handle_signals = handle_signals
        self._previous_handlers: dict[int, Any] = {}
        self._health_state = "starting"
        self._health_detail: dict[str, str | int | float | bool] = {}
        self._started = time.monotonic()
        self._token = None
        self._queryable = None

    # --- health -------------------------------------------------------------------------
    def set_health(self, state: str, **detail: str | int | float | bool) -> None:
        """Update the health answer. The first state past "starting" also declares the liveliness
        token: a service is listed as alive only once its subscriptions exist, so nothing sent to
        it after it shows up is lost."""
        self._health_state = state
        self._health_detail.update(detail)
        if state not in ("starting", "stopping") and self._token is None and self.session is not None:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))

    def health(self) -> ServiceHealth:
        return ServiceHealth(
            stamp_ns=time.time_ns(),
            service=self.name,
            state=self._health_state,
            detail=dict(self._health_detail),
            pid=os.getpid(),
            host=socket.gethostname(),
            uptime_s=time.monotonic() - self._started,
        )

    def _on_health_query(self, query: zenoh.Query) -> None:
        with contextlib.suppress(Exception):
            # Reply on our own key, not the query's (a wildcard such as health/*): zenoh keeps one
            # reply per key expression, so answering on the wildcard would hide the other services.
            query.reply(self.keys.health(self.name), encode(self.health()))

    # --- lifecycle ----------------------------------------------------------------------
    def request_stop(self, reason: str = "requested") -> None:
        if not self.stop_event.is_set():
            self.log.info("stopping", extra={"reason": reason})
            self._health_state = "stopping"
        self.stop_event.set()

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self.stop_event.is_set():
            raise KeyboardInterrupt  # a second signal: stop waiting for a graceful stop
        self.request_stop(signal.Signals(signum).name)

    def __enter__(self) -> ServiceRuntime:
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            self.session = open_session(self.settings, stop=self.stop_event)
            # Health answers from the start ("starting"); the token follows with set_health("ok").
            self._queryable = self.session.declare_queryable(self.keys.health(self.name), self._on_health_query)
        except BaseException:
            self._close()
            raise
        self.log.info(
            "started",
            extra={"zid": str(self.session.zid()), "prefix": self.keys.prefix, "mode": self.settings.mode or "peer"},
        )
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is KeyboardInterrupt:
            self.log.info("interrupted")
        self._close()
        self.log.info("stopped")
        return exc_type is KeyboardInterrupt

    def _close(self) -> None:
        self.stop_event.set()
        for entity in (self._token, self._queryable):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        if self.session is not None:
            close_session(self.session)
        for sig, handler in self._previous_handlers.items():
            with contextlib.suppress(Exception):
                signal.signal(sig, handler)
        self._previous_handlers.clear()
