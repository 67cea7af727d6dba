"""Configuration of the CompVLA policy (paper Section 4.2, Appendix A.1), registered as ``compvla``.

CompVLA is pi0 (PaliGemma VLM + a Gemma action expert, flow matching) with a second expert of
the action expert's architecture, the compliance expert. Every size is a field; ``preset`` fills
the fields left unset:

- ``paper``: the pi0 architecture of lerobot 0.6.1 (SigLIP so400m/14 vision tower, gemma_2b VLM,
  gemma_300m experts, 257152-token vocabulary), 224x224, three cameras, bfloat16.
- ``tiny``: a small vision tower, two tiny Gemma layers, a 128-token vocabulary and a tokenizer
  built locally (`tokenizer_compvla.TINY_TOKENIZER`): for CPU tests.

Data layout (the contract with the recorder's dataset converter, `shared.dataset`):

- ``observation.state`` (13): TCP rotation matrix flattened row-major (9), TCP position in the
  base frame (3), gripper (1).
- ``action`` (26 per step, a chunk of ``chunk_size`` steps): TCP body twist (omega, v) (6),
  gripper command (1), stiffness k (6), virtual displacement d (6), joint angles q (7, the
  auxiliary target). One packed feature because lerobot's data loader gives future windows
  (``action_delta_indices``) to the ``action`` key only.
- images: any ``observation.images.*`` features, [0, 1] floats (lerobot's convention).

The action expert's 32 padded channels carry (twist, gripper, q); the compliance expert's carry
(k, d) in channels 0..11 and the 13-value pose condition (R flattened row-major, p, gripper) in
channels 12..24, the unused padding channels of the noisy compliance input.

``variant="pi0"`` is the paper's pi0 baseline of the same backbone: the same VLM and action
expert (parameter for parameter lerobot's pi0 at the paper preset), no compliance expert, trained
on the motion (and auxiliary joint) loss alone, on the same datasets; its motion chunks are
executed by stiff position control, as the paper's position-only baselines are: k at the FR3's
Cartesian impedance limits and d = 0 (`services.policy.ablations.POSITION_K`, the ``position``
ablation's gains, "Comp w/o K & virtual ... identical to pure position control").

Training: L = L_a + L_c (App. A.1), each the squared norm summed over its channels (motion 7,
compliance 12; the auxiliary joints add their 7 to L_a with ``aux_joint_loss_weight``), averaged
over the valid steps of the chunk and the batch; flow time ``time_sampling`` (U(0, 1) as in the
paper, pi0's Beta optional). The optimiser and schedule presets are the paper's (AdamW, peak 2.5e-5, 1000 warmup
steps, cosine decay to 2.5e-6 over 30000 steps); ``init_from_pi0`` loads a lerobot pi0 checkpoint
(pi0_base) into a freshly built policy (`pi0_init`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

# Wire layout of state and action (see the module docstring): the dataset contract.
from shared.dataset import COMPLIANCE_DIM, CONDITION_DIM, JOINT_DIM, MOTION_DIM, STATE_DIM, image_key  # noqa: E402
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON  # noqa: E402

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"

VARIANTS = ("compvla", "pi0")
TIME_SAMPLING = ("uniform", "beta")  # the paper's U(0, 1), pi0's Beta

# Sizes per preset. Gemma sizes of the paper preset come from lerobot's own variant table
# (pi0's `get_gemma_config`), filled in __post_init__ through the *_variant fields.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m",
        # SigLIP so400m/14, as lerobot's pi0 builds it (PaliGemmaWithExpertModel).
        "vision_hidden_size": 1152,
        "vision_intermediate_size": 4304,
        "vision_num_layers": 27,
        "vision_num_heads": 16,
        "vision_patch_size": 14,
        "vocab_size": 257152,
        "image_resolution": (224, 224),
        "num_cameras": 3,
        "dtype": "bfloat16",
        "tokenizer_name": PALIGEMMA_TOKENIZER,
        "tokenizer_max_length": 48,
    },
    # Sized to train on a 2-core CPU within an hour (`compvla-policy train --preset small`): the
    # paper's architecture at 1.1M parameters (4.4 MB in float32), a training step of ~225 ms at
    # batch 16 (`python benchmarks/policy.py --train-step --preset small`), ~10k steps an hour
    # before data loading. 64x64 images in 8x8 patches, 64 tokens a camera, two cameras (front:
    # the board and the objects; wrist: the contact): a third camera at 96x96 (12x12 patches)
    # costs 1.56x the step in the same run. Four layers of width 128 (VLM) and 64 (experts); the
    # tiny preset's two layers of 64/32 step 5x faster but are a smoke-test size. The vocabulary
    # is the tiny tokenizer's (the four tasks' instruction words): one multi-task model.
    "small": {
        "paligemma_variant": "custom",
        "action_expert_variant": "custom",
        "vision_hidden_size": 64,
        "vision_intermediate_size": 128,
        "vision_num_layers": 2,
        "vision_num_heads": 2,
        "vision_patch_size": 8,
        "vlm_width": 128,
        "vlm_mlp_dim": 256,
        "expert_width": 64,
        "expert_mlp_dim": 128,
        "num_layers": 4,
        "num_heads": 4,
        "num_kv_heads": 1,
        "head_dim": 32,
        "vocab_size": 128,
        "image_resolution": (64, 64),
        "num_cameras": 2,
        "dtype": "float32",
        "tokenizer_name": "compvla:tiny",
        "tokenizer_max_length": 16,
    },
    "tiny": {
        "paligemma_variant": "custom",
        "action_expert_variant": "custom",
        "vision_hidden_size": 32,
        "vision_intermediate_size": 64,
        "vision_num_layers": 2,
        "vision_num_heads": 2,
        "vision_patch_size": 8,
        "vlm_width": 64,
        "vlm_mlp_dim": 128,
        "expert_width": 32,
        "expert_mlp_dim": 64,
        "num_layers": 2,
        "num_heads": 2,
        "num_kv_heads": 1,
        "head_dim": 16,
        "vocab_size": 128,
        "image_resolution": (32, 32),
        "num_cameras": 2,
        "dtype": "float32",
        "tokenizer_name": "compvla:tiny",
        "tokenizer_max_length": 16,
    },
}

_SIZE_FIELDS = (
    "vision_hidden_size",
    "vision_intermediate_size",
    "vision_num_layers",
    "vision_num_heads",
    "vision_patch_size",
    "vlm_width",
    "vlm_mlp_dim",
    "expert_width",
    "expert_mlp_dim",
    "num_layers",
    "num_heads",
    "num_kv_heads",
    "head_dim",
    "vocab_size",
    "num_cameras",
    "tokenizer_max_length",
)


@PreTrainedConfig.register_subclass("compvla")
@dataclass
class CompVLAConfig(PreTrainedConfig):
    preset: str = "paper"
    # "compvla": pi0 + the compliance expert. "pi0": the pi0 baseline of the same backbone (no
    # compliance expert, no compliance loss; its chunks are executed by stiff position control).
    variant: str = "compvla"

    # Backbone variants: "gemma_2b" / "gemma_300m" take their sizes from lerobot's pi0 table,
    # "custom" uses the explicit size fields below. The VLM and both experts share depth, heads
    # and head_dim (one joint attention per layer); widths and MLP sizes differ.
    paligemma_variant: str | None = None
    action_expert_variant: str | None = None
    vlm_width: int | None = None
    vlm_mlp_dim: int | None = None
    expert_width: int | None = None
    expert_mlp_dim: int | None = None
    num_layers: int | None = None
    num_heads: int | None = None
    num_kv_heads: int | None = None
    head_dim: int | None = None
    vocab_size: int | None = None
    # Vision tower (SigLIP).
    vision_hidden_size: int | None = None
    vision_intermediate_size: int | None = None
    vision_num_layers: int | None = None
    vision_num_heads: int | None = None
    vision_patch_size: int | None = None
    image_resolution: tuple[int, int] | None = None
    num_cameras: int | None = None  # cameras of the standalone default features (benchmarks, tests)
    dtype: str | None = None  # "bfloat16" | "float32"

    tokenizer_name: str | None = None  # hub id or local directory; "compvla:tiny" = built locally
    tokenizer_max_length: int | None = None

    n_obs_steps: int = 1
    chunk_size: int = CHUNK_HORIZON  # T
    n_action_steps: int = CHUNK_HORIZON
    chunk_dt: float = CHUNK_DT_S  # s per step of the chunk (one frame of the dataset)

    # Layout (see the module docstring); padded to the max dims like pi0.
    motion_dim: int = MOTION_DIM
    compliance_dim: int = COMPLIANCE_DIM
    aux_joint_dim: int = JOINT_DIM  # 0: no auxiliary joint-angle target
    max_state_dim: int = 32
    max_action_dim: int = 32
    max_compliance_dim: int = 32
    aux_joint_loss_weight: float = 1.0
    # Floor of the state spread used to normalise the pose condition: a dataset whose TCP
    # orientation barely varies would otherwise amplify a predicted pose's small deviations.
    condition_min_std: float = 0.05
    # Floor of the action statistics' std (SI units of each channel): a channel that is a
    # constant plus numerical noise in the demonstrations (the angular twist while the tool keeps
    # its orientation, d_R without torque) would otherwise be scaled to unit variance and be
    # learned as signal. Applied to the stats given to the model and to its processors alike.
    action_min_std: float = 0.01

    # Flow matching; 10 Euler steps per expert at inference.
    num_inference_steps: int = 10
    num_compliance_inference_steps: int | None = None  # None: num_inference_steps
    # Flow time tau in training: "uniform" is the paper's tau ~ U(0, 1) (App. A.1, L_a and L_c);
    # "beta" is pi0's tau = scale * Beta(alpha, beta) + offset (lerobot's pi0 default, which
    # weights the noisy end), kept for comparison. The two experts draw their tau independently,
    # one per sample each: the paper is silent, and nothing couples them while training, since
    # the compliance tokens never attend to the action tokens and are conditioned on the clean
    # reference poses (the target motion), not on the noisy actions; at inference the action
    # expert finishes its integration before the compliance expert starts, so every pairing
    # (tau_a, tau_c) is one the model meets, and one shared tau would train only the diagonal.
    time_sampling: str = "uniform"
    time_sampling_beta_alpha: float = 1.5
    time_sampling_beta_beta: float = 1.0
    time_sampling_scale: float = 0.999
    time_sampling_offset: float = 0.001
    min_period: float = 4e-3
    max_period: float = 4.0

    empty_cameras: int = 0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    gradient_checkpointing: bool = False
    device: str | None = None
    # Offline first: lerobot's default (True) makes lerobot-train demand a hub repo_id.
    push_to_hub: bool = False
    freeze_vision_encoder: bool = False
    train_expert_only: bool = False  # freeze the VLM, train both experts and projections

    # A lerobot pi0 checkpoint directory (the pi0_base layout) to initialise a freshly built policy
    # from (`pi0_init.init_from_pi0`; the compliance expert a copy of the action expert). Kept in
    # the saved config as a record; loading a saved policy (from_pretrained) does not re-apply it.
    init_from_pi0: str | None = None

    # Optimiser and schedule of the paper (Appendix A.1), as pi0's.
    optimizer_lr: float = 2.5e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.01
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 2.5e-6

    def __post_init__(self):
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"Unknown CompVLA preset {self.preset!r}; choose one of {sorted(PRESETS)}")
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self._apply_variants()
        missing = [name for name in _SIZE_FIELDS if getattr(self, name) is None]
        if missing:
            raise ValueError(f"CompVLA sizes left unset: {missing}")
        self.image_resolution = tuple(self.image_resolution)
        self._validate()

    def _apply_variants(self) -> None:
        variants = {
            "paligemma_variant": ("vlm_width", "vlm_mlp_dim"),
            "action_expert_variant": ("expert_width", "expert_mlp_dim"),
        }
        for field_name, (width_name, mlp_name) in variants.items():
            variant = getattr(self, field_name)
            if variant in (None, "custom"):
                continue
            from lerobot.policies.pi0.modeling_pi0 import get_gemma_config

            g = get_gemma_config(variant)
            for name, value in (
                (width_name, g.width),
                (mlp_name, g.mlp_dim),
                ("num_layers", g.depth),
                ("num_heads", g.num_heads),
                ("num_kv_heads", g.num_kv_heads),
                ("head_dim", g.head_dim),
            ):
                if getattr(self, name) is None:
                    setattr(self, name, value)
                elif getattr(self, name) != value and name not in (width_name, mlp_name):
                    raise ValueError(f"{field_name}={variant} has {name}={value}, got {getattr(self, name)}")

    def _validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"Unknown CompVLA variant {self.variant!r}; choose one of {VARIANTS}")
        if self.time_sampling not in TIME_SAMPLING:
            raise ValueError(f"Unknown time_sampling {self.time_sampling!r}; choose one of {TIME_SAMPLING}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) > chunk_size ({self.chunk_size})")
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"Invalid dtype: {self.dtype}")
        if self.image_resolution[0] != self.image_resolution[1]:
            raise ValueError(f"PaliGemma expects square images, got {self.image_resolution}")
        if self.image_resolution[0] % self.vision_patch_size:
            raise ValueError("image_resolution must be a multiple of vision_patch_size")
        if self.motion_dim + self.aux_joint_dim > self.max_action_dim:
            raise ValueError("motion_dim + aux_joint_dim exceeds max_action_dim")
        if self.compliance_dim + CONDITION_DIM > self.max_compliance_dim:
            raise ValueError("compliance_dim + 13 condition channels exceed max_compliance_dim")
        if STATE_DIM > self.max_state_dim:
            raise ValueError("state does not fit max_state_dim")
        if self.num_heads % self.num_kv_heads:
            raise ValueError("num_heads must be a multiple of num_kv_heads")
        if self.vlm_width % 2 or self.expert_width % 2:
            raise ValueError("widths must be even (sinusoidal time embedding)")

    # --- presets and features -------------------------------------------------------------

    @classmethod
    def paper(cls, **overrides) -> CompVLAConfig:
        return cls(preset="paper", **overrides)

    @classmethod
    def small(cls, **overrides) -> CompVLAConfig:
        return cls(preset="small", **overrides)

    @classmethod
    def tiny(cls, **overrides) -> CompVLAConfig:
        return cls(preset="tiny", **overrides)

    @property
    def has_compliance_expert(self) -> bool:
        return self.variant == "compvla"

    @property
    def action_dim(self) -> int:
        """Width of the packed ``action`` feature: motion, compliance, auxiliary joints."""
        return self.motion_dim + self.compliance_dim + self.aux_joint_dim

    @property
    def condition_channels(self) -> slice:
        """Channels of the padded compliance input that carry the 13-value pose condition."""
        return slice(self.compliance_dim, self.compliance_dim + CONDITION_DIM)

    def default_features(self, camera_names: list[str] | None = None) -> CompVLAConfig:
        """Fill input/output features with the canonical layout (standalone use: tests, benchmarks)."""
        names = list(camera_names) if camera_names else ["front", "side", "wrist"][: self.num_cameras]
        names += [f"cam{i}" for i in range(len(names), self.num_cameras)]
        self.input_features = {
            image_key(name): PolicyFeature(type=FeatureType.VISUAL, shape=(3, *self.image_resolution)) for name in names
        }
        self.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
        self.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,))}
        return self

    def validate_features(self) -> None:
        for i in range(self.empty_cameras):
            key = image_key(f"empty_camera_{i}")
            self.input_features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *self.image_resolution))
        if OBS_STATE not in self.input_features:
            self.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
        if ACTION not in self.output_features:
            self.output_features[ACTION] = PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,))
        state_shape = self.input_features[OBS_STATE].shape
        if tuple(state_shape) != (STATE_DIM,):
            raise ValueError(f"{OBS_STATE} must be R (9) + p (3) + gripper (1) = 13 values, got {state_shape}")
        action_shape = self.output_features[ACTION].shape
        if tuple(action_shape) != (self.action_dim,):
            raise ValueError(
                f"{ACTION} must pack twist+gripper ({self.motion_dim}), k+d ({self.compliance_dim}) and joints "
                f"({self.aux_joint_dim}) = {self.action_dim} values, got {action_shape}"
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self):
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
