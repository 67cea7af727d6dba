"""Chunk scheduler: turns ~10 Hz motion chunks into a 1 kHz reference (paper Sec. 4.3).

Timing follows the MotionChunk contract: knot 0 is `start_pose` at `obs_stamp_ns`, knot i + 1 is
`poses[i]` at obs_stamp_ns + (i + 1) dt, reached by holding `twists[i]` over step i; stiffness,
displacement and gripper of step i belong to knot i + 1, and knot 0 takes step 0's values.
Indexing by the observation time (not by arrival) skips the steps that inference latency has
already consumed, so a late chunk starts mid-way instead of lagging the motion.

Switching to a newer chunk blends over `blend_s`: the previous reference is carried as a
body-frame offset E = Exp(w xi) on the new chunk's reference, with xi = Log(X_new^-1 X_old) taken
at the switch and w falling linearly from 1 to 0; k, d and gripper offsets fall the same way.
This is the geodesic interpolation from the old reference to the new one, but it starts from the
reference actually commanded last, so a switch during a blend, out of a stale chunk or out of
hold is as continuous as a plain one.

The loop samples in the compiled tick (`tick_compiled.sample_plan`, `blend`, on `ChunkPlan.table`
and `ChunkScheduler.state`); `ChunkPlan.sample` and `_Blend.apply` are the readable forms it is
tested against (`GICGains(compiled=False)` runs them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared import se3
from shared.messages import MotionChunk

from . import tick_compiled as tc

DEFAULT_BLEND_S = 0.1


@dataclass(slots=True)
class Reference:
    """The reference for one tick: TCP pose X_d (4x4, base), body twist V_d, k, d, gripper width.

    Its arrays may be read-only views into the chunk: replace them, never modify them in place.
    """

    pose: np.ndarray
    twist: np.ndarray
    stiffness: np.ndarray
    displacement: np.ndarray
    gripper: float
    seq: int = -1  # chunk it came from; -1 when not from a chunk (hold)
    step: float = 0.0  # fractional step index into that chunk
    blend: float = 1.0  # weight of the current chunk; < 1 while a switch is blending in
    speed: tuple[float, float] = (0.0, 0.0)  # planned TCP speed (m/s, rad/s): the source's own, no blend


class ChunkPlan:
    """One chunk with its knots unpacked for per-tick sampling (built off the loop's thread)."""

    def __init__(self, chunk: MotionChunk):
        self.chunk = chunk
        self.seq = chunk.seq
        self.obs_ns = chunk.obs_stamp_ns
        self.T = chunk.T
        self.dt_ns = chunk.dt * 1e9
        self.end_ns = self.obs_ns + chunk.T * self.dt_ns
        # One (T + 1, PT_*) table, a knot and its step per row (step i's on row i, row T's unused),
        # for the compiled tick; the attributes below are views into it.
        T = chunk.T
        self.table = table = np.zeros((T + 1, tc.N_PLAN))
        self.knots = table[:, tc.PT_KNOT : tc.PT_KNOT + 16].reshape(T + 1, 4, 4)
        self.knots[:] = se3.poses_to_matrices(np.vstack([chunk.start_pose, chunk.poses]))
        self.twists = table[:T, tc.PT_TWIST : tc.PT_TWIST + 6]
        self.twists[:] = chunk.twists
        # Planned speed per step, the larger of the step's and the next one's (entering a faster
        # step is planned motion too): what the safety layer lets the TCP move at.
        v = np.sqrt((self.twists[:, 3:] ** 2).sum(axis=1))
        w = np.sqrt((self.twists[:, :3] ** 2).sum(axis=1))
        v[:-1], w[:-1] = np.maximum(v[:-1], v[1:]), np.maximum(w[:-1], w[1:])
        self.speeds = table[:T, tc.PT_SPEED : tc.PT_SPEED + 2]  # (T, 2)
        self.speeds[:] = np.stack([v, w], axis=1)
        # Per knot (k, d, gripper) in one row, knot 0 repeating step 0, so one interpolation does all.
        values = np.hstack([chunk.stiffness, chunk.displacement, chunk.gripper[:, None]]).astype(float)
        self.values = table[:, tc.PT_VALUES : tc.PT_VALUES + 13]
        self.values[:] = np.vstack([values[:1], values])
        self.slopes = table[:T, tc.PT_SLOPES : tc.PT_SLOPES + 13]
        self.slopes[:] = np.diff(self.values, axis=0)
        table.flags.writeable = False  # references hand out views of it
        self._segment = -1
        self._xi = np.zeros(6)  # Log(K_i^-1 K_i+1) of the current segment

    def key(self) -> tuple[int, int]:
        return self.obs_ns, self.seq

    def speed(self, step: float) -> tuple[float, float]:
        """The planned (m/s, rad/s) speed at a fractional step (from `sample`)."""
        v, w = self.speeds[min(max(int(step), 0), self.T - 1)].tolist()
        return v, w

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """(pose, twist, values, step) at t_ns, or None past the horizon; before obs it rests at knot 0.

        `values` is the row (k, d, gripper) of 13, interpolated linearly between knots.
        """
        if t_ns - self.obs_ns > self.T * self.dt_ns:  # past end_ns, in exact integer ns
            return None
        x = (t_ns - self.obs_ns) / self.dt_ns
        if x <= 0.0:
            return self.knots[0], np.zeros(6), self.values[0], 0.0
        i = min(int(x), self.T - 1)
        s = x - i
        if i != self._segment:
            # se3.interpolate_pose(K_i, K_i+1, s) = K_i Exp(s Log(K_i^-1 K_i+1)), with the Log of
            # the segment computed once instead of every tick.
            self._xi = se3.log_se3(se3.inverse(self.knots[i]) @ self.knots[i + 1])
            self._segment = i
        return self.knots[i] @ se3.exp_se3(s * self._xi), self.twists[i], self.values[i] + s * self.slopes[i], x


def _values(ref: Reference) -> np.ndarray:
    return np.concatenate([ref.stiffness, ref.displacement, [ref.gripper]])


class _Blend:
    """Offsets of the previous reference relative to the new chunk, decaying to zero."""

    def __init__(self, start_ns: int, duration_ns: float, src: Reference, new_pose: np.ndarray, new_values):
        self.start_ns = start_ns
        self.duration_ns = duration_ns
        self.xi = se3.log_se3(se3.inverse(new_pose) @ src.pose)
        self.xi_rate = self.xi / (duration_ns * 1e-9)
        self.dv = _values(src) - new_values

    def weight(self, t_ns: int) -> float:
        """Weight of the old reference: 1 at the switch, falling linearly to 0."""
        return 1.0 - max(0.0, (t_ns - self.start_ns) / self.duration_ns)

    def apply(self, pose, twist, values, w: float):
        E = se3.exp_se3(w * self.xi)
        # Body twist of X_new(t) Exp(w(t) xi): Ad_{E^-1} V_new + (dw/dt) xi, with dw/dt = -1/duration.
        twist = se3.adjoint_inv_apply(E[:3, :3], E[:3, 3], twist) - self.xi_rate
        return pose @ E, twist, values + w * self.dv


class ChunkScheduler:
    """Holds the newest valid chunk and samples the reference from it at the current time.

    `offer` takes a chunk (already validated by the safety layer) or says why not; `sample`
    returns the reference at a time, or None when there is no chunk or it has run past its
    horizon (`reason` says which): the caller then holds.
    """

    def __init__(self, blend_s: float = DEFAULT_BLEND_S):
        if not (blend_s >= 0.0 and math.isfinite(blend_s)):
            raise ValueError(f"blend_s must be finite and >= 0, got {blend_s}")
        self.blend_ns = blend_s * 1e9
        self._plan: ChunkPlan | None = None
        self._blend: _Blend | None = None
        self._last: Reference | np.ndarray | None = None  # or the compiled tick's output buffer
        self.reason = "no chunk"
        # The current chunk's timing, segment and blend for the compiled tick (`tick_compiled.SC_*`).
        self.state = np.zeros(tc.N_SCHED)
        self.state_ns = np.zeros(tc.N_SCHED_NS, dtype=np.int64)

    @property
    def seq(self) -> int:
        """Sequence number of the current chunk, -1 before the first."""
        return self._plan.seq if self._plan is not None else -1

    @property
    def obs_stamp_ns(self) -> int:
        return self._plan.obs_ns if self._plan is not None else -1

    def offer(self, chunk: MotionChunk | ChunkPlan, now_ns: int, current: Reference | None = None) -> str | None:
        """Switch to `chunk` at now_ns; returns None when accepted, else the reason for rejection.

        A chunk is newer when its (obs_stamp_ns, seq) is greater: a later observation wins, and
        for the same observation the higher seq. `current` is the reference commanded last (the
        hold reference when holding); without it the scheduler blends from its own last output.
        """
        plan = chunk if isinstance(chunk, ChunkPlan) else ChunkPlan(chunk)
        if self._plan is not None and plan.key() <= self._plan.key():
            return (
                f"chunk seq {plan.seq} obs {plan.obs_ns} is not newer than the current "
                f"seq {self._plan.seq} obs {self._plan.obs_ns}"
            )
        new = plan.sample(now_ns)
        if new is None:
            return f"chunk seq {plan.seq} is stale: its horizon ended {(now_ns - plan.end_ns) / 1e6:.1f} ms ago"
        src = current if current is not None else self.last_sample()
        blend = src is not None and self.blend_ns > 0
        self._blend = _Blend(now_ns, self.blend_ns, src, new[0], new[2]) if blend else None
        self._plan = plan
        self.reason = ""
        s = self.state
        s[tc.SC_HAS_PLAN], s[tc.SC_DT_NS], s[tc.SC_T], s[tc.SC_SEGMENT] = 1.0, plan.dt_ns, plan.T, -1.0
        self.state_ns[tc.SN_OBS] = plan.obs_ns
        s[tc.SC_HAS_BLEND] = 1.0 if blend else 0.0
        if blend:
            b = self._blend
            s[tc.SC_BLEND_NS] = b.duration_ns
            s[tc.SC_BLEND_XI : tc.SC_BLEND_XI + 6] = b.xi
            s[tc.SC_BLEND_XI_RATE : tc.SC_BLEND_XI_RATE + 6] = b.xi_rate
            s[tc.SC_BLEND_DV : tc.SC_BLEND_DV + 13] = b.dv
            self.state_ns[tc.SN_BLEND_START] = now_ns
        return None

    def last_sample(self) -> Reference | None:
        """The reference `sample` returned last (before the safety layer), None before the first."""
        last = self._last
        if isinstance(last, np.ndarray):  # the compiled tick's output: its sample slots
            self._last = last = reference_in(last, tc.O_S_POSE, self._plan.seq)
        return last

    def stale(self) -> None:
        """The current chunk has run past its horizon: drop its blend, say so."""
        self.reason = f"chunk seq {self._plan.seq} is stale (past its horizon)"
        self._blend = None
        self.state[tc.SC_HAS_BLEND] = 0.0

    def sample(self, t_ns: int) -> Reference | None:
        """The reference at t_ns, or None (see `reason`)."""
        if self._plan is None:
            return None
        sample = self._plan.sample(t_ns)
        if sample is None:
            self.stale()
            return None
        pose, twist, v, step = sample
        blend = 1.0
        if self._blend is not None:
            w = self._blend.weight(t_ns)
            if w > 0.0:
                pose, twist, v = self._blend.apply(pose, twist, v, w)
                blend = 1.0 - w
            else:
                self._blend = None
                self.state[tc.SC_HAS_BLEND] = 0.0
        speed = self._plan.speed(step)
        ref = Reference(pose, twist, v[:6], v[6:12], float(v[12]), self._plan.seq, step, blend, speed)
        self._last = ref
        return ref


def reference_in(out: np.ndarray, base: int, seq: int) -> Reference:
    """A Reference in a compiled tick's output buffer: the block at `tick_compiled.O_POSE` (what the
    law tracked) or at `O_S_POSE` (the scheduler's sample); both blocks share one layout."""
    o = base - tc.O_POSE
    return Reference(
        out[o + tc.O_POSE : o + tc.O_POSE + 16].reshape(4, 4),
        out[o + tc.O_TWIST : o + tc.O_TWIST + 6],
        out[o + tc.O_K : o + tc.O_K + 6],
        out[o + tc.O_D : o + tc.O_D + 6],
        float(out[o + tc.O_GRIPPER]),
        seq,
        float(out[o + tc.O_STEP]),
        float(out[o + tc.O_BLEND]),
        (float(out[o + tc.O_SPEED]), float(out[o + tc.O_SPEED + 1])),
    )
