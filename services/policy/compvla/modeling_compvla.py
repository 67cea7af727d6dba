"""CompVLA: pi0 with a compliance expert (paper Section 4.2, Appendix A.1), as a LeRobot policy.

Built on lerobot 0.6.1's pi0 pieces:

- VLM: `pi_gemma.PaliGemmaForConditionalGenerationWithPiGemma` (SigLIP vision tower + Gemma),
  action expert: `pi_gemma.PiGemmaForCausalLM` (its token embedding dropped, as in pi0),
  compliance expert: `pi_gemma.PiGemmaModel` with the action expert's configuration. Unlike
  lerobot's `PaliGemmaWithExpertModel`, every size comes from the config (`build_vlm_config`,
  `build_expert_config`); with the paper preset the VLM and the action expert are exactly pi0's.
- Prefix and action-suffix embedding are pi0's own (`PI0Pytorch.embed_prefix`/`embed_suffix`),
  flow matching uses `common.flow_matching` (noise, Euler integration; tau ~ U(0, 1) as in the
  paper, or pi0's beta time sampling) and masks
  use `common.vla_utils`.

One joint forward (training) runs the three token streams through each layer together: every
stream has its own projections, norms and MLP; attention is over the concatenated sequence

    [ prefix: images + language (P) | state (1) + actions (T) | compliance (T) ]

with a blockwise mask (`build_joint_attention_mask`): the prefix is bidirectional and sees no
suffix; state and action tokens see the prefix, the state and the action tokens (the state does
not see the actions, as in pi0); compliance tokens see the prefix and each other, never the
state or the action tokens. Positions: action suffix after the prefix as in pi0, compliance
token i at the position of action token i (prefix length + 1 + i), so that the compliance
expert, initialised as a copy of the action expert, sees the prefix at the same relative
offsets.

Inference (`CompVLAFlowMatching.sample_chunk`): the prefix KV cache is computed once; the action
expert denoises 10 Euler steps against it; its twists are integrated from the current TCP pose
(`shared.se3.integrate_body_twists`) into the reference trajectory, whose 13-value poses
(R, p, gripper) condition the compliance expert, which denoises 10 steps against the same cache.

Auxiliary joint angles: extra action channels. The action expert's 32 padded channels carry
(twist 6, gripper 1, q 7); q is trained with weight `aux_joint_loss_weight` and dropped from
the motion chunk at inference.

The pi0 baseline (`CompVLAConfig.variant == "pi0"`) is this network without the compliance
expert and its projections: the joint forward has two streams [prefix | state + actions] (pi0's
own mask and positions), the loss is L_a, inference is `sample_actions` alone (pi0's
`sample_actions`: the prefix cache, then the action expert's Euler steps; CompVLA runs the same
method before its compliance expert), and its chunks are executed by stiff position control:
k = `ablations.POSITION_K` (the FR3's Cartesian impedance limits, the ``position`` ablation's
gains) and d = 0.
"""

from __future__ import annotations

import contextvars
import copy
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import NormalizationMode
from lerobot.policies.common.flow_matching import euler_integrate, sample_noise, sample_time_beta
from lerobot.policies.common.vla_utils import (
    clone_past_key_values,
    create_sinusoidal_pos_embedding,
    make_att_2d_masks,
    pad_vector,
    prepare_attention_masks_4d,
)
from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from lerobot.policies.pi_gemma import (
    PaliGemmaForConditionalGenerationWithPiGemma,
    PiGemmaForCausalLM,
    PiGemmaModel,
    _gated_residual,
    layernorm_forward,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn
from transformers.models.auto import CONFIG_MAPPING
from transformers.models.gemma import modeling_gemma

from shared import se3
from shared.dataset import COMPLIANCE, GRIPPER, JOINTS, MOTION, TWIST, pose_from_state, unpack_action

from ..ablations import POSITION_K
from .configuration_compvla import CONDITION_DIM, STATE_DIM, CompVLAConfig

# Parameters kept in float32 under bfloat16, as in lerobot's pi0 (plus the compliance expert's final norm).
_KEEP_FLOAT32 = (
    "vision_tower",
    "multi_modal_projector",
    "input_layernorm",
    "post_attention_layernorm",
    "model.norm",
    "compliance_expert.norm",
)


# --- builders -------------------------------------------------------------------------------


def build_vlm_config(cfg: CompVLAConfig):
    """PaliGemma config with every size from `cfg` (the same fields lerobot's pi0 sets)."""
    vlm = CONFIG_MAPPING["paligemma"]()
    vlm._vocab_size = cfg.vocab_size  # noqa: SLF001
    vlm.image_token_index = cfg.vocab_size
    text = vlm.text_config
    text.hidden_size = cfg.vlm_width
    text.intermediate_size = cfg.vlm_mlp_dim
    text.num_attention_heads = cfg.num_heads
    text.head_dim = cfg.head_dim
    text.num_hidden_layers = cfg.num_layers
    text.num_key_value_heads = cfg.num_kv_heads
    text.hidden_activation = "gelu_pytorch_tanh"
    text.dtype = "float32"
    text.vocab_size = cfg.vocab_size
    text.use_adarms = False
    text.adarms_cond_dim = None
    vision = vlm.vision_config
    vision.hidden_size = cfg.vision_hidden_size
    vision.intermediate_size = cfg.vision_intermediate_size
    vision.num_hidden_layers = cfg.vision_num_layers
    vision.num_attention_heads = cfg.vision_num_heads
    vision.patch_size = cfg.vision_patch_size
    vision.image_size = cfg.image_resolution[0]
    vision.projection_dim = cfg.vlm_width
    vision.projector_hidden_act = "gelu_fast"
    vision.dtype = "float32"
    return vlm


def build_expert_config(cfg: CompVLAConfig):
    """Gemma config of the action expert (and of the compliance expert)."""
    return CONFIG_MAPPING["gemma"](
        head_dim=cfg.head_dim,
        hidden_size=cfg.expert_width,
        intermediate_size=cfg.expert_mlp_dim,
        num_attention_heads=cfg.num_heads,
        num_hidden_layers=cfg.num_layers,
        num_key_value_heads=cfg.num_kv_heads,
        vocab_size=cfg.vocab_size,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=False,
        adarms_cond_dim=None,
    )


class CompVLABackbone(nn.Module):
    """PaliGemma + action expert + compliance expert; pi0's module names for the first two."""

    def __init__(self, cfg: CompVLAConfig):
        super().__init__()
        self.freeze_vision_encoder = cfg.freeze_vision_encoder
        self.train_expert_only = cfg.train_expert_only
        vlm_config = build_vlm_config(cfg)
        expert_config = build_expert_config(cfg)

        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_config)
        self.gemma_expert = PiGemmaForCausalLM(config=expert_config)
        self.gemma_expert.model.embed_tokens = None
        if cfg.has_compliance_expert:
            # The compliance expert has no token embedding: build it with a 1-token vocabulary
            # (the embedding is dropped right away) instead of allocating and freeing vocab x width.
            compliance_config = copy.deepcopy(expert_config)
            compliance_config.vocab_size = 1
            self.compliance_expert = PiGemmaModel(compliance_config)
            self.compliance_expert.embed_tokens = None
        else:
            self.compliance_expert = None  # the pi0 baseline
        for model in self.experts:
            model.config._attn_implementation = "eager"  # noqa: SLF001 (4D additive masks, as pi0)

        self._set_precision(cfg.dtype)
        self._set_requires_grad()

    def _set_precision(self, precision: str) -> None:
        if precision == "float32":
            self.to(dtype=torch.float32)
            return
        self.to(dtype=torch.bfloat16)
        for name, param in self.named_parameters():
            if any(selector in name for selector in _KEEP_FLOAT32):
                param.data = param.data.to(dtype=torch.float32)

    def _set_requires_grad(self) -> None:
        if self.freeze_vision_encoder:
            self.paligemma.model.vision_tower.eval()
            for param in self.paligemma.model.vision_tower.parameters():
                param.requires_grad = False
        if self.train_expert_only:
            self.paligemma.eval()
            for param in self.paligemma.parameters():
                param.requires_grad = False

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_vision_encoder:
            self.paligemma.model.vision_tower.eval()
        if self.train_expert_only:
            self.paligemma.eval()
        return self

    def embed_image(self, image: Tensor) -> Tensor:
        out_dtype = image.dtype
        features = self.paligemma.model.get_image_features(image.to(torch.float32)).pooler_output
        return features.to(out_dtype)

    def embed_language_tokens(self, tokens: Tensor) -> Tensor:
        return self.paligemma.model.language_model.get_input_embeddings()(tokens)

    @property
    def experts(self) -> tuple[nn.Module, ...]:
        """The transformers of the joint forward: VLM language model, action, compliance (none in
        the pi0 baseline)."""
        experts = (self.paligemma.model.language_model, self.gemma_expert.model)
        return experts if self.compliance_expert is None else (*experts, self.compliance_expert)


# --- attention -------------------------------------------------------------------------------


def build_joint_attention_mask(
    prefix_pad: Tensor, prefix_att: Tensor, action_pad: Tensor, action_att: Tensor, compliance_pad: Tensor
) -> Tensor:
    """Boolean (B, L, L) mask, True where row token may attend to column token.

    Layout [prefix | state + actions | compliance]; prefix and action blocks follow pi0's
    cumulative `att_masks` rule (`make_att_2d_masks`); the compliance block sees the prefix and
    itself only, and no other token sees it.
    """
    pad = torch.cat([prefix_pad, action_pad], dim=1)
    att = torch.cat([prefix_att.to(action_att.dtype), action_att], dim=1)
    pa = make_att_2d_masks(pad, att)
    bsize, n_pa = pad.shape
    n_p, n_c = prefix_pad.shape[1], compliance_pad.shape[1]
    mask = torch.zeros(bsize, n_pa + n_c, n_pa + n_c, dtype=torch.bool, device=pad.device)
    mask[:, :n_pa, :n_pa] = pa
    mask[:, n_pa:, :n_p] = compliance_pad[:, :, None] & prefix_pad[:, None, :]
    mask[:, n_pa:, n_pa:] = compliance_pad[:, :, None] & compliance_pad[:, None, :]
    return mask


def joint_attention(attn, query: Tensor, key: Tensor, value: Tensor, mask_4d: Tensor) -> Tensor:
    """softmax(q k^T * scaling + mask) v of the joint forward, (B, L, H, D): what
    `modeling_gemma.eager_attention_forward` computes (the cached inference path keeps that one),
    through torch's fused kernel. On the CPU the eager form materialises and softmaxes the
    (B, H, L, L) scores in float32 and keeps them for the backward: a third of a small-preset
    training step; the fused kernel does neither. The additive mask keeps padded rows finite (a
    boolean mask would give them NaN)."""
    out = F.scaled_dot_product_attention(
        query,
        key,
        value,
        attn_mask=mask_4d.to(query.dtype),
        dropout_p=0.0,
        scale=attn.scaling,
        enable_gqa=attn.num_key_value_groups > 1,
    )
    return out.transpose(1, 2)


def _joint_layer(layers, streams: list[Tensor], mask_4d: Tensor, position_ids: Tensor, rotary_emb) -> list[Tensor]:
    """One decoder layer over several token streams with one shared attention (pi0's
    `compute_layer_complete`, generalised to any number of streams and heads)."""
    queries, keys, values, gates = [], [], [], []
    for layer, hidden in zip(layers, streams, strict=True):
        hidden, gate = layernorm_forward(layer.input_layernorm, hidden, None)
        gates.append(gate)
        shape = (*hidden.shape[:-1], -1, layer.self_attn.head_dim)
        queries.append(layer.self_attn.q_proj(hidden).view(shape).transpose(1, 2))
        keys.append(layer.self_attn.k_proj(hidden).view(shape).transpose(1, 2))
        values.append(layer.self_attn.v_proj(hidden).view(shape).transpose(1, 2))
    query = torch.cat(queries, dim=2)
    key = torch.cat(keys, dim=2)
    value = torch.cat(values, dim=2)
    cos, sin = rotary_emb(query.new_zeros(query.shape[0], query.shape[2], query.shape[-1]), position_ids)
    query, key = modeling_gemma.apply_rotary_pos_emb(query, key, cos, sin, unsqueeze_dim=1)
    att_out = joint_attention(layers[0].self_attn, query, key, value, mask_4d)
    att_out = att_out.reshape(query.shape[0], query.shape[2], -1)

    outputs, start = [], 0
    for layer, hidden, gate in zip(layers, streams, gates, strict=True):
        end = start + hidden.shape[1]
        out = att_out[:, start:end]
        if out.dtype != layer.self_attn.o_proj.weight.dtype:
            out = out.to(layer.self_attn.o_proj.weight.dtype)
        out = _gated_residual(hidden, layer.self_attn.o_proj(out), gate)
        residual = out
        out, gate2 = layernorm_forward(layer.post_attention_layernorm, out, None)
        if layer.mlp.up_proj.weight.dtype == torch.bfloat16:
            out = out.to(torch.bfloat16)
        outputs.append(_gated_residual(residual, layer.mlp(out), gate2))
        start = end
    return outputs


# --- the model -------------------------------------------------------------------------------


class CompVLAFlowMatching(nn.Module):
    """The CompVLA network: pi0's VLM and action expert plus the compliance expert.

    Parameter names follow lerobot's `PI0Pytorch` (``paligemma_with_expert.paligemma``,
    ``paligemma_with_expert.gemma_expert``, ``action_in_proj``, ``state_proj``,
    ``action_time_mlp_*``); CompVLA adds ``paligemma_with_expert.compliance_expert`` and
    ``compliance_in_proj``, ``compliance_out_proj``, ``compliance_time_mlp_in/out``.
    """

    # pi0's own embedding code, unchanged: it uses only the attributes named as in PI0Pytorch.
    embed_prefix = PI0Pytorch.embed_prefix
    embed_suffix = PI0Pytorch.embed_suffix
    _apply_checkpoint = PI0Pytorch._apply_checkpoint

    def __init__(self, config: CompVLAConfig):
        super().__init__()
        self.config = config
        self.paligemma_with_expert = CompVLABackbone(config)
        width = config.expert_width
        # pi0's action path (names as in PI0Pytorch).
        self.action_in_proj = nn.Linear(config.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, config.max_action_dim)
        self.state_proj = nn.Linear(config.max_state_dim, width)
        self.action_time_mlp_in = nn.Linear(2 * width, width)
        self.action_time_mlp_out = nn.Linear(width, width)
        # The compliance path: the same structure, no state token (none in the pi0 baseline).
        self.has_compliance = config.has_compliance_expert
        if self.has_compliance:
            self.compliance_in_proj = nn.Linear(config.max_compliance_dim, width)
            self.compliance_out_proj = nn.Linear(width, config.max_compliance_dim)
            self.compliance_time_mlp_in = nn.Linear(2 * width, width)
            self.compliance_time_mlp_out = nn.Linear(width, width)
        self.gradient_checkpointing_enabled = False

    # -- utilities

    def gradient_checkpointing_enable(self) -> None:
        self.gradient_checkpointing_enabled = True
        for model in (*self.paligemma_with_expert.experts, self.paligemma_with_expert.paligemma.model.vision_tower):
            model.gradient_checkpointing = True

    def gradient_checkpointing_disable(self) -> None:
        self.gradient_checkpointing_enabled = False
        for model in (*self.paligemma_with_expert.experts, self.paligemma_with_expert.paligemma.model.vision_tower):
            model.gradient_checkpointing = False

    def sample_noise(self, shape, device) -> Tensor:
        return sample_noise(shape, device)

    def sample_time(self, bsize: int, device) -> Tensor:
        """Flow times (bsize,): tau ~ U(0, 1) as in the paper, or pi0's Beta (`time_sampling`)."""
        c = self.config
        if c.time_sampling == "uniform":
            return torch.rand(bsize, dtype=torch.float32, device=device)
        return sample_time_beta(
            bsize,
            device,
            alpha=c.time_sampling_beta_alpha,
            beta=c.time_sampling_beta_beta,
            scale=c.time_sampling_scale,
            offset=c.time_sampling_offset,
        )

    @property
    def _bf16(self) -> bool:
        layer = self.paligemma_with_expert.paligemma.model.language_model.layers[0]
        return layer.self_attn.q_proj.weight.dtype == torch.bfloat16

    def embed_compliance(self, x_t: Tensor, condition: Tensor, timestep: Tensor) -> tuple[Tensor, Tensor]:
        """Noisy compliance (B, T, 32) with the pose condition (B, T, 13) written into its padding
        channels, projected and fused with the flow time by an MLP (pi0's action-time MLP)."""
        ch = self.config.condition_channels
        x = torch.cat([x_t[..., : ch.start], condition.to(x_t.dtype), x_t[..., ch.stop :]], dim=-1)
        if self.compliance_in_proj.weight.dtype == torch.float32:
            x = x.to(torch.float32)
        emb = self._apply_checkpoint(self.compliance_in_proj, x)
        time_emb = create_sinusoidal_pos_embedding(
            timestep,
            self.compliance_in_proj.out_features,
            min_period=self.config.min_period,
            max_period=self.config.max_period,
            device=timestep.device,
        ).type(dtype=timestep.dtype)
        time_emb = time_emb[:, None, :].expand_as(emb)

        def mlp(h):
            return self.compliance_time_mlp_out(F.silu(self.compliance_time_mlp_in(h)))

        emb = self._apply_checkpoint(mlp, torch.cat([emb, time_emb], dim=2))
        pad = torch.ones(emb.shape[:2], dtype=torch.bool, device=emb.device)
        return emb, pad

    # -- training: one joint forward

    def joint_forward(
        self,
        images,
        img_masks,
        lang_tokens,
        lang_masks,
        state,
        x_a,
        time_a,
        x_c,
        condition,
        time_c,
        return_mask: bool = False,
    ):
        """Velocities of both experts from one forward over [prefix | state + actions | compliance].

        The pi0 baseline (no compliance expert) takes ``x_c = None`` and returns ``(v_a, None)``:
        with no compliance tokens the mask and positions are pi0's own."""
        prefix_embs, prefix_pad, prefix_att = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        action_embs, action_pad, action_att, _ = self.embed_suffix(state, x_a, time_a)
        if (x_c is None) == self.has_compliance:
            raise ValueError("x_c must be given exactly when the model has a compliance expert")
        embs = [prefix_embs, action_embs]
        if x_c is not None:
            comp_embs, comp_pad = self.embed_compliance(x_c, condition, time_c)
            embs.append(comp_embs)
        else:
            comp_pad = torch.zeros(action_pad.shape[0], 0, dtype=torch.bool, device=action_pad.device)
        if self._bf16:
            embs = [e.to(torch.bfloat16) for e in embs]

        mask = build_joint_attention_mask(prefix_pad, prefix_att, action_pad, action_att, comp_pad)
        prefix_pos = torch.cumsum(prefix_pad, dim=1) - 1
        offset = prefix_pad.sum(dim=1, keepdim=True)
        action_pos = offset + torch.cumsum(action_pad, dim=1) - 1
        comp_pos = offset + torch.cumsum(comp_pad, dim=1)  # token i at action token i's position
        position_ids = torch.cat([prefix_pos, action_pos, comp_pos], dim=1)
        mask_4d = prepare_attention_masks_4d(mask)

        experts = self.paligemma_with_expert.experts
        rotary_emb = experts[0].rotary_emb
        streams = embs
        checkpointing = self.gradient_checkpointing_enabled and self.training
        for layers in zip(*(m.layers for m in experts), strict=True):
            if checkpointing:
                streams = torch.utils.checkpoint.checkpoint(
                    _joint_layer,
                    layers,
                    streams,
                    mask_4d,
                    position_ids,
                    rotary_emb,
                    use_reentrant=False,
                    preserve_rng_state=False,
                )
            else:
                streams = _joint_layer(layers, streams, mask_4d, position_ids, rotary_emb)
        action_out, _ = layernorm_forward(experts[1].norm, streams[1], None)
        v_a = self.action_out_proj(action_out[:, -self.config.chunk_size :].to(torch.float32))
        v_c = None
        if x_c is not None:
            comp_out, _ = layernorm_forward(experts[2].norm, streams[2], None)
            v_c = self.compliance_out_proj(comp_out.to(torch.float32))
        if return_mask:
            return v_a, v_c, mask
        return v_a, v_c

    def forward(
        self,
        images,
        img_masks,
        lang_tokens,
        lang_masks,
        state,
        actions,
        compliance,
        condition,
        noise_a,
        time_a,
        noise_c,
        time_c,
    ) -> tuple[Tensor, Tensor | None]:
        """Element-wise flow-matching losses (B, T, 32) of both experts (paper convention:
        x = tau * eps + (1 - tau) * Y, target eps - Y). The pi0 baseline takes ``compliance =
        None`` (and no condition, noise_c, time_c) and returns ``(loss_a, None)``."""
        ta = time_a[:, None, None]
        x_a = ta * noise_a + (1 - ta) * actions
        x_c = None
        if compliance is not None:
            tc = time_c[:, None, None]
            x_c = tc * noise_c + (1 - tc) * compliance
        v_a, v_c = self.joint_forward(
            images, img_masks, lang_tokens, lang_masks, state, x_a, time_a, x_c, condition, time_c
        )
        loss_a = F.mse_loss(noise_a - actions, v_a, reduction="none")
        loss_c = F.mse_loss(noise_c - compliance, v_c, reduction="none") if v_c is not None else None
        return loss_a, loss_c

    # -- inference: the prefix once, then both experts against its KV cache

    @torch.no_grad()
    def compute_prefix(self, images, img_masks, lang_tokens, lang_masks):
        prefix_embs, prefix_pad, prefix_att = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        mask_4d = prepare_attention_masks_4d(make_att_2d_masks(prefix_pad, prefix_att))
        out = self.paligemma_with_expert.paligemma.model.language_model.forward(
            inputs_embeds=prefix_embs,
            attention_mask=mask_4d,
            position_ids=torch.cumsum(prefix_pad, dim=1) - 1,
            use_cache=True,
        )
        return prefix_pad, out.past_key_values

    def denoise_action(self, state, prefix_pad, past_key_values, x_t, timestep) -> Tensor:
        """Action-expert velocity against the cached prefix (pi0's `denoise_step`)."""
        embs, pad, att, _ = self.embed_suffix(state, x_t, timestep)
        bsize, n_s = pad.shape
        prefix_2d = prefix_pad[:, None, :].expand(bsize, n_s, prefix_pad.shape[1])
        mask = torch.cat([prefix_2d, make_att_2d_masks(pad, att)], dim=2)
        position_ids = prefix_pad.sum(dim=-1)[:, None] + torch.cumsum(pad, dim=1) - 1
        out = self.paligemma_with_expert.gemma_expert.model.forward(
            inputs_embeds=embs,
            attention_mask=prepare_attention_masks_4d(mask),
            position_ids=position_ids,
            past_key_values=clone_past_key_values(past_key_values),
            use_cache=False,
        ).last_hidden_state
        return self.action_out_proj(out[:, -self.config.chunk_size :].to(torch.float32))

    def denoise_compliance(self, condition, prefix_pad, past_key_values, x_t, timestep) -> Tensor:
        """Compliance-expert velocity against the same cached prefix."""
        embs, pad = self.embed_compliance(x_t, condition, timestep)
        bsize, n_c = pad.shape
        prefix_2d = prefix_pad[:, None, :].expand(bsize, n_c, prefix_pad.shape[1])
        mask = torch.cat([prefix_2d, pad[:, :, None] & pad[:, None, :]], dim=2)
        position_ids = prefix_pad.sum(dim=-1)[:, None] + torch.cumsum(pad, dim=1)
        out = self.paligemma_with_expert.compliance_expert.forward(
            inputs_embeds=embs,
            attention_mask=prepare_attention_masks_4d(mask),
            position_ids=position_ids,
            past_key_values=clone_past_key_values(past_key_values),
            use_cache=False,
        ).last_hidden_state
        return self.compliance_out_proj(out.to(torch.float32))

    @torch.no_grad()
    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise_a=None):
        """pi0's inference (lerobot's `PI0Pytorch.sample_actions`): the prefix KV cache once, then
        `num_inference_steps` Euler steps of the action expert against it. Actions (B, T, 32) and
        the prefix (padding mask, cache) for the compliance expert. The pi0 baseline is this alone."""
        c = self.config
        if noise_a is None:
            noise_a = self.sample_noise((state.shape[0], c.chunk_size, c.max_action_dim), state.device)
        prefix_pad, kv = self.compute_prefix(images, img_masks, lang_tokens, lang_masks)
        actions = euler_integrate(
            lambda x, t: self.denoise_action(state, prefix_pad, kv, x, t), noise_a, c.num_inference_steps
        )
        return actions, prefix_pad, kv

    @torch.no_grad()
    def sample_chunk(
        self,
        images,
        img_masks,
        lang_tokens,
        lang_masks,
        state,
        condition_fn,
        noise_a=None,
        noise_c=None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Actions (B, T, 32), compliance (B, T, 32) and the condition used (B, T, 13).

        `condition_fn(actions)` turns the denoised (normalised) actions into the normalised pose
        condition: the policy integrates the twists from the current TCP pose.
        """
        c = self.config
        if not self.has_compliance:
            raise ValueError("sample_chunk needs the compliance expert; the pi0 baseline uses sample_actions")
        bsize, device = state.shape[0], state.device
        if noise_a is None:
            noise_a = self.sample_noise((bsize, c.chunk_size, c.max_action_dim), device)
        if noise_c is None:
            noise_c = self.sample_noise((bsize, c.chunk_size, c.max_compliance_dim), device)
        actions, prefix_pad, kv = self.sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise_a)
        condition = condition_fn(actions)
        steps = c.num_compliance_inference_steps or c.num_inference_steps
        compliance = euler_integrate(
            lambda x, t: self.denoise_compliance(condition, prefix_pad, kv, x, t), noise_c, steps
        )
        return actions, compliance, condition


# --- normalisation statistics inside the model (for the integration step) ------------------


def floor_action_std(stats: dict, min_std: float) -> dict:
    """The dataset statistics with the action's std floored at `min_std` (see the config)."""
    if min_std <= 0 or ACTION not in stats or "std" not in stats[ACTION]:
        return stats
    std = stats[ACTION]["std"]
    floored = torch.clamp(std, min=min_std) if isinstance(std, Tensor) else np.maximum(np.asarray(std), min_std)
    return {**stats, ACTION: {**stats[ACTION], "std": floored}}


class FeatureStats(nn.Module):
    """Normalisation statistics of one feature, applied as lerobot's Normalizer/Unnormalizer do.

    The policy needs them between its experts: the twists are integrated in SI units and the
    resulting poses are normalised again to condition the compliance expert. Buffers, so they
    are saved with the weights; identity until dataset statistics are given.
    """

    def __init__(self, dim: int, mode: NormalizationMode, stats: dict | None = None, eps: float = 1e-8):
        super().__init__()
        self.mode = NormalizationMode(mode)
        self.eps = eps
        if self.mode not in (NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX, NormalizationMode.IDENTITY):
            raise ValueError(f"CompVLA supports MEAN_STD, MIN_MAX and IDENTITY for state and action, got {mode}")
        defaults = {"mean": 0.0, "std": 1.0, "min": -1.0, "max": 1.0}
        for name, value in defaults.items():
            tensor = torch.full((dim,), value, dtype=torch.float32)
            if stats is not None and name in stats:
                given = torch.as_tensor(np.asarray(stats[name], dtype=np.float32)).reshape(-1)
                if given.numel() != dim:
                    raise ValueError(f"statistic {name!r} has {given.numel()} values, expected {dim}")
                tensor = given.clone()
            self.register_buffer(name, tensor)

    def _params(self, index):
        return (getattr(self, n)[index] for n in ("mean", "std", "min", "max"))

    def normalize(self, x: Tensor, index=slice(None), min_std: float = 0.0) -> Tensor:
        """lerobot's normalisation; `min_std` > 0 floors the spread (std, or half the min-max
        range) so that values off the dataset's manifold cannot blow up along near-constant dims."""
        mean, std, lo, hi = (p.to(x) for p in self._params(index))
        if self.mode == NormalizationMode.MEAN_STD:
            return (x - mean) / (std.clamp(min=min_std) + self.eps)
        if self.mode == NormalizationMode.MIN_MAX:
            denom = torch.where(hi - lo == 0, torch.full_like(hi, self.eps), hi - lo).clamp(min=2 * min_std)
            return 2 * (x - lo) / denom - 1
        return x

    def unnormalize(self, x: Tensor, index=slice(None)) -> Tensor:
        mean, std, lo, hi = (p.to(x) for p in self._params(index))
        if self.mode == NormalizationMode.MEAN_STD:
            return x * std + mean
        if self.mode == NormalizationMode.MIN_MAX:
            denom = torch.where(hi - lo == 0, torch.full_like(hi, self.eps), hi - lo)
            return (x + 1) / 2 * denom + lo
        return x


# --- the policy ------------------------------------------------------------------------------

# Set while `CompVLAPolicy.from_pretrained` builds the instance it loads weights into: the
# config's `init_from_pi0` applies to freshly built policies only.
_LOADING_PRETRAINED: contextvars.ContextVar[bool] = contextvars.ContextVar("compvla_loading", default=False)


class CompVLAPolicy(PreTrainedPolicy):
    """CompVLA for LeRobot: ``forward`` gives L = L_a + L_c, ``predict_action_chunk`` the packed
    normalised action (twist, gripper, k, d, q) for the postprocessor, ``predict_motion_chunk``
    the unnormalised motion chunk with the integrated reference poses.

    With ``config.variant == "pi0"`` (the pi0 baseline) L = L_a, and the chunks' k and d are
    stiff position control's, `POSITION_K` and zero (exactly so in `predict_motion_chunk`;
    normalised with the dataset statistics in the packed `predict_action_chunk`)."""

    config_class = CompVLAConfig
    name = "compvla"

    # pi0's image preparation ([0, 1] -> resize with pad -> [-1, 1], empty cameras masked).
    _preprocess_images = PI0Policy._preprocess_images

    def __init__(self, config: CompVLAConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = CompVLAFlowMatching(config)
        stats = floor_action_std(dataset_stats or {}, config.action_min_std)
        self.state_stats = FeatureStats(STATE_DIM, config.normalization_mapping["STATE"], stats.get(OBS_STATE))
        self.action_stats = FeatureStats(config.action_dim, config.normalization_mapping["ACTION"], stats.get(ACTION))
        self.init_report = None
        if config.init_from_pi0 and not _LOADING_PRETRAINED.get():
            from .pi0_init import init_from_pi0

            self.init_report = init_from_pi0(self, config.init_from_pi0, verbose=True)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        if config.device is not None:
            self.to(config.device)
        self.reset()

    @classmethod
    def from_pretrained(cls, *args, **kwargs):
        """lerobot's loader; the saved weights replace any initialisation (no pi0 init is re-run)."""
        token = _LOADING_PRETRAINED.set(True)
        try:
            return super().from_pretrained(*args, **kwargs)
        finally:
            _LOADING_PRETRAINED.reset(token)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)
        self._queues = {ACTION: deque(maxlen=self.config.n_action_steps)}

    # -- layout helpers

    def split_action(self, action: Tensor) -> dict[str, Tensor]:
        """Packed action (..., 26) -> motion (7), compliance (12), joints (7; none without the
        auxiliary target): the expert's views of the dataset layout (`shared.dataset`)."""
        return {"motion": action[..., MOTION], "compliance": action[..., COMPLIANCE], "joints": action[..., JOINTS]}

    def reference_poses(self, state: Tensor, motion: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Poses (B, T, 4, 4) of the (normalised) twists integrated from the (normalised) current
        TCP pose, and the start poses (B, 4, 4), in SI units."""
        c = self.config
        state_si = self.state_stats.unnormalize(state.float()).double().cpu().numpy()
        motion_si = self.action_stats.unnormalize(motion.float(), MOTION).double().cpu().numpy()
        starts, _ = pose_from_state(state_si)
        poses = np.stack(
            [se3.integrate_body_twists(T0, tw[:, TWIST], c.chunk_dt) for T0, tw in zip(starts, motion_si, strict=True)]
        )
        return poses, starts

    def stiff_compliance(self, like: Tensor) -> Tensor:
        """The pi0 baseline's (k, d) = (`POSITION_K`, 0) for every step of `like` (B, T, ...),
        normalised with the action statistics (B, T, 12)."""
        si = torch.tensor([*POSITION_K, *([0.0] * 6)], dtype=torch.float32, device=like.device)
        si = si.expand(*like.shape[:2], self.config.compliance_dim)
        return self.action_stats.normalize(si, COMPLIANCE)

    def reference_condition(self, state: Tensor, motion: Tensor) -> tuple[Tensor, np.ndarray, np.ndarray]:
        """Integrate (normalised) twists from the (normalised) current TCP pose.

        Returns the normalised condition (B, T, 13) — each step's pose as R (9, row-major) and
        p (3), normalised with the state's statistics (spread floored at `condition_min_std`),
        and the gripper command, normalised with the action's — plus the poses (B, T, 4, 4) and
        the start poses (B, 4, 4) in SI units.
        """
        c = self.config
        poses, starts = self.reference_poses(state, motion)
        bsize, horizon = poses.shape[:2]
        rp = np.concatenate([poses[:, :, :3, :3].reshape(bsize, horizon, 9), poses[:, :, :3, 3]], axis=-1)
        rp = torch.as_tensor(rp, dtype=torch.float32, device=state.device)
        grip = motion[..., GRIPPER : GRIPPER + 1].float()  # already normalised with the action's gripper statistics
        rp = self.state_stats.normalize(rp, slice(0, 12), min_std=c.condition_min_std)
        condition = torch.cat([rp, grip], dim=-1)
        assert condition.shape[-1] == CONDITION_DIM
        return condition, poses, starts

    def _inputs(self, batch: dict[str, Tensor]):
        images, img_masks = self._preprocess_images(batch)
        lang_tokens, lang_masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        state = pad_vector(batch[OBS_STATE], self.config.max_state_dim)
        return images, img_masks, lang_tokens, lang_masks, state

    # -- training

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean", noise=None, time=None):
        """L = L_a + L_c (+ the auxiliary joint term inside L_a; L = L_a for the pi0 baseline).
        `noise`/`time`: optional (noise_a, noise_c) / (time_a, time_c) for reproducible tests
        (the second of each is ignored by the pi0 baseline)."""
        c = self.config
        inputs = self._inputs(batch)  # images, img_masks, lang_tokens, lang_masks, state
        parts = self.split_action(batch[ACTION])
        actions = pad_vector(torch.cat([parts["motion"], parts["joints"]], dim=-1), c.max_action_dim)
        bsize, device = actions.shape[0], actions.device
        has_c = self.model.has_compliance
        compliance = condition = noise_c = time_c = None
        if has_c:
            compliance = pad_vector(parts["compliance"], c.max_compliance_dim)
            with torch.no_grad():
                condition, _, _ = self.reference_condition(batch[OBS_STATE], parts["motion"])
        if noise is not None:
            noise_a, noise_c = noise
        else:
            noise_a = self.model.sample_noise(actions.shape, device)
            noise_c = self.model.sample_noise(compliance.shape, device) if has_c else None
        if time is not None:
            time_a, time_c = time
        else:
            time_a = self.model.sample_time(bsize, device)
            time_c = self.model.sample_time(bsize, device) if has_c else None
        loss_a, loss_c = self.model(*inputs, actions, compliance, condition, noise_a, time_a, noise_c, time_c)
        valid = torch.ones(loss_a.shape[:2], device=device)
        if "action_is_pad" in batch:
            valid = (~batch["action_is_pad"].bool()).float()
        n_valid = valid.sum(dim=1).clamp(min=1.0)

        def per_sample(loss, channels):
            # A.1: the squared norm of each step's error, summed over its channels (every channel
            # of either expert weighs the same), averaged over the chunk's valid steps.
            return (loss[:, :, channels].sum(dim=-1) * valid).sum(dim=1) / n_valid

        m = c.motion_dim
        la_motion = per_sample(loss_a, slice(0, m))
        la_joints = (
            per_sample(loss_a, slice(m, m + c.aux_joint_dim)) if c.aux_joint_dim else torch.zeros_like(la_motion)
        )
        l_a = la_motion + c.aux_joint_loss_weight * la_joints
        info = {"loss_action": la_motion.mean().item(), "loss_joints_aux": la_joints.mean().item()}
        per = l_a
        if loss_c is not None:
            l_c = per_sample(loss_c, slice(0, c.compliance_dim))
            per = l_a + l_c
            info["loss_compliance"] = l_c.mean().item()
        if reduction == "none":
            info["loss"] = per.mean().item()
            return per, info
        loss = per.mean()
        info["loss"] = loss.item()
        return loss, info

    # -- inference

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise=None, **kwargs) -> Tensor:
        """Packed normalised action chunk (B, T, 26) = (twist, gripper, k, d, q) for the postprocessor."""
        return self._sample_chunk(batch, noise)[0]

    def _sample_chunk(self, batch: dict[str, Tensor], noise=None) -> tuple[Tensor, dict]:
        """The packed normalised action chunk and the reference poses its compliance was conditioned
        on ({"poses", "start"}; empty for the pi0 baseline, which integrates no condition:
        `predict_motion_chunk` does), both of this call: nothing is kept between calls."""
        self.eval()
        c = self.config
        images, img_masks, lang_tokens, lang_masks, state = self._inputs(batch)
        m = c.motion_dim
        if not self.model.has_compliance:
            noise_a = noise[0] if isinstance(noise, (tuple, list)) else noise
            actions, _, _ = self.model.sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise_a)
            packed = torch.cat(
                [actions[..., :m], self.stiff_compliance(actions), actions[..., m : m + c.aux_joint_dim]], dim=-1
            )
            return packed, {}
        reference = {}

        def condition_fn(actions):
            cond, poses, starts = self.reference_condition(batch[OBS_STATE], actions[..., : c.motion_dim])
            reference.update(poses=poses, start=starts)
            return cond

        noise_a, noise_c = noise if noise is not None else (None, None)
        actions, compliance, _ = self.model.sample_chunk(
            images, img_masks, lang_tokens, lang_masks, state, condition_fn, noise_a=noise_a, noise_c=noise_c
        )
        packed = torch.cat(
            [actions[..., :m], compliance[..., : c.compliance_dim], actions[..., m : m + c.aux_joint_dim]], dim=-1
        )
        return packed, reference

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self.eval()
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch, **kwargs)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()

    @torch.no_grad()
    def predict_motion_chunk(self, batch: dict[str, Tensor], postprocessor=None, noise=None) -> dict[str, np.ndarray]:
        """The motion chunk in SI units (batch first): twists (B, T, 6), gripper (B, T),
        stiffness (B, T, 6, clamped >= 0), displacement (B, T, 6), poses (B, T, 7) and
        start_pose (B, 7) as (x, y, z, qw, qx, qy, qz), poses_matrix (B, T, 4, 4). The action is
        unnormalised by `postprocessor` (the policy's own statistics when None, the same numbers);
        the auxiliary joint angles are dropped. The pi0 baseline's stiffness and displacement are
        exactly `POSITION_K` and zero."""
        normalised, reference = self._sample_chunk(batch, noise)
        action = postprocessor(normalised) if postprocessor is not None else self.action_stats.unnormalize(normalised)
        parts = unpack_action(action.float().cpu().double().numpy())
        k, d = parts["stiffness"], parts["displacement"]
        if self.model.has_compliance:
            poses, starts = reference["poses"], reference["start"]
        else:
            poses, starts = self.reference_poses(batch[OBS_STATE], normalised[..., MOTION])
            k, d = np.broadcast_to(POSITION_K, k.shape), np.zeros_like(d)
        return {
            "twists": parts["twist"],
            "gripper": parts["gripper"],
            "stiffness": np.clip(k, 0.0, None),
            "displacement": d,
            "poses": np.stack([[se3.matrix_to_pose(p) for p in seq] for seq in poses]),
            "poses_matrix": poses,
            "start_pose": np.stack([se3.matrix_to_pose(s) for s in starts]),
        }
