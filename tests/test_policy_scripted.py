"""The scripted policies (services/policy/plans.py) of pivot, cup_dispense and pick_place: they
plan from the RobotState and the SceneObjects only, keep k and d inside the controller's
SafetyLimits, and the service refuses to plan without the scene objects with a clear reason."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from compvla_test_support import script, wait_until
from fixtures.messages import robot_state

from services.controller.safety import SafetyLimits
from services.policy.scripted import SCRIPTS, ScriptedBackend
from shared.episode import Observation, PlannedChunk
from shared.messages import MotionChunk, RobotState, SceneObjects, TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

SCENE_TASKS = ("cup_dispense", "pick_place", "pivot")


def state(stamp_ns: int, z: float = 0.2) -> RobotState:
    # TCP down, hand x along base y
    return robot_state(stamp_ns, tcp_pose=(0.55, 0.0, z, 0.0, 0.7071067811865476, 0.7071067811865476, 0.0), gripper=0.0)


def button_scene(stamp_ns: int) -> SceneObjects:
    return SceneObjects(
        stamp_ns=stamp_ns,
        count=1,
        names=["dispenser_button"],
        poses=np.array([[0.55, 0.0, 0.11, 1.0, 0.0, 0.0, 0.0]]),
        sizes=np.array([[0.02, 0.02, 0.02]]),
    )


def test_every_sim_task_has_a_script_and_the_object_tasks_need_the_scene():
    assert set(SCRIPTS) == {"erase", *SCENE_TASKS}
    backend = ScriptedBackend()
    assert all(backend.needs_scene(t) for t in ("erase", *SCENE_TASKS))  # erase: the board's height and tilt
    assert "no scripted policy for task 'juggle' yet" in backend.check_task("juggle")


@pytest.mark.parametrize("task", SCENE_TASKS)
def test_the_backend_refuses_to_plan_without_the_scene(task):
    backend = ScriptedBackend()
    backend.start_episode(task, "")
    with pytest.raises(ValueError, match=f"no scene objects yet: the scripted {task} policy"):
        backend.infer(Observation(state(10**9), {}, "", task, 0.0))


@pytest.mark.parametrize("task", SCENE_TASKS)
def test_an_episode_succeeds_with_k_and_d_inside_the_safety_limits(task):
    """One episode in the lockstep eval harness; every chunk the plan made is inside SafetyLimits,
    so the controller's safety layer never had to clamp k or d."""
    from services.cli.eval import EpisodeRunner

    made: list[PlannedChunk] = []

    class Recording(ScriptedBackend):
        def infer(self, obs):
            assert obs.scene is not None  # the harness passes SimEnv.scene()
            out = super().infer(obs)
            made.append(out)
            return out

    runner = EpisodeRunner(Recording(), "scripted")
    result = runner.run(task, seed=0)
    assert result.success, result
    L = SafetyLimits()
    k = np.concatenate([c.stiffness for c in made])
    d = np.concatenate([c.displacement for c in made])
    assert (k >= L.k_min).all() and (k <= L.k_max).all()
    assert np.linalg.norm(d[:, 3:], axis=1).max() <= L.d_pos_max
    assert np.linalg.norm(d[:, :3], axis=1).max() <= L.d_rot_max
    assert (k[:, 3] * np.linalg.norm(d[:, 3:], axis=1)).max() <= L.force_max  # k along d times |d|
    clamps = runner.controller.safety.clamps
    assert not {"k_min", "k_max", "d_pos", "d_rot", "force", "moment", "gripper"} & set(clamps), clamps


def test_served_scripted_policy_waits_for_the_scene_objects(procs):
    """`compvla-policy serve --policy scripted`: cup_dispense with states but no scene objects is
    refused with "no scene objects yet" (no chunk); once the scene arrives, chunks go out."""
    settings = settings_from_env()
    keys = settings.keys
    service = procs.start(script("compvla-policy"), "serve", "--policy", "scripted")
    statuses: list[TaskStatus] = []
    received: list[MotionChunk] = []
    stop, publish_scene = threading.Event(), threading.Event()
    with session_scope(settings) as session:
        subs = [
            subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _: received.append(m)),
            subscribe(
                session, keys.task_status, TaskStatus, lambda m, _: statuses.append(m) if m.source == "policy" else None
            ),
        ]
        state_pub = MessagePublisher(session, keys.robot_state, first_put_wait_s=0)
        scene_pub = MessagePublisher(session, keys.scene_objects, first_put_wait_s=0)

        def observations():
            i = 0
            while not stop.wait(0.02):
                now = time.time_ns()
                state_pub.put(state(now))
                if publish_scene.is_set() and i % 5 == 0:
                    scene_pub.put(button_scene(now))
                i += 1

        thread = threading.Thread(target=observations, daemon=True)
        thread.start()
        try:
            commands = MessagePublisher(session, keys.task_command, first_put_wait_s=0)
            assert commands.wait_for_subscriber(30), service.stderr.read() if service.poll() is not None else ""
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task="cup_dispense"))
            refused = f"refused: incomplete observation: no scene objects yet on {keys.scene_objects}"
            ok = wait_until(lambda: any(s.reason == refused for s in statuses), timeout=10)
            assert ok, [s.reason for s in statuses]
            assert not received
            publish_scene.set()
            assert wait_until(lambda: len(received) >= 2, timeout=10), [s.reason for s in statuses]
            c = received[0]
            assert c.policy == "scripted:cup_dispense" and c.T == 25
            assert wait_until(lambda: statuses[-1].reason == "", timeout=5), statuses[-1]
        finally:
            stop.set()
            thread.join(2)
            for sub in subs:
                sub.undeclare()
            state_pub.close()
            scene_pub.close()
    assert service.poll() is None, service.stderr.read()


def test_pick_place_grasps_again_when_the_cube_did_not_come_up(monkeypatch):
    """The grasp is checked on the scene: a first grasp that closes beside the cube is noticed
    over the table (the cube is still on it) and the cube is approached again where it lies."""
    from services.cli.eval import EpisodeRunner
    from services.policy import plans, scripted

    class MissFirst(plans.PickPlacePlan):
        def _plan_from(self, T, gripper, cube, t):
            if self.attempts == 0:  # the first grasp closes 6 cm beside the cube
                cube = cube.copy()
                cube[1, 3] += 0.06
            super()._plan_from(T, gripper, cube, t)

    monkeypatch.setitem(scripted.SCRIPTS, "pick_place", MissFirst)
    backend = ScriptedBackend()
    result = EpisodeRunner(backend, "scripted").run("pick_place", seed=1)
    assert result.success, result
    assert backend._plan.attempts == 1
