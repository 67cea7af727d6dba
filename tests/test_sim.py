"""The MuJoCo sim in process: torque interface, gravity compensation, F/T, safety stop, erase task."""

import mujoco
import numpy as np
import pytest
from sim_scripts import ScriptedArm

from services.sim.env import SimEnv
from services.sim.model import TORQUE_LIMITS

DOWN = np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def env():
    e = SimEnv("erase", seed=3)
    yield e
    e.close()


def test_zero_torque_holds_the_arm_within_1mm_for_2s(env):
    env.reset("erase", seed=5)
    p0 = env.robot.tcp_pose()[:3, 3].copy()
    for _ in range(2000):
        env.step(np.zeros(7))
    assert np.linalg.norm(env.robot.tcp_pose()[:3, 3] - p0) < 1e-3
    assert env.time_s == pytest.approx(2.0)


def test_ft_reads_zero_in_free_space_and_the_pressing_force_in_contact(env):
    env.reset("erase", seed=3)
    arm, task = ScriptedArm(env), env.task
    T0 = env.robot.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    arm.hold(p, R, 0.3)
    assert np.linalg.norm(env.state().wrench_tcp) < 0.2  # compensated: the hand and eraser weigh ~8 N
    contact_z = task.board_top + 0.01
    arm.move(p, [p[0], p[1], contact_z + 0.005], R, 1.0)
    for i in range(1500):  # pure force along z (no z spring), ramped in: 10 N onto the board
        z = env.robot.tcp_pose()[2, 3]
        env.step(arm.torque([p[0], p[1], z], R, DOWN * 10.0 * min(1.0, (i + 1) / 500)))
    w = env.state().wrench_tcp
    # The TCP z axis points down: the robot pushes along +z of the TCP frame.
    assert w[5] == pytest.approx(10.0, rel=0.1)
    assert np.linalg.norm(w[3:5]) < 1.0
    assert task.contact_force == pytest.approx(10.0, rel=0.1)


def press_and_sweep(env, force, height=0.0, seconds=5.0):
    arm, task = ScriptedArm(env), env.task
    T0 = env.robot.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    z = task.board_top + 0.01 + height  # the board under the start (it is tilted: follow its plane)
    arm.move(p, [p[0], p[1], z + 0.01], R, 1.0)
    arm.move([p[0], p[1], z + 0.01], [p[0], p[1], z], R, 1.0)
    for i in range(500):
        env.step(arm.torque([p[0], p[1], z], R, DOWN * force * (i + 1) / 500))
        if env.status().state != "running":
            return
    x_end = task.cells[:, 0].max() + 0.04
    z_end = task.surface_z(x_end, p[1]) + 0.01 + height
    arm.move([p[0], p[1], z], [x_end, p[1], z_end], R, seconds, force=DOWN * force)


def test_erase_succeeds_with_a_firm_wipe(env):
    env.reset("erase", seed=4)
    press_and_sweep(env, force=10.0)
    st = env.status()
    assert st.state == "succeeded" and st.metric == 1.0 and st.task == "erase"
    assert st.instruction == "erase the whiteboard"


def test_erase_hovering_erases_nothing_and_times_out(env):
    env.reset("erase", seed=4)
    env.task.time_limit_s = 6.0
    press_and_sweep(env, force=0.0, height=0.01)  # clear of the tilted board's edges
    for _ in range(2000):
        env.step()
        if env.status().state != "running":
            break
    st = env.status()
    assert st.state == "failed" and st.reason == "timeout" and st.metric == 0.0
    assert not env.task.wiped.any()


def test_erase_pressing_too_hard_trips_the_safety_stop(env):
    env.reset("erase", seed=4)
    press_and_sweep(env, force=80.0)
    st = env.status()
    assert st.state == "failed" and st.reason.startswith("safety_stop")
    assert env.state().mode == "safety_stop"
    assert np.all(env.data.ctrl[env.robot.ids.arm_act] == 0.0)  # no torque after the stop


def test_lockstep_is_deterministic():
    rng = np.random.default_rng(0)
    torques = rng.normal(scale=2.0, size=(300, 7))
    runs = []
    for _ in range(2):
        e = SimEnv("erase", seed=11)
        for tau in torques:
            e.step(tau, 0.04)
        runs.append((e.data.qpos.copy(), e.data.qvel.copy(), e.state().wrench_tcp))
        e.close()
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)


def test_bad_torque_commands_keep_the_last_valid_one(env):
    env.reset("erase", seed=1)
    env.step(np.full(7, 1.0))
    env.step(np.array([np.nan] * 7))
    assert np.array_equal(env.robot.tau, np.full(7, 1.0))
    assert "non_finite_torque" in env.robot.log.faults and env.robot.log.rejected == 1
    env.step(np.ones(3))
    assert "torque_shape" in env.robot.log.faults
    env.step(np.full(7, 500.0))
    assert np.array_equal(env.robot.tau, TORQUE_LIMITS) and env.robot.log.clipped == 1


def test_gripper_width_is_clipped_and_followed(env):
    env.reset("erase", seed=1)
    env.step(None, 0.2)
    assert env.robot.gripper_width == 0.08


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown task 'wipe'; valid tasks: erase, pivot"):
        SimEnv("wipe")
    with pytest.raises(ValueError, match="unknown camera"):
        SimEnv("erase", cameras=("top",))


def test_cameras_render_at_their_rate(env):
    env.reset("erase", seed=2)
    frames = []
    for _ in range(1000):
        env.step()
        frames += env.frames_due()
    names = [f.name for f in frames]
    assert {n: names.count(n) for n in set(names)} == {"front": 10, "side": 10, "wrist": 10}
    f = frames[0]
    assert f.data.shape == (224, 224, 3) and f.data.dtype == np.uint8 and f.data.std() > 5  # not blank


def test_cameras_draw_the_arms_collision_geometry_by_default():
    """The default draws the FR3's collision geometry (what a CPU renderer draws in ~1 ms): no
    visual mesh (geom group 2) in the scene; `camera_geoms="visual"` draws those instead. The two
    images differ only where the arm is."""
    from services.sim.model import SceneOptions

    fast = SimEnv("erase", 0, options=SceneOptions(width=64, height=64))
    pretty = SimEnv("erase", 0, options=SceneOptions(width=64, height=64, camera_geoms="visual"))
    a, b = fast.render("front").data, pretty.render("front").data

    def drawn_groups(env):
        scene = env._renderer.scene
        return {int(env.model.geom_group[g.objid]) for g in scene.geoms[: scene.ngeom]}

    assert 2 not in drawn_groups(fast) and 3 in drawn_groups(fast)
    assert 2 in drawn_groups(pretty) and 3 not in drawn_groups(pretty)
    diff = np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 30
    assert 0 < diff.mean() < 0.2, diff.mean()  # the arm's pixels, not the scene's
    with pytest.raises(ValueError, match="unknown camera_geoms 'wire'"):
        SimEnv("erase", options=SceneOptions(camera_geoms="wire"))


def test_the_ft_calibration_is_the_sensor_to_tcp_transform_at_any_configuration(env):
    env.reset("pivot", seed=2)
    rng = np.random.default_rng(0)
    r = env.robot
    for _ in range(3):
        env.data.qpos[r.ids.arm_qpos] += rng.uniform(-0.3, 0.3, 7)
        mujoco.mj_forward(env.model, env.data)
        *_, T_s_tcp = r.ft_raw()
        T_w_s = np.eye(4)
        T_w_s[:3, :3] = env.data.site_xmat[r.ids.ft_site].reshape(3, 3)
        T_w_s[:3, 3] = env.data.site_xpos[r.ids.ft_site]
        assert np.allclose(T_w_s @ T_s_tcp, r.tcp_pose(), atol=1e-12)


def test_the_cameras_draw_what_mujocos_renderer_draws_across_resets_with_one_gl_context():
    """The renderer outlives a reset (one GL context; the meshes uploaded again only when they
    change): frame for frame the same images as a fresh mujoco.Renderer of each new scene."""
    from services.sim.model import CAMERA_GEOMS, SceneOptions

    env = SimEnv("erase", 0, options=SceneOptions(width=64, height=48))
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    for group in CAMERA_GEOMS["collision"]:
        option.geomgroup[group] = 1
    for task, seed in (("erase", 0), ("pivot", 3), ("cup_dispense", 1), ("erase", 5)):
        env.reset(task, seed)
        for _ in range(20):
            env.step()
        with mujoco.Renderer(env.model, 48, 64) as reference:
            for camera in ("front", "side", "wrist"):
                reference.update_scene(env.data, camera=camera, scene_option=option)
                assert np.array_equal(env.render(camera).data, reference.render()), (task, seed, camera)
    assert env._renderer.contexts_made == 1  # the tasks add primitives only: one upload of the meshes
    env.close()


def test_the_reflex_bound_on_the_tcp_wrench_holds_while_pressing_and_gripping(env):
    """The reflex computes the compensated wrench only where a bound from the raw reading says it
    could trip: that bound must hold, pressing on the board, shoved about, opening the hand."""
    env.reset("erase", seed=3)
    arm, task, r = ScriptedArm(env), env.task, env.robot
    T0 = r.tcp_pose()
    R, p = T0[:3, :3], T0[:3, 3].copy()
    z = task.board_top + 0.01
    arm.move(p, [p[0], p[1], z + 0.005], R, 0.5)
    rng = np.random.default_rng(1)
    margin = []
    for i in range(1500):
        push = DOWN * 40.0 * min(1.0, (i + 1) / 500) + rng.normal(0, 5.0, 3)  # with a shove sideways
        env.step(arm.torque([p[0], p[1], r.tcp_pose()[2, 3]], R, push), gripper=0.04 + 0.04 * np.sin(i / 100))
        w = r.wrench_tcp()
        f_bound, t_bound = r.tcp_wrench_bounds()
        margin.append((f_bound - np.linalg.norm(w[3:]), t_bound - np.linalg.norm(w[:3])))
        if env.status().state != "running":
            break
    margin = np.array(margin)
    assert margin.min() >= -1e-9, margin.min(axis=0)
    assert task.contact_force > 20.0  # it pressed
