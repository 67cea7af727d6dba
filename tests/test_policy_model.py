"""CompVLA model: architecture, attention mask, cached inference,
processors and a learning smoke check. CPU, tiny preset, float32 (the paper preset on meta)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")

from lerobot.configs import NormalizationMode, PreTrainedConfig  # noqa: E402
from lerobot.policies.common.flow_matching import euler_integrate  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_pre_post_processors  # noqa: E402
from transformers.models.gemma import modeling_gemma  # noqa: E402

from services.policy.compvla import CompVLAConfig, CompVLAPolicy, build_tiny_tokenizer  # noqa: E402
from services.policy.compvla.modeling_compvla import CompVLAFlowMatching  # noqa: E402
from shared import dataset as ds  # noqa: E402
from shared import se3  # noqa: E402

B = 2
CAMERAS = ["front", "side"]


def numel(module) -> int:
    return sum(p.numel() for p in module.parameters())


def tiny_policy(seed=0, **overrides) -> CompVLAPolicy:
    torch.manual_seed(seed)
    cfg = CompVLAConfig.tiny(device="cpu", **overrides).default_features(CAMERAS)
    return CompVLAPolicy(cfg).eval()


def random_rotation(rng) -> np.ndarray:
    return se3.exp_so3(rng.normal(size=3))


def tiny_batch(cfg: CompVLAConfig, seed=0, pad_last_tokens=2) -> dict:
    """A normalised batch as the preprocessor would give it (tokens from the tiny tokenizer)."""
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    h, w = cfg.image_resolution
    batch = {ds.image_key(n): torch.rand(B, 3, h, w, generator=g) for n in CAMERAS}
    states = []
    for _ in range(B):
        states.append(np.concatenate([random_rotation(rng).reshape(9), rng.normal(size=3) * 0.3, [0.04]]))
    batch["observation.state"] = torch.tensor(np.array(states), dtype=torch.float32)
    tok = build_tiny_tokenizer()(
        ["erase the whiteboard\n", "pivot the box\n"],
        padding="max_length",
        max_length=cfg.tokenizer_max_length,
        padding_side="right",
        truncation=True,
        return_tensors="pt",
    )
    batch["observation.language.tokens"] = tok["input_ids"]
    batch["observation.language.attention_mask"] = tok["attention_mask"].bool()
    batch["action"] = 0.3 * torch.randn(B, cfg.chunk_size, cfg.action_dim, generator=g)
    return batch


@pytest.fixture(scope="module")
def policy():
    return tiny_policy()


# --- architecture ------------------------------------------------------------------------------


def test_paper_preset_is_pi0_plus_one_expert_on_meta():
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch

    cfg = CompVLAConfig.paper()
    assert (cfg.paligemma_variant, cfg.action_expert_variant, cfg.dtype) == ("gemma_2b", "gemma_300m", "bfloat16")
    assert cfg.image_resolution == (224, 224) and cfg.num_cameras == 3 and cfg.chunk_size == 25
    with torch.device("meta"):
        compvla = CompVLAFlowMatching(cfg)
        pi0 = PI0Pytorch(PI0Config(paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", dtype="bfloat16"))
    assert next(compvla.parameters()).is_meta

    # pi0's modules are reproduced name for name, shape for shape, dtype for dtype.
    pi0_params = {n: (tuple(p.shape), p.dtype) for n, p in pi0.named_parameters()}
    ours = {n: (tuple(p.shape), p.dtype) for n, p in compvla.named_parameters()}
    assert {n: ours[n] for n in pi0_params} == pi0_params

    # What CompVLA adds: one expert of the action expert's architecture (pi0's gemma_expert
    # transformer: 18 layers + final norm; no token embedding, no LM head) and the compliance
    # input/output projections and time MLP (the same shapes as pi0's action_in/out_proj and
    # action_time_mlp_in/out; no state projection, the compliance expert has no state token).
    added = set(ours) - set(pi0_params)
    assert all(n.startswith(("paligemma_with_expert.compliance_expert.", "compliance_")) for n in added)
    expert = numel(pi0.paligemma_with_expert.gemma_expert.model)
    comp_expert = numel(compvla.paligemma_with_expert.compliance_expert)
    assert comp_expert == expert == 311_464_960
    w, d = 1024, 32
    projections = (d * w + w) + (w * d + d) + (2 * w * w + w) + (w * w + w)
    assert projections == 3_214_368
    assert (
        sum(
            numel(getattr(compvla, n))
            for n in ("compliance_in_proj", "compliance_out_proj", "compliance_time_mlp_in", "compliance_time_mlp_out")
        )
        == projections
    )
    assert numel(pi0) == 4_028_019_472  # lerobot 0.6.1's pi0 as built on meta (LM heads untied)
    assert numel(compvla) == numel(pi0) + expert + projections == 4_342_698_800


def test_registered_as_lerobot_policy():
    assert "compvla" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("compvla") is CompVLAPolicy
    pre, post = make_pre_post_processors(CompVLAConfig.tiny(device="cpu").default_features(CAMERAS))
    assert any(type(s).__name__ == "CompVLATokenizerProcessorStep" for s in pre.steps)


def test_dataset_keys_are_lerobots():
    # The converter writes and the policy reads these keys; lerobot's processors look them up by its own names.
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    assert (ds.STATE_KEY, ds.ACTION_KEY) == (OBS_STATE, ACTION)
    assert ds.image_key("front") == f"{OBS_IMAGES}.front" and ds.camera_of(f"{OBS_IMAGES}.front") == "front"


def test_presets_every_size_configurable():
    cfg = CompVLAConfig.tiny(expert_width=48, num_layers=3, vocab_size=64)
    assert (cfg.expert_width, cfg.num_layers, cfg.vocab_size, cfg.vlm_width) == (48, 3, 64, 64)
    with pytest.raises(ValueError):
        CompVLAConfig(preset="nope")
    with pytest.raises(ValueError):
        CompVLAConfig.paper(num_layers=4)  # gemma variants fix the depth


def test_small_preset_is_the_architecture_at_cpu_size():
    """The small preset: the paper's parts (VLM prefix with a vision tower, action expert,
    compliance expert) at a size that trains on a CPU and ships (float32 weights under 30 MB);
    it runs a chunk whose output depends on the instruction."""
    torch.manual_seed(0)
    cfg = CompVLAConfig.small(device="cpu").default_features(["front", "wrist"])
    assert cfg.image_resolution == (64, 64) and cfg.num_layers == 4 and cfg.dtype == "float32"
    p = CompVLAPolicy(cfg).eval()
    n = numel(p)
    assert 0.5e6 < n and 4 * n < 30e6, n
    for part in ("vision_tower", "gemma_expert", "compliance_expert"):
        assert any(part in name for name, _ in p.named_parameters()), part
    global CAMERAS
    saved, CAMERAS = CAMERAS, ["front", "wrist"]
    try:
        batch = tiny_batch(cfg)
    finally:
        CAMERAS = saved
    batch.pop("action")
    noise = (
        torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(1)),
        torch.randn(B, cfg.chunk_size, cfg.max_compliance_dim, generator=torch.Generator().manual_seed(2)),
    )
    with torch.no_grad():
        out = p.predict_action_chunk(batch, noise=noise)
        # the same observation and noise with the other sample's instruction
        swapped = {**batch, "observation.language.tokens": batch["observation.language.tokens"].flip(0)}
        swapped["observation.language.attention_mask"] = batch["observation.language.attention_mask"].flip(0)
        other = p.predict_action_chunk(swapped, noise=noise)
    assert out.shape == (B, cfg.chunk_size, cfg.action_dim) and torch.isfinite(out).all()
    assert (out - other).abs().max() > 1e-4  # the instruction conditions the chunk


# --- mask and shapes ---------------------------------------------------------------------------


def _joint_inputs(policy, batch, seed=1):
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    images, img_masks, lang_tokens, lang_masks, state = policy._inputs(batch)
    x_a = torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=g)
    x_c = torch.randn(B, cfg.chunk_size, cfg.max_compliance_dim, generator=g)
    cond = torch.randn(B, cfg.chunk_size, 13, generator=g)
    t_a, t_c = torch.tensor([0.3, 0.8]), torch.tensor([0.6, 0.1])
    return [images, img_masks, lang_tokens, lang_masks, state, x_a, t_a, x_c, cond, t_c]


def test_attention_mask_blocks(policy):
    cfg = policy.config
    batch = tiny_batch(cfg)
    _, _, mask = policy.model.joint_forward(*_joint_inputs(policy, batch), return_mask=True)
    n_img = len(CAMERAS) * (cfg.image_resolution[0] // cfg.vision_patch_size) ** 2
    P = n_img + cfg.tokenizer_max_length
    T = cfg.chunk_size
    s, a, c = P, slice(P + 1, P + 1 + T), slice(P + 1 + T, P + 1 + 2 * T)
    assert mask.shape == (B, P + 1 + 2 * T, P + 1 + 2 * T)
    valid_prefix = torch.cat([torch.ones(B, n_img, dtype=torch.bool), batch["observation.language.attention_mask"]], 1)
    assert not valid_prefix.all()  # the language padding is exercised

    assert not mask[:, c, s : P + 1 + T].any()  # compliance tokens see neither the state nor the actions
    assert not mask[:, :P, P:].any()  # the prefix sees no suffix token
    assert not mask[:, s : P + 1 + T, c].any()  # state and actions do not see compliance tokens
    assert not mask[:, s, a].any()  # the state does not see the actions (pi0)
    for rows in (a, c):  # both experts see exactly the valid prefix tokens, bidirectionally among themselves
        assert torch.equal(mask[:, rows, :P], valid_prefix[:, None, :].expand(B, T, P))
    assert mask[:, a, s].all() and mask[:, a, a].all() and mask[:, c, c].all()
    # The prefix is bidirectional over its valid tokens.
    vp = valid_prefix[:, :, None] & valid_prefix[:, None, :]
    assert torch.equal(mask[:, :P, :P], vp)


def test_experts_are_independent_functionally(policy):
    args = _joint_inputs(policy, tiny_batch(policy.config))
    with torch.no_grad():
        v_a, v_c = policy.model.joint_forward(*args)
        other = list(args)
        other[5] = torch.randn_like(args[5])  # different noisy actions
        other[4] = torch.randn_like(args[4])  # different state
        _, v_c2 = policy.model.joint_forward(*other)
        other = list(args)
        other[7], other[8] = torch.randn_like(args[7]), torch.randn_like(args[8])  # compliance input
        v_a2, v_c3 = policy.model.joint_forward(*other)
    torch.testing.assert_close(v_c, v_c2, atol=1e-6, rtol=0)
    torch.testing.assert_close(v_a, v_a2, atol=1e-6, rtol=0)
    assert not torch.allclose(v_c, v_c3)  # the condition and the noisy compliance do matter


def test_condition_fills_the_compliance_padding_channels(policy):
    cfg = policy.config
    assert cfg.condition_channels == slice(12, 25) and cfg.max_compliance_dim == 32
    g = torch.Generator().manual_seed(2)
    x = torch.randn(B, cfg.chunk_size, 32, generator=g)
    cond = torch.randn(B, cfg.chunk_size, 13, generator=g)
    t = torch.tensor([0.4, 0.9])
    with torch.no_grad():
        e1, _ = policy.model.embed_compliance(x, cond, t)
        x2 = x.clone()
        x2[..., 12:25] = torch.randn(B, cfg.chunk_size, 13, generator=g)  # overwritten by the condition
        e2, _ = policy.model.embed_compliance(x2, cond, t)
        e3, _ = policy.model.embed_compliance(x, cond + 1.0, t)
        e4, _ = policy.model.embed_compliance(x, cond, torch.tensor([0.1, 0.2]))
    assert e1.shape == (B, cfg.chunk_size, cfg.expert_width)
    torch.testing.assert_close(e1, e2, atol=0, rtol=0)
    assert not torch.allclose(e1, e3) and not torch.allclose(e1, e4)


def test_output_shapes(policy):
    cfg = policy.config
    batch = tiny_batch(cfg)
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and {"loss_action", "loss_compliance", "loss_joints_aux"} <= set(info)
    per, _ = policy.forward(batch, reduction="none")
    assert per.shape == (B,)
    action = policy.predict_action_chunk(batch)
    assert action.shape == (B, cfg.chunk_size, 26)
    out = policy.predict_motion_chunk(batch)
    T = cfg.chunk_size
    shapes = {k: v.shape for k, v in out.items()}
    assert shapes == {
        "twists": (B, T, 6),
        "gripper": (B, T),
        "stiffness": (B, T, 6),
        "displacement": (B, T, 6),
        "poses": (B, T, 7),
        "poses_matrix": (B, T, 4, 4),
        "start_pose": (B, 7),
    }
    assert (out["stiffness"] >= 0).all()
    assert not hasattr(policy, "last_reference")  # the reference poses are this call's, kept nowhere
    # The reference poses are the returned twists integrated from the current TCP pose.
    for b in range(B):
        start = se3.pose_to_matrix(out["start_pose"][b])
        np.testing.assert_allclose(start[:3, 3], batch["observation.state"][b, 9:12].numpy(), atol=1e-5)
        ref = se3.integrate_body_twists(start, out["twists"][b], cfg.chunk_dt)
        np.testing.assert_allclose(ref, out["poses_matrix"][b], atol=1e-4)
    policy.reset()
    assert policy.select_action(batch).shape == (B, 26)


def test_bfloat16_tiny_runs():
    p = tiny_policy(dtype="bfloat16")
    assert p.model.paligemma_with_expert.gemma_expert.model.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    batch = tiny_batch(p.config)
    loss, _ = p.forward(batch)
    assert torch.isfinite(loss)
    assert torch.isfinite(p.predict_action_chunk(batch)).all()


# --- cached inference == the joint forward ----------------------------------------------------


def test_cached_prefix_equals_joint_forward(policy):
    args = _joint_inputs(policy, tiny_batch(policy.config))
    images, img_masks, lang_tokens, lang_masks, state, x_a, t_a, x_c, cond, t_c = args
    m = policy.model
    with torch.no_grad():
        v_a, v_c = m.joint_forward(*args)
        prefix_pad, kv = m.compute_prefix(images, img_masks, lang_tokens, lang_masks)
        v_a_cached = m.denoise_action(state, prefix_pad, kv, x_a, t_a)
        v_c_cached = m.denoise_compliance(cond, prefix_pad, kv, x_c, t_c)
        # the cache is reusable: a second call gives the same (the experts work on clones)
        v_c_again = m.denoise_compliance(cond, prefix_pad, kv, x_c, t_c)
    torch.testing.assert_close(v_a_cached, v_a, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(v_c_cached, v_c, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(v_c_again, v_c_cached, atol=0, rtol=0)


def test_fused_joint_attention_equals_the_eager_form_in_value_and_gradient(monkeypatch):
    """The training forward's fused attention against transformers' eager attention (the form the
    cached inference runs), on a batch with padded language tokens: the same losses and the same
    gradient in every parameter."""
    from services.policy.compvla import modeling_compvla as mc

    def grads():
        p = tiny_policy(seed=3).train()
        loss, _ = p.forward(tiny_batch(p.config))
        loss.backward()
        return loss.detach(), {n: w.grad.clone() for n, w in p.named_parameters() if w.grad is not None}

    def eager(attn, query, key, value, mask_4d):
        return modeling_gemma.eager_attention_forward(attn, query, key, value, mask_4d, attn.scaling)[0]

    torch.manual_seed(11)
    loss_fused, g_fused = grads()
    monkeypatch.setattr(mc, "joint_attention", eager)
    torch.manual_seed(11)
    loss_eager, g_eager = grads()
    torch.testing.assert_close(loss_fused, loss_eager, atol=1e-5, rtol=1e-5)
    assert g_fused.keys() == g_eager.keys() and len(g_fused) > 20
    for name in g_fused:
        torch.testing.assert_close(g_fused[name], g_eager[name], atol=1e-5, rtol=1e-4, msg=name)


def test_cached_sampling_equals_uncached_reference(policy):
    """The whole chunk (10 + 10 Euler steps, the integration between) against a reference
    that recomputes the full joint forward at every step."""
    cfg = policy.config
    batch = tiny_batch(cfg)
    g = torch.Generator().manual_seed(5)
    noise_a = torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=g)
    noise_c = torch.randn(B, cfg.chunk_size, cfg.max_compliance_dim, generator=g)
    got = policy.predict_action_chunk(batch, noise=(noise_a, noise_c))

    images, img_masks, lang_tokens, lang_masks, state = policy._inputs(batch)
    m = policy.model
    dummy_c = torch.zeros_like(noise_c)
    dummy_cond = torch.zeros(B, cfg.chunk_size, 13)
    ones = torch.ones(B)
    with torch.no_grad():
        actions = euler_integrate(
            lambda x, t: m.joint_forward(
                images, img_masks, lang_tokens, lang_masks, state, x, t, dummy_c, dummy_cond, ones
            )[0],
            noise_a,
            cfg.num_inference_steps,
        )
        cond, _, _ = policy.reference_condition(batch["observation.state"], actions[..., :7])
        comp = euler_integrate(
            lambda x, t: m.joint_forward(images, img_masks, lang_tokens, lang_masks, state, actions, ones, x, cond, t)[
                1
            ],
            noise_c,
            cfg.num_inference_steps,
        )
    want = torch.cat([actions[..., :7], comp[..., :12], actions[..., 7:14]], dim=-1)
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


# --- processors -----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX])
def test_processor_normalisation_round_trip(mode):
    from services.policy.compvla import make_compvla_pre_post_processors

    cfg = CompVLAConfig.tiny(
        device="cpu",
        normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": mode, "ACTION": mode},
    ).default_features(CAMERAS)
    rng = np.random.default_rng(0)

    def stats(dim):
        lo = rng.normal(size=dim) - 2.0
        return {
            "mean": rng.normal(size=dim),
            "std": rng.uniform(0.1, 2.0, size=dim),
            "min": lo,
            "max": lo + rng.uniform(0.5, 4.0, size=dim),
        }

    dataset_stats = {"observation.state": stats(13), "action": stats(26)}
    pre, post = make_compvla_pre_post_processors(cfg, dataset_stats=dataset_stats)
    raw = tiny_batch(cfg)
    raw = {k: v for k, v in raw.items() if not k.startswith("observation.language")}
    raw["task"] = ["erase the whiteboard", "pivot the box up against the fixture"]
    out = pre(dict(raw))
    assert out["observation.language.tokens"].shape == (B, cfg.tokenizer_max_length)
    assert not torch.allclose(out["action"], raw["action"])
    torch.testing.assert_close(post(out["action"]), raw["action"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[ds.image_key("front")], raw[ds.image_key("front")])

    # The policy's own statistics (used to integrate twists between the experts) agree.
    policy = CompVLAPolicy(cfg, dataset_stats=dataset_stats)
    torch.testing.assert_close(policy.action_stats.normalize(raw["action"]), out["action"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        policy.state_stats.unnormalize(out["observation.state"]), raw["observation.state"], atol=1e-5, rtol=1e-5
    )


# --- learning smoke check ---------------------------------------------------------------------


def test_loss_decreases_on_a_tiny_batch():
    """Smoke check: with the flow noise and times held fixed, 60 AdamW steps on one batch cut
    both experts' losses (gradients reach the VLM, the action and the compliance expert)."""
    p = tiny_policy(seed=3).train()
    cfg = p.config
    batch = tiny_batch(cfg, seed=3)
    g = torch.Generator().manual_seed(3)
    noise = (
        torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=g),
        torch.randn(B, cfg.chunk_size, cfg.max_compliance_dim, generator=g),
    )
    time = (torch.tensor([0.2, 0.7]), torch.tensor([0.5, 0.9]))
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    history = []
    for _ in range(60):
        loss, info = p.forward(batch, noise=noise, time=time)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(info)
    for key in ("loss", "loss_action", "loss_compliance", "loss_joints_aux"):
        assert history[-1][key] < 0.3 * history[0][key], (key, history[0][key], history[-1][key])
    grads = {n: prm.grad for n, prm in p.named_parameters()}
    for prefix in (
        "model.paligemma_with_expert.paligemma.model.vision_tower.",
        "model.compliance_in_proj.",
        "model.paligemma_with_expert.compliance_expert.layers.0.",
        "model.paligemma_with_expert.gemma_expert.",
    ):
        assert any(v is not None and v.abs().sum() > 0 for n, v in grads.items() if n.startswith(prefix)), prefix


def test_save_and_reload_policy_and_processors(tmp_path):
    """lerobot's save_pretrained/from_pretrained keep weights, statistics and the tiny tokenizer."""
    from lerobot.processor import PolicyProcessorPipeline

    from services.policy.compvla import make_compvla_pre_post_processors

    cfg = CompVLAConfig.tiny(device="cpu").default_features(CAMERAS)
    stats = {
        "observation.state": {"mean": np.arange(13.0), "std": np.full(13, 2.0)},
        "action": {"mean": np.arange(26.0), "std": np.full(26, 0.5)},
    }
    torch.manual_seed(0)
    p = CompVLAPolicy(cfg, dataset_stats=stats)
    pre, post = make_compvla_pre_post_processors(cfg, stats)
    p.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    q = CompVLAPolicy.from_pretrained(tmp_path)
    assert q.config.preset == "tiny"
    sd_p, sd_q = p.state_dict(), q.state_dict()
    assert sd_p.keys() == sd_q.keys() and all(torch.equal(sd_p[k], sd_q[k]) for k in sd_p)
    torch.testing.assert_close(q.action_stats.mean, torch.arange(26.0))
    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    assert "CompVLATokenizerProcessorStep" in [type(s).__name__ for s in pre2.steps]


# --- the pi0 baseline (variant="pi0") -------------------------------------------------------


def test_pi0_variant_paper_preset_is_lerobot_pi0_on_meta():
    """The pi0 baseline of the paper preset has exactly lerobot pi0's parameters: names, shapes, dtypes."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch

    with torch.device("meta"):
        baseline = CompVLAFlowMatching(CompVLAConfig.paper(variant="pi0"))
        pi0 = PI0Pytorch(PI0Config(paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", dtype="bfloat16"))
    ours = {n: (tuple(p.shape), p.dtype) for n, p in baseline.named_parameters()}
    assert ours == {n: (tuple(p.shape), p.dtype) for n, p in pi0.named_parameters()}
    assert baseline.paligemma_with_expert.compliance_expert is None


def test_pi0_variant_is_compvla_without_the_compliance_expert(policy):
    """With CompVLA's weights, the pi0 baseline predicts CompVLA's motion and joints exactly (the
    compliance tokens are invisible to the action expert), trains on L_a alone, and its motion
    chunk carries stiff position control's gains."""
    from services.policy.ablations import POSITION_K

    cfg = CompVLAConfig.tiny(device="cpu", variant="pi0").default_features(CAMERAS)
    pi0 = CompVLAPolicy(cfg).eval()
    result = pi0.load_state_dict(policy.state_dict(), strict=False)
    assert result.missing_keys == []
    assert result.unexpected_keys and all("compliance" in k for k in result.unexpected_keys)

    batch = tiny_batch(cfg)
    g = torch.Generator().manual_seed(11)
    noise_a = torch.randn(B, cfg.chunk_size, cfg.max_action_dim, generator=g)
    noise_c = torch.randn(B, cfg.chunk_size, cfg.max_compliance_dim, generator=g)
    full = policy.predict_action_chunk(batch, noise=(noise_a, noise_c))
    base = pi0.predict_action_chunk(batch, noise=(noise_a, None))
    motion_and_joints = list(range(7)) + list(range(19, 26))
    torch.testing.assert_close(base[..., motion_and_joints], full[..., motion_and_joints], atol=1e-5, rtol=1e-5)

    time = (torch.tensor([0.3, 0.8]), torch.tensor([0.5, 0.5]))
    loss_full, info_full = policy.forward(batch, noise=(noise_a, noise_c), time=time)
    loss_base, info_base = pi0.forward(batch, noise=(noise_a, None), time=time)
    assert "loss_compliance" not in info_base
    for key in ("loss_action", "loss_joints_aux"):
        assert info_base[key] == pytest.approx(info_full[key], rel=1e-5)
    assert loss_base.item() == pytest.approx(info_full["loss_action"] + info_full["loss_joints_aux"], rel=1e-5)

    out = pi0.predict_motion_chunk(batch, noise=(noise_a, None))
    np.testing.assert_array_equal(out["stiffness"], np.broadcast_to(POSITION_K, (B, cfg.chunk_size, 6)))
    np.testing.assert_array_equal(out["displacement"], np.zeros((B, cfg.chunk_size, 6)))
    for b in range(B):
        start = se3.pose_to_matrix(out["start_pose"][b])
        ref = se3.integrate_body_twists(start, out["twists"][b], cfg.chunk_dt)
        np.testing.assert_allclose(ref, out["poses_matrix"][b], atol=1e-4)
    with pytest.raises(ValueError, match="variant"):
        CompVLAConfig.tiny(variant="pi05")
