"""The checkpoints shipped in checkpoints/ load from a fresh clone and plan finite chunks that the
safety layer accepts, from a sim observation of each task they were trained on, at their
training image size; the multi-task one plans by its instruction."""

import dataclasses

import numpy as np
import pytest

from shared import se3

pytest.importorskip("torch")
pytest.importorskip("lerobot")

from compvla_test_support import ROOT  # noqa: E402

TASKS = ("erase", "pivot", "cup_dispense", "pick_place")
SHIPPED = {  # name: (the policy kind it loads as, the tasks it was trained on)
    "compvla-small-erase": ("compvla", ("erase",)),
    "compvla-small": ("compvla", TASKS),
    "pi0-small": ("pi0", TASKS),
}


def observe(backend, task: str, seed: int = 0):
    from services.sim.env import SimEnv
    from services.sim.model import SceneOptions
    from shared.episode import Observation

    w, h = backend.camera_size
    env = SimEnv(task, seed, cameras=backend.cameras, options=SceneOptions(width=w, height=h))
    state = env.state()
    images = {c: env.render(c).data for c in backend.cameras}
    return Observation(state, images, env.task.instruction, task, 0.0)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_checkpoint_plans_chunks_the_safety_layer_accepts(name):
    import torch

    from services.controller.safety import validate_chunk
    from services.policy.ablations import POSITION_K
    from services.policy.model_backend import load_model_backend
    from shared.episode import PlannedChunk, to_motion_chunk

    kind, tasks = SHIPPED[name]
    backend = load_model_backend(kind, str(ROOT / "checkpoints" / name), "cpu")
    assert backend.cameras == ("front", "wrist") and backend.camera_size == (64, 64)
    for task in tasks:
        obs = observe(backend, task)
        backend.start_episode(task, obs.instruction)
        # The flow's noise from a fixed seed: what the tests before this one drew from torch's
        # generator does not change the chunk (a weak model's chunk can leave the workspace on
        # some draws, and the safety layer refuses it: a property of the model, not this test).
        torch.manual_seed(0)
        plan = backend.infer(obs)  # finite, stiffness >= 0: PlannedChunk checks it
        assert isinstance(plan, PlannedChunk)
        stamp = obs.state.stamp_ns
        chunk = to_motion_chunk(
            plan, seq=0, stamp_ns=stamp, obs_stamp_ns=stamp, task_id="", policy=backend.policy_name()
        )
        assert validate_chunk(chunk, stamp) is None, task
        if kind == "pi0":  # motion only, executed by stiff position control
            assert np.allclose(plan.stiffness, POSITION_K) and not plan.displacement.any(), task
        # planned from where the arm is (the reference's start is the observed TCP pose)
        assert np.linalg.norm(plan.start[:3, 3] - obs.state.tcp_pose[:3]) < 0.02, task


def test_the_multitask_checkpoint_plans_by_its_instruction():
    import torch

    from services.policy.model_backend import load_model_backend

    backend = load_model_backend("compvla", str(ROOT / "checkpoints" / "compvla-small"), "cpu")
    obs = observe(backend, "erase")
    plans = {}
    for task, instruction in (("erase", obs.instruction), ("pivot", observe(backend, "pivot").instruction)):
        backend.start_episode(task, instruction)
        torch.manual_seed(0)  # the same flow noise: only the instruction differs
        plans[task] = backend.infer(dataclasses.replace(obs, instruction=instruction, task=task))
    a, b = plans["erase"], plans["pivot"]
    moved = np.abs(a.twists - b.twists).max()
    assert moved > 1e-3 or np.abs(a.stiffness - b.stiffness).max() > 1.0, moved


def test_a_learned_chunk_starts_on_the_previous_chunks_reference_when_carried():
    """`--anchor carried`: the second chunk of an episode is integrated from the reference the
    first commands at the second observation (shared.episode.ReferenceAnchor), not from the
    measured TCP pose; a new episode starts from the measured pose again."""
    import torch

    from services.policy.model_backend import load_model_backend

    backend = load_model_backend("compvla", str(ROOT / "checkpoints" / "compvla-small"), "cpu", anchor="carried")
    obs = observe(backend, "cup_dispense")
    backend.start_episode("cup_dispense", obs.instruction)
    torch.manual_seed(0)
    first = backend.infer(obs)
    np.testing.assert_allclose(first.start[:3, 3], obs.state.tcp_pose[:3], atol=1e-12)
    later = dataclasses.replace(obs, state=obs.state.model_copy(update={"stamp_ns": obs.state.stamp_ns + 200_000_000}))
    second = backend.infer(later)  # 0.2 s on, the TCP measured where it was
    carried = se3.integrate_body_twists(first.start, first.twists, first.dt)[1]  # the first chunk's reference at 0.2 s
    np.testing.assert_allclose(second.start, carried, atol=1e-9)
    backend.start_episode("cup_dispense", obs.instruction)
    np.testing.assert_allclose(backend.infer(later).start[:3, 3], obs.state.tcp_pose[:3], atol=1e-12)


def test_an_episode_seed_plans_the_same_chunk_whatever_was_drawn_before():
    """`compvla eval` passes each episode's scene seed: the flow's noise is drawn from it, so an
    evaluation reruns (or resumes) to the same chunks; another seed draws other noise."""
    import torch

    from services.policy.model_backend import load_model_backend

    backend = load_model_backend("compvla", str(ROOT / "checkpoints" / "compvla-small"), "cpu")
    obs = observe(backend, "erase")
    backend.start_episode("erase", obs.instruction, seed=3)
    first = backend.infer(obs)
    torch.rand(1000)  # whatever else the process drew in between
    backend.start_episode("erase", obs.instruction, seed=3)
    again = backend.infer(obs)
    np.testing.assert_array_equal(first.twists, again.twists)
    np.testing.assert_array_equal(first.stiffness, again.stiffness)
    backend.start_episode("erase", obs.instruction, seed=4)
    assert np.abs(backend.infer(obs).twists - first.twists).max() > 0
