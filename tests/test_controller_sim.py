"""The edge controller closing the loop on the MuJoCo sim in process (`sim-inproc`, lockstep).

A scripted "policy" emits MotionChunks every 100 ms of sim time (T = 25, dt = 0.1 s), stamped in
sim time with the observation they were planned from: start_pose is the TCP pose observed then
(env.state(), the sim's own FK: ground truth independent of the controller's pinocchio model),
twists steer from there onto a desired path, poses are their integral (se3.integrate_body_twists).
The sim compensates gravity itself and has no joint friction (as the FR3's torque interface).
"""

import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from fixtures.chunks import chunk_of_knots  # noqa: E402

from services.controller.backends import SimInprocBackend  # noqa: E402
from services.controller.core import EdgeController  # noqa: E402
from services.controller.loop import ControlLoop  # noqa: E402
from services.sim.env import SimEnv  # noqa: E402
from services.sim.tasks.erase import FACE_BELOW_TCP  # noqa: E402
from shared import se3  # noqa: E402
from shared.messages import MotionChunk  # noqa: E402

DT = 0.1
T_STEPS = 25
CHUNK_EVERY = 100  # ticks (1 ms each) between chunks
K_TRACK = (30.0, 30.0, 30.0, 500.0, 500.0, 500.0)


def tcp(env) -> np.ndarray:
    return se3.pose_to_matrix(env.state().tcp_pose)


def chunk_towards(seq, obs_ns, start, desired, t_obs, k=K_TRACK, d=None, gripper=0.04, bad=None) -> MotionChunk:
    """A chunk from `start` whose knot i + 1 lies on desired(t_obs + (i + 1) dt).

    `d(t)` gives the displacement per knot (default 0). The twists are the constant body twists
    between consecutive knots, so integrating them from start reproduces the knots exactly.
    """
    knots = [start] + [desired(t_obs + (i + 1) * DT) for i in range(T_STEPS)]
    disp = np.zeros((T_STEPS, 6)) if d is None else np.array([d(t_obs + (i + 1) * DT) for i in range(T_STEPS)])
    return chunk_of_knots(seq, obs_ns, knots, dt=DT, k=k, d=disp, gripper=gripper)


class Rig:
    """Sim + backend + controller + lockstep loop, recording per-tick torque and TCP position."""

    def __init__(self, task="erase", seed=0):
        self.env = SimEnv(task, seed, cameras=("front",))
        self.loop = ControlLoop(SimInprocBackend(env=self.env), EdgeController(), clock="lockstep")
        self.taus: list[np.ndarray] = []
        self.modes: list[str] = []

    @property
    def t(self) -> float:
        return self.env.time_s

    def run(self, n, policy=None, probe=None):
        """n ticks; policy(tick_index) may return a chunk to offer before that tick."""
        for i in range(n):
            if policy is not None:
                chunk = policy(i)
                if chunk is not None:
                    self.loop.offer_chunk(chunk)
            out = self.loop.tick()
            self.taus.append(out.tau)
            self.modes.append(out.mode)
            if probe is not None:
                probe(i, out)

    def max_torque_step(self) -> float:
        return float(np.abs(np.diff(np.array(self.taus), axis=0)).max())


@pytest.fixture(scope="module")
def rig_factory():
    rigs = []

    def make(**kw):
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.env.close()


def circle_path(T0, t0, radius=0.05, speed=0.03, ramp=2.0):
    """A horizontal circle through T0's position, orientation fixed, speed ramped in smoothly.

    The arc length s(t) has a cosine speed ramp over `ramp` s, then runs at `speed`: peak
    tangential acceleration pi/2 * speed / ramp = 0.024 m/s^2, centripetal speed^2 / radius =
    0.018 m/s^2.
    """
    centre = T0[:3, 3] - np.array([radius, 0.0, 0.0])

    def arc(t):
        tau = max(0.0, t - t0)
        if tau < ramp:
            return speed * (tau - ramp / math.pi * math.sin(math.pi * tau / ramp)) / 2.0
        return speed * (tau - ramp / 2.0)

    def desired(t):
        phi = arc(t) / radius
        T = T0.copy()
        T[:3, 3] = centre + radius * np.array([math.cos(phi), math.sin(phi), 0.0])
        return T

    return desired


def test_free_space_tracking_of_a_circle(rig_factory):
    rig = rig_factory()
    rig.run(1200)  # hold ramps in, the nullspace posture term settles the elbow (see the report)
    T0 = tcp(rig.env)
    t0 = rig.t
    desired = circle_path(T0, t0)
    seq = iter(range(10**6))
    errors = []

    def policy(i):
        if i % CHUNK_EVERY == 0:
            return chunk_towards(next(seq), rig.env.stamp_ns, tcp(rig.env), desired, rig.t)
        return None

    def probe(i, out):
        if i % 10 == 0:
            errors.append(np.linalg.norm(tcp(rig.env)[:3, 3] - desired(rig.t)[:3, 3]))

    rig.run(5000, policy, probe)
    err = np.array(errors)
    # Quasi-static error budget at k_p = 500 N/m: the arm's Cartesian mass Lambda = (J M^-1 J^T)^-1
    # at this pose has translational eigenvalues 6-17 kg (reflected armature dominates), and the
    # path accelerates at most sqrt(0.024^2 + 0.018^2) = 0.03 m/s^2 (circle_path), so inertia
    # alone lags by m_eff a / k <= 17 * 0.03 / 500 = 1.0 mm; the joint damping (0.21 Nm s/rad at
    # ~0.1 rad/s) adds < 0.1 mm. The policy re-plans from the observed pose every 100 ms, so the
    # lag does not accumulate. Hence 1.5 mm. A wrong sign, a missing twist feed-forward (its
    # damping lag c v / k = 2 sqrt(500) 0.03 / 500 = 2.7 mm alone) or a lagging scheduler exceed it.
    print(f"tracking error: max {err.max() * 1e3:.2f} mm, mean {err.mean() * 1e3:.2f} mm")
    assert rig.loop.controller.safety.mode == "tracking"
    assert np.linalg.norm(tcp(rig.env)[:3, 3] - T0[:3, 3]) > 0.02  # it did move along the circle
    assert err.max() < 1.5e-3
    assert rig.max_torque_step() <= 1.0 + 1e-9


def descend_path(T0, t0, depth, duration=2.0):
    """Straight down (base -z) by `depth` with a cosine velocity profile, orientation fixed."""

    def desired(t):
        s = min(max((t - t0) / duration, 0.0), 1.0)
        T = T0.copy()
        T[2, 3] -= depth * 0.5 * (1.0 - math.cos(math.pi * s))
        return T

    return desired


def test_force_modulation_presses_the_eraser_with_k_times_d(rig_factory):
    """Reference on the board surface, d_p = 5 cm along TCP +z (into the board), k = 200 N/m along d.

    At rest in contact the law's force along d is k (d - (p - p_ref)) with p - p_ref the eraser's
    sub-millimetre penetration, so the board pushes back with 200 * 0.05 = 10 N.
    """
    rig = rig_factory()
    env = rig.env
    rig.run(1000)
    T0 = tcp(env)
    surface = env.task.board_top + FACE_BELOW_TCP  # TCP height with the eraser face on the board
    t_touch = rig.t + 2.0
    desired = descend_path(T0, rig.t, T0[2, 3] - surface)

    def d(t):  # 0 while approaching; then 0 -> 5 cm along TCP z over 0.5 s
        s = min(max((t - t_touch - 0.3) / 0.5, 0.0), 1.0)
        return [0.0, 0.0, 0.0, 0.0, 0.0, 0.05 * s]

    seq = iter(range(10**6))
    k_press = (30.0, 30.0, 30.0, 200.0, 500.0, 500.0)  # first translational entry: along d

    def policy(i):
        if i % CHUNK_EVERY == 0:
            k = K_TRACK if rig.t < t_touch else k_press
            return chunk_towards(next(seq), env.stamp_ns, tcp(env), desired, rig.t, k=k, d=d)
        return None

    forces, ft = [], []

    def probe(i, out):
        if i >= 3500:
            forces.append(env.task.contact_force)
            ft.append(env.state().wrench_tcp[5])

    rig.run(4000, policy, probe)
    force, ft_force = float(np.mean(forces)), float(np.mean(ft))
    print(f"contact force {force:.2f} N (F/T along TCP z {ft_force:.2f} N), std {np.std(forces):.3f} N")
    assert env.robot.reflex is None and rig.loop.controller.safety.mode == "tracking"
    assert 8.0 <= force <= 12.0  # 10 N within 20 %
    assert 8.0 <= ft_force <= 12.0  # the F/T sensor agrees: the robot pushes along its +z
    assert np.std(forces) < 1.0  # steady, not bouncing
    assert rig.max_torque_step() <= 1.0 + 1e-9


def push(env, force_world):
    """A pure force at the TCP on the hand body (xfrc_applied acts at the body's centre of mass)."""
    hand = env.robot.ids.hand_body
    p_tcp = env.data.site_xpos[env.robot.ids.tcp_site]
    arm = p_tcp - env.data.xipos[hand]
    env.data.xfrc_applied[hand, :3] = force_world
    env.data.xfrc_applied[hand, 3:] = np.cross(arm, force_world)


def test_directional_compliance_soft_axis_gives_k_ratio_more_displacement(rig_factory):
    rig = rig_factory()
    env = rig.env
    rig.run(1000)
    T0 = tcp(env)
    k_soft, k_stiff = 100.0, 500.0
    k = (30.0, 30.0, 30.0, k_soft, k_stiff, k_stiff)  # d = 0: compliance frame = TCP frame, soft along x
    seq = iter(range(10**6))
    force = 4.0
    state = {"f": np.zeros(3)}

    def policy(i):
        push(env, state["f"])
        if i % CHUNK_EVERY == 0:  # a policy holding T0 (planned from its reference, not the push)
            return chunk_towards(next(seq), env.stamp_ns, T0, lambda t: T0, rig.t, k=k)
        return None

    displacement = {}
    for axis, name in ((0, "soft"), (1, "stiff")):
        direction = T0[:3, axis]  # TCP x (soft) or y (stiff), in the base frame
        samples = []
        state["f"] = force * direction
        # Beyond the reference's planned speed (zero here) the TCP moves at most at the drift
        # allowance plus what the push overcomes of its damping: ~1-2 cm/s, so 4 cm take ~3 s.
        rig.run(5000, policy, lambda i, out, s=samples, u=direction: i >= 4500 and s.append(tcp(env)[:3, 3] @ u))
        displacement[name] = float(np.mean(samples) - T0[:3, 3] @ direction)
        state["f"] = np.zeros(3)
        rig.run(5000, policy)
    ratio = displacement["soft"] / displacement["stiff"]
    print(
        f"displacement soft {displacement['soft'] * 1e3:.2f} mm, stiff {displacement['stiff'] * 1e3:.2f} mm, "
        f"ratio {ratio:.2f} (k ratio {k_stiff / k_soft:.1f})"
    )
    assert displacement["soft"] == pytest.approx(force / k_soft, rel=0.25)  # 4 cm
    assert displacement["stiff"] == pytest.approx(force / k_stiff, rel=0.25)  # 8 mm
    assert ratio == pytest.approx(k_stiff / k_soft, rel=0.25)
    # Released: back on the reference (the elbow self-motion the push excited settles slowly).
    assert np.linalg.norm(tcp(env)[:3, 3] - T0[:3, 3]) < 3e-3


def test_continuity_through_switches_a_late_chunk_an_invalid_chunk_and_a_killed_policy(rig_factory):
    rig = rig_factory()
    env = rig.env
    ctrl = rig.loop.controller
    rig.run(1000)
    T0 = tcp(env)
    desired = circle_path(T0, rig.t, ramp=0.5)
    t_start = rig.t
    seq = iter(range(10**6))
    observed: list[tuple[int, np.ndarray, float]] = []  # (stamp, TCP pose, t) per tick, for the late chunk
    bad = {}

    def policy(i):
        observed.append((env.stamp_ns, tcp(env), rig.t))
        elapsed = rig.t - t_start
        if i % CHUNK_EVERY != 0 or elapsed > 1.55:  # the policy dies after 1.5 s
            return None
        if i == 1000:  # late: planned from an observation 60 ms old
            stamp, pose, t = observed[-61]
            return chunk_towards(next(seq), stamp, pose, desired, t)
        chunk = chunk_towards(next(seq), env.stamp_ns, tcp(env), desired, rig.t)
        if i == 1200:  # invalid: NaN twists, built bypassing validation
            fields = chunk.model_dump()
            fields["twists"] = np.full((T_STEPS, 6), np.nan)
            fields["seq"] = next(seq)
            bad["nan"] = MotionChunk.model_construct(**fields)
            return bad["nan"]
        if i == 1300:  # invalid: wrong shape
            fields = chunk.model_dump()
            fields["stiffness"] = np.ones((T_STEPS, 5))
            fields["seq"] = next(seq)
            return MotionChunk.model_construct(**fields)
        return chunk

    rejected_before = rig.loop.chunks_rejected
    hold_at = {}

    def probe(i, out):
        if out.mode == "hold" and "i" not in hold_at:
            hold_at["i"] = i

    # 1.5 s of chunks, then the last chunk's 2.5 s horizon runs out, then 1.5 s of hold.
    rig.run(5500, policy, probe)
    assert rig.loop.chunks_rejected - rejected_before == 2
    assert "twists: not finite" in rig.loop.last_rejection or "stiffness: shape" in rig.loop.last_rejection
    assert "i" in hold_at, "no hold after the policy died"
    assert 1500 + 2000 < hold_at["i"] < 1500 + 2700  # the last chunk ran to its horizon, then hold
    assert ctrl.safety.mode == "hold" and not ctrl.safety.faults
    taus = np.array(rig.taus[-5500:])
    max_step = float(np.abs(np.diff(taus, axis=0)).max())
    positions = []
    rig.run(1000, probe=lambda i, out: positions.append(tcp(env)[:3, 3]))
    drift = float(np.linalg.norm(positions[-1] - positions[0]))
    print(
        f"max torque step {max_step:.3f} Nm/ms, rate-limited ticks {ctrl.safety.clamps['tau_rate']}, "
        f"hold drift over 1 s {drift * 1e3:.3f} mm"
    )
    assert max_step <= 1.0 + 1e-9
    # The law itself is smooth through all of it: the 1 Nm/ms limiter hardly ever had to act.
    assert ctrl.safety.clamps["tau_rate"] <= 5
    assert drift < 1e-3  # the arm holds


def test_the_loop_keeps_its_start_up_objects_out_of_the_garbage_collector():
    """A full collection over a service's start-up objects takes ~14 ms: many missed ticks."""
    import gc

    env = SimEnv("erase", 0, cameras=())
    frozen = []
    loop = ControlLoop(
        SimInprocBackend(env=env),
        EdgeController(),
        clock="lockstep",
        on_tick=lambda *_: frozen.append(gc.get_freeze_count()),
    )
    gc.unfreeze()  # whatever froze before (a library, an earlier test)
    assert loop.run(max_ticks=20) == 20
    assert min(frozen) > 1000  # the model, the sim, the modules: frozen while it ran
    assert gc.get_freeze_count() == 0  # and given back to the collector afterwards
