"""Teleop mode: the follower tracks TeleopTargets with slight compliance and holds without them."""

import numpy as np
import pytest

from services.controller.backends import SimInprocBackend
from services.controller.core import EdgeController
from services.controller.loop import ControlLoop
from services.controller.teleop import TeleopFollower, TeleopGains
from shared import se3
from shared.messages import TeleopTarget

MS = 1_000_000


def target(T, seq, gripper=0.04, source="test"):
    return TeleopTarget(stamp_ns=seq * 10 * MS, seq=seq, source=source, pose=se3.matrix_to_pose(T), gripper=gripper)


def shifted(T, dx=0.0, dz=0.0):
    T = T.copy()
    T[0, 3] += dx
    T[2, 3] += dz
    return T


T0 = se3.pose_to_matrix(np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0]))


def test_first_order_hold_between_targets():
    f = TeleopFollower()
    assert f.sample(0) is None and f.offer(target(T0, 1), 0) is None
    assert np.allclose(f.sample(1 * MS).pose, T0)
    assert f.offer(target(shifted(T0, dx=0.002), 2), 10 * MS) is None  # 10 ms later, 2 mm further
    mid = f.sample(15 * MS)
    assert mid.pose[0, 3] == pytest.approx(T0[0, 3] + 0.001, abs=1e-6)
    assert np.linalg.norm(mid.twist[3:]) == pytest.approx(0.2, rel=1e-3)  # 2 mm in 10 ms
    end = f.sample(25 * MS)
    assert end.pose[0, 3] == pytest.approx(T0[0, 3] + 0.002) and not end.twist.any()
    assert np.allclose(end.stiffness, TeleopGains().stiffness) and not end.displacement.any()
    assert end.gripper == 0.04


def test_a_leaping_target_is_approached_at_the_speed_limit():
    f = TeleopFollower()
    f.offer(target(T0, 1), 0)
    f.offer(target(shifted(T0, dz=-0.02), 2), 10 * MS)  # a stalled source leaps 2 cm
    g = TeleopGains()
    assert f.sample(50 * MS).pose[2, 3] == pytest.approx(T0[2, 3] - g.max_speed * 0.04, abs=1e-6)
    assert np.linalg.norm(f.sample(50 * MS).twist[3:]) == pytest.approx(g.max_speed)
    assert f.sample(10 * MS + int(0.02 / g.max_speed * 1e9)).pose[2, 3] == pytest.approx(T0[2, 3] - 0.02)


def test_refuses_old_and_far_targets_and_times_out():
    f = TeleopFollower()
    assert f.offer(target(T0, 5), 0) is None
    assert "not newer" in f.offer(target(T0, 5), 1 * MS)
    assert "align the leader" in f.offer(target(shifted(T0, dx=0.2), 6), 2 * MS)
    assert f.sample(50 * MS) is not None
    assert f.sample(200 * MS) is None and "no teleop target" in f.reason


def test_controller_in_teleop_mode_refuses_chunks_and_outside_it_refuses_targets():
    assert "teleop mode" in EdgeController(teleop=TeleopGains()).offer_chunk(object(), 0)
    assert "--teleop" in EdgeController().offer_teleop(target(T0, 1), 0)


def test_follower_tracks_a_moving_target_in_the_sim_and_holds_when_it_stops():
    backend = SimInprocBackend("erase", seed=0, cameras=())
    loop = ControlLoop(backend, EdgeController(teleop=TeleopGains()), clock="lockstep")
    ctrl = loop.controller
    loop.run(max_ticks=50)
    start = ctrl.kinematics.T.copy()
    start[2, 3] += 0.03  # stay clear of the board
    taus, seq = [], 0
    for i in range(1500):  # 1.5 s: rise 3 cm, then 6 cm along x in 1 s, targets at 100 Hz
        if i % 10 == 0:
            seq += 1
            s = min(1.0, i / 1000)
            loop.offer_chunk(target(shifted(start, dx=0.06 * s, dz=0.0), seq))
        taus.append(loop.tick().tau.copy())
    assert loop.last_output.mode == "tracking"
    err = np.linalg.norm(ctrl.kinematics.T[:3, 3] - shifted(start, dx=0.06)[:3, 3])
    assert err < 0.01, f"follower {err * 1000:.1f} mm from the target"
    assert np.abs(np.diff(np.array(taus), axis=0)).max() <= 1.0 + 1e-9  # the rate limit, every tick
    loop.run(max_ticks=300)  # no more targets
    assert loop.last_output.mode == "hold"
    backend.close()
