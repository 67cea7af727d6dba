"""GIC law (paper Appendix A.2): signs, directional stiffness, coordinate-freedom, twist error, nullspace."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from fixtures import gic_paper as paper
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.controller import gic
from shared import se3
from shared.compliance import compliance_frame
from shared.fr3 import HOME_Q
from shared.se3 import adjoint_apply, adjoint_inv_apply

vec3 = arrays(np.float64, 3, elements=st.floats(-1.0, 1.0))
small3 = arrays(np.float64, 3, elements=st.floats(-0.1, 0.1))
gains = arrays(np.float64, 6, elements=st.floats(1.0, 1000.0))


def pose(w, p):
    T = np.eye(4)
    T[:3, :3] = se3.exp_so3(np.asarray(w, dtype=float))
    T[:3, 3] = p
    return T


def fake_state(T, V=None):
    """An arm state for wrench-only checks: the wrench does not depend on J or M."""
    rng = np.random.default_rng(0)
    return SimpleNamespace(
        q=np.array(HOME_Q),
        dq=np.zeros(7),
        T=T,
        V=np.zeros(6) if V is None else V,
        J=rng.normal(size=(6, 7)),
        Minv=np.eye(7),
    )


def ref(T, twist=None, k=(30, 30, 30, 500, 500, 500), d=(0, 0, 0, 0, 0, 0)):
    return SimpleNamespace(
        pose=T,
        twist=np.zeros(6) if twist is None else np.asarray(twist, float),
        stiffness=np.asarray(k, float),
        displacement=np.asarray(d, float),
    )


def wrench(state, reference):
    return gic.GICController().compute_torque(state, reference)[1]


T_REF = pose([0.3, -0.2, 0.5], [0.4, 0.1, 0.3])


def test_zero_error_gives_zero_wrench():
    V = np.array([0.1, -0.2, 0.3, 0.05, 0.0, -0.02])
    assert np.allclose(wrench(fake_state(T_REF, V), ref(T_REF, V)), 0.0, atol=1e-12)


def test_translational_displacement_pushes_toward_the_virtual_target():
    # At the reference, d_p = 5 cm along TCP z, k_p = (200, 500, 500) in the compliance frame whose
    # first axis is along d: p_e = -d_p, so F = K d = 200 N/m * 0.05 m = 10 N along +z (TCP frame).
    F = wrench(fake_state(T_REF), ref(T_REF, k=(30, 30, 30, 200, 500, 500), d=(0, 0, 0, 0, 0, 0.05)))
    assert F == pytest.approx([0, 0, 0, 0, 0, 10.0], abs=1e-9)
    R_v, p_v = gic.virtual_target(T_REF[:3, :3], T_REF[:3, 3], np.array([0, 0, 0, 0, 0, 0.05]))
    base_force = T_REF[:3, :3] @ F[3:]
    assert np.allclose(np.cross(base_force, p_v - T_REF[:3, 3]), 0.0, atol=1e-12)
    assert base_force @ (p_v - T_REF[:3, 3]) > 0.0


def test_rotational_displacement_gives_k_times_d_torque():
    F = wrench(fake_state(T_REF), ref(T_REF, k=(20, 5, 5, 500, 500, 500), d=(0.1, 0, 0, 0, 0, 0)))
    assert F == pytest.approx([2.0, 0, 0, 0, 0, 0], abs=1e-9)


def test_position_error_against_a_stiff_and_a_soft_axis():
    # d along TCP x: the compliance frame is the TCP frame, k_p = (100 along x, 1000, 1000).
    k = (30, 30, 30, 100, 1000, 1000)
    d = (0, 0, 0, 0.01, 0, 0)
    for axis, stiffness in ((0, 100.0), (1, 1000.0), (2, 1000.0)):
        offset = np.zeros(3)
        offset[axis] = 0.002
        T = T_REF.copy()
        T[:3, 3] += T_REF[:3, :3] @ offset  # TCP moved 2 mm along one of its axes
        F = wrench(fake_state(T), ref(T_REF, k=k, d=d))
        expected = -stiffness * offset
        expected[0] += 100.0 * 0.01  # the displacement's push along x
        assert F[3:] == pytest.approx(expected, abs=1e-9)


@given(vec3.filter(lambda v: np.linalg.norm(v) > 1e-3), gains, small3)
def test_stiffness_in_rotated_compliance_frames(direction, k, offset):
    """K_p = R diag(k_p) R^T with R the rotation whose first axis is along d_p."""
    d = np.concatenate([np.zeros(3), 0.05 * direction / np.linalg.norm(direction)])
    R = compliance_frame(d[3:])
    assert np.allclose(R[:, 0], d[3:] / np.linalg.norm(d[3:]))
    T = T_REF.copy()
    T[:3, 3] += T_REF[:3, :3] @ offset
    F = wrench(fake_state(T), ref(T_REF, k=k, d=d))
    T_v = np.block([[T_REF[:3, :3], (T_REF[:3, 3] + T_REF[:3, :3] @ d[3:])[:, None]], [0, 0, 0, 1]])
    X_e = paper.pose_error(T, T_v)
    assert np.allclose(F[3:], -(R @ np.diag(k[3:]) @ R.T) @ X_e[3:], atol=1e-9)
    # eigen-structure: the displacement direction is an axis with stiffness k_p[0]
    K_p = R @ np.diag(k[3:]) @ R.T
    assert np.allclose(K_p @ R[:, 0], k[3] * R[:, 0])


@settings(max_examples=60)
@given(
    vec3,
    vec3,
    vec3,
    small3,
    vec3,
    small3,
    arrays(np.float64, 6, elements=st.floats(-0.5, 0.5)),
    arrays(np.float64, 6, elements=st.floats(-0.5, 0.5)),
    gains,
    small3,
    small3,
)
def test_wrench_is_coordinate_free(wg, pg, w, p, wd, pd, V, V_d, k, dR, dp):
    """Moving robot and reference by the same base-frame transform leaves the TCP-frame wrench."""
    G = pose(wg, pg)
    T = pose(w, p)
    # the reference within ~1 rad of the TCP: Log is discontinuous at a half turn, invariance is not the point there
    T_d = T @ pose(0.5 * np.asarray(wd), pd)
    r = ref(T_d, V_d, k, np.concatenate([dR, dp]))
    F = wrench(fake_state(T, V), r)
    r.pose = G @ T_d
    F_moved = wrench(fake_state(G @ T, V), r)
    assert np.allclose(F, F_moved, atol=1e-8 * (1.0 + np.abs(F).max()))


def test_pose_error_is_the_papers_decoupled_error():
    T = pose([0.1, 0.2, -0.1], [0.5, 0.0, 0.2])
    T_v = pose([0.0, 0.25, 0.0], [0.45, 0.05, 0.25])
    X_e = paper.pose_error(T, T_v)
    assert np.allclose(se3.exp_so3(X_e[:3]), T_v[:3, :3].T @ T[:3, :3])
    assert np.allclose(T[:3, :3] @ X_e[3:], T[:3, 3] - T_v[:3, 3])


def test_virtual_target_twist_is_the_body_twist_of_the_moving_virtual_target():
    V_d = np.array([0.3, -0.1, 0.2, 0.05, 0.1, -0.07])
    d = np.array([0.2, 0.0, -0.1, 0.03, -0.02, 0.05])
    D = pose(d[:3], d[3:])
    h = 1e-6
    X_v0 = T_REF @ D
    X_v1 = T_REF @ se3.exp_se3(V_d * h) @ D
    numeric = se3.log_se3(se3.inverse(X_v0) @ X_v1) / h
    assert np.allclose(paper.virtual_target_twist(V_d, d), numeric, atol=1e-6)


def test_twist_error_relative_to_the_virtual_target():
    V_d = np.array([0.3, -0.1, 0.2, 0.05, 0.1, -0.07])
    d = np.array([0.2, 0.0, -0.1, 0.03, -0.02, 0.05])
    R_v, p_v = gic.virtual_target(T_REF[:3, :3], T_REF[:3, 3], d)
    T_v = np.eye(4)
    T_v[:3, :3], T_v[:3, 3] = R_v, p_v
    T = pose([0.35, -0.1, 0.4], [0.42, 0.12, 0.28])
    V = np.array([0.0, 0.1, -0.2, 0.3, 0.0, 0.1])
    via_virtual = paper.twist_error(V, paper.virtual_target_twist(V_d, d), T, T_v)
    assert np.allclose(via_virtual, paper.twist_error(V, V_d, T, T_REF))
    # A TCP rigidly attached to the moving reference (X = X_d G) has no twist error.
    G = se3.inverse(T_REF) @ T
    V_attached = adjoint_inv_apply(G[:3, :3], G[:3, 3], V_d)
    assert np.allclose(paper.twist_error(V_attached, V_d, T, T_REF), 0.0, atol=1e-12)
    # damping opposes the velocity error: with no pose error, F = -C V_e
    F = wrench(fake_state(T_REF, V), ref(T_REF, np.zeros(6)))
    assert float(F @ V) < 0.0


def test_law_errors_match_the_explicit_virtual_target():
    """The per-tick form (one relative transform, D composed in floats) against the definitions."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        T = pose(rng.normal(size=3), rng.normal(size=3))
        T_d = T @ pose(0.4 * rng.normal(size=3), 0.1 * rng.normal(size=3))
        d = rng.normal(scale=0.2, size=6) * (rng.random(6) < 0.8)
        V, V_d = rng.normal(size=6), rng.normal(size=6)
        T_v = T_d @ pose(d[:3], d[3:])  # X_v = X_d D, built independently of gic
        R_v, p_v = T_v[:3, :3], T_v[:3, 3]
        R_g, p_g = gic.virtual_target(T_d[:3, :3], T_d[:3, 3], d)
        assert np.allclose(R_g, R_v, atol=1e-12) and np.allclose(p_g, p_v, atol=1e-12)
        X_e, V_e = gic.law_errors(T.tolist(), V.tolist(), T_d.tolist(), V_d.tolist(), d.tolist())
        assert np.allclose(se3.exp_so3(np.array(X_e[:3])), R_v.T @ T[:3, :3], atol=1e-10)
        assert np.allclose(X_e[3:], T[:3, :3].T @ (T[:3, 3] - p_v), atol=1e-12)
        G = se3.inverse(T) @ T_d
        assert np.allclose(V_e, V - se3.adjoint(G) @ V_d, atol=1e-12)


def test_adjoint_action_matches_the_matrix():
    rng = np.random.default_rng(5)
    for _ in range(20):
        T = pose(rng.normal(size=3), rng.normal(size=3))
        V = rng.normal(size=6)
        assert np.allclose(adjoint_apply(T[:3, :3], T[:3, 3], V), se3.adjoint(T) @ V)
        assert np.allclose(adjoint_inv_apply(T[:3, :3], T[:3, 3], V), se3.adjoint(se3.inverse(T)) @ V)


def test_nullspace_torque_is_dynamically_consistent(kin):
    rng = np.random.default_rng(6)
    q = np.array(HOME_Q) + rng.normal(scale=0.2, size=7)
    kin.update(q, np.zeros(7))
    tau0 = rng.normal(size=7)
    tau_null = gic.nullspace_torque(kin.J, kin.Minv, tau0, damping=0.0)
    assert np.allclose(kin.J @ kin.Minv @ tau_null, 0.0, atol=1e-10)  # no TCP acceleration
    assert np.linalg.norm(tau_null) > 1e-3  # and it is not trivially zero
    F = rng.normal(size=6)
    assert np.allclose(gic.nullspace_torque(kin.J, kin.Minv, kin.J.T @ F, damping=0.0), 0.0, atol=1e-9)
    # the damped projector stays bounded at a singularity (stretched-out elbow, q4 ~ 0)
    q_sing = np.array([0.0, 0.0, 0.0, -1e-6, 0.0, math.pi / 2, 0.0])
    kin.update(q_sing, np.zeros(7))
    assert np.all(np.isfinite(gic.nullspace_torque(kin.J, kin.Minv, tau0)))
    # undamped and rank-deficient (a zero Jacobian row): the Cholesky fails, least squares takes over
    kin.update(q, np.zeros(7))
    J = kin.J.copy()
    J[5] = 0.0
    tau_null = gic.nullspace_torque(J, kin.Minv, tau0, damping=0.0)
    assert np.all(np.isfinite(tau_null)) and np.allclose(J @ kin.Minv @ tau_null, 0.0, atol=1e-9)


def test_compute_torque_maps_the_wrench_through_the_body_jacobian(kin):
    q = np.array(HOME_Q) + 0.1
    kin.update(q, np.full(7, 0.05))
    T_d = kin.T @ pose([0.02, 0.0, -0.03], [0.01, -0.02, 0.005])
    law = gic.GICController(gic.GICGains(posture=np.array(HOME_Q)))
    tau, F, diag = law.compute_torque(kin, ref(T_d, np.zeros(6), d=(0, 0, 0.1, 0, 0, 0.02)))
    assert np.allclose(diag.tau_task, kin.J.T @ F)
    assert np.allclose(tau, diag.tau_task + diag.tau_null)
    # at the posture with the arm at rest the nullspace term vanishes
    kin.update(np.array(HOME_Q), np.zeros(7))
    _, _, diag = law.compute_torque(kin, ref(kin.T))
    assert np.allclose(diag.tau_null, 0.0, atol=1e-12)


def test_default_posture_is_where_the_first_tick_found_the_arm(kin):
    q0 = np.array(HOME_Q) + 0.2
    law = gic.GICController()
    kin.update(q0, np.zeros(7))
    _, _, diag = law.compute_torque(kin, ref(kin.T))
    assert np.allclose(diag.tau_null, 0.0, atol=1e-12) and np.allclose(law.posture, q0)
    kin.update(q0 + 0.1, np.zeros(7))
    _, _, diag = law.compute_torque(kin, ref(kin.T))
    assert np.abs(diag.tau_null).max() > 1e-3  # pulled back toward q0, not toward the new q
