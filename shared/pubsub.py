"""Typed publishers and subscribers over a zenoh session.

- `MessagePublisher` encodes messages and holds its first put until a subscriber matches
  (a sample published before the route exists is lost).
- `subscribe` decodes in zenoh's callback: for light topics; callbacks must stay tiny, a
  slow one stalls every subscription of the session.
- `WorkerSubscriber` takes heavy topics (images) through a `zenoh.handlers.RingChannel`
  to a worker thread, keeping only the newest samples when the worker falls behind.

Bad payloads never reach the handler and never raise into zenoh: they are counted and
reported through `on_error` (default: a rate-limited log line).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

import zenoh

from shared.codec import DEFAULT_MAX_BYTES, CodecError, decode, encode
from shared.messages import Message, TaskStatus

M = TypeVar("M", bound=Message)
log = logging.getLogger("compvla.pubsub")


class _ErrorReporter:
    """Logs the first bad payload on a key and then at most one line per `interval_s`."""

    def __init__(self, key: str, interval_s: float = 5.0) -> None:
        self.key, self.interval_s = key, interval_s
        self.count = 0
        self._last = -float("inf")

    def __call__(self, exc: Exception) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            log.warning("dropped invalid message", extra={"key": self.key, "error": str(exc), "dropped": self.count})


class MessagePublisher:
    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        first_put_wait_s: float = 2.0,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP,
        priority: zenoh.Priority = zenoh.Priority.DATA,
        express: bool = False,
        stop_event: threading.Event | None = None,
    ) -> None:
        self.key = key
        self._stop = stop_event or threading.Event()  # set: stop waiting for a subscriber
        self._pub = session.declare_publisher(
            key, congestion_control=congestion_control, priority=priority, express=express
        )
        self._first_put_wait_s = first_put_wait_s
        self._waited = first_put_wait_s <= 0
        self.published = 0

    @property
    def matched(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.matched:
            if time.monotonic() >= deadline or self._stop.wait(0.005):
                return False
        return True

    def put(self, msg: Message) -> None:
        self.put_bytes(encode(msg))

    def put_bytes(self, payload: bytes) -> None:
        if not self._waited:
            self._waited = True
            if not self.wait_for_subscriber(self._first_put_wait_s):
                log.info("no subscriber yet, publishing anyway", extra={"key": self.key})
        self._pub.put(payload)
        self.published += 1

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # already undeclared, or the session is closed
            pass

    undeclare = close  # one name for every declared handle (see `undeclare`)


class OnChange:
    """Passes a message on when what it says changes (`summary(msg)`), and at least every
    `heartbeat_s` when it does not: a status computed every tick must not flood the bus, and a
    subscriber that joins late still hears it within a heartbeat."""

    def __init__(self, pub: MessagePublisher, summary: Callable[[M], Hashable], heartbeat_s: float = 1.0) -> None:
        self.pub, self.summary, self.heartbeat_s = pub, summary, heartbeat_s
        self._last: Hashable | None = None
        self._due = 0.0

    def put(self, msg: M, force: bool = False) -> bool:
        """Publish `msg` if it is due (or `force`); whether it was published."""
        key, now = self.summary(msg), time.monotonic()
        if not (force or key != self._last or now >= self._due):
            return False
        self._last, self._due = key, now + self.heartbeat_s
        self.pub.put(msg)
        return True


def task_summary(status: TaskStatus) -> tuple:
    """What of a TaskStatus is news: its task, state, reason and metric (to 1e-4)."""
    return (status.task_id, status.state, round(status.metric, 4), status.reason)


def subscribe(
    session: zenoh.Session,
    key: str,
    msg_type: type[M],
    handler: Callable[[M, zenoh.Sample], None],
    *,
    on_error: Callable[[Exception], None] | None = None,
) -> zenoh.Subscriber:
    """Decode in zenoh's callback and hand valid messages to `handler` (keep it short).

    A payload larger than the message type can be (`MAX_WIRE_BYTES`, e.g. a MotionChunk at its
    horizon limit) is refused by its length, before it is copied out of zenoh or parsed: a flood
    of oversized payloads costs the receiving thread, and the GIL it shares, next to nothing."""
    report = on_error or _ErrorReporter(key)
    max_bytes = getattr(msg_type, "MAX_WIRE_BYTES", DEFAULT_MAX_BYTES)

    def callback(sample: zenoh.Sample) -> None:
        size = len(sample.payload)
        if size > max_bytes:
            report(CodecError(f"{msg_type.__name__}: payload of {size} bytes exceeds the limit of {max_bytes}"))
            return
        try:
            msg = decode(sample.payload.to_bytes(), msg_type, max_bytes)
        except CodecError as exc:
            report(exc)
            return
        try:
            handler(msg, sample)
        except Exception as exc:  # a handler bug must not take zenoh's thread down
            log.exception("handler failed", extra={"key": key})
            report(exc)

    return session.declare_subscriber(key, callback)


class WorkerSubscriber(Generic[M]):
    """Heavy samples go through a ring of `capacity` to a worker thread that decodes them."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msg_type: type[M] | None,
        handler: Callable[[M, zenoh.Sample], None],
        *,
        capacity: int = 2,
        on_error: Callable[[Exception], None] | None = None,
        name: str | None = None,
    ) -> None:
        self.key = key
        self._msg_type = msg_type
        self._handler = handler
        self._report = on_error or _ErrorReporter(key)
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        # recv() on the handler, not the subscriber: undeclaring then closes the channel,
        # which wakes the worker (the subscriber object itself is locked during a recv).
        self._channel = self._sub.handler
        self.received = 0
        self._thread = threading.Thread(target=self._run, name=name or f"sub:{key}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                sample = self._channel.recv()
            except Exception:  # the channel closed: the subscriber was undeclared
                return
            self.received += 1
            try:
                payload = sample.payload.to_bytes()
                msg = decode(payload, self._msg_type) if self._msg_type is not None else payload
            except CodecError as exc:
                self._report(exc)
                continue
            try:
                self._handler(msg, sample)
            except Exception as exc:
                log.exception("handler failed", extra={"key": self.key})
                self._report(exc)

    def close(self, timeout_s: float = 2.0) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self._thread.join(timeout_s)

    undeclare = close

    def __enter__(self) -> WorkerSubscriber[M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def undeclare(*handles) -> None:
    """Undeclare a service's handles in order: zenoh's subscribers, queryables and publishers and
    this module's, each alone or in a list; None (a handle the service did not declare) is passed over."""
    for h in handles:
        if isinstance(h, (list, tuple)):
            undeclare(*h)
        elif h is not None:
            h.undeclare()
