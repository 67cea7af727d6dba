"""Label heuristic (paper App. B) and the F/T pipeline, on synthetic data with known answers."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.recorder.ft_pipeline import FTConfig, ToolLoad, clip_magnitude, compensate, lowpass, process, to_tcp
from services.recorder.labels import ROTATIONAL, TRANSLATIONAL, StiffnessRule, compliance_labels
from shared import se3
from shared.compliance import stiffness_and_damping
from shared.wrench import GRAVITY


@pytest.mark.parametrize("rule", [TRANSLATIONAL, ROTATIONAL], ids=["translational", "rotational"])
def test_k_low_at_and_around_the_breakpoints(rule):
    eps = 1e-6
    assert rule.k_low(0.0) == rule.k_max
    assert rule.k_low(rule.f_min - eps) == rule.k_max
    assert rule.k_low(rule.f_min) == pytest.approx(rule.k_max)
    assert rule.k_low(rule.f_min + eps) < rule.k_max
    mid = 0.5 * (rule.f_min + rule.f_max)
    assert rule.k_low(mid) == pytest.approx(0.5 * (rule.k_max + rule.k_min))
    assert rule.k_low(rule.f_max) == pytest.approx(rule.k_min)
    assert rule.k_low(rule.f_max + 10) == rule.k_min


def test_the_papers_parameters():
    assert (TRANSLATIONAL.k_max, TRANSLATIONAL.k_min, TRANSLATIONAL.f_min, TRANSLATIONAL.f_max) == (500, 200, 1, 15)
    assert (ROTATIONAL.k_max, ROTATIONAL.k_min, ROTATIONAL.f_min, ROTATIONAL.f_max) == (30, 10, 0.1, 2.5)
    with pytest.raises(ValueError):
        StiffnessRule(100, 200, 1, 15)


wrenches = arrays(np.float64, 6, elements=st.floats(-40, 40))


@given(wrenches)
def test_contact_axis_gets_k_low_and_d_reproduces_the_force(w):
    k, d = compliance_labels(w)
    for blk, rule in ((slice(0, 3), ROTATIONAL), (slice(3, 6), TRANSLATIONAL)):
        f = w[blk]
        mag = np.linalg.norm(f)
        k_low = rule.k_low(mag)
        assert k[blk][0] == pytest.approx(k_low) and np.all(k[blk][1:] == rule.k_max)
        assert np.linalg.norm(d[blk]) * k_low == pytest.approx(mag, abs=1e-9)  # d * k_low = |f|
        if mag > 1e-6:
            n = f / mag
            assert np.allclose(d[blk] / np.linalg.norm(d[blk]), n)  # d along the contact direction
    # In the TCP frame, K maps d back to the demonstrated wrench: the virtual spring presses with f.
    K, _ = stiffness_and_damping(k, d)
    assert np.allclose(K @ d, w, atol=1e-8)


def test_free_space_is_stiff_everywhere():
    k, d = compliance_labels(np.zeros((4, 6)))
    assert np.all(k[:, :3] == 30) and np.all(k[:, 3:] == 500) and np.all(d == 0)


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([se3.exp_so3(rng.normal(size=3)) for _ in range(n)])


def test_tool_weight_compensates_to_zero_in_any_pose():
    load = ToolLoad(mass=0.9, com=(0.01, -0.02, 0.05))
    R = random_rotations(50)
    # What the sensor reads when the tool only hangs there: it holds the weight and its moment.
    readings = np.stack(
        [
            np.concatenate(
                [se3.cross(np.array(load.com), -Ri.T @ (load.mass * GRAVITY)), -Ri.T @ (load.mass * GRAVITY)]
            )
            for Ri in R
        ]
    )
    assert np.abs(readings).max() > 5  # not trivially zero
    assert np.abs(compensate(readings, R, load)).max() < 1e-9


def test_inertial_compensation():
    load = ToolLoad(mass=1.0, com=(0.0, 0.0, 0.1))
    R = np.stack([np.eye(3)] * 3)
    acc = np.array([[0, 0, 0], [2.0, 0, 0], [0, 0, -3.0]])
    readings = np.stack([np.concatenate([se3.cross(np.array(load.com), a - GRAVITY), a - GRAVITY]) for a in acc])
    assert np.abs(compensate(readings, R, load, accel_w=acc)).max() < 1e-12


def test_a_contact_force_comes_out_in_the_tcp_frame():
    # Sensor at the flange, TCP 0.1034 m along its z axis (the Franka hand, no rotation).
    T_s_tcp = np.eye(4)
    T_s_tcp[2, 3] = 0.1034
    f_tcp = np.array([1.0, -2.0, 10.0])  # pushed at the TCP, expressed in TCP = sensor axes
    # At the sensor the same push also has a moment: r_tcp x f.
    w_s = np.concatenate([se3.cross(T_s_tcp[:3, 3], f_tcp), f_tcp])
    out = to_tcp(w_s[None], T_s_tcp)[0]
    assert np.allclose(out, np.concatenate([np.zeros(3), f_tcp]))
    # A rotated TCP frame sees the force in its own axes.
    T_rot = T_s_tcp.copy()
    T_rot[:3, :3] = se3.exp_so3(np.array([0, 0, np.pi / 2]))
    out = to_tcp(w_s[None], T_rot)[0]
    assert np.allclose(out[3:], T_rot[:3, :3].T @ f_tcp) and np.allclose(out[:3], 0, atol=1e-12)


def test_lowpass_removes_noise_and_keeps_the_step_without_lag():
    fs = 100.0
    t = np.arange(0, 4, 1 / fs)
    clean = np.where(t > 2, 10.0, 0.0)
    noisy = clean + np.random.default_rng(0).normal(scale=1.0, size=t.size)
    out = lowpass(noisy[:, None], fs, FTConfig(cutoff_hz=5.0))[:, 0]
    assert np.std(out[50:150] - clean[50:150]) < 0.3  # noise down from 1.0
    assert abs(np.interp(5.0, out[180:220], t[180:220]) - 2.0) < 0.02  # zero phase: the edge stays at 2 s
    with pytest.raises(ValueError, match="cutoff"):
        lowpass(noisy[:, None], fs, FTConfig(cutoff_hz=60.0))


def test_clipping_keeps_direction():
    w = np.array([[0, 0, 10.0, 60.0, 80.0, 0]])
    out = clip_magnitude(w, FTConfig(max_force=50.0, max_torque=5.0))[0]
    assert np.linalg.norm(out[3:]) == pytest.approx(50.0) and np.allclose(out[3:] / 50, [0.6, 0.8, 0])
    assert np.allclose(out[:3], [0, 0, 5.0])


def test_whole_chain():
    load = ToolLoad(mass=0.5, com=(0, 0, 0.03))
    n = 200
    R = np.stack([np.eye(3)] * n)
    T_s_tcp = np.eye(4)
    T_s_tcp[2, 3] = 0.1
    f_contact = np.array([0.0, 0.0, 8.0])
    weight_hold = -load.mass * GRAVITY
    readings = np.tile(
        np.concatenate(
            [se3.cross(np.array(load.com), weight_hold) + se3.cross(T_s_tcp[:3, 3], f_contact), weight_hold + f_contact]
        ),
        (n, 1),
    )
    out = process(readings, R, load, T_s_tcp, fs=100.0)
    assert np.allclose(out[:, 3:], f_contact, atol=1e-6) and np.allclose(out[:, :3], 0, atol=1e-6)
