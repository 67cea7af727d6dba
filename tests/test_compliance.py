"""Compliance frames and K, C of the paper (Appendix A.2)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared import se3
from shared.compliance import compliance_frame, in_frame, stiffness_and_damping, stiffness_damping_apply

direction = arrays(np.float64, 3, elements=st.floats(-5.0, 5.0)).filter(lambda v: np.linalg.norm(v) > 1e-3)
k_pos = arrays(np.float64, 6, elements=st.floats(0.1, 3000.0))


def angle(R):
    return np.linalg.norm(se3.log_so3(R))


@given(direction)
def test_first_axis_is_the_normalised_direction(d):
    R = compliance_frame(d)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 0], d / np.linalg.norm(d), atol=1e-12)


@given(direction, st.floats(-math.pi, math.pi))
def test_frame_is_the_closest_to_the_tcp_frame(d, phi):
    # Every frame with the same first axis is R Rx(phi); none is nearer to the identity.
    R = compliance_frame(d)
    other = R @ se3.exp_so3(np.array([phi, 0.0, 0.0]))
    assert angle(R) <= angle(other) + 1e-9
    # ... and its angle is the angle between e1 and d, the shortest geodesic.
    cos = d[0] / np.linalg.norm(d)
    assert angle(R) == pytest.approx(math.acos(np.clip(cos, -1, 1)), abs=1e-6)


def test_degenerate_directions():
    assert np.allclose(compliance_frame(np.zeros(3)), np.eye(3))
    assert np.allclose(compliance_frame(np.array([2.0, 0, 0])), np.eye(3))
    R = compliance_frame(np.array([-1.0, 0, 0]))
    assert np.allclose(R[:, 0], [-1, 0, 0]) and np.linalg.det(R) == pytest.approx(1.0)


@given(k_pos, arrays(np.float64, 6, elements=st.floats(-0.2, 0.2)))
def test_K_and_C_are_spd_with_the_given_eigenvalues(k, d):
    K, C = stiffness_and_damping(k, d)
    for blk in (slice(0, 3), slice(3, 6)):
        assert np.allclose(K[blk, blk], K[blk, blk].T)
        assert np.allclose(np.sort(np.linalg.eigvalsh(K[blk, blk])), np.sort(k[blk]), rtol=1e-9)
        assert np.allclose(np.sort(np.linalg.eigvalsh(C[blk, blk])), np.sort(2 * np.sqrt(k[blk])), rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(K) > 0)
    assert np.allclose(K[:3, 3:], 0) and np.allclose(K[3:, :3], 0)


@given(direction, arrays(np.float64, 3, elements=st.floats(1.0, 1000.0)))
def test_first_stiffness_acts_along_the_displacement(d, k):
    # K n = k_1 n: the contact axis gets the first (low) stiffness, in TCP coordinates.
    K, _ = stiffness_and_damping(np.concatenate([[1.0, 1.0, 1.0], k]), np.concatenate([[0, 0, 0], d]))
    n = d / np.linalg.norm(d)
    assert np.allclose(K[3:, 3:] @ n, k[0] * n, rtol=1e-9, atol=1e-9)


@given(
    st.builds(lambda w: se3.exp_so3(w), arrays(np.float64, 3, elements=st.floats(-3, 3))),
    arrays(np.float64, 3, elements=st.floats(0.0, 100.0)),
)
def test_in_frame_is_R_diag_RT(R, k):
    assert np.allclose(in_frame(R, k), R @ np.diag(k) @ R.T)


@given(
    k_pos,
    arrays(np.float64, 6, elements=st.floats(-0.2, 0.2)),
    arrays(np.float64, 6, elements=st.floats(-1, 1)),
    arrays(np.float64, 6, elements=st.floats(-1, 1)),
)
def test_per_tick_form_applies_the_same_K_and_C(k, d, x, v):
    """The controller's stiffness_damping_apply is K x + C v of stiffness_and_damping, frames and all."""
    d[rng_zero_mask(d)] = 0.0  # exercise the identity frame of a zero block too
    K, C = stiffness_and_damping(k, d)
    got = stiffness_damping_apply(k.tolist(), d.tolist(), x.tolist(), v.tolist())
    assert np.allclose(got, K @ x + C @ v, rtol=1e-9, atol=1e-9)


def rng_zero_mask(d):
    """Zero the rotational block when its first entry is negative: a data-driven half of the cases."""
    return slice(0, 3) if d[0] < 0 else slice(0, 0)


def test_negative_stiffness_is_refused():
    with pytest.raises(ValueError, match="non-negative"):
        stiffness_and_damping(np.array([1, 1, 1, -1, 1, 1.0]), np.zeros(6))
    with pytest.raises(ValueError, match="non-negative"):
        stiffness_damping_apply([1, 1, 1, -1, 1, 1.0], [0.0] * 6, [0.0] * 6, [0.0] * 6)
