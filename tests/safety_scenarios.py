"""Adversarial chunk streams and step responses against the in-process MuJoCo FR3 (lockstep).

Shared by the safety tests (`test_controller_motion_safety.py`) and the controller benchmark
(`benchmarks/controller.py`), which prints their figures. Everything runs the real tick
(`EdgeController` in a `ControlLoop`) against the real sim; nothing is mocked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from fixtures.chunks import chunk_of_knots

from services.controller.backends import SimInprocBackend
from services.controller.core import EdgeController
from services.controller.gic import GICGains, spring_potential
from services.controller.loop import ControlLoop
from services.controller.safety import SafetyLimits
from services.sim.env import SimEnv
from shared import chunks, limits, se3
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON

MS = 1_000_000
DT = CHUNK_DT_S
T_STEPS = CHUNK_HORIZON


def tcp(env) -> np.ndarray:
    return se3.pose_to_matrix(env.state().tcp_pose)


def still_chunk(seq: int, obs_ns: int, pose: np.ndarray, k, d, gripper: float = 0.04):
    """A chunk whose reference rests at `pose` for its whole horizon, with constant k and d."""
    return chunk_of_knots(seq, obs_ns, [pose] * (T_STEPS + 1), dt=DT, k=k, d=d, gripper=gripper)


def make_rig(
    task: str = "erase", seed: int = 0, gains: GICGains | None = None, limits_: SafetyLimits | None = None, **kw
):
    env = SimEnv(task, seed, cameras=())
    ctrl = EdgeController(gains=gains, limits=limits_, **kw)
    loop = ControlLoop(SimInprocBackend(env=env), ctrl, clock="lockstep")
    return env, loop


def settle_and_lift(env, loop, rise_m: float, seconds: float = 2.3) -> np.ndarray:
    """Hold for 0.3 s, then move the TCP `rise_m` straight up over 1.5 s (a planned chunk) and let
    it settle; returns the lifted pose (the reference the chunk ended on)."""
    for _ in range(300):
        loop.tick()
    start = tcp(env)
    lifted = start.copy()
    lifted[2, 3] += rise_m
    knots = [start] + [se3.interpolate_pose(start, lifted, min(1.0, (i + 1) / 15)) for i in range(T_STEPS)]
    loop.offer_chunk(
        chunks.from_knots(
            knots,
            DT,
            seq=0,
            stamp_ns=env.stamp_ns,
            obs_stamp_ns=env.stamp_ns,
            gripper=np.full(T_STEPS, 0.04),
            stiffness=np.tile([30.0, 30.0, 30.0, 1000.0, 1000.0, 1000.0], (T_STEPS, 1)),
            displacement=np.zeros((T_STEPS, 6)),
        )
    )
    for _ in range(int(seconds * 1000)):
        loop.tick()
    return lifted


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@dataclass
class StreamResult:
    peak_speed_mps: float = 0.0  # TCP speed
    peak_force_n: float = 0.0  # contact force at the TCP (while a contact is active)
    travel_m: float = 0.0  # TCP distance from its start
    contact: bool = False  # the tool met the scene
    safety_stop: str = ""  # the sim's reflex, if it tripped
    faults: list[str] = field(default_factory=list)
    rejected: int = 0
    last_rejection: str = ""
    clamps: dict = field(default_factory=dict)


def clamp_stream(
    walk_m: float = 0.0,
    seconds: float = 12.0,
    rise_m: float = 0.1,
    hold_contact_s: float = 1.0,
    every_ms: int = 333,
    gains: GICGains | None = None,
    limits_: SafetyLimits | None = None,
    trace: list | None = None,
    on_tick=None,
) -> StreamResult:
    """A hostile policy: every `every_ms` (3 Hz) a chunk whose reference rests at the arm's
    measured pose (re-anchored, as a policy does on what it observes) and whose d sits at its
    clamps (|d_p| = D_POS_MAX, |d_R| = D_ROT_MAX, oblique axes) with the stiffness that makes
    |k d| the force bound. `walk_m` > 0 walks the reference `walk_m` further along d per chunk
    (from where the last chunk put it), so re-anchoring cannot hold the target back.

    The erase scene: the arm is first lifted `rise_m` above its start so that d drives it
    through free space onto the board; the stream runs until the tool has pressed on it for
    `hold_contact_s` (or `seconds` pass). `on_tick(loop)` is called after each of the stream's ticks."""
    env, loop = make_rig(gains=gains, limits_=limits_)
    L = loop.controller.safety.limits
    seq = 0
    settle_and_lift(env, loop, rise_m)
    # d in the TCP frame (z points down at the board): mostly down, obliquely; the rotation too.
    d_p = limits.D_POS_MAX * _unit([0.3, -0.3, 1.0])
    d_R = limits.D_ROT_MAX * _unit([1.0, -1.0, 1.0])
    k = [L.moment_max / limits.D_ROT_MAX] + [300.0] * 2 + [L.force_max / limits.D_POS_MAX] + [3000.0] * 2
    d = [*d_R, *d_p]
    res = StreamResult()
    start = tcp(env)[:3, 3]
    reference = tcp(env)
    every = max(1, int(every_ms))
    n_ticks = int(seconds * 1000)
    rejected0 = loop.chunks_rejected
    pressed = 0
    for i in range(n_ticks):
        if i % every == 0:
            seq += 1
            reference = tcp(env)
            if walk_m > 0.0:  # re-anchored, then walked ahead along d (base frame)
                reference[:3, 3] += walk_m * (reference[:3, :3] @ _unit(d_p))
            loop.offer_chunk(still_chunk(seq, env.stamp_ns, reference, k, d))
        loop.tick()
        if on_tick is not None:
            on_tick(loop)
        st = env.robot
        v = np.linalg.norm(st.tcp_twist()[3:])
        res.peak_speed_mps = max(res.peak_speed_mps, float(v))
        if env.data.nefc > 0:
            w = st.wrench_tcp()
            f = float(np.linalg.norm(w[3:]))
            if trace is not None:
                trace.append((i, f, float(v)))
            if f > 2.0:
                res.contact = True
                pressed += 1
            res.peak_force_n = max(res.peak_force_n, f)
        if st.reflex:
            res.safety_stop = st.reflex
            break
        if pressed >= hold_contact_s * 1000 or loop.controller.safety.faults:
            break
    res.travel_m = float(np.linalg.norm(tcp(env)[:3, 3] - start))
    res.faults = list(loop.controller.safety.faults)
    res.rejected = loop.chunks_rejected - rejected0
    res.last_rejection = loop.last_rejection
    res.clamps = dict(loop.controller.safety.clamps)
    env.close()
    return res


@dataclass
class PumpResult:
    injected_j: float  # energy the (k, d) changes put into the spring (what the tank meters)
    peak_mechanical_j: float  # the arm's kinetic energy + the spring's potential, peak
    initial_mechanical_j: float
    tank_bound_j: float


def pump_schedule(tank: bool, seconds: float = 6.0, half_period_chunks: int = 5) -> PumpResult:
    """An adversarial (k, d) schedule with the reference at rest in free space, switched at the
    chunk rate in step with the arm's swing (soft: 500 N/m and 5-14 kg resonate near 1 Hz):
    soft with d at its clamp along TCP x (the arm runs towards the virtual target), then stiff
    with d = 0 while the arm is far out (the spring, stretched, is made 11x stiffer), and again.
    Each stiffening multiplies the stretched spring's potential; without a tank that energy goes
    into the arm chunk after chunk.

    The drift allowance is lifted here (it would keep the arm near its reference and so hide the
    pump): this measures the tank alone. The hard TCP speed limit stays."""
    L = SafetyLimits(drift_speed_max=10.0, drift_rot_speed_max=10.0, energy_tank=tank)
    env, loop = make_rig("erase", 0, limits_=L)
    ctrl = loop.controller
    T0 = settle_and_lift(env, loop, 0.12, 2.0)  # away from the board: free space
    kin = ctrl.kinematics
    ctrl.safety.energy_drawn_j = 0.0  # only the schedule's energy counts
    ctrl.safety.energy_j = min(L.tank_initial_j, L.tank_max_j)

    def mechanical() -> float:
        dq = kin.dq
        kinetic = 0.5 * float(dq @ kin.mass_matrix() @ dq)
        ref = ctrl.last_reference
        if ref is None:
            return kinetic
        k, d = ref.stiffness.tolist(), ref.displacement.tolist()
        return kinetic + spring_potential(kin.T.tolist(), ref.pose.tolist(), k, d, ctrl.law.error_bound)

    initial = peak = mechanical()
    soft_k = [30.0, 30.0, 30.0, L.force_max / limits.D_POS_MAX, 3000.0, 3000.0]
    soft_d = [0.0, 0.0, 0.0, limits.D_POS_MAX, 0.0, 0.0]
    stiff_k = [30.0, 30.0, 30.0, 3000.0, 3000.0, 3000.0]
    seq = 1
    for i in range(int(seconds * 1000)):
        if i % 100 == 0:
            phase = (i // 100 // half_period_chunks) % 2
            k, d = (soft_k, soft_d) if phase == 0 else (stiff_k, [0.0] * 6)
            loop.offer_chunk(still_chunk(seq, env.stamp_ns, T0, k, d))
            seq += 1
        loop.tick()
        if i % 5 == 0:
            peak = max(peak, mechanical())
        if env.robot.reflex or ctrl.safety.faults:
            break
    drawn = ctrl.safety.energy_drawn_j
    env.close()
    return PumpResult(drawn, peak, initial, L.tank_max_j)


def step_response(axis: int, damping: str = "critical", step: float | None = None, seconds: float = 1.5) -> dict:
    """Free-space step of the reference along TCP axis `axis` (0-2 rotation, 3-5 translation):
    overshoot and the damping ratio of the second-order response that fits it best."""
    gains = GICGains(damping=damping)
    # The law's own damping: the drift allowance would otherwise set the pace of a step (a
    # reference jump with no planned motion is followed at `drift_speed_max`).
    L = SafetyLimits(drift_speed_max=10.0, drift_rot_speed_max=10.0)
    # No blend: a true step of the reference, with no reference twist for the damper to follow.
    env, loop = make_rig("erase", 0, gains=gains, limits_=L, blend_s=0.0)
    settle_and_lift(env, loop, 0.12, 2.0)
    start = tcp(env)
    twist = np.zeros(6)
    size = step if step is not None else (0.1 if axis < 3 else 0.02)
    twist[axis] = size
    goal = start @ se3.exp_se3(twist)
    k = [30.0, 30.0, 30.0, 500.0, 500.0, 500.0]
    # A step: the reference jumps to the goal (within the switch bound) and rests there.
    seq, samples = 1, []
    for i in range(int(seconds * 1000)):
        if i % 500 == 0:
            loop.offer_chunk(still_chunk(seq, env.stamp_ns, goal, k, [0.0] * 6))
            seq += 1
        loop.tick()
        X = tcp(env)
        xi = se3.log_se3(se3.inverse(start) @ X)  # (w, v) displacement from the start, TCP frame
        samples.append(float(xi[axis]))
    env.close()
    x = np.array(samples) / size
    t = np.arange(len(x)) * 1e-3
    overshoot = max(0.0, float(x.max()) - 1.0)
    zeta = fit_damping_ratio(t, x)
    return {"overshoot": overshoot, "zeta": zeta, "final": float(x[-1])}


def fit_damping_ratio(t: np.ndarray, x: np.ndarray) -> float:
    """The damping ratio of the unit step response of a second-order system (with a delay: the
    blend's) that fits x(t) best in least squares."""
    from scipy.optimize import least_squares

    def residual(p):
        zeta, wn, delay = p
        return _step2(np.clip(t - delay, 0.0, None), zeta, wn) - x

    best = None
    for zeta0 in (0.3, 0.7, 1.0, 1.5):
        for wn0 in (5.0, 15.0, 40.0):
            fit = least_squares(residual, [zeta0, wn0, 0.03], bounds=([0.05, 0.5, 0.0], [5.0, 200.0, 0.2]))
            if best is None or fit.cost < best.cost:
                best = fit
    return float(best.x[0])


def _step2(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    if abs(zeta - 1.0) < 1e-6:
        return 1.0 - (1.0 + wn * t) * np.exp(-wn * t)
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        return 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta * zeta) * np.sin(wd * t))
    s = math.sqrt(zeta * zeta - 1.0)
    r1, r2 = -wn * (zeta - s), -wn * (zeta + s)
    return 1.0 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2)
