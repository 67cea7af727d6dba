"""The tick composed (kinematics, scheduler, safety, GIC) closing the loop on a rigid-body FR3 model.

The plant is pinocchio's forward dynamics of the same URDF with gravity off (the FR3 and the sim
compensate it) and no friction: enough to check signs, convergence and continuity, not a sim.
"""

import numpy as np
import pinocchio as pin
import pytest
from fixtures.chunks import chunk_of_twists

from services.controller.core import EdgeController
from shared import se3
from shared.fr3 import HOME_Q
from shared.kinematics import build_arm_model
from shared.messages import MotionChunk

MS = 1_000_000
DT = 0.1


class Plant:
    def __init__(self, q):
        self.model = build_arm_model()
        self.model.gravity.linear[:] = 0.0
        self.data = self.model.createData()
        self.q = np.array(q, float)
        self.dq = np.zeros(7)

    def step(self, tau, dt=1e-3):
        ddq = pin.aba(self.model, self.data, self.q, self.dq, tau - 0.2 * self.dq)
        self.dq = self.dq + dt * ddq
        self.q = self.q + dt * self.dq


def make_chunk(seq, obs_ns, start, twist, k=(30, 30, 30, 500, 500, 500), d=(0, 0, 0, 0, 0, 0), T=25, moving=10):
    twists = np.zeros((T, 6))
    twists[:moving] = twist
    return chunk_of_twists(seq, obs_ns, start, twists, dt=DT, k=k, d=d)


def run(ctrl, plant, t0, n, on_tick=None):
    taus, outs = [], []
    for i in range(n):
        t = t0 + i * MS
        if on_tick:
            on_tick(t)
        out = ctrl.step(plant.q, plant.dq, t)
        plant.step(out.tau)
        taus.append(out.tau)
        outs.append(out)
    return np.array(taus), outs


@pytest.fixture
def setup():
    ctrl = EdgeController()
    plant = Plant(HOME_Q)
    return ctrl, plant


def test_holds_at_start_up_then_tracks_a_chunk_then_holds_again(setup):
    ctrl, plant = setup
    taus0, outs = run(ctrl, plant, 0, 200)
    assert outs[-1].mode == "hold"
    T_start = ctrl.kinematics.forward(plant.q)
    # 5 cm along the TCP's y axis in 1 s (body twist), then still for 1.5 s
    chunk = make_chunk(0, 170 * MS, T_start, [0, 0, 0, 0, 0.05, 0])
    now = 200 * MS  # arrives 30 ms after its observation, on the next tick
    assert ctrl.offer_chunk(chunk, now) is None
    taus1, outs = run(ctrl, plant, now, 2600)
    modes = [o.mode for o in outs]
    assert modes[0] == "tracking" and modes[-1] == "hold"  # stale after 2.5 s -> hold
    T_end = ctrl.kinematics.forward(plant.q)
    goal = se3.pose_to_matrix(chunk.poses[-1])
    assert np.linalg.norm(T_end[:3, 3] - goal[:3, 3]) < 3e-3
    assert np.linalg.norm(se3.log_so3(goal[:3, :3].T @ T_end[:3, :3])) < 0.02
    taus = np.vstack([taus0, taus1])
    assert np.abs(np.diff(taus, axis=0)).max() <= 1.0 + 1e-9
    assert not ctrl.safety.faulted


def test_virtual_displacement_moves_the_free_arm_onto_the_virtual_target(setup):
    ctrl, plant = setup
    run(ctrl, plant, 0, 100)
    T_start = ctrl.kinematics.forward(plant.q)
    d = (0, 0, 0, 0, 0, 0.02)  # 2 cm along TCP z; nothing to push against
    chunk = make_chunk(0, 100 * MS, T_start, np.zeros(6), d=d, moving=0)
    assert ctrl.offer_chunk(chunk, 100 * MS) is None
    # d moves the arm at no more than the drift allowance (1 cm/s and what the spring overcomes of
    # the injected damping): 2 cm take about 1.7 s.
    run(ctrl, plant, 100 * MS, 2400)
    T_end = ctrl.kinematics.forward(plant.q)
    target = T_start[:3, 3] + T_start[:3, :3] @ np.array(d[3:])
    assert np.linalg.norm(T_end[:3, 3] - target) < 2e-3


def test_continuity_through_switches_late_and_invalid_chunks_and_a_killed_policy(setup):
    ctrl, plant = setup
    run(ctrl, plant, 0, 100)
    twist = np.array([0.0, 0.0, 0.1, 0.03, 0.0, 0.0])
    rejections = []

    def policy(t):
        # a new chunk every 100 ms, observed 40 ms before it arrives, alternating k; it dies at 1.2 s
        if t % (100 * MS) or t > 1200 * MS:
            return
        obs = t - 40 * MS
        seq = t // (100 * MS)
        start = ctrl.kinematics.forward(plant.q)
        k = (30, 30, 30, 300, 300, 300) if seq % 2 else (60, 60, 60, 1500, 800, 800)
        if seq == 7:  # an invalid one (built without validation)
            fields = dict(make_chunk(seq, obs, start, twist, k))
            fields["stiffness"] = np.full((25, 6), np.nan)
            rejections.append(ctrl.offer_chunk(MotionChunk.model_construct(**fields), t))
            return
        assert ctrl.offer_chunk(make_chunk(seq, obs, start, twist, k), t) is None

    taus, outs = run(ctrl, plant, 100 * MS, 4000, on_tick=policy)
    assert rejections and "not finite" in rejections[0]
    assert np.abs(np.diff(taus, axis=0)).max() <= 1.0 + 1e-9
    assert outs[500].mode == "tracking" and outs[-1].mode == "hold"
    assert not ctrl.safety.faulted
    # the arm holds: at rest at the end
    assert np.abs(plant.dq).max() < 1e-2


def test_a_stale_chunk_is_refused_and_reported(setup):
    ctrl, plant = setup
    run(ctrl, plant, 0, 10)
    chunk = make_chunk(0, 0, ctrl.kinematics.forward(plant.q), np.zeros(6))
    reason = ctrl.offer_chunk(chunk, 3000 * MS)
    assert reason is not None and "stale" in reason and ctrl.last_rejection == reason
