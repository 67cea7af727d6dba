"""Controller safety under hostile chunk streams: motion bounds, passivity, damping (in-process MuJoCo FR3).

The scenarios live in `safety_scenarios.py` (the controller benchmark prints the same figures).
"""

import numpy as np
import pytest

pytest.importorskip("mujoco")

import safety_scenarios as sc  # noqa: E402

from services.controller.safety import SafetyLimits, validate_chunk  # noqa: E402
from shared import chunks, limits, se3  # noqa: E402


def test_a_stream_at_the_d_clamps_moves_slowly_and_presses_within_the_force_bound():
    """Reference re-anchored on the measured pose at 3 Hz, d at its clamps on oblique axes, the
    stiffness that makes |k d| the force bound: the arm drifts onto the board, never faster than
    the drift allowance lets the spring carry it, and presses there without a safety stop."""
    L = SafetyLimits()
    r = sc.clamp_stream()
    print(f"clamp stream: peak speed {r.peak_speed_mps:.3f} m/s, peak force {r.peak_force_n:.1f} N, {r.clamps}")
    assert r.contact and not r.safety_stop and not r.faults
    assert r.travel_m > 0.05  # it did move the arm: the bounds slow it, they do not freeze it
    assert r.peak_speed_mps < L.tcp_speed_max
    # the spring cannot transport the arm: the drift allowance plus what 40 N overcomes of the
    # injected damping (capped by the arm's inertia for stability), far below the speed limit
    assert r.peak_speed_mps < 0.4 * L.tcp_speed_max
    # The board's contact force: the commanded wrench (spring, damper and the damping injected
    # against the sliding, turning tool) is held to the force bound while d presses; only the
    # contact's dynamics come on top, within +10%.
    assert r.peak_force_n <= 1.1 * L.force_max
    assert r.clamps.get("drift_tcp_speed", 0) > 0 and r.clamps.get("force", 0) > 0
    assert r.clamps.get("press_damping", 0) > 0  # the injected damping met the bound, and was held to it


def test_a_walked_reference_cannot_pull_harder_than_the_largest_label():
    """The same, with each chunk's reference 5 cm ahead of the measured pose along d: the virtual
    target sits 20 cm from the arm, the spring's stretch is bounded to 15 cm."""
    L = SafetyLimits()
    r = sc.clamp_stream(walk_m=0.05)
    print(f"walked stream: peak speed {r.peak_speed_mps:.3f} m/s, peak force {r.peak_force_n:.1f} N, {r.clamps}")
    assert r.contact and not r.safety_stop and not r.faults
    assert r.peak_speed_mps < L.tcp_speed_max
    assert r.peak_force_n <= 1.1 * L.force_max
    assert r.clamps.get("target_distance", 0) > 0


def _chunk_from(start, knots, **kw):
    T = len(knots) - 1
    return chunks.from_knots(
        knots,
        0.1,
        seq=kw.get("seq", 1),
        stamp_ns=kw["obs"],
        obs_stamp_ns=kw["obs"],
        gripper=np.full(T, 0.04),
        stiffness=np.tile([30.0, 30.0, 30.0, 500.0, 500.0, 500.0], (T, 1)),
        displacement=np.zeros((T, 6)),
    )


def _shifted(T0, dp):
    T = T0.copy()
    T[:3, 3] += dp
    return T


@pytest.mark.parametrize(
    "case, words",
    [
        ("far", "reference speed"),  # poses 2 m from the start pose: 20 m/s
        ("fast", "reference speed"),  # 5 m/s
        ("box", "workspace"),  # through the mounting plane
        ("accel", "reference acceleration"),  # 0.45 m/s one way, then the other: 9 m/s^2
        ("jump", "switch jump"),  # starts 20 cm from where the arm is
    ],
)
def test_chunks_beyond_the_motion_bounds_are_refused_and_the_arm_does_not_move(case, words):
    env, loop = sc.make_rig()
    for _ in range(300):
        loop.tick()
    T0 = sc.tcp(env)
    obs = env.stamp_ns
    if case == "far":
        knots = [T0] + [_shifted(T0, [2.0, 0.0, 0.0])] * 25
    elif case == "fast":
        knots = [T0] + [_shifted(T0, [0.5 * (i + 1), 0.0, 0.0]) for i in range(25)]
    elif case == "box":
        knots = [T0] + [_shifted(T0, [0.0, 0.0, -0.02 * (i + 1)]) for i in range(25)]
    elif case == "accel":
        knots = [T0] + [_shifted(T0, [0.045 * ((i + 1) % 2), 0.0, 0.0]) for i in range(25)]
    else:
        start = _shifted(T0, [0.0, 0.2, 0.0])
        knots = [start] * 26
    chunk = _chunk_from(knots[0], knots, obs=obs)
    p0 = T0[:3, 3].copy()
    loop.offer_chunk(chunk)
    for _ in range(500):
        loop.tick()
    env.close()
    assert loop.chunks_rejected == 1 and loop.chunks_accepted == 0
    assert words in loop.last_rejection, loop.last_rejection
    assert np.linalg.norm(sc.tcp(env)[:3, 3] - p0) < 1e-3  # held where it was


def test_motion_bounds_accept_what_the_tasks_need():
    """A chunk at 0.2 m/s with a gentle start passes every bound."""
    T0 = se3.pose_to_matrix(np.array([0.3, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0]))
    knots = [T0] + [_shifted(T0, [0.02 * (i + 1) * min(1.0, (i + 1) / 5), 0.0, 0.0]) for i in range(25)]
    chunk = _chunk_from(T0, knots, obs=10**9)
    assert validate_chunk(chunk, 10**9) is None


def test_energy_tank_bounds_what_an_adversarial_k_d_schedule_puts_into_the_arm():
    with_tank = sc.pump_schedule(tank=True)
    without = sc.pump_schedule(tank=False)
    gained_tank = with_tank.peak_mechanical_j - with_tank.initial_mechanical_j
    gained_free = without.peak_mechanical_j - without.initial_mechanical_j
    print(
        f"adversarial k/d schedule: arm energy gained {gained_tank:.2f} J with the tank "
        f"(bound {with_tank.tank_bound_j} J), {gained_free:.2f} J without; (k, d) changes drew "
        f"{with_tank.injected_j:.1f} J gross with the tank, {without.injected_j:.1f} J without"
    )
    assert gained_tank <= with_tank.tank_bound_j * 1.05
    assert gained_free > 2.0 * gained_tank


@pytest.mark.parametrize("axis", [0, 3, 5], ids=["rot_x", "trans_x", "trans_z"])
def test_default_damping_is_critical_and_the_unit_mass_form_is_not(axis):
    crit = sc.step_response(axis, "critical")
    unit = sc.step_response(axis, "unit-mass")
    print(
        f"axis {axis}: critical zeta {crit['zeta']:.2f} overshoot {crit['overshoot']:.1%}; "
        f"unit-mass zeta {unit['zeta']:.2f} overshoot {unit['overshoot']:.1%}"
    )
    assert crit["overshoot"] <= 0.05
    assert 0.8 <= crit["zeta"] <= 1.3
    assert abs(crit["final"] - 1.0) < 0.03
    if axis >= 3:  # translation: 5-14 kg, where c = 2 sqrt(k) is far from critical
        assert unit["overshoot"] > 0.1 and unit["zeta"] < 0.6


def test_the_largest_label_passes_the_safety_layer_unclamped():
    """The displacement bound admits every label the converter can emit (one definition)."""
    L = SafetyLimits()
    assert L.d_pos_max >= limits.LABEL_FORCE_MAX / limits.K_LOW_MIN_P
    assert L.target_pos_max >= L.d_pos_max and L.target_rot_max >= L.d_rot_max
