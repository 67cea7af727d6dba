"""Scripted operators on the randomised tasks: 5/5 on seeds no other test uses.

In process and in lockstep, the way `compvla-recorder demos` runs them but without zenoh and
wall time: the operator sees what a teleoperator sees (the follower's RobotState, the scene
estimate of `SimEnv.scene()`, a few mm off), its targets go to the controller's own teleop
follower (`EdgeController(teleop=...)`), which drives the MuJoCo FR3. The scenes vary as the
tasks declare (erase: board height +-2 cm, tilt +-5 deg), so a plan from the seen scene alone
would miss: the operators succeed by feeling for the contact and regulating on it.
"""

import numpy as np
import pytest

from services.controller.backends import SimInprocBackend
from services.controller.core import EdgeController
from services.controller.loop import ControlLoop
from services.controller.teleop import TeleopGains
from services.recorder.operators import make_operator
from services.sim.env import SimEnv
from shared import se3
from shared.messages import TeleopTarget

SEEDS = range(7100, 7105)
STATE_EVERY, TARGET_EVERY = 10, 5  # ticks: RobotState at 100 Hz, targets at 200 Hz (as `demos`)


def run_operator(task: str, seed: int, max_s: float = 40.0):
    env = SimEnv(task, seed, cameras=())
    try:
        ctrl = EdgeController(teleop=TeleopGains())
        ctrl.restart()
        loop = ControlLoop(SimInprocBackend(env=env), ctrl, clock="lockstep")
        state = env.state()
        operator = make_operator(task, state, np.random.default_rng(seed), env.scene())
        seq = 0
        while env.task.outcome.state == "running" and env.time_s < max_s:
            if loop.ticks % STATE_EVERY == 0:
                state = env.state()
            if loop.ticks % TARGET_EVERY == 0:
                T = operator.target(env.time_s, state, env.scene())
                if T is None:
                    break
                target = TeleopTarget(
                    stamp_ns=env.stamp_ns, seq=seq, pose=se3.matrix_to_pose(T), gripper=float(operator.gripper)
                )
                seq += 1
                ctrl.offer_teleop(target, env.stamp_ns)  # a refused target is dropped, as over zenoh
            loop.tick()
        end = env.time_s + 1.0  # the operator is done: the follower holds while the sim decides
        while env.task.outcome.state == "running" and env.time_s < end:
            loop.tick()
        return env.task.outcome, dict(env.task.params)
    finally:
        env.close()


@pytest.mark.parametrize("task", ["erase", "pivot", "cup_dispense", "pick_place"])
def test_the_scripted_operator_succeeds_on_five_new_seeds(task):
    results = [run_operator(task, s) for s in SEEDS]
    failed = [(s, o.reason, p) for s, (o, p) in zip(SEEDS, results, strict=True) if o.state != "succeeded"]
    assert not failed, failed
    if task == "erase":  # and the scenes did differ as declared
        heights = [p["height"] for _, p in results]
        assert np.ptp(heights) > 0.01
