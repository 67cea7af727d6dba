"""SE(3) toolkit against group identities, closed forms and finite differences."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared import se3

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
vec6 = arrays(np.float64, 6, elements=finite)


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])


# Rotation vectors with angle in [0, pi): including exactly tiny and nearly half-turn angles.
angles = st.one_of(
    st.floats(0.0, 1e-7),
    st.floats(1e-7, 1e-3),
    st.floats(1e-3, math.pi - 1e-3),
    st.floats(math.pi - 1e-3, math.pi - 1e-9),
)
rotvec = st.builds(lambda axis, a: unit(axis) * a, vec3, angles)
twist = st.builds(lambda w, v: np.concatenate([w, v]), rotvec, vec3)


def random_pose(w, p):
    T = np.eye(4)
    T[:3, :3] = se3.exp_so3(w)
    T[:3, 3] = p
    return T


pose = st.builds(random_pose, rotvec, vec3)


def expm(M, terms=40):
    """Reference matrix exponential by scaling and squaring of a Taylor series."""
    s = max(0, int(np.ceil(np.log2(max(np.abs(M).sum(), 1e-16)))) + 1)
    A = M / 2**s
    out, term = np.eye(len(M)), np.eye(len(M))
    for k in range(1, terms):
        term = term @ A / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


@given(vec3)
def test_hat_vee(w):
    assert np.allclose(se3.vee(se3.hat(w)), w)
    x = np.array([0.3, -1.2, 2.0])
    assert np.allclose(se3.hat(w) @ x, np.cross(w, x))
    assert np.allclose(se3.cross(w, x), np.cross(w, x))


@given(vec6)
def test_hat_vee_se3(xi):
    assert np.allclose(se3.vee_se3(se3.hat_se3(xi)), xi)


@given(rotvec)
def test_exp_so3_is_a_rotation_and_matches_matrix_exponential(w):
    R = se3.exp_so3(w)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R, expm(se3.hat(w)), atol=1e-9)


@given(rotvec)
def test_log_exp_so3_inside_injectivity_radius(w):
    assert np.allclose(se3.log_so3(se3.exp_so3(w)), w, atol=1e-7)


@given(rotvec)
def test_exp_log_so3(w):
    R = se3.exp_so3(w)
    assert np.allclose(se3.exp_so3(se3.log_so3(R)), R, atol=1e-9)


def test_log_so3_exactly_half_turn():
    for axis in np.eye(3):
        R = se3.exp_so3(math.pi * axis)
        w = se3.log_so3(R)
        assert np.linalg.norm(w) == pytest.approx(math.pi)
        assert np.allclose(se3.exp_so3(w), R, atol=1e-12)
    R = np.diag([-1.0, -1.0, 1.0])
    assert np.allclose(se3.exp_so3(se3.log_so3(R)), R)


@given(twist)
def test_exp_se3_matches_matrix_exponential(xi):
    assert np.allclose(se3.exp_se3(xi), expm(se3.hat_se3(xi)), atol=1e-8)


@given(twist)
def test_log_exp_se3(xi):
    assert np.allclose(se3.log_se3(se3.exp_se3(xi)), xi, atol=1e-6)


@given(pose)
def test_exp_log_se3(T):
    assert np.allclose(se3.exp_se3(se3.log_se3(T)), T, atol=1e-8)


@given(pose, pose)
def test_adjoint_of_product_is_product_of_adjoints(A, B):
    assert np.allclose(se3.adjoint(A @ B), se3.adjoint(A) @ se3.adjoint(B), atol=1e-9)


@given(pose, vec6)
def test_adjoint_transports_twists(T, xi):
    # T hat(xi) T^-1 = hat(Ad_T xi): the defining identity of the adjoint.
    lhs = T @ se3.hat_se3(xi) @ se3.inverse(T)
    assert np.allclose(se3.vee_se3(lhs), se3.adjoint(T) @ xi, atol=1e-9)


@given(pose)
def test_inverse(T):
    assert np.allclose(se3.inverse(T) @ T, np.eye(4), atol=1e-12)


@given(rotvec)
def test_left_jacobian_by_finite_differences(w):
    # d/de Exp(w + e) Exp(w)^-1 at e = 0 is J_l(w): the V matrix of exp_se3.
    J = np.zeros((3, 3))
    h = 1e-6
    R = se3.exp_so3(w)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        J[:, i] = se3.log_so3(se3.exp_so3(w + e) @ R.T) / h
    if np.linalg.norm(w) < math.pi - 1e-2:
        assert np.allclose(J, se3.left_jacobian_so3(w), atol=1e-4)
        assert np.allclose(se3.left_jacobian_inv_so3(w) @ se3.left_jacobian_so3(w), np.eye(3), atol=1e-8)


@given(rotvec)
def test_quaternion_round_trip(w):
    R = se3.exp_so3(w)
    q = se3.rot_to_quat(R)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert q[0] >= 0.0
    assert np.allclose(se3.quat_to_rot(q), R, atol=1e-12)
    # Half-angle identity: q = (cos(t/2), sin(t/2) n).
    theta = np.linalg.norm(w)
    assert q[0] == pytest.approx(math.cos(theta / 2), abs=1e-9)


def test_quaternion_rejects_zero():
    with pytest.raises(ValueError):
        se3.quat_to_rot(np.zeros(4))


@given(pose)
def test_pose_wire_round_trip(T):
    assert np.allclose(se3.pose_to_matrix(se3.matrix_to_pose(T)), T, atol=1e-12)


def _fine_step_reference(T0, twists, dt, substeps=400):
    """Euler integration of dT/dt = T hat(V) with re-orthonormalisation: independent of Exp."""
    T = T0.copy()
    out = []
    h = dt / substeps
    for V in twists:
        for _ in range(substeps):
            T = T @ (np.eye(4) + se3.hat_se3(V) * h + se3.hat_se3(V) @ se3.hat_se3(V) * h * h / 2)
            U, _, Vt = np.linalg.svd(T[:3, :3])
            T[:3, :3] = U @ Vt
        out.append(T.copy())
    return np.array(out)


@settings(max_examples=20, deadline=None)
@given(pose, arrays(np.float64, (5, 6), elements=st.floats(-1.0, 1.0)))
def test_twist_integration_matches_fine_step_reference(T0, twists):
    dt = 0.1
    exact = se3.integrate_body_twists(T0, twists, dt)
    ref = _fine_step_reference(T0, twists, dt)
    assert exact.shape == (5, 4, 4)
    assert np.allclose(exact, ref, atol=1e-5)


@given(pose, twist)
def test_body_twist_between_inverts_integration(T0, xi):
    dt = 0.1
    T1 = se3.integrate_body_twists(T0, [xi / dt], dt)[0]
    assert np.allclose(se3.exp_se3(se3.body_twist_between(T0, T1, dt) * dt), se3.exp_se3(xi), atol=1e-8)


@given(pose, twist, st.floats(0.0, 1.0))
def test_interpolation_follows_the_constant_twist_path(T0, xi, s):
    T1 = T0 @ se3.exp_se3(xi)
    assert np.allclose(se3.interpolate_pose(T0, T1, 0.0), T0, atol=1e-9)
    assert np.allclose(se3.interpolate_pose(T0, T1, 1.0), T1, atol=1e-7)
    assert np.allclose(se3.interpolate_pose(T0, T1, s), T0 @ se3.exp_se3(s * xi), atol=1e-7)


@given(st.lists(pose, min_size=1, max_size=5))
def test_batch_pose_conversion_matches_one_by_one(Ts):
    wire = np.stack([se3.matrix_to_pose(T) for T in Ts])
    assert np.allclose(se3.poses_to_matrices(wire), np.stack([se3.pose_to_matrix(p) for p in wire]), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rotvec, vec3, vec6, vec6)
def test_transform_wrench_is_the_adjoint_transpose_and_keeps_the_power(w, p, wrench, twist_b):
    from shared.wrench import transform_wrench

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = se3.exp_so3(w), p
    W_b = transform_wrench(wrench, T)
    assert np.allclose(W_b, se3.adjoint(T).T @ wrench, atol=1e-9)
    # The same power in both frames for the twist V_a = Ad_T V_b.
    assert W_b @ twist_b == pytest.approx(wrench @ (se3.adjoint(T) @ twist_b), abs=1e-7)


@settings(max_examples=40, deadline=None)
@given(rotvec, vec3, st.floats(0.0, 5.0))
def test_load_wrench_is_the_weight_and_its_moment_about_the_sensor(w, com, mass):
    from shared.wrench import GRAVITY, load_wrench

    R = se3.exp_so3(w)
    force = R.T @ (-mass * GRAVITY)  # what the sensor holds up, in its frame
    assert np.allclose(load_wrench(R, mass, com), np.concatenate([np.cross(com, force), force]), atol=1e-9)
