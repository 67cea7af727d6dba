"""The tasks' declared randomisation and the scene as a perception system sees it.

Each task declares its randomisation (`Task.randomisation`, bounds per parameter) and which of
it is uncertain to a policy (`Task.uncertain`); seeds draw inside the bounds, repeatably;
`SimEnv(perturb=i)` re-draws only the uncertain parameters (the arm starts where the seed's
scene starts it); `SimEnv.scene()` is off by a constant, bounded perception error.
"""

import numpy as np
import pytest

from services.sim.env import SimEnv
from services.sim.tasks import TASKS
from services.sim.tasks.base import PERCEPTION_POS_M, PERCEPTION_ROT_DEG
from shared import se3

SEEDS = range(40)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_seeds_draw_every_declared_parameter_inside_its_bounds_and_repeatably(name):
    cls = TASKS[name]
    draws = [cls(np.random.default_rng(s)).params for s in SEEDS]
    for p, (lo, hi) in cls.randomisation.items():
        values = np.array([d[p] for d in draws])
        assert (values >= lo).all() and (values <= hi).all(), p
        assert values.std() > 0.15 * (hi - lo), f"{p} barely varies over seeds"
    assert cls(np.random.default_rng(7)).params == cls(np.random.default_rng(7)).params
    assert set(cls.uncertain) <= set(cls.randomisation)


def test_erase_board_height_and_tilt_vary_per_episode_as_declared():
    cls = TASKS["erase"]
    lo_h, hi_h = cls.randomisation["height"]
    assert lo_h <= -0.01 and hi_h >= 0.01  # at least +-1 cm
    for axis in ("pitch", "roll"):
        lo, hi = cls.randomisation[axis]
        assert np.degrees(hi) >= 4.0 and np.degrees(lo) <= -4.0  # at least +-4 deg
    assert set(cls.uncertain) == {"height", "pitch", "roll"}
    tops, tilts = [], []
    for s in range(12):
        env = SimEnv("erase", s, cameras=())
        board = env.true_scene().pose("board")
        tops.append(env.task.top_center[2])
        tilts.append(np.degrees(np.arccos(board[2, 2])))
        # The arm starts at the same height above the nominal board whatever the board does.
        assert env.robot.tcp_pose()[2, 3] == pytest.approx(env.task.start_tcp_pose()[2, 3], abs=2e-3)
        env.close()
    assert np.ptp(tops) > 0.012 and max(tilts) > 3.0


@pytest.mark.parametrize("name", sorted(TASKS))
def test_perturb_redraws_only_the_uncertain_parameters_and_keeps_the_start(name):
    base = SimEnv(name, 5, cameras=())
    moved = SimEnv(name, 5, cameras=(), perturb=0)
    other = SimEnv(name, 5, cameras=(), perturb=1)
    cls = TASKS[name]
    assert set(moved.perturbation) == set(cls.uncertain)
    for p, (lo, hi) in cls.randomisation.items():
        if p in cls.uncertain:
            assert moved.perturbation[p][0] == base.task.params[p]
            assert lo <= moved.task.params[p] <= hi and moved.task.params[p] != base.task.params[p]
            assert other.task.params[p] != moved.task.params[p]  # each evaluation episode its own
        else:
            assert moved.task.params[p] == base.task.params[p]
    np.testing.assert_allclose(moved.robot.tcp_pose(), base.robot.tcp_pose(), atol=1e-9)
    again = SimEnv(name, 5, cameras=(), perturb=0)
    assert again.task.params == moved.task.params  # repeatable
    for e in (base, moved, other, again):
        e.close()


def test_shift_displaces_named_parameters_by_fixed_amounts_and_refuses_what_it_cannot():
    """`SimEnv(shift=...)` (`compvla eval --shift`): the seed's scene with named parameters moved
    by exact amounts (what follows from them rebuilt), the rest and the arm's start unchanged."""
    from services.sim.tasks.base import SceneShiftError

    base = SimEnv("pivot", 5, cameras=())
    short = SimEnv("pivot", 5, cameras=(), shift={"box_half_x": -0.015})
    was = base.task.params["box_half_x"]
    assert short.perturbation == {"box_half_x": (was, pytest.approx(was - 0.015, abs=1e-12))}
    assert {p: v for p, v in short.task.params.items() if p != "box_half_x"} == {
        p: v for p, v in base.task.params.items() if p != "box_half_x"
    }
    size = short.model.geom("pivot_box").size[0]
    assert size == pytest.approx(was - 0.015) and base.model.geom("pivot_box").size[0] == pytest.approx(was)
    assert short.task.box_center0[0] == pytest.approx(base.task.box_center0[0] - 0.015)  # derived again
    np.testing.assert_allclose(short.robot.tcp_pose(), base.robot.tcp_pose(), atol=1e-9)
    with pytest.raises(SceneShiftError, match="pivot has no parameter 'height'; its declared parameters: lip_x"):
        SimEnv("pivot", 5, cameras=(), shift={"height": 0.01})
    lo, hi = TASKS["pivot"].randomisation["box_half_x"]
    with pytest.raises(SceneShiftError, match=rf"outside the admissible \[{lo - (hi - lo):g}, {hi + (hi - lo):g}\]"):
        SimEnv("pivot", 5, cameras=(), shift={"box_half_x": -(was - lo) - (hi - lo) - 1e-3})
    with pytest.raises(ValueError, match="exclusive"):
        SimEnv("pivot", 5, cameras=(), shift={"plate": 0.001}, perturb=0)
    for e in (base, short):
        e.close()


def test_the_scene_estimate_is_off_by_a_constant_bounded_error():
    errors = []
    for s in range(10):
        env = SimEnv("erase", s, cameras=())
        est, true = env.scene().pose("board"), env.true_scene().pose("board")
        dp = est[:3, 3] - true[:3, 3]
        dr = np.degrees(np.linalg.norm(se3.log_so3(est[:3, :3] @ true[:3, :3].T)))
        assert np.abs(dp).max() <= PERCEPTION_POS_M + 1e-9 and dr <= np.sqrt(3) * PERCEPTION_ROT_DEG + 1e-6
        for _ in range(200):
            env.step()
        np.testing.assert_allclose(env.scene().pose("board"), est, atol=1e-9)  # constant in the episode
        errors.append(np.abs(dp).max())
        env.close()
    assert max(errors) > 0.5 * PERCEPTION_POS_M  # a few mm, not zero
