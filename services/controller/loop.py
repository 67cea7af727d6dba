"""The 1 kHz control loop: per tick read the backend, run `EdgeController.step`, write the torque.

Clocks:
- `lockstep`: the next tick starts as soon as the last one is done. Only for backends whose time
  advances per command (the in-process sim): deterministic, and as fast as the CPU allows.
- `realtime`: ticks are paced to wall time on absolute deadlines t0 + n * period (no drift from
  accumulated sleep error). The loop sleeps until shortly before a deadline and spins the rest
  (time.sleep overshoots by 50-100 us here). When it falls more than `MAX_LAG_TICKS` behind, it
  drops the lost time instead of racing through a burst of ticks. A backend whose `read` blocks
  until the robot's next state (`self_paced = True`: the FR3, whose controller sends a state every
  1 ms and expects the command in reply) is its own clock: the loop does not sleep for it.

Measured per tick: compute time of `EdgeController.step` (the law + safety layer: what the issue's
tick p50/p99 means) and the period between tick starts. A deadline miss is a period longer
than `miss_factor` (default 1.5) nominal periods, i.e. a tick started more than half a period
late, counted in realtime only (lockstep has no deadlines). Statistics cover the last
`window` ticks (default 1000, one second) and are read from other threads (status publisher):
they copy small arrays and never block the loop.

Chunks arrive on other threads (zenoh callbacks): `offer_chunk` validates and unpacks them there
(`EdgeController.prepare_chunk`) and appends them to a deque; the loop hands them to the
controller at the start of its next tick, stamped with backend time.
"""

from __future__ import annotations

import collections
import gc
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.messages import TeleopTarget

from .backends import Backend, JointReading
from .core import EdgeController, TickOutput

CLOCKS = ("lockstep", "realtime")
PERIOD_S = 1e-3
MISS_FACTOR = 1.5
SPIN_S = 300e-6  # realtime: sleep until this long before a deadline, then spin
MAX_LAG_TICKS = 20  # realtime: further behind than this, skip ahead instead of catching up


@dataclass(slots=True)
class LoopStats:
    ticks: int
    tick_p50_us: float
    tick_p99_us: float
    period_p50_us: float
    period_p99_us: float
    jitter_us: float  # standard deviation of the period
    deadline_misses: int
    chunks_accepted: int
    chunks_rejected: int


def _yield_gil() -> None:
    time.sleep(0)


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else 0.0


class ControlLoop:
    def __init__(
        self,
        backend: Backend,
        controller: EdgeController | None = None,
        clock: str = "lockstep",
        period_s: float = PERIOD_S,
        miss_factor: float = MISS_FACTOR,
        window: int = 1000,
        on_tick: Callable[[ControlLoop, JointReading, TickOutput], None] | None = None,
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        if clock == "lockstep" and not backend.lockstep_capable:
            raise ValueError(f"backend {backend.name!r} runs in real time only: use clock='realtime'")
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.backend = backend
        self.controller = controller or EdgeController()
        self.clock = clock
        self.period_ns = int(round(period_s * 1e9))
        self.miss_ns = miss_factor * self.period_ns
        self.on_tick = on_tick
        self.ticks = 0
        self.deadline_misses = 0
        self.chunks_accepted = 0
        self.chunks_rejected = 0
        self.last_rejection = ""
        self.last_output: TickOutput | None = None
        self.last_reading: JointReading | None = None
        self._inbox: collections.deque = collections.deque(maxlen=16)
        self._window = int(window)
        self._tick_ns = np.zeros(self._window)
        self._period_ns = np.zeros(self._window)
        self._last_start: int | None = None
        self.stop_event = threading.Event()

    # -- inputs from other threads -----------------------------------------------------------
    def offer_chunk(self, chunk) -> None:
        """Queue a chunk (or a TeleopTarget) for the next tick (thread-safe, never blocks).

        A chunk is validated and unpacked here, on the caller's thread, so that the tick only
        switches to it. That thread shares the GIL with the loop's: decoding, validating and
        unpacking a chunk each hold it for 0.1-0.3 ms, together long enough to delay a tick past
        its deadline, so the GIL is handed over between them (`time.sleep(0)` releases it, and a
        loop thread waiting for it takes it then)."""
        if not isinstance(chunk, TeleopTarget):
            time.sleep(0)  # after the decode
            chunk = self.controller.prepare_chunk(chunk, self.backend.now_ns(), between=_yield_gil)
        self._inbox.append(chunk)

    def stop(self) -> None:
        self.stop_event.set()

    # -- the tick ----------------------------------------------------------------------------
    def tick(self) -> TickOutput:
        start = time.perf_counter_ns()
        backend, ctrl = self.backend, self.controller
        reading = backend.read()
        while self._inbox:
            item = self._inbox.popleft()
            offer = ctrl.offer_teleop if isinstance(item, TeleopTarget) else ctrl.offer_chunk
            reason = offer(item, reading.t_ns)
            if reason is None:
                self.chunks_accepted += 1
            else:
                self.chunks_rejected += 1
                self.last_rejection = reason
        error = backend.error()
        if error and error not in ctrl.safety.faults:
            ctrl.safety.fault(f"robot: {error}")
        t0 = time.perf_counter_ns()
        out = ctrl.step(reading.q, reading.dq, reading.t_ns, reading.coriolis)
        t1 = time.perf_counter_ns()
        backend.write(out.tau, out.gripper)
        i = self.ticks % self._window
        self._tick_ns[i] = t1 - t0
        if self._last_start is not None:
            period = start - self._last_start
            self._period_ns[i] = period
            if self.clock == "realtime" and period > self.miss_ns:
                self.deadline_misses += 1
        self._last_start = start
        self.ticks += 1
        self.last_output, self.last_reading = out, reading
        if self.on_tick is not None:
            self.on_tick(self, reading, out)
        return out

    def run(self, max_ticks: int | None = None, stop: threading.Event | None = None) -> int:
        """Tick until `stop` (or `self.stop_event`) is set or `max_ticks` ran; returns the ticks run.

        The objects alive at the start (modules, the model, zenoh: ~70k in the service) are frozen
        out of the garbage collector while it runs: a full collection over them takes ~14 ms here,
        fourteen missed ticks, and the ticks' own garbage is young and freed by reference counting.
        """
        frozen_by_others = gc.get_freeze_count() > 0
        gc.collect()
        gc.freeze()
        try:
            return self._run(max_ticks, stop or self.stop_event)
        finally:
            if not frozen_by_others:  # unfreeze thaws everything: leave others' freeze standing
                gc.unfreeze()

    def _run(self, max_ticks: int | None, stop: threading.Event) -> int:
        n = 0
        period = self.period_ns
        deadline = time.perf_counter_ns()
        paced = self.clock == "realtime" and not getattr(self.backend, "self_paced", False)
        while not stop.is_set() and (max_ticks is None or n < max_ticks):
            if paced:
                now = time.perf_counter_ns()
                if now - deadline > MAX_LAG_TICKS * period:
                    deadline = now  # too far behind: drop the lost time
                wait = deadline - now
                if wait > SPIN_S * 1e9:
                    time.sleep((wait - SPIN_S * 1e9) * 1e-9)
                while time.perf_counter_ns() < deadline:
                    pass
                deadline += period
            self.tick()
            n += 1
        return n

    # -- statistics --------------------------------------------------------------------------
    def stats(self) -> LoopStats:
        """Tick and period statistics over the last `window` ticks (safe to call from any thread)."""
        n = min(self.ticks, self._window)
        tick = self._tick_ns[:n].copy() / 1e3
        periods = self._period_ns[: min(max(self.ticks - 1, 0), self._window)].copy() / 1e3
        periods = periods[periods > 0]
        return LoopStats(
            ticks=self.ticks,
            tick_p50_us=_pct(tick, 50),
            tick_p99_us=_pct(tick, 99),
            period_p50_us=_pct(periods, 50),
            period_p99_us=_pct(periods, 99),
            jitter_us=float(periods.std()) if len(periods) else 0.0,
            deadline_misses=self.deadline_misses,
            chunks_accepted=self.chunks_accepted,
            chunks_rejected=self.chunks_rejected,
        )
