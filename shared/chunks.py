"""Building MotionChunks the way the contract defines them (shared.messages.MotionChunk).

The reference trajectory always comes from integrating the twists from the start pose, so
that `poses` and `twists` can never disagree; `from_knots` goes the other way for planners
that think in poses (scripted operators, tests, benchmarks).
"""

from __future__ import annotations

import numpy as np

from shared import se3
from shared.messages import MotionChunk


def smoothstep(s: float) -> float:
    """3 s^2 - 2 s^3 on [0, 1], clamped: a path parameter that starts and stops with zero velocity."""
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


def from_twists(
    start: np.ndarray, twists: np.ndarray, dt: float, *, gripper, stiffness, displacement, **fields
) -> MotionChunk:
    """A chunk from a 4x4 start pose and (T, 6) body twists; `fields` are seq, stamps, task_id, policy."""
    twists = np.asarray(twists, dtype=float)
    poses = se3.integrate_body_twists(start, twists, dt)
    return MotionChunk(
        dt=dt,
        T=len(twists),
        start_pose=se3.matrix_to_pose(start),
        twists=twists,
        poses=np.stack([se3.matrix_to_pose(P) for P in poses]),
        gripper=np.asarray(gripper, float),
        stiffness=np.asarray(stiffness, float),
        displacement=np.asarray(displacement, float),
        **fields,
    )


def twists_through(knots: list[np.ndarray], dt: float) -> np.ndarray:
    """The constant body twists that carry each knot to the next in dt: (len(knots) - 1, 6)."""
    return np.array([se3.body_twist_between(a, b, dt) for a, b in zip(knots[:-1], knots[1:], strict=True)])


def from_knots(knots: list[np.ndarray], dt: float, **kwargs) -> MotionChunk:
    """A chunk through 4x4 poses: knots[0] is the start (at obs_stamp_ns), knots[i] the pose at i dt."""
    return from_twists(knots[0], twists_through(knots, dt), dt, **kwargs)
