"""The motion primitives (shared/motion.py) the scripted plans and operators compose: waypoint
timing and continuity at the joins, interpolation endpoints, orthonormal frames, press ramps
monotone and bounded by shared/limits.py, and the contact primitives' guards."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fixtures.messages import robot_state

from shared import limits, motion, se3
from shared.messages import RobotState, SceneObjects

DOWN = np.diag([1.0, -1.0, -1.0])  # TCP z pointing down


def state(stamp_ns: int) -> RobotState:
    return robot_state(stamp_ns, tcp_pose=(0.5, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0), gripper=0.0)


def scene(R=None, p=(0.5, 0.0, 0.05), half=(0.1, 0.1, 0.01)) -> SceneObjects:
    return SceneObjects(
        stamp_ns=0,
        count=1,
        names=["board"],
        poses=np.array([se3.matrix_to_pose(motion.pose(np.eye(3) if R is None else R, p))]),
        sizes=np.array([half]),
    )


def orthonormal(R: np.ndarray) -> bool:
    return np.allclose(R.T @ R, np.eye(3), atol=1e-12) and abs(np.linalg.det(R) - 1.0) < 1e-12


# --- frames -------------------------------------------------------------------------------------


@pytest.mark.parametrize("rot", [motion.rot_x, motion.rot_y, motion.rot_z])
def test_rotations_about_axes_are_orthonormal_and_keep_their_axis(rot):
    axis = {motion.rot_x: 0, motion.rot_y: 1, motion.rot_z: 2}[rot]
    for a in np.linspace(-4.0, 4.0, 17):
        R = rot(a)
        assert orthonormal(R)
        np.testing.assert_allclose(R[:, axis], np.eye(3)[axis], atol=1e-15)
        np.testing.assert_allclose(se3.log_so3(R)[axis], math.remainder(a, 2 * math.pi), atol=1e-9)
    np.testing.assert_allclose(motion.rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def test_pose_and_its_copies():
    R, p = motion.rot_y(0.3), np.array([0.1, 0.2, 0.3])
    T = motion.pose(R, p)
    assert T.shape == (4, 4) and np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], p)
    turned, lower = motion.with_rotation(T, DOWN), motion.with_z(T, 0.05)
    np.testing.assert_array_equal(turned[:3, 3], p)
    np.testing.assert_array_equal(turned[:3, :3], DOWN)
    np.testing.assert_array_equal(lower[:3, :3], R)
    assert lower[2, 3] == 0.05 and T[2, 3] == 0.3  # copies: T is left as it was


def test_turn_goes_from_one_rotation_to_the_other_and_stays_orthonormal():
    R0, R1 = DOWN, motion.rot_z(0.7) @ motion.rot_x(0.2) @ DOWN
    np.testing.assert_allclose(motion.turn(R0, R1, 0.0), R0, atol=1e-12)
    np.testing.assert_allclose(motion.turn(R0, R1, 1.0), R1, atol=1e-12)
    angles = [np.linalg.norm(se3.log_so3(R0.T @ motion.turn(R0, R1, s))) for s in np.linspace(0, 1, 11)]
    np.testing.assert_allclose(angles, np.linspace(0, 1, 11) * angles[-1], atol=1e-9)  # the geodesic, uniformly
    assert all(orthonormal(motion.turn(R0, R1, s)) for s in np.linspace(0, 1, 11))


def test_facing_turns_the_least_to_a_cubes_faces():
    for yaw in np.linspace(-3.0, 3.0, 25):
        R = motion.facing(motion.pose(motion.rot_z(yaw), [0.0, 0.0, 0.0]), DOWN)
        assert orthonormal(R)
        turned = math.atan2((R @ DOWN.T)[1, 0], (R @ DOWN.T)[0, 0])
        assert -math.pi / 4 - 1e-12 <= turned < math.pi / 4 + 1e-12
        assert abs(math.remainder(turned - yaw, math.pi / 2)) < 1e-9  # to a face


def test_scene_object_and_its_errors_name_the_task_and_what_is_missing():
    T, half = motion.scene_object(scene(), "board", "erase")
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.0, 0.05])
    np.testing.assert_allclose(half, [0.1, 0.1, 0.01])
    with pytest.raises(ValueError, match=r"erase: the scripted policy needs the scene objects"):
        motion.scene_object(None, "board", "erase")
    with pytest.raises(
        ValueError, match=r"pivot: the operator sees no 'pivot_box' in the scene objects \(objects: board\)"
    ):
        motion.scene_object(scene(), "pivot_box", "pivot", "the operator")


def test_a_tilted_plane_gives_the_height_of_its_top_face():
    R = motion.rot_y(0.08) @ motion.rot_x(-0.05)
    plane = motion.Plane.top_of(scene(R=R), "board", "erase", offset=0.01)
    top = np.array([0.5, 0.0, 0.05]) + R[:, 2] * 0.01
    for x, y in [(0.4, -0.1), (0.5, 0.0), (0.62, 0.07)]:
        p = np.array([x, y, plane.z(x, y) - 0.01])
        assert abs(R[:, 2] @ (p - top)) < 1e-12  # on the top face
    assert plane.z(top[0], top[1]) == pytest.approx(top[2] + 0.01, abs=1e-15)


def test_a_hinged_face_turns_about_its_edge():
    face = motion.HingedFace(edge_x=0.4, edge_z=0.0, y=0.1, length=0.2, height=0.035)
    np.testing.assert_allclose(face.point(0.0), [0.6, 0.1, 0.035], atol=1e-15)
    for tilt in np.linspace(0.0, math.radians(100.0), 9):
        p, n = face.point(tilt), face.normal(tilt)
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert np.linalg.norm(p[[0, 2]] - [0.4, 0.0]) == pytest.approx(math.hypot(0.2, 0.035))  # on the lever
        T = face.tcp(DOWN, tilt, 0.02)
        np.testing.assert_allclose(T[:3, 3], p + 0.02 * n)
        np.testing.assert_array_equal(T[:3, :3], DOWN)
    np.testing.assert_allclose(face.normal(math.pi / 2), [0.0, 0.0, 1.0], atol=1e-15)  # standing on its end


# --- timing -------------------------------------------------------------------------------------


def test_ramp_blend_and_move_seconds():
    assert motion.ramp(0.9, 1.0, start=1.0) == 0.0 and motion.ramp(2.5, 1.0, start=1.0) == 1.0
    assert motion.ramp(1.5, 1.0, start=1.0) == pytest.approx(0.5)
    values = [motion.ramp(t, 2.0, 0.5) for t in np.linspace(0.0, 3.0, 61)]
    assert all(b >= a for a, b in zip(values, values[1:], strict=False))
    a, b = np.array([0.0, 1.0]), np.array([2.0, 3.0])
    np.testing.assert_array_equal(motion.blend(a, b, 0.0), a)
    np.testing.assert_array_equal(motion.blend(a, b, 1.0), b)
    assert motion.move_seconds([0.0, 0.0], [0.3, 0.4], 1.0, peak_speed=0.2) == pytest.approx(1.5 * 0.5 / 0.2)
    assert motion.move_seconds([0.0, 0.0], [0.03, 0.04], 1.0, peak_speed=0.2) == 1.0


def test_clock_steps_are_never_negative_and_capped():
    clock = motion.Clock(max_step=0.02)
    assert clock.step(0.01) == pytest.approx(0.01)
    assert clock.step(0.005) == 0.0  # back in time: no step
    assert clock.step(1.0) == 0.02  # a stall: no leap
    assert clock.t == 1.0
    assert motion.Clock().step(5.0) == 5.0


def path() -> motion.Waypoints:
    T0 = motion.pose(DOWN, [0.5, 0.0, 0.3])
    target = motion.pose(motion.rot_z(0.4) @ DOWN, [0.6, 0.1, 0.05])
    return (
        motion.Waypoints(T0, 0.08, start=2.0)
        .approach(target, over_z=0.15, seconds=(1.2, 1.0))
        .grip(0.8, 0.0)
        .retreat(0.15, 1.0, phase="lift")
        .release(0.6, 0.08, up_z=0.25, up_s=0.8)
    )


def test_waypoint_timing_chains_the_segments():
    wp = path()
    segs = wp.segments
    assert [s.phase for s in segs] == ["approach", "approach", "grasp", "lift", "release", "retreat"]
    assert segs[0].start == 2.0 and wp.end == pytest.approx(2.0 + 1.2 + 1.0 + 0.8 + 1.0 + 0.6 + 0.8)
    for a, b in zip(segs, segs[1:], strict=False):
        assert b.start == a.end and b.A is a.B  # each segment starts where the last ended
    assert [s.gripper for s in segs] == [0.08, 0.08, 0.0, 0.0, 0.08, 0.08]
    over, down = segs[0].B, segs[1].B
    np.testing.assert_array_equal(over[:3, :3], down[:3, :3])
    np.testing.assert_array_equal(over[:2, 3], down[:2, 3])  # over the target, then straight down
    assert over[2, 3] == 0.15 and down[2, 3] == 0.05 and segs[3].B[2, 3] == 0.15
    assert wp.segment(0.0) is segs[0] and wp.segment(wp.end + 0.1) is None


def test_waypoints_hit_their_endpoints_and_join_continuously():
    wp = path()
    T, g = wp.at(wp.start)
    np.testing.assert_allclose(T, wp.segments[0].A, atol=1e-12)
    assert g == 0.08
    for seg in wp.segments:
        np.testing.assert_allclose(wp.at(seg.end)[0], seg.B, atol=1e-12)
        eps = 1e-4  # continuity at the join, in pose and (at rest there) in velocity
        before, after = wp.at(seg.end - eps)[0], wp.hold(seg.end + eps)[0]
        assert np.abs(before - seg.B).max() < 1e-6 and np.abs(after - seg.B).max() < 1e-6
    assert wp.at(wp.end + 0.01) is None
    T_end, g_end = wp.hold(wp.end + 5.0)
    np.testing.assert_array_equal(T_end, wp.last[0])
    assert g_end == 0.08
    # Along the way the poses stay rigid transforms.
    for t in np.linspace(wp.start, wp.end, 40):
        assert orthonormal(wp.hold(t)[0][:3, :3])


def test_approach_through_a_via_and_its_count_check():
    T0 = motion.pose(DOWN, [0.5, 0.0, 0.3])
    beside, start = motion.pose(DOWN, [0.56, 0.0, 0.05]), motion.pose(DOWN, [0.52, 0.0, 0.05])
    wp = motion.Waypoints(T0).approach(start, over_z=0.3, via=beside, seconds=(0.6, 0.8, 0.6))
    ends = [s.B[:3, 3].tolist() for s in wp.segments]
    assert ends == [[0.56, 0.0, 0.3], [0.56, 0.0, 0.05], [0.52, 0.0, 0.05]]
    with pytest.raises(ValueError, match="3 moves"):
        motion.Waypoints(T0).approach(start, over_z=0.3, via=beside, seconds=(0.6, 0.8))


# --- contact ------------------------------------------------------------------------------------


def test_touch_is_a_force_that_lasts_counted_once_per_state():
    touch = motion.Touch(newtons=1.5, states=3)
    assert not touch.update(state(1), 2.0) and not touch.update(state(1), 2.0)  # the same state twice
    assert not touch.update(state(2), 2.0)
    assert not touch.update(state(3), 0.5)  # a jolt, then nothing: not a touch
    assert [touch.update(state(s), 2.0) for s in (4, 5, 6)] == [False, False, True]
    touch.reset()
    assert touch.count == 0 and not touch.update(state(7), 2.0)


def test_descent_slows_down_near_the_surface_and_stops_at_the_floor():
    d = motion.Descent(z0=0.2, slow_z=0.12, floor_z=0.09, fast=0.03, slow=0.006)
    s = np.linspace(0.0, 12.0, 1201)
    z = np.array([d.at(x) for x in s])
    assert z[0] == 0.2 and z.min() == 0.09 and (np.diff(z) <= 1e-15).all()
    assert d.at(d.fast_s) == pytest.approx(0.12)  # continuous at the change of speed
    rate = -np.diff(z) / np.diff(s)
    assert rate.max() == pytest.approx(0.03) and rate[(z[1:] < 0.119) & (z[1:] > 0.091)].max() == pytest.approx(0.006)
    zz, steps = 0.2, 0
    while not d.reached(zz):  # stepped as an operator does: the same profile
        zz, steps = d.step(zz, 0.01), steps + 1
    assert steps * 0.01 == pytest.approx(d.fast_s + (0.12 - 0.09) / 0.006, abs=0.03)
    assert d.at(-1.0) == 0.2


@pytest.mark.parametrize("k", [200.0, 300.0, 400.0, 1000.0, 3000.0])
def test_displacement_bound_keeps_the_spring_inside_the_safety_limits(k):
    d = motion.displacement_bound(k)
    assert 0.0 < d <= limits.D_POS_MAX
    assert k * d <= 0.85 * limits.FORCE_MAX + 1e-12
    assert k * motion.displacement_bound(k, share=1.0) <= limits.FORCE_MAX + 1e-12


def test_a_press_ramps_its_goal_in_monotonically():
    press = motion.Press(15.0, gain=0.002, hi=motion.displacement_bound(200.0), ramp_s=0.6, start=1.0)
    goals = [press.goal_at(t) for t in np.linspace(0.0, 3.0, 301)]
    assert goals[0] == 0.0 and goals[-1] == 15.0
    assert all(b >= a for a, b in zip(goals, goals[1:], strict=False))
    assert motion.Press(10.0, gain=1.0, hi=1.0).goal_at(-5.0) == 10.0  # no ramp: the goal at once


def test_a_press_push_stays_in_its_bounds_and_the_force_limit_stops_it_growing():
    k = 400.0
    press = motion.Press(0.015, gain=4.0, lo=0.002, hi=motion.displacement_bound(k), ramp_s=1.5, force_limit=24.0)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(2000):
        t += 0.1
        d = press.update(rng.uniform(-0.05, 0.05), t, 0.1, felt=rng.uniform(0.0, 20.0))
        assert press.lo <= d <= press.hi
        assert k * d <= limits.FORCE_MAX and d <= limits.D_POS_MAX
    press.push = 0.01
    assert press.update(0.0, t, 0.1, felt=30.0) == 0.01  # above the force limit: no more push...
    assert press.update(0.05, t, 0.1, felt=30.0) < 0.01  # ...but it may ease off
    # Regulated on a force it converges where the contact gives it: felt = k_contact * push.
    force = motion.Press(10.0, gain=0.002, hi=motion.displacement_bound(200.0), push=0.0)
    for i in range(3000):
        force.update(2000.0 * force.push, i * 0.01, 0.01)
    assert 2000.0 * force.push == pytest.approx(10.0, rel=1e-3)
    with pytest.raises(ValueError, match="lo"):
        motion.Press(1.0, gain=1.0, lo=0.2, hi=0.1)


def test_a_wipe_follows_the_surface_and_starts_after_the_press_settles():
    plane = motion.Plane.top_of(scene(R=motion.rot_y(0.05)), "board", "erase", offset=0.01)
    wipe = motion.Wipe(plane, [0.4, 0.0], 0.24, 7.0, start=2.0, settle_s=0.6)
    np.testing.assert_array_equal(wipe.xy(2.5), [0.4, 0.0])  # settling: no stroke yet
    np.testing.assert_allclose(wipe.xy(9.6), [0.64, 0.0])
    assert not wipe.done(9.5) and wipe.done(9.6)
    xs = [wipe.xy(t)[0] for t in np.linspace(0.0, 12.0, 121)]
    assert all(b >= a for a, b in zip(xs, xs[1:], strict=False))
    for t in (3.0, 6.0, 9.0):
        x, y = wipe.xy(t)
        assert wipe.z(t) == plane.z(x, y)
    diagonal = motion.Wipe(plane, [0.4, 0.0], 0.1, 1.0, direction=(0.6, 0.8), wobble_m=0.004, wobble_hz=0.5)
    np.testing.assert_allclose(diagonal.xy(0.5), [0.43 - 0.8 * 0.004, 0.04 + 0.6 * 0.004])  # halfway, wobbled across
