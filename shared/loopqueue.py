"""Never-blocking hand-offs between a service and its 1 kHz loop process (multiprocessing queues).

A realtime loop must never wait on its parent, and a parent must never wait on a loop that
has fallen behind: puts drop instead of blocking, gets take what is there.
"""

from __future__ import annotations

import queue


def put_or_drop(q, item) -> bool:
    """Put `item` if there is room; False (the item dropped) when the queue is full."""
    try:
        q.put_nowait(item)
        return True
    except queue.Full:
        return False


def put_latest(q, item, attempts: int = 3) -> int:
    """Put `item`, dropping the oldest items to make room; returns how many were dropped."""
    dropped = 0
    for _ in range(attempts):
        if put_or_drop(q, item):
            return dropped
        dropped += 1
        try:
            q.get_nowait()
        except queue.Empty:
            pass
    return dropped + 1  # still full after `attempts`: the new item is dropped too


def drain(q, timeout_s: float = 0.0) -> list:
    """Everything queued now (waiting up to timeout_s for the first item)."""
    out = []
    try:
        out.append(q.get(timeout=timeout_s) if timeout_s > 0 else q.get_nowait())
        while True:
            out.append(q.get_nowait())
    except queue.Empty:
        pass
    return out
