"""Model backends of the inference service (torch): `compvla:DIR` and `pi0:DIR`.

`compvla:DIR` is a directory written by `CompVLAPolicy.save_pretrained` plus its processors
(`policy_preprocessor.json` / `policy_postprocessor.json` and their statistics, as
lerobot-train saves them under `checkpoints/<step>/pretrained_model`). The weights are loaded
strictly (a missing or unexpected key is an error, never random weights). CUDA is used when
present (`torch.cuda.is_available()`), else the CPU; `--device` overrides.

`pi0:DIR` is the same kind of directory holding the pi0 baseline (`CompVLAConfig.variant ==
"pi0"`, trained with `compvla-policy train --baseline pi0`): the same backbone without the
compliance expert. Its chunks carry its motion and stiff position control's gains, k =
`ablations.POSITION_K` and d = 0 (what `--ablation position` gives a CompVLA's chunks). Each
spec refuses the other's checkpoints with the spec to use.

Observation -> batch: the cameras the policy was trained with (`observation.images.<name>`)
as [0, 1] floats, `observation.state` = TCP rotation row-major (9) + position (3) + gripper
width (1) of the RobotState (the dataset layout, `shared.dataset.state_vector`), `task` = the
instruction. The start pose of the chunk is the RobotState's TCP pose itself.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from shared import dataset as ds
from shared import se3
from shared.episode import BackendBase, Observation, PlannedChunk, ReferenceAnchor

log = logging.getLogger("compvla.policy")


def _state(tcp_pose: np.ndarray, gripper_width: float) -> np.ndarray:
    """A RobotState's observation.state, float32 as the dataset stores it."""
    return ds.state_vector(se3.pose_to_matrix(np.asarray(tcp_pose, dtype=float)), gripper_width).astype(np.float32)


def checkpoint_label(root: Path) -> str:
    """The name in MotionChunk.policy: the directory's name, or RUN/STEP for a lerobot-train
    checkpoint (RUN/checkpoints/STEP/pretrained_model, `last` resolved to its step)."""
    resolved = root.resolve()
    if resolved.name == "pretrained_model" and resolved.parent.parent.name == "checkpoints":
        return f"{resolved.parent.parent.parent.name}/{resolved.parent.name}"
    return root.name


def pick_device(device: str | None) -> str:
    if device:
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this host")
        return device
    return "cuda" if torch.cuda.is_available() else "cpu"


class CompVLABackend(BackendBase):
    """A language-conditioned policy: any task with an instruction, from the cameras it was
    trained with, rendered at `camera_size`; no scene objects."""

    needs_instruction = True
    kind = "compvla"
    variant = "compvla"  # CompVLAConfig.variant of the checkpoints this spec serves

    def __init__(self, path: str, device: str | None = None, anchor: str = "measured") -> None:
        from lerobot.configs import FeatureType, PreTrainedConfig
        from lerobot.policies.factory import make_pre_post_processors

        from .compvla import CompVLAConfig, CompVLAPolicy

        root = Path(path)
        spec = f"{self.kind}:{path}"
        for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
            if not (root / name).is_file():
                raise ValueError(
                    f"{spec}: no {name} there; expected a directory saved with CompVLAPolicy.save_pretrained "
                    "and its processors (pre/post .save_pretrained), e.g. RUN/checkpoints/last/pretrained_model"
                )
        self.device = pick_device(device)
        config = PreTrainedConfig.from_pretrained(root)
        if not isinstance(config, CompVLAConfig):
            raise ValueError(f"{spec}: config type is {config.type!r}, not 'compvla'")
        if config.variant != self.variant:
            use = "pi0" if config.variant == "pi0" else "compvla"
            raise ValueError(
                f"{spec}: this checkpoint is the {config.variant!r} variant (CompVLAConfig.variant); "
                f"serve it as {use}:{path}"
            )
        config.device = self.device
        self.policy = CompVLAPolicy.from_pretrained(root, config=config, strict=True).to(self.device).eval()
        self.config = config
        self.pre, self.post = make_pre_post_processors(
            config,
            pretrained_path=str(root),
            preprocessor_overrides={"device_processor": {"device": self.device}},
        )
        self.cameras = tuple(
            key.removeprefix(ds.IMAGE_PREFIX)
            for key, feat in config.input_features.items()
            if feat.type is FeatureType.VISUAL and not key.removeprefix(ds.IMAGE_PREFIX).startswith("empty_camera_")
        )
        # the image size the checkpoint was trained on (its dataset's), (width, height): a sim
        # renders at it, as the recorder did, rather than resizing a larger frame
        shapes = [config.input_features[ds.image_key(c)].shape for c in self.cameras]
        self.camera_size = (int(shapes[0][2]), int(shapes[0][1])) if shapes else None
        self.name = self.kind
        self.anchor = ReferenceAnchor(anchor)  # where each chunk's twists are integrated from
        self._variant = f"{self.kind}:{checkpoint_label(root)}"

    def start_episode(self, task: str, instruction: str, selected=None, seed: int | None = None) -> None:
        self.policy.reset()
        if seed is not None:
            # The flow's noise comes from torch's generator: seeded by the episode, an evaluation's
            # episode plans the same chunks in every run (the same checkpoint's pick_place scored
            # 25% and 15% on the same seeds before), a resumed one included.
            torch.manual_seed(seed)
        self.anchor.reset()

    def policy_name(self) -> str:
        return self._variant

    def batch(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str) -> dict:
        batch = {
            ds.image_key(name): torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0
            for name, img in images.items()
        }
        batch[ds.STATE_KEY] = torch.from_numpy(state)[None]
        batch["task"] = [instruction]
        return self.pre(batch)

    def _run(self, images, state, instruction) -> dict:
        out = self.policy.predict_motion_chunk(self.batch(images, state, instruction), postprocessor=self.post)
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
        return out

    def warmup(self, iterations: int = 2) -> None:
        h, w = self.config.image_resolution
        images = {cam: np.zeros((h, w, 3), dtype=np.uint8) for cam in self.cameras}
        state = _state(np.array([0.4, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0]), 0.04)
        for _ in range(iterations):
            self._run(images, state, "warm up")

    @torch.inference_mode()
    def infer(self, obs: Observation) -> PlannedChunk:
        out = self._run(obs.images, _state(obs.state.tcp_pose, obs.state.gripper_width), obs.instruction)
        plan = PlannedChunk(
            start=self.anchor.start(
                obs.state.stamp_ns,
                se3.pose_to_matrix(obs.state.tcp_pose),
                float(np.linalg.norm(obs.state.wrench_tcp[3:])),
            ),
            twists=out["twists"][0],
            dt=self.config.chunk_dt,
            gripper=out["gripper"][0],
            stiffness=out["stiffness"][0],
            displacement=out["displacement"][0],
        )
        self.anchor.planned(obs.state.stamp_ns, plan)
        return plan


class Pi0Backend(CompVLABackend):
    """The pi0 baseline: motion from the action expert, executed by stiff position control (the
    policy's `predict_motion_chunk` gives k = `ablations.POSITION_K`, d = 0)."""

    kind = "pi0"
    variant = "pi0"
    predicts_compliance = False


def load_model_backend(kind: str, path: str, device: str | None = None, anchor: str = "measured"):
    backends = {"compvla": CompVLABackend, "pi0": Pi0Backend}
    if kind not in backends:
        raise ValueError(f"unknown model spec {kind!r}: use compvla:CHECKPOINT_DIR or pi0:CHECKPOINT_DIR")
    return backends[kind](path, device, anchor)
