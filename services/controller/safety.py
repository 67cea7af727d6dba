"""Per-tick safety layer: chunk validation, motion bounds, energy tank, hold, faults, torque limits.

It wraps the law on both sides. Before: the reference's k and d are clamped and smoothed, the
implied force |k d| is bounded, and the energy tank meters what changes of k and d may inject;
with no valid reference it holds the current pose. After: damping is injected beyond the TCP
speed limit, and the torque is saturated and rate-limited to what the FCI accepts (1000 Nm/s,
1 Nm per 1 ms tick), so no path through here (switch, hold, fault, bad input) can make the
command jump.

Motion bounds, each refused or clamped with its reason (ControllerStatus `reason` / `clamps`):
- a chunk whose reference moves faster or accelerates harder than `ref_speed_max` /
  `ref_accel_max` (from its poses and its twists), leaves the workspace box, or whose
  reference at the switch lies further than `switch_jump_max` from the measured TCP, is refused
  (`validate_chunk`, `check_switch`): never scheduled, never clipped silently;
- the spring's stretch, the virtual target's distance from the *measured* TCP, is bounded by
  `target_pos_max` / `target_rot_max` (in the law, `gic.bound_error`): re-anchored or walked
  references cannot pull harder than the largest label;
- beyond `tcp_speed_soft` of `tcp_speed_max` the TCP speed meets injected damping, whatever
  the law asks (`speed_damping`): a stream of chunks at the d clamps moves the arm at most at
  the speed limit, so it meets a surface without an impact.

Energy tank (Ferraguti et al., ICRA 2013; Kronander and Billard, T-RO 2016): a variable
stiffness or a moving virtual displacement can inject energy that a fixed spring could not.
The tank holds at most `tank_max_j`; each tick the change of the spring's potential that the new
(k, d) cause at the current pose is drawn from it (a release gives it back), and the damper's
dissipation V_e^T C V_e refills it. When it cannot pay, only the affordable fraction of the
change is applied. So the energy the learned k and d put into the arm is bounded by the tank
(`energy_tank=False` to compare).

Faults (non-finite state, joint-limit proximity, joint speed, tracking error, an error the
backend reports) latch until `reset`. A faulted controller stops commanding motion: it ramps,
at the rate limit, to pure joint damping -D dq, which brings a moving arm to rest and is zero
torque at rest (the robot compensates gravity). It does not hold a Cartesian pose, because a
fault means the state or the reference is not to be trusted.

The loop runs all of this per tick compiled (`tick_compiled.edge_tick`, on `SafetyLayer.state`);
the methods here are the readable forms it is tested against and what names a fault.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from shared import limits as shared_limits
from shared import se3
from shared.fr3 import DQ_MAX, GRIPPER_MAX_M, Q_MAX_DATASHEET, Q_MIN_DATASHEET, TAU_MAX
from shared.messages import QUAT_NORM_TOL, MotionChunk

from . import tick_compiled as tc
from .gic import law_params
from .gic_compiled import spring_potential
from .scheduler import Reference


def _vec(*values: float) -> np.ndarray:
    return np.array(values, dtype=float)


@dataclass
class SafetyLimits:
    """Bounds for the FR3 (SI units; 6-vectors rotation first)."""

    # The compliance bounds come from `shared.limits`: every label the converter emits passes them.
    k_min: np.ndarray = field(default_factory=lambda: _vec(*shared_limits.K_MIN))  # Nm/rad, N/m
    k_max: np.ndarray = field(default_factory=lambda: _vec(*shared_limits.K_MAX))
    d_rot_max: float = shared_limits.D_ROT_MAX  # rad, |d_R|
    d_pos_max: float = shared_limits.D_POS_MAX  # m, |d_p|
    moment_max: float = shared_limits.MOMENT_MAX  # Nm, |K_R d_R|
    force_max: float = shared_limits.FORCE_MAX  # N, |K_p d_p|
    gripper_min: float = 0.0  # m
    gripper_max: float = GRIPPER_MAX_M  # m
    tau_max: np.ndarray = field(default_factory=lambda: np.array(TAU_MAX))  # Nm per joint
    tau_rate: float = 1000.0  # Nm/s per joint (FCI limit)
    dt_nominal: float = 1e-3  # s, first tick
    dt_max: float = 5e-3  # s: a late tick may step at most this much worth of torque rate
    stiffness_tau_s: float = 0.02  # s, first-order filter on k and d
    hold_stiffness: np.ndarray = field(default_factory=lambda: _vec(30, 30, 30, 500, 500, 500))
    hold_ramp_s: float = 0.2  # s, blend from the last command into the hold law
    tracking_pos_max: float = 0.15  # m, |p - p_d| before a fault
    tracking_rot_max: float = 0.8  # rad, |Log(R_d^T R)| before a fault
    q_min: np.ndarray = field(default_factory=lambda: np.array(Q_MIN_DATASHEET))
    q_max: np.ndarray = field(default_factory=lambda: np.array(Q_MAX_DATASHEET))
    q_margin: float = 0.03  # rad: closer than this to a joint limit is a fault
    dq_max: np.ndarray = field(default_factory=lambda: np.array(DQ_MAX))  # rad/s
    fault_damping: np.ndarray = field(default_factory=lambda: _vec(5, 5, 5, 5, 2, 2, 2))  # Nm s/rad
    chunk_future_max_s: float = 0.5  # s: obs_stamp further ahead than this is a clock problem
    # Motion bounds on a chunk's reference (refused beyond them).
    ref_speed_max: float = 0.5  # m/s, TCP speed between knots and in the twists
    ref_rot_speed_max: float = 2.0  # rad/s
    ref_accel_max: float = 5.0  # m/s^2, between consecutive steps
    ref_rot_accel_max: float = 20.0  # rad/s^2
    switch_jump_max: float = 0.1  # m: the new reference at its switch, from the measured TCP
    switch_rot_jump_max: float = 0.5  # rad
    # Workspace box of the reference TCP position in the base frame (m): the FR3's reach
    # (0.855 m from the shoulder) above its mounting plane, the space behind the base excluded.
    workspace_min: np.ndarray = field(default_factory=lambda: _vec(-0.2, -0.85, 0.0))
    workspace_max: np.ndarray = field(default_factory=lambda: _vec(0.9, 0.85, 1.2))
    # The spring's stretch: the virtual target's distance from the measured TCP.
    target_pos_max: float = shared_limits.D_POS_MAX  # m
    target_rot_max: float = shared_limits.D_ROT_MAX  # rad
    # The TCP speed the law may produce: damping injected beyond soft * max.
    tcp_speed_max: float = 0.25  # m/s
    tcp_rot_speed_max: float = 1.0  # rad/s
    tcp_speed_soft: float = 0.8  # fraction of the limit where the injection starts
    speed_damping: float = 1000.0  # N s/m beyond the soft limit: 50 N at the limit
    rot_speed_damping: float = 40.0  # Nm s/rad: 8 Nm at the limit
    # Speed beyond the reference's planned speed (its chunk's twists, not a switch's blend): what
    # the spring alone (d, a stretched reference) makes the arm do. d exists to press, not to
    # transport, and a surface met at this speed gives an impact inside the force bound. The TCP
    # speed limit becomes min(soft * max, planned + drift) with `drift_damping` beyond it.
    drift_speed_max: float = 0.01  # m/s
    drift_rot_speed_max: float = 0.1  # rad/s
    drift_damping: float = 3000.0  # N s/m
    drift_rot_damping: float = 30.0  # Nm s/rad
    inject_tau_s: float = 0.0025  # s: injected damping capped at inertia / this (c dt / m <= 0.4)
    drift_d_full: tuple[float, float] = (0.05, 0.005)  # |d_R| rad, |d_p| m from which the drift limit holds fully
    # Energy tank (J).
    energy_tank: bool = True
    tank_max_j: float = 2.0
    tank_initial_j: float = 2.0


def validate_chunk(chunk: object, now_ns: int, limits: SafetyLimits | None = None) -> str | None:
    """None when the chunk may be scheduled, else the reason to reject it.

    The codec already rejects malformed messages; this guards chunks built in-process too (a
    pydantic `model_construct` skips validation) and adds the checks that need the clock.
    """
    limits = limits or SafetyLimits()
    if not isinstance(chunk, MotionChunk):
        return f"not a MotionChunk: {type(chunk).__name__}"
    T = chunk.T
    if not (isinstance(T, int) and T >= 1):
        return f"invalid horizon T={T!r}"
    if not (isinstance(chunk.dt, float | int) and math.isfinite(chunk.dt) and chunk.dt > 0.0):
        return f"invalid dt={chunk.dt!r}"
    shapes = {
        "start_pose": (7,),
        "twists": (T, 6),
        "poses": (T, 7),
        "gripper": (T,),
        "stiffness": (T, 6),
        "displacement": (T, 6),
    }
    for name, shape in shapes.items():
        arr = getattr(chunk, name)
        if not isinstance(arr, np.ndarray) or arr.shape != shape:
            return f"{name}: shape {getattr(arr, 'shape', None)}, expected {shape}"
        if arr.dtype.kind != "f" or not np.isfinite(arr).all():
            return f"{name}: not finite"
    for name, q in (("start_pose", chunk.start_pose[None, 3:7]), ("poses", chunk.poses[:, 3:7])):
        if np.abs(np.sqrt((q * q).sum(axis=1)) - 1.0).max() > QUAT_NORM_TOL:
            return f"{name}: quaternion not unit"
    if (chunk.stiffness < 0.0).any():
        return "stiffness: negative"
    end_ns = chunk.obs_stamp_ns + T * chunk.dt * 1e9
    if now_ns > end_ns:
        return f"stale: horizon ended {(now_ns - end_ns) / 1e6:.1f} ms ago"
    if chunk.obs_stamp_ns - now_ns > limits.chunk_future_max_s * 1e9:
        return f"obs_stamp {(chunk.obs_stamp_ns - now_ns) / 1e6:.1f} ms in the future (clock skew?)"
    return check_motion(chunk, limits)


def check_motion(chunk: MotionChunk, limits: SafetyLimits) -> str | None:
    """None when the chunk's reference keeps to the motion bounds, else the first it breaks.

    Speeds are checked on both what the controller tracks (the knots, between which it
    interpolates) and what it feeds forward (the twists); accelerations on the knots' finite
    differences. Vectorised: a chunk at the horizon limit (T = 1000) costs ~0.2 ms here.
    """
    L, dt = limits, float(chunk.dt)
    knots = np.vstack([chunk.start_pose[None], chunk.poses])
    p = knots[:, :3]
    v = np.diff(p, axis=0) / dt  # (T, 3) base-frame velocity over each step
    speed = np.sqrt((v * v).sum(axis=1))
    # Rotation between knots from the quaternions: angle = 2 acos |q_i . q_i+1|.
    q = knots[:, 3:7] / np.sqrt((knots[:, 3:7] ** 2).sum(axis=1, keepdims=True))
    dots = np.minimum(np.abs((q[:-1] * q[1:]).sum(axis=1)), 1.0)
    rot_speed = 2.0 * np.arccos(dots) / dt
    tw = chunk.twists
    speeds = (
        ("reference speed", speed, L.ref_speed_max, "m/s"),
        ("twist speed", np.sqrt((tw[:, 3:] ** 2).sum(axis=1)), L.ref_speed_max, "m/s"),
        ("reference rotation speed", rot_speed, L.ref_rot_speed_max, "rad/s"),
        ("twist rotation speed", np.sqrt((tw[:, :3] ** 2).sum(axis=1)), L.ref_rot_speed_max, "rad/s"),
    )
    if len(v) > 1:
        a = np.diff(v, axis=0) / dt
        w = np.diff(tw[:, :3], axis=0) / dt
        speeds += (
            ("reference acceleration", np.sqrt((a * a).sum(axis=1)), L.ref_accel_max, "m/s^2"),
            ("twist angular acceleration", np.sqrt((w * w).sum(axis=1)), L.ref_rot_accel_max, "rad/s^2"),
        )
    for what, values, bound, unit in speeds:
        over = values > bound * (1.0 + 1e-9)
        if over.any():
            i = int(np.argmax(over))
            return f"{what} {values[i]:.3g} {unit} at step {i} exceeds {bound:g} {unit}"
    lo, hi = L.workspace_min, L.workspace_max
    outside = ((p < lo) | (p > hi)).any(axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        where = "start_pose" if i == 0 else f"poses[{i - 1}]"
        return (
            f"workspace: {where} at ({p[i, 0]:.3f}, {p[i, 1]:.3f}, {p[i, 2]:.3f}) m leaves the box "
            f"{np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m"
        )
    return None


def _vector(offset: int, flag: int | None, n: int, doc: str) -> property:
    """An attribute over state[offset:offset + n]: a copy as a list (an array when flag is None),
    None while state[flag] is 0; assigning None clears the flag."""

    def get(self):
        if flag is None:
            return self.state[offset : offset + n].copy()
        return self.state[offset : offset + n].tolist() if self.state[flag] else None

    def set(self, value) -> None:
        if flag is not None:
            self.state[flag] = 0.0 if value is None else 1.0
        if value is not None:
            self.state[offset : offset + n] = value

    return property(get, set, doc=doc)


def _scalar(offset: int) -> property:
    def get(self) -> float:
        return float(self.state[offset])

    def set(self, value: float) -> None:
        self.state[offset] = value

    return property(get, set)


_BLOCK = {0: np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]), 3: np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])}


def _norm3(v: np.ndarray) -> float:
    return math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)


class SafetyLayer:
    """Stateful per-tick guard. Per tick: `reference` before the law, `command` after it.

    `mode` is "idle" before the first tick, then "hold", "tracking" or "fault"; `clamps` counts
    ticks on which each kind of clamp acted; `faults` lists the latched fault reasons. The limits
    are read at construction (some are folded into precomputed thresholds).
    """

    def __init__(self, limits: SafetyLimits | None = None):
        self.limits = L = limits or SafetyLimits()
        # Joint-limit check as one comparison: |q - mid| > half, with the margin folded in.
        self._q_mid = 0.5 * (L.q_max + L.q_min)
        self._q_half = 0.5 * (L.q_max - L.q_min) - L.q_margin
        self._inv_tau_max = 1.0 / L.tau_max
        self._neg_tau_max = -L.tau_max
        self._cos_rot_max = math.cos(L.tracking_rot_max)
        self._k_min = np.asarray(L.k_min, dtype=float).tolist()
        self._k_max = np.asarray(L.k_max, dtype=float).tolist()
        self.limit_array = self._limit_array()
        # The state, in the arrays the compiled tick (`tick_compiled.edge_tick`) updates in place;
        # the attributes below read and write them (floats; integer ns in state_ns).
        self.state = np.zeros(tc.N_SAFETY)
        self.state_ns = np.zeros(tc.N_SAFETY_NS, dtype=np.int64)
        self.mode = "idle"
        self.clamps: Counter[str] = Counter()
        self.faults: list[str] = []
        self._dt = self.limits.dt_nominal
        self._error_bound = (L.target_pos_max, L.target_rot_max)
        self._law_params = law_params(self._error_bound)  # the compiled spring_potential's bound
        self.energy_j = min(L.tank_initial_j, L.tank_max_j)  # the tank's level
        self.energy_drawn_j = 0.0  # what (k, d) changes put into the spring since the start (J)

    def _limit_array(self) -> np.ndarray:
        """The limits as `tick_compiled`'s LM_* layout."""
        L, a = self.limits, np.zeros(tc.N_LIMITS)
        for offset, value in (
            (tc.LM_K_MIN, L.k_min),
            (tc.LM_K_MAX, L.k_max),
            (tc.LM_D_ROT_MAX, L.d_rot_max),
            (tc.LM_D_POS_MAX, L.d_pos_max),
            (tc.LM_MOMENT_MAX, L.moment_max),
            (tc.LM_FORCE_MAX, L.force_max),
            (tc.LM_GRIPPER_MIN, L.gripper_min),
            (tc.LM_GRIPPER_MAX, L.gripper_max),
            (tc.LM_TAU_MAX, L.tau_max),
            (tc.LM_INV_TAU_MAX, self._inv_tau_max),
            (tc.LM_TAU_RATE, L.tau_rate),
            (tc.LM_DT_NOMINAL, L.dt_nominal),
            (tc.LM_DT_MAX, L.dt_max),
            (tc.LM_STIFFNESS_TAU, L.stiffness_tau_s),
            (tc.LM_HOLD_K, L.hold_stiffness),
            (tc.LM_HOLD_RAMP, L.hold_ramp_s),
            (tc.LM_TRACKING_POS_MAX, L.tracking_pos_max),
            (tc.LM_COS_ROT_MAX, self._cos_rot_max),
            (tc.LM_Q_MID, self._q_mid),
            (tc.LM_Q_HALF, self._q_half),
            (tc.LM_DQ_MAX, L.dq_max),
            (tc.LM_FAULT_DAMPING, L.fault_damping),
            (tc.LM_TCP_SPEED_MAX, L.tcp_speed_max),
            (tc.LM_TCP_ROT_SPEED_MAX, L.tcp_rot_speed_max),
            (tc.LM_SPEED_SOFT, L.tcp_speed_soft),
            (tc.LM_SPEED_DAMPING, L.speed_damping),
            (tc.LM_ROT_SPEED_DAMPING, L.rot_speed_damping),
            (tc.LM_DRIFT_SPEED_MAX, L.drift_speed_max),
            (tc.LM_DRIFT_ROT_SPEED_MAX, L.drift_rot_speed_max),
            (tc.LM_DRIFT_DAMPING, L.drift_damping),
            (tc.LM_DRIFT_ROT_DAMPING, L.drift_rot_damping),
            (tc.LM_INJECT_TAU, L.inject_tau_s),
            (tc.LM_DRIFT_D_FULL, L.drift_d_full),
            (tc.LM_ENERGY_TANK, 1.0 if L.energy_tank else 0.0),
            (tc.LM_TANK_MAX, L.tank_max_j),
        ):
            value = np.atleast_1d(np.asarray(value, dtype=float))
            a[offset : offset + len(value)] = value
        a.flags.writeable = False
        return a

    # -- the state's attributes, over `state` / `state_ns` --------------------------------------

    tau = _vector(tc.SF_TAU, None, 7, "last commanded torque (Nm)")
    _ramp_from = _vector(tc.SF_RAMP_FROM, None, 7, "the command a hold ramps in from")
    _k = _vector(tc.SF_K, tc.SF_HAS_K, 6, "filtered stiffness (list), None before the first reference")
    _d = _vector(tc.SF_D, tc.SF_HAS_K, 6, "filtered displacement (list)")
    _k_out = _vector(tc.SF_K_OUT, tc.SF_HAS_OUT, 6, "k the law got last tick, after the tank (list)")
    _d_out = _vector(tc.SF_D_OUT, tc.SF_HAS_OUT, 6, "d the law got last tick, after the tank (list)")
    _gripper = _scalar(tc.SF_GRIPPER)
    _dt = _scalar(tc.SF_DT)
    energy_j = _scalar(tc.SF_ENERGY)
    energy_drawn_j = _scalar(tc.SF_DRAWN)

    @property
    def mode(self) -> str:
        return tc.MODES[int(self.state[tc.SF_MODE])]

    @mode.setter
    def mode(self, value: str) -> None:
        self.state[tc.SF_MODE] = tc.MODES.index(value)

    @property
    def _t_ns(self) -> int | None:
        return int(self.state_ns[tc.SN_T]) if self.state_ns[tc.SN_HAS_T] else None

    @_t_ns.setter
    def _t_ns(self, t_ns: int) -> None:
        self.state_ns[tc.SN_HAS_T], self.state_ns[tc.SN_T] = 1, t_ns

    @property
    def _ramp_start_ns(self) -> int:
        return int(self.state_ns[tc.SN_RAMP_START])

    @_ramp_start_ns.setter
    def _ramp_start_ns(self, t_ns: int) -> None:
        self.state_ns[tc.SN_RAMP_START] = t_ns

    @property
    def hold_reference(self) -> Reference | None:
        """The pose held (the TCP where the hold began) with the hold stiffness, None when not holding."""
        s = self.state
        if not s[tc.SF_HAS_HOLD]:
            return None
        pose = s[tc.SF_HOLD_POSE : tc.SF_HOLD_POSE + 16].reshape(4, 4).copy()
        k = self.limits.hold_stiffness.copy()
        return Reference(pose, np.zeros(6), k, np.zeros(6), float(s[tc.SF_HOLD_GRIPPER]))

    @hold_reference.setter
    def hold_reference(self, ref: Reference | None) -> None:
        s = self.state
        s[tc.SF_HAS_HOLD] = 0.0 if ref is None else 1.0
        if ref is not None:
            s[tc.SF_HOLD_POSE : tc.SF_HOLD_POSE + 16] = np.asarray(ref.pose, dtype=float).reshape(16)
            s[tc.SF_HOLD_GRIPPER] = ref.gripper

    @property
    def faulted(self) -> bool:
        return bool(self.faults)

    @property
    def energy_level_j(self) -> float:
        """The tank's level for telemetry: 0 when the tank is off."""
        return self.energy_j if self.limits.energy_tank else 0.0

    @property
    def dt(self) -> float:
        """The current tick's duration (s), as the torque rate limit uses it."""
        return self._dt

    @property
    def hold_gripper(self) -> float:
        """The last commanded gripper width (kept while holding or faulted)."""
        return self._gripper

    def fault(self, reason: str) -> None:
        """Latch a fault (also for errors the backend reports, e.g. a robot reflex)."""
        if reason not in self.faults:
            self.faults.append(reason)
        self.state[tc.SF_FAULTED] = 1.0
        self.mode = "fault"

    def reset(self) -> None:
        """Clear latched faults; the next tick with no chunk re-enters hold from the last command."""
        self.faults.clear()
        self.state[tc.SF_FAULTED] = 0.0
        self.mode = "idle"
        self.hold_reference = None

    # -- before the law --------------------------------------------------------------------

    def reference(
        self, ref: Reference | None, q: np.ndarray, dq: np.ndarray, T: np.ndarray, t_ns: int
    ) -> Reference | None:
        """The reference the law should track this tick, or None when faulted.

        `ref` is the scheduler's sample (None: no valid chunk -> hold the current pose T).
        """
        L = self.limits
        self._dt = L.dt_nominal if self._t_ns is None else min(max((t_ns - self._t_ns) * 1e-9, 0.0), L.dt_max)
        self._t_ns = t_ns
        self._check_state(q, dq)
        if self.faults:
            self.mode = "fault"
            return None
        if ref is not None:
            k, d = ref.stiffness.tolist(), ref.displacement.tolist()
            # NaN would slip through the clamps' comparisons. Pose and twist come from validated
            # chunks; were one not finite, the torque would not be either, and `command` faults on that.
            if not math.isfinite(sum(k) + sum(d) + ref.gripper):
                self.clamps["nonfinite_reference"] += 1
                ref = None
        if ref is None:
            if self.mode != "hold":
                self._enter_hold(T, t_ns)
            ref = self.hold_reference
            k, d = ref.stiffness.tolist(), ref.displacement.tolist()
        else:
            self.mode = "tracking"
            self.hold_reference = None
        self._check_tracking(ref, T)
        if self.faults:
            self.mode = "fault"
            return None
        return self._metered(self._bounded(ref, k, d), T)

    def check_switch(self, pose: np.ndarray, T: np.ndarray) -> str | None:
        """None when a new chunk's reference `pose` (at the switch) lies within the jump bounds of
        the measured TCP pose T, else why not: the blend would drag the reference that far in
        `blend_s`, and a far start means the chunk was planned for another state of the arm."""
        L = self.limits
        e_pos = float(np.linalg.norm(pose[:3, 3] - T[:3, 3]))
        if e_pos > L.switch_jump_max:
            return (
                f"switch jump: the chunk's reference lies {e_pos:.3f} m from the measured TCP "
                f"(max {L.switch_jump_max} m)"
            )
        e_rot = _norm3(se3.log_so3(T[:3, :3].T @ pose[:3, :3]))
        if e_rot > L.switch_rot_jump_max:
            return (
                f"switch jump: the chunk's reference is turned {e_rot:.3f} rad from the measured TCP "
                f"(max {L.switch_rot_jump_max} rad)"
            )
        return None

    def _enter_hold(self, T: np.ndarray, t_ns: int) -> None:
        L = self.limits
        self.mode = "hold"
        self.hold_reference = Reference(T.copy(), np.zeros(6), L.hold_stiffness.copy(), np.zeros(6), self._gripper)
        self._ramp_start_ns = t_ns
        self._ramp_from = self.tau.copy()

    def _check_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        # Written as "all within" so that NaN, which fails every comparison, takes the slow path.
        L = self.limits
        if (np.abs(q - self._q_mid) <= self._q_half).all() and (np.abs(dq) <= L.dq_max).all():
            return
        if not math.isfinite(float(q.sum() + dq.sum())):
            self.fault("non-finite joint state")
            return
        near = np.abs(q - self._q_mid) > self._q_half
        if near.any():
            i = int(np.argmax(near))
            self.fault(f"joint {i + 1} at {q[i]:.3f} rad is within {L.q_margin} rad of its limit")
        fast = np.abs(dq) > L.dq_max
        if fast.any():
            i = int(np.argmax(fast))
            self.fault(f"joint {i + 1} speed {dq[i]:.2f} rad/s exceeds {L.dq_max[i]} rad/s")

    def _check_tracking(self, ref: Reference, T: np.ndarray) -> None:
        """Fault when the TCP is too far from the reference (not the virtual target: |d| is bounded)."""
        L = self.limits
        P, X = ref.pose.tolist(), T.tolist()
        e_pos = math.sqrt((X[0][3] - P[0][3]) ** 2 + (X[1][3] - P[1][3]) ** 2 + (X[2][3] - P[2][3]) ** 2)
        if e_pos > L.tracking_pos_max:
            self.fault(f"tracking error {e_pos:.3f} m exceeds {L.tracking_pos_max} m")
            return
        # The angle of R_d^T R from its trace, tr = sum(R_d * R) = 1 + 2 cos(angle).
        trace = sum(P[i][j] * X[i][j] for i in range(3) for j in range(3))
        if 0.5 * (trace - 1.0) < self._cos_rot_max:
            e_rot = _norm3(se3.log_so3(ref.pose[:3, :3].T @ T[:3, :3]))
            self.fault(f"tracking error {e_rot:.3f} rad exceeds {L.tracking_rot_max} rad")

    def _bounded(self, ref: Reference, k: list[float], d: list[float]) -> Reference:
        """Copy of ref with k in bounds, |d| bounded, both smoothed, and |k d| bounded.

        On Python floats (k, d: ref's, as lists): at 6 entries a numpy call costs more than the
        arithmetic it does.
        """
        L = self.limits
        if any(v < lo for v, lo in zip(k, self._k_min, strict=True)):
            self.clamps["k_min"] += 1
            k = [max(v, lo) for v, lo in zip(k, self._k_min, strict=True)]
        if any(v > hi for v, hi in zip(k, self._k_max, strict=True)):
            self.clamps["k_max"] += 1
            k = [min(v, hi) for v, hi in zip(k, self._k_max, strict=True)]
        self._scale(d, 0, L.d_rot_max, 1.0, "d_rot")
        self._scale(d, 3, L.d_pos_max, 1.0, "d_pos")
        if self._k is None:
            self._k, self._d = k, d
        else:
            a = self._dt / (L.stiffness_tau_s + self._dt) if L.stiffness_tau_s > 0.0 else 1.0
            self._k = [x + a * (v - x) for x, v in zip(self._k, k, strict=True)]
            self._d = [x + a * (v - x) for x, v in zip(self._d, d, strict=True)]
        # The compliance frame's first axis is along d, so K d = k_1 |d| d/|d|: bound k_1 |d|.
        d = list(self._d)
        self._scale(d, 0, L.moment_max, self._k[0], "moment")
        self._scale(d, 3, L.force_max, self._k[3], "force")
        g = ref.gripper
        if not (L.gripper_min <= g <= L.gripper_max):
            self.clamps["gripper"] += 1
            g = min(max(g, L.gripper_min), L.gripper_max)
        self._gripper = g
        return Reference(
            ref.pose, ref.twist, np.array(self._k), np.array(d), g, ref.seq, ref.step, ref.blend, ref.speed
        )

    def _metered(self, ref: Reference, T: np.ndarray) -> Reference:
        """ref with its (k, d) change since the last tick paid from the energy tank, or the part of
        it the tank can pay. The change's energy is that of the spring at the current pose and
        reference: Delta V = V(k, d) - V(k_last, d_last); a negative one refills the tank. With the
        tank off the change is applied whole and only counted (`energy_drawn_j`)."""
        L = self.limits
        k, d = ref.stiffness.tolist(), ref.displacement.tolist()
        k0, d0 = self._k_out, self._d_out
        self._k_out, self._d_out = k, d
        if k0 is None or (k == k0 and d == d0):
            return ref
        P, params = ref.pose, self._law_params
        ka, da, k0a, d0a = ref.stiffness, ref.displacement, np.array(k0), np.array(d0)
        V0 = spring_potential(T, P, k0a, d0a, params)
        dV = spring_potential(T, P, ka, da, params) - V0
        if not L.energy_tank or dV <= self.energy_j:
            if dV > 0.0:
                self.energy_drawn_j += dV
            if L.energy_tank:
                self.energy_j = min(self.energy_j - dV, L.tank_max_j)
            return ref
        # The tank cannot pay the whole change: bisect on the fraction s of it that it can.
        self.clamps["energy_tank"] += 1
        lo, hi, dV_lo = 0.0, 1.0, 0.0
        for _ in range(10):
            s = 0.5 * (lo + hi)
            dV_s = spring_potential(T, P, k0a + s * (ka - k0a), d0a + s * (da - d0a), params) - V0
            if dV_s <= self.energy_j:
                lo, dV_lo = s, dV_s
            else:
                hi = s
        k = [a + lo * (b - a) for a, b in zip(k0, k, strict=True)]
        d = [a + lo * (b - a) for a, b in zip(d0, d, strict=True)]
        self.energy_j = max(self.energy_j - dV_lo, 0.0)
        if dV_lo > 0.0:
            self.energy_drawn_j += dV_lo
        self._k_out, self._d_out = k, d
        return Reference(
            ref.pose, ref.twist, np.array(k), np.array(d), ref.gripper, ref.seq, ref.step, ref.blend, ref.speed
        )

    def refill(self, dissipation_w: float) -> None:
        """Return the damper's dissipation over this tick (V_e^T C V_e dt) to the tank, up to its bound."""
        if dissipation_w > 0.0 and self.energy_j < self.limits.tank_max_j:
            self.energy_j = min(self.energy_j + dissipation_w * self._dt, self.limits.tank_max_j)

    def speed_damping(
        self,
        J: np.ndarray,
        V: np.ndarray,
        planned: tuple[float, float] = (0.0, 0.0),
        Lambda=None,
        d: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """The TCP wrench F_inj (moment, force; TCP frame) of the damping injected beyond the TCP
        speed limit, or None (applied as J^T F_inj; see `press_bounded` while d presses).

        F_inj = -c (|v| - v_lim) v / |v| (and the same for the rotation) opposes the TCP's own
        motion, so it only ever removes energy, whatever the law and the reference do. The limit
        is the planned speed (`planned` = (m/s, rad/s), the reference's own) plus the drift
        allowance, never above the soft share of the hard limit: a virtual displacement d may
        not carry the arm faster than its reference moves. The drift limit comes in with |d|
        (fully from `drift_d_full`, per space): without d, as in position control or teleop, the
        arm tracks and yields up to the hard limit. The drift's (stiff) gain acts up to the hard
        limit's soft share, the hard limit's gain beyond it.

        A damper c on an inertia m, applied once per tick dt, is stable only for c dt / m well
        below 1: with `Lambda` (the operational-space inertia), c is capped at m / `inject_tau_s`
        for the inertia m = 1 / (u^T Lambda^-1 u) the arm shows along the motion u (the wrist's
        is 0.02-0.1 kg m^2, posture-dependent).
        """
        L = self.limits
        out = [0.0] * 6
        V6 = V.tolist()
        d6 = d.tolist() if d is not None else [1.0] * 6
        hit = False
        for i, v_max, drift, c_drift, c_max, kind in (
            (
                0,
                L.tcp_rot_speed_max,
                planned[1] + L.drift_rot_speed_max,
                L.drift_rot_damping,
                L.rot_speed_damping,
                "tcp_rot_speed",
            ),
            (3, L.tcp_speed_max, planned[0] + L.drift_speed_max, L.drift_damping, L.speed_damping, "tcp_speed"),
        ):
            x, y, z = V6[i], V6[i + 1], V6[i + 2]
            n = math.sqrt(x * x + y * y + z * z)
            soft = L.tcp_speed_soft * v_max
            pressing = min(_norm3(d6[i : i + 3]) / L.drift_d_full[0 if i == 0 else 1], 1.0)
            lim = soft - pressing * (soft - min(soft, drift))
            if n <= lim:
                continue
            if Lambda is not None:
                u = np.array([x, y, z]) / n
                # the inertia along u with the other directions free: 1 / (u^T Lambda^-1 u), from
                # Lambda's block through a 3x3 solve of u (Lambda^-1 = Lambda's inverse)
                m_u = 1.0 / float(u @ np.linalg.solve(Lambda, np.concatenate([u, u]) * _BLOCK[i])[i : i + 3])
                cap = max(m_u, 0.0) / L.inject_tau_s
                c_drift, c_max = min(c_drift, cap), min(c_max, cap)
            f = (c_drift * (min(n, soft) - lim) if lim < soft else 0.0) + (c_max * (n - soft) if n > soft else 0.0)
            f = -f / n
            out[i], out[i + 1], out[i + 2] = f * x, f * y, f * z
            self.clamps[kind if n > soft else "drift_" + kind] += 1
            hit = True
        return np.array(out) if hit else None

    def press_bounded(self, F_law: np.ndarray, F_inj: np.ndarray, d: np.ndarray) -> np.ndarray:
        """F_law + F_inj with its moment and force each scaled to the force bound, or to the law's
        own where that is more, in a space where d presses; elsewhere the plain sum.

        The injected damping opposes the TCP's motion, not the law's wrench: a tool sliding or
        turning under a pressing d (the wrist spun by a re-anchored d_R) meets it across the
        press, and the board would take the sum. d exists to press up to the bound, whatever
        the damping adds; without d (position control, teleop) the damping is never scaled."""
        L = self.limits
        F = F_law + F_inj
        for i, bound in ((0, L.moment_max), (3, L.force_max)):
            if not d[i : i + 3].any():
                continue
            n = _norm3(F[i : i + 3])
            limit = max(bound, _norm3(F_law[i : i + 3]))
            if n > limit:
                F[i : i + 3] *= limit / n
                self.clamps["press_damping" if i == 3 else "press_damping_moment"] += 1
        return F

    def _scale(self, d: list[float], i: int, bound: float, gain: float, kind: str) -> None:
        """Shrink d[i:i+3] in place so that gain |d[i:i+3]| <= bound."""
        x, y, z = d[i], d[i + 1], d[i + 2]
        n = gain * math.sqrt(x * x + y * y + z * z)
        if n > bound:
            self.clamps[kind] += 1
            f = bound / n
            d[i], d[i + 1], d[i + 2] = x * f, y * f, z * f

    # -- after the law ---------------------------------------------------------------------

    def command(self, tau: np.ndarray | None, dq: np.ndarray, t_ns: int) -> np.ndarray:
        """The torque to send: `tau` from the law (None when faulted) saturated and rate-limited."""
        L = self.limits
        if tau is not None and not math.isfinite(float(tau.sum())):
            self.fault("non-finite torque from the control law")
        if self.faults or tau is None:
            self.mode = "fault" if self.faults else self.mode
            target = -L.fault_damping * dq if math.isfinite(float(dq.sum())) else np.zeros(7)
        else:
            target = tau
            if self.mode == "hold":
                b = (t_ns - self._ramp_start_ns) * 1e-9 / L.hold_ramp_s if L.hold_ramp_s > 0.0 else 1.0
                if b < 1.0:
                    target = self._ramp_from + max(b, 0.0) * (target - self._ramp_from)
        # Saturate by a common factor, so the saturated torque still points the way the law asked.
        ratio = float((np.abs(target) * self._inv_tau_max).max())
        if ratio > 1.0:
            self.clamps["tau_limit"] += 1
            target = target * (1.0 / ratio)
        step = L.tau_rate * self._dt
        delta = target - self.tau
        if float(np.abs(delta).max()) > step:
            self.clamps["tau_rate"] += 1
            delta = np.minimum(np.maximum(delta, -step), step)
        # Within the limits already (a step toward a saturated target); the clip guards round-off.
        self.tau = np.minimum(np.maximum(self.tau + delta, self._neg_tau_max), L.tau_max)
        return self.tau.copy()
