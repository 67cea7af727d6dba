"""Never-blocking queue hand-offs between a service and its loop process."""

import queue

from shared.loopqueue import drain, put_latest, put_or_drop


def test_put_latest_drops_the_oldest_and_drain_takes_everything():
    q = queue.Queue(maxsize=2)  # the same interface as multiprocessing queues, without their feeder thread
    assert put_latest(q, 1) == 0 and put_latest(q, 2) == 0
    assert put_latest(q, 3) == 1  # 1 made room
    assert drain(q, timeout_s=1.0) == [2, 3]
    assert drain(q) == []


def test_put_or_drop_never_blocks_and_keeps_what_was_queued():
    q = queue.Queue(maxsize=1)
    assert put_or_drop(q, "a") and not put_or_drop(q, "b")
    assert drain(q) == ["a"]
