"""`compvla topics list|echo|hz`: look at the live system, like `ros2 topic`."""

from __future__ import annotations

import json
import statistics
import sys
import threading
import time
from collections import deque

import numpy as np
import zenoh

from shared.codec import CodecError, decode, decode_envelope
from shared.discovery import live_services, wait_connected
from shared.keys import Keys
from shared.pubsub import WorkerSubscriber


# --- list ----------------------------------------------------------------------------------
def live_keys(session: zenoh.Session, keys: Keys, window_s: float) -> dict[str, dict]:
    """Keys that carried data during `window_s`, with message type, rate and bandwidth."""
    seen: dict[str, list] = {}  # key -> [count, bytes, first payload]
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        n = len(sample.payload)
        with lock:
            entry = seen.get(key)
            if entry is None:
                seen[key] = [1, n, sample.payload.to_bytes()]
            else:
                entry[0] += 1
                entry[1] += n

    sub = session.declare_subscriber(keys.everything, on_sample)
    try:
        time.sleep(window_s)
    finally:
        sub.undeclare()
    out = {}
    for key, (count, nbytes, first) in sorted(seen.items()):
        try:
            kind = decode_envelope(first).get("type", "?")
        except CodecError:
            kind = "(not a compvla message)"
        out[key] = {
            "type": kind,
            "count": count,
            "rate_hz": round(count / window_s, 1),
            "bandwidth_Bps": round(nbytes / window_s),
        }
    return out


def cmd_list(session: zenoh.Session, keys: Keys, window_s: float, as_json: bool) -> int:
    wait_connected(session)
    services = live_services(session, keys)
    topics = live_keys(session, keys, window_s)
    if as_json:
        print(json.dumps({"prefix": keys.prefix, "services": services, "keys": topics}))
        return 0
    print(f"services under {keys.prefix}:")
    for name, info in sorted(services.items()) or [("(none)", {})]:
        print(f"  {name:<14} {info.get('state', '')}")
    print(f"keys with data in the last {window_s:g} s:")
    for key, info in topics.items() or [("(none)", {})]:
        if info:
            print(f"  {key:<40} {info['type']:<18} {info['rate_hz']:>8.1f} Hz {info['bandwidth_Bps'] / 1e3:>9.1f} kB/s")
        else:
            print(f"  {key}")
    return 0


# --- echo ----------------------------------------------------------------------------------
def summarise(value: object, full: bool = False) -> object:
    """Arrays summarised as dtype[shape] with their range, unless `full`."""
    if isinstance(value, np.ndarray):
        if full or value.size <= 8:
            return value.tolist()
        head = f"{value.dtype}{list(value.shape)}"
        if value.dtype.kind in "fiu" and value.size:
            return f"{head} min={value.min():.4g} max={value.max():.4g} mean={value.mean():.4g}"
        return head
    if isinstance(value, dict):
        return {k: summarise(v, full) for k, v in value.items()}
    if isinstance(value, list):
        return [summarise(v, full) for v in value]
    return value


def format_message(payload: bytes, raw: bool, full: bool) -> str:
    if raw:
        return payload.hex()
    try:
        msg = decode(payload)
        body = {"type": type(msg).__name__, **summarise(dict(msg.__dict__), full)}
    except CodecError as exc:
        body = {"invalid": str(exc)}
    return json.dumps(body, default=str, indent=None if full else 2)


def cmd_echo(
    session: zenoh.Session, key: str, count: int, timeout_s: float | None, raw: bool, full: bool, stop: threading.Event
) -> int:
    done = stop
    printed = [0]

    def show(payload: bytes, sample: zenoh.Sample) -> None:
        if done.is_set():
            return
        print(f"--- {sample.key_expr}")
        print(format_message(payload, raw, full), flush=True)
        printed[0] += 1
        if count and printed[0] >= count:
            done.set()

    with WorkerSubscriber(session, key, None, show, capacity=16):
        done.wait(timeout_s)
    if printed[0] == 0:
        waited = f" within {timeout_s:g} s" if timeout_s is not None else ""
        print(f"no message on {key}{waited}", file=sys.stderr)
        return 1
    return 0


# --- hz ------------------------------------------------------------------------------------
class RateMeter:
    """Arrival times and sizes over a sliding time window."""

    def __init__(self, window_s: float) -> None:
        self.window_ns = int(window_s * 1e9)
        self.samples: deque[tuple[int, int]] = deque()
        self.total = 0
        self.lock = threading.Lock()

    def add(self, t_ns: int, nbytes: int) -> None:
        with self.lock:
            self.samples.append((t_ns, nbytes))
            self.total += 1
            while self.samples and t_ns - self.samples[0][0] > self.window_ns:
                self.samples.popleft()

    def stats(self) -> dict:
        with self.lock:
            samples = list(self.samples)
        out = {"count": len(samples), "total": self.total}
        if len(samples) < 3:
            return out
        t = np.array([s[0] for s in samples], dtype=np.int64)
        dts = np.diff(t) / 1e9
        span = (t[-1] - t[0]) / 1e9
        mean = float(dts.mean())
        out.update(
            rate_hz=(len(t) - 1) / span,
            period_mean_ms=mean * 1e3,
            period_min_ms=float(dts.min()) * 1e3,
            period_max_ms=float(dts.max()) * 1e3,
            jitter_std_ms=float(statistics.pstdev(dts)) * 1e3,
            bandwidth_Bps=sum(s[1] for s in samples[1:]) / span,
        )
        return out


def cmd_hz(
    session: zenoh.Session, key: str, window_s: float, duration_s: float | None, as_json: bool, stop: threading.Event
) -> int:
    meter = RateMeter(window_s)
    sub = session.declare_subscriber(key, lambda s: meter.add(time.monotonic_ns(), len(s.payload)))
    start = time.monotonic()
    try:
        while not stop.wait(1.0):
            if not as_json:
                s = meter.stats()
                if "rate_hz" in s:
                    print(
                        f"{key}: {s['rate_hz']:.2f} Hz  period min {s['period_min_ms']:.2f} max "
                        f"{s['period_max_ms']:.2f} ms  jitter {s['jitter_std_ms']:.3f} ms  "
                        f"{s['bandwidth_Bps'] / 1e3:.1f} kB/s  (window {s['count']})",
                        flush=True,
                    )
                else:
                    print(f"{key}: waiting for messages ({s['total']} so far)", flush=True)
            if duration_s is not None and time.monotonic() - start >= duration_s:
                break
    finally:
        sub.undeclare()
    if as_json:
        print(json.dumps({"key": key, **meter.stats()}))
    return 0
