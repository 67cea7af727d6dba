"""Pivot: a scripted push that follows the turning face tips the box up; wrong pushes fail."""

import math

import numpy as np
import pytest
from sim_scripts import ScriptedArm

from services.sim.env import SimEnv
from services.sim.tasks.pivot import FIXTURE_HOLD_N, PivotTask


def push(env, height, force, seconds=8.0, follow=True):
    """Push the box's far end face toward the fixture at `height`, following the face as it turns."""
    arm, task = ScriptedArm(env), env.task
    T0 = env.robot.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    P, L, y = task.pivot_edge, 2 * task.half[0], task.box_y
    r, phi0, off = math.hypot(L, height), math.atan2(height, L), 0.012
    start = np.array([P[0] + L + off + 0.01, y, P[1] + height])  # heights above the base plate
    arm.move(p, [start[0], y, p[2]], R, 0.5)
    arm.move([start[0], y, p[2]], start, R, 1.0)
    n = int(seconds / env.model.opt.timestep)
    for i in range(n):
        th = math.radians(95) * min(1.0, (i + 1) / n * 1.1) if follow else 0.0
        normal = np.array([math.cos(th), 0.0, math.sin(th)])
        contact = np.array([P[0] + r * math.cos(phi0 + th), y, P[1] + r * math.sin(phi0 + th)])
        env.step(arm.torque(contact + normal * (off - 0.004), R, -normal * force))
        if env.status().state != "running":
            return
    arm.hold(contact + normal * off, R, 1.0)


@pytest.fixture(scope="module")
def env():
    e = SimEnv("pivot", seed=1)
    yield e
    e.close()


@pytest.mark.parametrize("seed", [1, 2])
def test_a_push_that_follows_the_face_pivots_the_box_upright(env, seed):
    env.reset("pivot", seed=seed)
    push(env, height=0.035, force=10.0)  # the box weighs 0.15-0.35 kg
    st = env.status()
    assert st.state == "succeeded" and st.metric == 1.0, st.reason
    assert math.degrees(env.task.angle) >= 80.0


def test_pushing_at_the_bottom_edge_does_not_tip_it(env):
    env.reset("pivot", seed=1)
    env.task.time_limit_s = 6.0
    push(env, height=0.004, force=6.0, seconds=3.0, follow=False)
    while env.status().state == "running":
        env.step()
    st = env.status()
    assert st.state == "failed" and st.reason == "timeout"
    assert math.degrees(env.task.angle) < 10.0


def test_ramming_the_box_trips_the_safety_stop(env):
    env.reset("pivot", seed=1)
    push(env, height=0.035, force=90.0, follow=False)
    st = env.status()
    assert st.state == "failed" and st.reason.startswith("safety_stop")


def test_seed_moves_the_scene():
    a, b, c = SimEnv("pivot", seed=1), SimEnv("pivot", seed=2), SimEnv("pivot", seed=1)
    assert a.task.lip_x != b.task.lip_x and a.task.lip_x == c.task.lip_x
    for e in (a, b, c):
        e.close()


def test_a_push_beyond_the_clamps_hold_slips_the_fixture(env):
    env.reset("pivot", seed=1)
    push(env, height=0.035, force=40.0)  # 20 N pivots it (22 N on the fixture), 30 N still (29 N)
    st = env.status()
    assert st.state == "failed" and st.reason == "pressed too hard: the fixture's clamp slipped"
    assert env.task.fixture_peak > FIXTURE_HOLD_N


def test_the_box_length_is_drawn_perturbed_and_built():
    a, b = SimEnv("pivot", seed=1), SimEnv("pivot", seed=1, perturb=0)
    lo, hi = PivotTask.randomisation["box_half_x"]
    for e in (a, b):
        assert lo <= e.task.half[0] <= hi
        assert e.model.geom("pivot_box").size[0] == pytest.approx(e.task.half[0])
        # The box's -x end rests on the fixture's face, whatever its length.
        assert e.task.box_center0[0] - e.task.half[0] == pytest.approx(e.task.lip_x)
    assert a.task.half[0] != b.task.half[0] and "box_half_x" in b.perturbation
    for e in (a, b):
        e.close()
