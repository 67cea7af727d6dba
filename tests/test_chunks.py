"""shared.chunks: a chunk built through knots reproduces them, and its poses follow its twists."""

import numpy as np

from shared import chunks, se3


def test_from_knots_reproduces_the_knots():
    rng = np.random.default_rng(0)
    knots = [se3.exp_se3(rng.normal(scale=0.3, size=6)) for _ in range(6)]
    c = chunks.from_knots(
        knots,
        0.1,
        seq=1,
        stamp_ns=5,
        obs_stamp_ns=4,
        gripper=np.zeros(5),
        stiffness=np.ones((5, 6)),
        displacement=np.zeros((5, 6)),
    )
    assert c.T == 5 and c.dt == 0.1
    assert np.allclose(se3.pose_to_matrix(c.start_pose), knots[0])
    for pose, knot in zip(c.poses, knots[1:], strict=True):
        assert np.allclose(se3.pose_to_matrix(pose), knot, atol=1e-9)
    # poses are the twists integrated from start_pose, as the contract says
    integrated = se3.integrate_body_twists(knots[0], c.twists, c.dt)
    assert np.allclose(np.stack([se3.pose_to_matrix(p) for p in c.poses]), integrated, atol=1e-12)


def test_smoothstep_starts_and_stops_at_rest_and_clamps():
    from shared.chunks import smoothstep

    assert smoothstep(-1.0) == 0.0 and smoothstep(0.0) == 0.0 and smoothstep(0.5) == 0.5 and smoothstep(2.0) == 1.0
    h = 1e-6
    assert abs(smoothstep(h) / h) < 1e-5 and abs((1.0 - smoothstep(1.0 - h)) / h) < 1e-5  # zero slope at the ends
    xs = [i / 100 for i in range(101)]
    assert all(smoothstep(a) < smoothstep(b) for a, b in zip(xs, xs[1:], strict=False))
