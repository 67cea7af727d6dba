"""The controller's 1 kHz loop: `shared.tickloop.TickLoop` with `EdgeController` as its law.

The loop itself (clocks, pacing, the statistics window, the garbage-collector freeze) is
`shared.tickloop`, the one tick loop the FR3 follower and the teleoperation leader share; this
module adds what only the controller has: chunks and teleop targets arriving on other threads.

Chunks arrive on other threads (zenoh callbacks): `offer_chunk` validates and unpacks them there
(`EdgeController.prepare_chunk`) and appends them to a deque; the loop hands them to the
controller at the start of its next tick, stamped with backend time. An error the backend reports
(`Backend.error`: a reflex, a safety stop) faults the controller there too.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

from shared.messages import TeleopTarget
from shared.tickloop import CLOCKS, MAX_LAG_TICKS, MISS_FACTOR, PERIOD_S, SPIN_S, LoopStats, TickLoop

from .backends import Backend, JointReading
from .core import EdgeController, TickOutput

__all__ = ["CLOCKS", "MAX_LAG_TICKS", "MISS_FACTOR", "PERIOD_S", "SPIN_S", "ControlLoop", "LoopStats"]


def _yield_gil() -> None:
    time.sleep(0)


class ControlLoop(TickLoop):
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
        super().__init__(backend, self._step, clock, period_s, miss_factor, window, on_tick)
        self.controller = controller or EdgeController()
        self.last_rejection = ""
        self._inbox: collections.deque = collections.deque(maxlen=16)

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

    # -- the tick ----------------------------------------------------------------------------
    def _prepare(self, reading: JointReading) -> None:
        ctrl = self.controller
        while self._inbox:
            item = self._inbox.popleft()
            offer = ctrl.offer_teleop if isinstance(item, TeleopTarget) else ctrl.offer_chunk
            reason = offer(item, reading.t_ns)
            if reason is None:
                self.chunks_accepted += 1
            else:
                self.chunks_rejected += 1
                self.last_rejection = reason
        error = self.backend.error()
        if error and f"robot: {error}" not in ctrl.safety.faults:  # latched once, not every tick
            ctrl.safety.fault(f"robot: {error}")

    def _step(self, reading: JointReading) -> TickOutput:
        return self.controller.step(reading.q, reading.dq, reading.t_ns, reading.coriolis)
