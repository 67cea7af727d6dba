"""Safety layer: chunk validation, reference clamps, torque limits and rate, hold ramp, latched faults."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.controller.safety import SafetyLayer, SafetyLimits, validate_chunk
from services.controller.scheduler import Reference
from shared import se3
from shared.fr3 import HOME_Q, Q_MAX, TAU_MAX
from shared.messages import MotionChunk

MS = 1_000_000
Q = np.array(HOME_Q)
DQ = np.zeros(7)
T_HOME = np.eye(4)
T_HOME[:3, :3] = np.diag([1.0, -1.0, -1.0])
T_HOME[:3, 3] = [0.307, 0.0, 0.487]
TAU_MAX_A = np.array(TAU_MAX)


def chunk(obs_ns=1000 * MS, T=25, **over):
    fields = dict(
        seq=1,
        stamp_ns=obs_ns,
        obs_stamp_ns=obs_ns,
        T=T,
        start_pose=se3.matrix_to_pose(T_HOME),
        twists=np.zeros((T, 6)),
        poses=np.tile(se3.matrix_to_pose(T_HOME), (T, 1)),
        gripper=np.full(T, 0.04),
        stiffness=np.tile([30.0, 30, 30, 500, 500, 500], (T, 1)),
        displacement=np.zeros((T, 6)),
    )
    fields.update(over)
    return fields


def ref(k=(30, 30, 30, 500, 500, 500), d=(0, 0, 0, 0, 0, 0), pose=T_HOME, gripper=0.04):
    return Reference(pose.copy(), np.zeros(6), np.asarray(k, float), np.asarray(d, float), gripper, seq=1)


def test_valid_chunk_passes():
    assert validate_chunk(MotionChunk(**chunk()), 1000 * MS) is None


@pytest.mark.parametrize(
    "over, now, words",
    [
        (dict(stiffness=np.full((25, 6), np.nan)), 1000 * MS, "not finite"),
        (dict(poses=np.zeros((24, 7))), 1000 * MS, "shape"),
        (dict(twists=np.full((25, 6), np.inf)), 1000 * MS, "not finite"),
        (dict(stiffness=np.full((25, 6), -1.0)), 1000 * MS, "negative"),
        (dict(start_pose=np.array([0, 0, 0, 2.0, 0, 0, 0])), 1000 * MS, "quaternion"),
        ({}, 1000 * MS + 2600 * MS, "stale"),
        ({}, 1000 * MS - 2000 * MS, "future"),
    ],
)
def test_invalid_chunks_are_rejected_with_a_reason(over, now, words):
    bad = MotionChunk.model_construct(**chunk(**over))  # bypasses pydantic, as an in-process producer could
    reason = validate_chunk(bad, now)
    assert reason is not None and words in reason


def test_non_chunks_are_rejected():
    assert "MotionChunk" in validate_chunk({"seq": 1}, 0)


def first_reference(layer, r, t=0):
    return layer.reference(r, Q, DQ, T_HOME, t)


def test_stiffness_is_clamped_to_its_bounds():
    layer = SafetyLayer()
    out = first_reference(layer, ref(k=(1e6, 0.0, 100, 1e9, 0.0, 500)))
    L = layer.limits
    assert np.all(out.stiffness <= L.k_max) and np.all(out.stiffness >= L.k_min)
    assert layer.clamps["k_max"] == 1 and layer.clamps["k_min"] == 1


def test_displacement_and_implied_force_are_bounded():
    layer = SafetyLayer()
    out = first_reference(layer, ref(k=(300, 30, 30, 3000, 500, 500), d=(0, 0, 2.0, 0, 0, 0.5)))
    L = layer.limits
    d_rot, d_pos = np.linalg.norm(out.displacement[:3]), np.linalg.norm(out.displacement[3:])
    assert d_rot <= L.d_rot_max + 1e-12 and d_pos <= L.d_pos_max + 1e-12
    assert out.stiffness[0] * d_rot == pytest.approx(L.moment_max)  # 300 Nm/rad * 0.5 rad -> 10 Nm
    assert out.stiffness[3] * d_pos == pytest.approx(L.force_max)  # 3000 N/m * 0.1 m -> 40 N
    assert np.allclose(out.displacement[3:] / d_pos, [0, 0, 1])  # direction kept
    for kind in ("d_rot", "d_pos", "moment", "force"):
        assert layer.clamps[kind] == 1


def test_stiffness_changes_are_smoothed():
    layer = SafetyLayer()
    first_reference(layer, ref(k=(30, 30, 30, 200, 200, 200)), 0)
    ks = [first_reference(layer, ref(k=(30, 30, 30, 3000, 200, 200)), i * MS).stiffness[3] for i in range(1, 200)]
    steps = np.diff([200.0, *ks])
    assert steps.max() < 0.06 * 2800  # 1 ms against a 20 ms time constant
    assert np.all(steps >= 0.0) and ks[-1] == pytest.approx(3000.0, rel=1e-3)


def test_nonfinite_reference_falls_back_to_hold():
    layer = SafetyLayer()
    out = first_reference(layer, ref(k=(30, 30, 30, np.nan, 500, 500)))
    assert layer.mode == "hold" and layer.clamps["nonfinite_reference"] == 1
    assert np.allclose(out.pose, T_HOME) and np.all(np.isfinite(out.stiffness))


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (50, 7), elements=st.floats(-1e4, 1e4)), st.integers(1, 3))
def test_torque_stays_within_limits_and_rate(taus, dt_ms):
    layer = SafetyLayer()
    prev = np.zeros(7)
    for i, tau in enumerate(taus):
        t = i * dt_ms * MS
        layer.reference(ref(), Q, DQ, T_HOME, t)
        out = layer.command(tau, DQ, t)
        assert np.all(np.abs(out) <= TAU_MAX_A)
        step = layer.limits.tau_rate * (dt_ms * 1e-3 if i else layer.limits.dt_nominal)
        assert np.abs(out - prev).max() <= step + 1e-9
        prev = out


def test_saturation_keeps_the_torque_direction():
    layer = SafetyLayer(SafetyLimits(tau_rate=1e9))
    layer.reference(ref(), Q, DQ, T_HOME, 0)
    tau = np.array([174.0, -87.0, 0, 0, 6.0, 0, 0])
    out = layer.command(tau, DQ, 0)
    assert np.allclose(out, tau / 2.0) and layer.clamps["tau_limit"] == 1


def test_a_late_tick_may_step_more_but_not_unboundedly():
    layer = SafetyLayer()
    layer.reference(ref(), Q, DQ, T_HOME, 0)
    layer.command(np.zeros(7), DQ, 0)
    layer.reference(ref(), Q, DQ, T_HOME, 3 * MS)
    assert layer.command(np.full(7, 10.0), DQ, 3 * MS) == pytest.approx(np.full(7, 3.0))
    layer.reference(ref(), Q, DQ, T_HOME, 1000 * MS)  # a stall of a second
    assert layer.command(np.full(7, 10.0), DQ, 1000 * MS) == pytest.approx(np.full(7, 8.0))  # + dt_max worth


def drive(layer, tau_law, t0, n, r=None):
    out = []
    for i in range(n):
        t = t0 + i * MS
        layer.reference(r() if r else None, Q, DQ, T_HOME, t)
        out.append(layer.command(tau_law, DQ, t))
    return np.array(out)


def test_hold_holds_the_current_pose_and_ramps_in_from_the_last_command():
    layer = SafetyLayer()
    tracking = np.array([8.0, -6.0, 4.0, 5.0, 1.0, -1.0, 0.5])
    drive(layer, tracking, 0, 50, r=ref)  # tracking, settled on `tracking`
    assert layer.mode == "tracking" and np.allclose(layer.tau, tracking)
    T_now = T_HOME.copy()
    T_now[:3, 3] += [0.01, 0.0, 0.0]
    out = layer.reference(None, Q, DQ, T_now, 50 * MS)  # chunk went stale
    assert layer.mode == "hold"
    assert np.allclose(out.pose, T_now) and np.allclose(layer.hold_reference.stiffness, layer.limits.hold_stiffness)
    assert np.allclose(layer.hold_reference.displacement, 0.0)
    hold_law = np.zeros(7)
    taus = np.vstack([layer.command(hold_law, DQ, 50 * MS), drive(layer, hold_law, 51 * MS, 300)])
    steps = np.abs(np.diff(np.vstack([tracking, taus]), axis=0)).max(axis=1)
    assert steps.max() <= 1.0 + 1e-12
    ramp = int(layer.limits.hold_ramp_s * 1000)
    # the ramp is what sets the pace: well below the 1 Nm/ms limit, linear over hold_ramp_s
    assert np.abs(taus[ramp // 2] - 0.5 * tracking).max() < 0.05
    assert np.allclose(taus[ramp + 1 :], hold_law)


def test_start_up_ramps_in_from_zero():
    layer = SafetyLayer()
    taus = drive(layer, np.full(7, 5.0), 0, 300)
    assert layer.mode == "hold"
    assert np.abs(taus[0]).max() <= 0.03 and np.allclose(taus[-1], 5.0)


def test_fault_latches_reports_and_ramps_down_to_damping():
    layer = SafetyLayer()
    drive(layer, np.full(7, 5.0), 0, 250, r=ref)
    q_bad = Q.copy()
    q_bad[3] = Q_MAX[3] - 0.01  # 10 mrad from joint 4's upper limit
    assert layer.reference(ref(), q_bad, DQ, T_HOME, 250 * MS) is None
    assert layer.mode == "fault" and layer.faulted and "joint 4" in layer.faults[0]
    dq = np.full(7, 0.1)
    outs = []
    for i in range(1, 40):  # the state is fine again: the fault stays
        t = (250 + i) * MS
        assert layer.reference(ref(), Q, dq, T_HOME, t) is None
        outs.append(layer.command(None, dq, t))
    assert layer.mode == "fault" and len(layer.faults) == 1
    outs = np.array(outs)
    assert np.abs(np.diff(outs, axis=0)).max() <= 1.0 + 1e-12
    assert np.allclose(outs[-1], -layer.limits.fault_damping * dq)  # no motion commanded, only damping
    layer.reset()
    assert not layer.faulted and layer.reference(None, Q, DQ, T_HOME, 300 * MS) is not None
    assert layer.mode == "hold"


@pytest.mark.parametrize(
    "q, dq, pose_offset, words",
    [
        (np.full(7, np.nan), DQ, 0.0, "non-finite"),
        (Q, np.array([0, 0, 0, 0, 0, 0, 9.0]), 0.0, "speed"),
        (Q, DQ, 0.2, "tracking error"),
    ],
)
def test_state_faults(q, dq, pose_offset, words):
    layer = SafetyLayer()
    r = ref()
    r.pose = r.pose.copy()
    r.pose[0, 3] += pose_offset
    assert layer.reference(r, q, dq, T_HOME, 0) is None
    assert layer.faulted and words in layer.faults[0]
    out = layer.command(None, dq, 0)
    assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1.0


def test_rotation_tracking_fault():
    layer = SafetyLayer()
    r = ref()
    r.pose = T_HOME @ se3.exp_se3(np.array([0.0, 0.0, 1.0, 0, 0, 0]))
    assert layer.reference(r, Q, DQ, T_HOME, 0) is None and "rad" in layer.faults[0]
    layer = SafetyLayer()
    r.pose = T_HOME @ se3.exp_se3(np.array([0.0, 0.0, 0.5, 0, 0, 0]))
    assert layer.reference(r, Q, DQ, T_HOME, 0) is not None


def test_nonfinite_law_torque_faults_without_a_jump():
    layer = SafetyLayer()
    drive(layer, np.full(7, 2.0), 0, 300, r=ref)
    layer.reference(ref(), Q, DQ, T_HOME, 300 * MS)
    out = layer.command(np.full(7, math.nan), DQ, 300 * MS)
    assert layer.faulted and np.abs(out - 2.0).max() <= 1.0 + 1e-12


def test_external_fault_is_reported():
    layer = SafetyLayer()
    layer.fault("robot reflex: cartesian_reflex")
    assert layer.reference(ref(), Q, DQ, T_HOME, 0) is None
    assert layer.faults == ["robot reflex: cartesian_reflex"]


def test_gripper_is_clamped():
    layer = SafetyLayer()
    assert first_reference(layer, ref(gripper=0.5)).gripper == pytest.approx(0.08)
    assert layer.clamps["gripper"] == 1


def test_injected_damping_adds_no_force_beyond_the_bound_while_d_presses():
    """The damping injected against a sliding tool may not push the press past the force bound
    (nor the moment past its bound); it is never scaled without d, nor where it only opposes."""
    layer = SafetyLayer(SafetyLimits())
    L = layer.limits
    law = np.array([0.0, 0.0, 9.0, 0.0, 0.0, 38.0])  # pressing along z, close to both bounds
    across = np.array([0.0, 6.0, 0.0, 25.0, 0.0, 0.0])  # damping against a slide along x, a turn about y
    d = np.array([0.1, 0.0, 0.3, 0.0, 0.0, 0.1])
    total = layer.press_bounded(law, across, d)
    assert np.linalg.norm(total[3:]) == pytest.approx(L.force_max)
    assert np.linalg.norm(total[:3]) == pytest.approx(L.moment_max)
    assert np.linalg.norm(law[3:] + across[3:]) > 1.1 * L.force_max  # what the sum alone would press
    assert layer.clamps["press_damping"] == 1 and layer.clamps["press_damping_moment"] == 1
    # no d: position control and teleop keep the whole damping
    np.testing.assert_array_equal(layer.press_bounded(law, across, np.zeros(6)), law + across)
    # damping that takes force away from the press is kept whole
    against = np.array([0.0, 0.0, -2.0, 0.0, 0.0, -10.0])
    np.testing.assert_array_equal(layer.press_bounded(law, against, d), law + against)
    # a law above the bound (the reference's own error, d = 0 would give as much) is not cut
    strong = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 55.0])
    assert np.linalg.norm(layer.press_bounded(strong, across, d)[3:]) == pytest.approx(55.0)
