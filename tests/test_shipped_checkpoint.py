"""The checkpoint shipped in checkpoints/ loads from a fresh clone and plans finite chunks that the
safety layer accepts, from a sim observation of its task at its training image size."""

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("lerobot")

from compvla_test_support import ROOT  # noqa: E402

CKPT = ROOT / "checkpoints" / "compvla-small-erase"


def test_shipped_erase_checkpoint_plans_chunks_the_safety_layer_accepts():
    from services.controller.safety import validate_chunk
    from services.policy.model_backend import load_model_backend
    from services.sim.env import SimEnv
    from services.sim.model import SceneOptions
    from shared.episode import Observation, PlannedChunk, to_motion_chunk

    backend = load_model_backend("compvla", str(CKPT), "cpu")
    assert backend.cameras == ("front", "wrist") and backend.camera_size == (64, 64)
    env = SimEnv("erase", 0, cameras=backend.cameras, options=SceneOptions(width=64, height=64))
    backend.start_episode("erase", env.task.instruction)
    state = env.state()
    obs = Observation(state, {c: env.render(c).data for c in backend.cameras}, env.task.instruction, "erase", 0.0)
    plan = backend.infer(obs)  # finite, stiffness >= 0: PlannedChunk checks it
    assert isinstance(plan, PlannedChunk)
    chunk = to_motion_chunk(
        plan, seq=0, stamp_ns=state.stamp_ns, obs_stamp_ns=state.stamp_ns, task_id="", policy=backend.policy_name()
    )
    assert validate_chunk(chunk, state.stamp_ns) is None
    # planned from where the arm is (the reference's start is the observed TCP pose)
    assert np.linalg.norm(plan.start[:3, 3] - state.tcp_pose[:3]) < 0.02
