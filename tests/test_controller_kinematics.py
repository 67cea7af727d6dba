"""FR3 kinematics: TCP frame, body Jacobian against finite differences, mass matrix, MuJoCo agreement."""

import importlib.resources
import math

import numpy as np
import pinocchio as pin
import pytest

from shared import fr3 as fr3_spec
from shared import se3
from shared.kinematics import FR3Kinematics


def random_configurations(kin, n, seed=0):
    rng = np.random.default_rng(seed)
    margin = 0.2
    return [rng.uniform(kin.q_min + margin, kin.q_max - margin) for _ in range(n)]


def test_spec_constants_match_the_urdf(kin):
    assert np.allclose(kin.q_min, fr3_spec.Q_MIN)
    assert np.allclose(kin.q_max, fr3_spec.Q_MAX)
    assert np.allclose(kin.tau_max, fr3_spec.TAU_MAX)
    assert np.allclose(kin.dq_max, fr3_spec.DQ_MAX)
    assert tuple(kin.model.names[1:]) == fr3_spec.JOINT_NAMES


def test_tcp_is_the_hand_frame_shifted_along_its_z(kin):
    """TCP = flange (link8) turned by -pi/4 about z (the Franka hand), then 0.1034 m along z."""
    data = kin.model.createData()
    for q in random_configurations(kin, 5):
        pin.framesForwardKinematics(kin.model, data, q)
        flange = data.oMf[kin.model.getFrameId("fr3_link8")].homogeneous
        offset = np.eye(4)
        offset[:3, :3] = se3.exp_so3(np.array([0.0, 0.0, -math.pi / 4]))
        offset[2, 3] = 0.1034
        assert np.allclose(kin.forward(q), flange @ offset, atol=1e-12)


def test_home_pose_points_down_in_front_of_the_base(kin):
    T = kin.forward(fr3_spec.HOME_Q)
    assert np.allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)  # approach axis down
    assert np.allclose(T[:3, 0], [1.0, 0.0, 0.0], atol=1e-9)  # q7 = pi/4 undoes the hand's -pi/4
    assert T[:3, 3] == pytest.approx([0.3069, 0.0, 0.4869], abs=2e-4)


def test_body_jacobian_matches_finite_differences_of_fk(kin):
    h = 1e-6
    for q in random_configurations(kin, 8, seed=1):
        kin.update(q, np.zeros(7))
        T_inv = se3.inverse(kin.forward(q))
        for i in range(7):
            e = np.zeros(7)
            e[i] = h
            plus = se3.log_se3(T_inv @ kin.forward(q + e))
            minus = se3.log_se3(T_inv @ kin.forward(q - e))
            assert np.allclose((plus - minus) / (2 * h), kin.J[:, i], atol=1e-7), f"column {i}"


def test_body_twist_is_jacobian_times_joint_velocity(kin):
    rng = np.random.default_rng(2)
    for q in random_configurations(kin, 4, seed=2):
        dq = rng.normal(size=7)
        kin.update(q, dq)
        assert np.allclose(kin.V, kin.J @ dq)
        # and it is the rate of the pose: T(q + dq h) ~ T(q) Exp(V h)
        h = 1e-6
        step = se3.log_se3(se3.inverse(kin.T) @ kin.forward(q + h * dq)) / h
        assert np.allclose(step, kin.V, atol=1e-5)


def test_mass_matrix_and_inverse(kin):
    for q in random_configurations(kin, 4, seed=3):
        kin.update(q, np.zeros(7))
        M = kin.mass_matrix()
        assert np.allclose(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0.0)
        assert np.allclose(M @ kin.Minv, np.eye(7), atol=1e-9)
        assert np.all(np.diag(M) >= np.array(fr3_spec.ARMATURE))  # rotor inertia included


def test_urdf_and_mujoco_model_agree():
    mujoco = pytest.importorskip("mujoco")
    assets = importlib.resources.files("franky_sim").joinpath("assets")
    spec = mujoco.MjSpec.from_file(str(assets.joinpath("fr3.xml")))
    spec.meshdir = str(assets.joinpath("meshes"))
    model = spec.compile()
    data = mujoco.MjData(model)
    kin = FR3Kinematics()
    hand = model.body("hand").id
    for q in [np.array(fr3_spec.HOME_Q), *random_configurations(kin, 6, seed=4)]:
        data.qpos[:7] = q
        mujoco.mj_forward(model, data)
        R = data.xmat[hand].reshape(3, 3)
        p = data.xpos[hand] + 0.1034 * R[:, 2]
        T = kin.forward(q)
        assert np.linalg.norm(T[:3, 3] - p) < 1e-3
        assert np.linalg.norm(se3.log_so3(R.T @ T[:3, :3])) < 1e-6
