"""Cup Dispense and Pick and Place in the MuJoCo sim: scripted sequences through `env.step` only.

Each episode's commands come from ScriptedArm (a test-only impedance loop); the scripts read
the task's state (button depth, cube pose) the way a policy would see it, and never write
to the simulation.
"""

import numpy as np
import pytest
from sim_scripts import ScriptedArm

from services.sim.env import SimEnv
from services.sim.tasks.cup_dispense import FINGERTIP_BELOW_TCP
from services.sim.tasks.pick_place import CUBE_HALF, TARGET_HALF

DOWN = np.array([0.0, 0.0, -1.0])


def run_out(env, seconds):
    """Hold the last command until the episode is decided or `seconds` have passed."""
    for _ in range(int(seconds / env.model.opt.timestep)):
        if env.status().state != "running":
            return
        env.step()


# --- cup_dispense -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def cup_env():
    e = SimEnv("cup_dispense", seed=0)
    yield e
    e.close()


def touch_button(env, speed=0.02):
    """Come down over the button and lower the closed fingertips at `speed` until they touch it."""
    arm, task = ScriptedArm(env), env.task
    T0 = env.robot.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    x, y = task.center
    z = task.button_top0 + FINGERTIP_BELOW_TCP + 0.01
    arm.move(p, [x, y, z], R, 0.6)
    while task.contact_force < 0.2:
        assert z > task.button_top0 - 0.01, "never touched the button"
        z -= speed * env.model.opt.timestep
        env.step(arm.torque([x, y, z], R))
    return arm, R


def press_to(env, depth, seconds, gain=3000.0):
    """Press down to `depth` (ramped in over 0.8 s), regulating the force on the measured depth:
    a pure force along z (no z spring) that integrates the depth error (`gain` in N/s per m)."""
    arm, R = touch_button(env)
    task, dt = env.task, env.model.opt.timestep
    x, y = task.center
    force = 0.0
    for i in range(int(seconds / dt)):
        force = max(0.0, force + gain * (depth * min(1.0, (i + 1) / 800) - task.depth) * dt)
        env.step(arm.torque([x, y, env.robot.tcp_pose()[2, 3]], R, DOWN * force))
        if env.status().state != "running":
            return


@pytest.mark.parametrize("seed", [0, 2])
def test_cup_dispense_a_steady_press_into_the_band_dispenses_a_cup(cup_env, seed):
    env = cup_env
    env.reset("cup_dispense", seed=seed)
    press_to(env, 0.015, seconds=3.0)
    st = env.status()
    assert st.state == "succeeded" and st.metric == 1.0 and st.reason == "cup dispensed", st.reason
    assert st.task == "cup_dispense" and st.instruction == "press the dispenser button to dispense a cup"
    task = env.task
    assert task.band_min <= task.depth <= task.band_max
    assert task.max_depth < task.jam_depth and task.max_force < task.force_max
    assert env.model.geom_group[task.cup_geom] == 0  # the cup is shown
    assert env.robot.reflex is None


def test_cup_dispense_pressing_too_shallow_does_nothing_and_times_out(cup_env):
    env = cup_env
    env.reset("cup_dispense", seed=0)
    env.task.time_limit_s = 3.0
    press_to(env, 0.008, seconds=4.0)
    run_out(env, 1.0)
    st = env.status()
    assert st.state == "failed" and st.reason == "timeout" and st.metric == 0.0
    assert 0.005 < env.task.max_depth < env.task.band_min  # it was pressed, just not far enough
    assert env.model.geom_group[env.task.cup_geom] == 3  # no cup


def test_cup_dispense_pressing_too_deep_jams_it(cup_env):
    env = cup_env
    env.reset("cup_dispense", seed=0)
    press_to(env, 0.026, seconds=3.0)
    st = env.status()
    assert st.state == "failed" and st.reason == "pressed too deep"
    assert env.task.max_force < env.task.force_max  # a slow press: the depth decides, not the force
    assert env.robot.reflex is None


def test_cup_dispense_a_stiff_jab_presses_too_hard_before_the_safety_stop(cup_env):
    env = cup_env
    env.reset("cup_dispense", seed=0)
    arm, task = ScriptedArm(env, kp=3000.0), env.task
    T0 = env.robot.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    goal = [*task.center, task.button_top0 + FINGERTIP_BELOW_TCP - 0.03]  # 3 cm into the button in 0.15 s
    arm.move(p, goal, R, 0.15)
    arm.hold(goal, R, 0.3, until=lambda: env.status().state != "running")
    st = env.status()
    assert st.state == "failed" and st.reason == "pressed too hard"
    assert task.depth < task.jam_depth  # the force, not the depth, ended it
    assert env.robot.reflex is None  # 30 N is the task's limit, below the robot's 60 N safety stop


def test_cup_dispense_seed_randomises_the_dispenser_and_is_repeatable():
    scenes = {}
    for seed in (0, 1, 0):
        env = SimEnv("cup_dispense", seed=seed, cameras=())
        button = env.model.body("dispenser_button").id
        scene = (env.task.stiffness, *env.data.xpos[button], *env.state().q)
        assert env.model.jnt_stiffness[env.model.joint("dispenser_button").id] == env.task.stiffness
        assert scenes.setdefault(seed, scene) == scene
        env.close()
    a, b = np.array(scenes[0]), np.array(scenes[1])
    assert abs(a[0] - b[0]) > 1.0 and np.linalg.norm(a[1:3] - b[1:3]) > 0.002


# --- pick_place -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pick_env():
    e = SimEnv("pick_place", seed=0)
    yield e
    e.close()


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp(env, offset=(0.0, 0.0)):
    """Open above the cube, turn the fingers to its yaw, come down to its centre, close, lift 8 cm."""
    arm, task = ScriptedArm(env), env.task
    T0 = env.robot.tcp_pose()
    R = rot_z(task.cube_yaw0) @ T0[:3, :3]
    pos, _ = task.cube_pose(env.data)
    x, y = pos[:2] + np.asarray(offset)
    above, at = np.array([x, y, 0.1]), np.array([x, y, CUBE_HALF])
    arm.move(T0[:3, 3], above, R, 0.8, gripper=0.08)
    arm.move(above, at, R, 0.8, gripper=0.08)
    arm.hold(at, R, 0.5, gripper=0.0)
    arm.move(at, above, R, 0.8, gripper=0.0)
    return arm, R, above


def carry_and_release(env, arm, R, start, xy, release_height):
    dest = np.array([xy[0], xy[1], 0.1])
    low = np.array([xy[0], xy[1], CUBE_HALF + release_height])
    arm.move(start, dest, R, 1.2, gripper=0.0)
    arm.move(dest, low, R, 0.6, gripper=0.0)
    arm.hold(low, R, 0.4, gripper=0.08)  # open
    arm.move(low, dest, R, 0.5, gripper=0.08)
    arm.hold(dest, R, 1.0, gripper=0.08, until=lambda: env.status().state != "running")


@pytest.mark.parametrize("seed", [0, 3])
def test_pick_place_grasp_by_friction_carry_and_set_down_on_the_target(pick_env, seed):
    env = pick_env
    env.reset("pick_place", seed=seed)
    task = env.task
    arm, R, above = grasp(env)
    assert task.lifted and task.touching_fingers(env.data)
    rel0 = task.cube_pose(env.data)[0] - env.robot.tcp_pose()[:3, 3]
    arm.hold(above, R, 0.5, gripper=0.0)  # held in the air by finger friction only
    rel1 = task.cube_pose(env.data)[0] - env.robot.tcp_pose()[:3, 3]
    assert np.linalg.norm(rel1 - rel0) < 1e-3  # no more than creep
    assert env.robot.measured_gripper_width() == pytest.approx(2 * CUBE_HALF, abs=1e-3)  # fingers on its faces
    carry_and_release(env, arm, R, above, task.target_xy, release_height=0.005)
    st = env.status()
    assert st.state == "succeeded" and st.metric == 1.0 and st.reason == "object placed on the target", st.reason
    assert st.task == "pick_place" and st.instruction == "put the cube on the target square"
    pos, _ = task.cube_pose(env.data)
    assert np.all(np.abs(pos[:2] - task.target_xy) <= TARGET_HALF)
    assert pos[2] == pytest.approx(CUBE_HALF, abs=1e-3) and not task.touching_fingers(env.data)


def test_pick_place_closing_beside_the_cube_picks_nothing_and_times_out(pick_env):
    env = pick_env
    env.reset("pick_place", seed=0)
    task = env.task
    task.time_limit_s = 6.0
    start, _ = task.cube_pose(env.data)
    arm, R, above = grasp(env, offset=(0.0, 0.07))  # beside the cube, across the fingers' closing axis
    assert not task.lifted and env.robot.measured_gripper_width() < 0.005  # closed on nothing
    carry_and_release(env, arm, R, above, task.target_xy, release_height=0.005)
    run_out(env, 3.0)
    st = env.status()
    assert st.state == "failed" and st.reason == "timeout" and st.metric == 0.0
    assert np.linalg.norm(task.cube_pose(env.data)[0] - start) < 0.005  # the cube never moved


def test_pick_place_releasing_far_from_the_target_fails(pick_env):
    env = pick_env
    env.reset("pick_place", seed=0)
    task = env.task
    arm, R, above = grasp(env)
    away = above[:2] + (above[:2] - task.target_xy) / np.linalg.norm(above[:2] - task.target_xy) * 0.06
    carry_and_release(env, arm, R, above, away, release_height=0.03)  # dropped from 3 cm
    run_out(env, 1.0)
    st = env.status()
    assert st.state == "failed" and st.reason == "object dropped outside the target" and st.metric == 0.0
    pos, _ = task.cube_pose(env.data)
    assert np.linalg.norm(pos[:2] - task.target_xy) > 0.15


def test_pick_place_seed_randomises_the_scene_and_is_repeatable():
    scenes = {}
    for seed in (0, 1, 0):
        env = SimEnv("pick_place", seed=seed, cameras=())
        cube = env.model.body("cube").id
        target = env.model.geom("target").id
        scene = (*env.data.xpos[cube], *env.data.xquat[cube], *env.model.geom_pos[target], *env.state().q)
        assert np.allclose(env.data.xpos[cube][:2], env.task.cube_xy0)
        assert scenes.setdefault(seed, scene) == scene
        env.close()
    a, b = np.array(scenes[0]), np.array(scenes[1])
    assert np.linalg.norm(a[:2] - b[:2]) > 0.01 and np.linalg.norm(a[7:9] - b[7:9]) > 0.01
