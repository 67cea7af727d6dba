"""The 1 kHz tick loop with a pluggable law: per tick read the backend, run the law, write the torque.

One loop for every robot loop of the project: the controller's `ControlLoop` (the GIC law through
`EdgeController`, on the sim and on the FR3) and the teleoperation leader's haptic loop (the
recorder's `LeaderTorque`) both tick here, so pacing, timing and the statistics window exist
once. It lives in `shared/` because the controller and the recorder may not import each other.

A law is a callable `law(reading) -> command` with `command.tau` (Nm, no gravity) and
`command.gripper` (m); `Command` is the plain one. `_prepare(reading)` (a subclass hook, untimed)
hands the law its inputs before it runs; `on_tick(loop, reading, command)` runs after the write.

Clocks:
- `lockstep`: the next tick starts as soon as the last one is done. Only for backends whose time
  advances per command (the in-process sim): deterministic, and as fast as the CPU allows.
- `realtime`: ticks are paced to wall time on absolute deadlines t0 + n * period (no drift from
  accumulated sleep error). The loop sleeps until shortly before a deadline and spins the rest
  (time.sleep overshoots by 50-100 us here). When it falls more than `MAX_LAG_TICKS` behind, it
  drops the lost time instead of racing through a burst of ticks. A backend whose `read` blocks
  until the robot's next state (`self_paced = True`: the FR3, whose controller sends a state every
  1 ms and expects the command in reply) is its own clock: the loop does not sleep for it.

Measured per tick: compute time of the law (for the controller `EdgeController.step`: the law +
safety layer, what the controller's tick p50/p99 means) and the period between tick starts. A
deadline miss is a period longer than `miss_factor` (default 1.5) nominal periods, i.e. a tick
started more than half a period late, counted in realtime only (lockstep has no deadlines).
Statistics cover the last `window` ticks (default 1000, one second) and are read from other
threads (status publisher): they copy small arrays and never block the loop.
"""

from __future__ import annotations

import gc
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

CLOCKS = ("lockstep", "realtime")
PERIOD_S = 1e-3
MISS_FACTOR = 1.5
SPIN_S = 300e-6  # realtime: sleep until this long before a deadline, then spin
MAX_LAG_TICKS = 20  # realtime: further behind than this, skip ahead instead of catching up


@dataclass(slots=True)
class JointReading:
    """One read of the robot: joint state at `t_ns` (the backend's clock, integer ns)."""

    t_ns: int
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad/s
    wrench: np.ndarray | None = None  # (6,) compensated F/T wrench in the TCP frame, when a sensor exists
    coriolis: np.ndarray | None = None  # (7,) C(q, dq) dq from the robot's own model, when it has one


@dataclass(slots=True)
class Command:
    """What a law commands for one tick (EdgeController's TickOutput carries the same two fields)."""

    tau: np.ndarray  # (7,) Nm, without gravity
    gripper: float = 0.0  # m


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

    def timing(self) -> dict[str, float | int]:
        """The fields a ControllerStatus reports of the loop's timing, by their names there."""
        return {f: getattr(self, f) for f in TIMING_FIELDS}


# What of LoopStats a ControllerStatus carries (the chunk counts go to its clamps).
TIMING_FIELDS = (
    "ticks",
    "tick_p50_us",
    "tick_p99_us",
    "period_p50_us",
    "period_p99_us",
    "jitter_us",
    "deadline_misses",
)


def percentiles(a: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """np.percentile at each q in one pass (one sort of the window), 0 for an empty window (the
    first ticks)."""
    return [float(v) for v in np.percentile(a, qs)] if len(a) else [0.0] * len(qs)


class TickLoop:
    """Read, run the law, write, once per tick; paced by `clock`, timed over a window of ticks."""

    def __init__(
        self,
        backend,
        law: Callable,
        clock: str = "lockstep",
        period_s: float = PERIOD_S,
        miss_factor: float = MISS_FACTOR,
        window: int = 1000,
        on_tick: Callable | None = None,
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        if clock == "lockstep" and not backend.lockstep_capable:
            raise ValueError(f"backend {backend.name!r} runs in real time only: use clock='realtime'")
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.backend = backend
        self.law = law
        self.clock = clock
        self.period_ns = int(round(period_s * 1e9))
        self.miss_ns = miss_factor * self.period_ns
        self.on_tick = on_tick
        self.ticks = 0
        self.deadline_misses = 0
        # Inputs (chunks, teleop targets) the law took or refused; ControlLoop counts them.
        self.chunks_accepted = 0
        self.chunks_rejected = 0
        self.last_output = None
        self.last_reading: JointReading | None = None
        self._window = int(window)
        self._tick_ns = np.zeros(self._window)
        self._period_ns = np.zeros(self._window)
        self._last_start: int | None = None
        self.stop_event = threading.Event()

    def stop(self) -> None:
        self.stop_event.set()

    # -- the tick ----------------------------------------------------------------------------
    def _prepare(self, reading: JointReading) -> None:
        """Hand the law this tick's inputs (a subclass's hook; outside the timed law)."""

    def tick(self):
        start = time.perf_counter_ns()
        backend = self.backend
        reading = backend.read()
        self._prepare(reading)
        t0 = time.perf_counter_ns()
        out = self.law(reading)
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
        paced = self.clock == "realtime" and not self.backend.self_paced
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
        periods = self._period_ns[:n].copy() / 1e3
        periods = periods[periods > 0]  # the first tick has no period
        tick_p50, tick_p99 = percentiles(tick, (50, 99))
        period_p50, period_p99 = percentiles(periods, (50, 99))
        return LoopStats(
            ticks=self.ticks,
            tick_p50_us=tick_p50,
            tick_p99_us=tick_p99,
            period_p50_us=period_p50,
            period_p99_us=period_p99,
            jitter_us=float(periods.std()) if len(periods) else 0.0,
            deadline_misses=self.deadline_misses,
            chunks_accepted=self.chunks_accepted,
            chunks_rejected=self.chunks_rejected,
        )
