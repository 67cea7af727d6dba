"""Initialisation from pi0: a tiny checkpoint in lerobot pi0's key layout
(config.json + model.safetensors, `model.`-prefixed PI0Policy names) loads into a fresh CompVLA,
every key accounted for, the compliance expert a copy of the action expert."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")
from safetensors.torch import save_file  # noqa: E402

from services.policy.compvla import CompVLAConfig, CompVLAPolicy  # noqa: E402
from services.policy.compvla.pi0_init import (  # noqa: E402
    ACTION_EXPERT,
    COMPLIANCE_EXPERT,
    COPIED_PROJECTIONS,
    Pi0InitError,
    init_from_pi0,
)

CAMERAS = ["front", "side"]


def tiny(seed: int) -> CompVLAPolicy:
    torch.manual_seed(seed)
    return CompVLAPolicy(CompVLAConfig.tiny(device="cpu").default_features(CAMERAS)).eval()


def is_compvla_only(key: str) -> bool:
    return key.startswith(COMPLIANCE_EXPERT) or key.startswith(tuple(COPIED_PROJECTIONS))


def pi0_state_dict(policy: CompVLAPolicy) -> dict[str, torch.Tensor]:
    """The pi0-named subset of a CompVLA, as PI0Policy.state_dict() names it (`model.` prefix)."""
    return {
        f"model.{k}": v.detach().clone().contiguous()
        for k, v in policy.model.state_dict().items()
        if not is_compvla_only(k)
    }


def write_checkpoint(path, state: dict, config: dict | None = None):
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config or {"type": "pi0", "chunk_size": 50}))
    save_file(state, str(path / "model.safetensors"))
    return path


def test_init_from_pi0_loads_everything_and_copies_the_action_expert(tmp_path):
    source = tiny(seed=0)
    ckpt = write_checkpoint(tmp_path / "pi0_tiny", pi0_state_dict(source))
    policy = tiny(seed=1)
    report = init_from_pi0(policy, ckpt)
    assert report.missing == [] and report.unexpected == [] and report.mismatched == []
    print(report)

    want = source.model.state_dict()
    got = policy.model.state_dict()
    pi0_keys = [k for k in want if not is_compvla_only(k)]
    assert sorted(report.loaded) == sorted(pi0_keys)
    for k in pi0_keys:
        assert torch.equal(got[k], want[k]), k
    # The compliance expert == the action expert (layers and final norm), tensor by tensor.
    expert = policy.model.paligemma_with_expert.gemma_expert.model.state_dict()
    compliance = policy.model.paligemma_with_expert.compliance_expert.state_dict()
    assert compliance.keys() == expert.keys() and len(compliance) > 0
    for k in compliance:
        assert torch.equal(compliance[k], expert[k]), k
    for dst, src in COPIED_PROJECTIONS.items():
        for p in ("weight", "bias"):
            assert torch.equal(got[dst + p], want[src + p])
    copied = set(report.copied)
    assert copied == {k for k in got if is_compvla_only(k)}
    assert all(report.copied[k].startswith(ACTION_EXPERT) for k in copied if k.startswith(COMPLIANCE_EXPERT))
    # The initialised policy runs.
    from test_policy_model import tiny_batch

    assert torch.isfinite(policy.predict_action_chunk(tiny_batch(policy.config))).all()


def test_openpi_names_and_tied_lm_head(tmp_path):
    source = tiny(seed=0)
    state = pi0_state_dict(source)
    # openpi's older names, no `model.` prefix, and only the tied LM head stored for the VLM embedding.
    state = {k.removeprefix("model."): v for k, v in state.items()}
    for name in ("weight", "bias"):
        state[f"time_mlp_in.{name}"] = state.pop(f"action_time_mlp_in.{name}")
    embed = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    head = "paligemma_with_expert.paligemma.lm_head.weight"
    state[head] = state.pop(embed).clone()
    ckpt = write_checkpoint(tmp_path / "openpi", state)
    policy = tiny(seed=1)
    report = init_from_pi0(policy, ckpt)
    assert report.copied[embed] == head and not report.missing
    got = policy.model.state_dict()
    assert torch.equal(got["action_time_mlp_in.weight"], source.model.state_dict()["action_time_mlp_in.weight"])
    assert torch.equal(got[embed], source.model.state_dict()[embed])


def test_never_silently_random(tmp_path):
    source = tiny(seed=0)
    state = pi0_state_dict(source)
    dropped = "model.state_proj.weight"
    partial = {k: v for k, v in state.items() if k != dropped}
    ckpt = write_checkpoint(tmp_path / "partial", partial)
    with pytest.raises(Pi0InitError, match="state_proj.weight"):
        init_from_pi0(tiny(seed=1), ckpt)
    report = init_from_pi0(tiny(seed=1), ckpt, allow_missing=("state_proj.*",))
    assert report.missing == ["state_proj.weight"]

    extra = dict(state, **{"model.something_else.weight": torch.zeros(3)})
    ckpt = write_checkpoint(tmp_path / "extra", extra)
    with pytest.raises(Pi0InitError, match="something_else"):
        init_from_pi0(tiny(seed=1), ckpt)
    assert init_from_pi0(tiny(seed=1), ckpt, allow_unexpected=("*something_else*",)).unexpected

    wrong = dict(state, **{"model.state_proj.weight": torch.zeros(5, 5)})
    ckpt = write_checkpoint(tmp_path / "wrong", wrong)
    policy = tiny(seed=1)
    before = policy.model.state_dict()["action_in_proj.weight"].clone()
    with pytest.raises(Pi0InitError, match="shape mismatch"):
        init_from_pi0(policy, ckpt)
    assert torch.equal(policy.model.state_dict()["action_in_proj.weight"], before)  # nothing written

    ckpt = write_checkpoint(tmp_path / "pi05", state, {"type": "pi05"})
    with pytest.raises(Pi0InitError, match="pi0"):
        init_from_pi0(tiny(seed=1), ckpt)


def test_paper_pi0_layout_is_fully_accounted_for():
    """On meta (no weights): every key of lerobot's pi0 (gemma_2b + gemma_300m), as PI0Policy names
    it, has a place in the paper CompVLA, and every other CompVLA tensor has a pi0 source to copy."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch

    from services.policy.compvla.modeling_compvla import CompVLAFlowMatching
    from services.policy.compvla.pi0_init import _checkpoint_key

    with torch.device("meta"):
        compvla = CompVLAFlowMatching(CompVLAConfig.paper())
        pi0 = PI0Pytorch(PI0Config(paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", dtype="bfloat16"))
    ours = {k: tuple(v.shape) for k, v in compvla.state_dict().items()}
    theirs = {_checkpoint_key(f"model.{k}"): tuple(v.shape) for k, v in pi0.state_dict().items()}
    assert {k: ours.get(k) for k in theirs} == theirs
    for k in set(ours) - set(theirs):
        assert is_compvla_only(k), k
        if k.startswith(COMPLIANCE_EXPERT):
            src = ACTION_EXPERT + k[len(COMPLIANCE_EXPERT) :]
        else:
            dst = next(d for d in COPIED_PROJECTIONS if k.startswith(d))
            src = COPIED_PROJECTIONS[dst] + k[len(dst) :]
        assert theirs.get(src) == ours[k], (k, src)


@pytest.mark.parametrize("variant", ["compvla", "pi0"])
def test_config_init_from_pi0_initialises_fresh_policies_only(tmp_path, variant):
    """`--policy.init_from_pi0=DIR` (CompVLAConfig.init_from_pi0): a freshly built policy (what
    lerobot-train's make_policy builds) is initialised from the checkpoint; the pi0 baseline takes
    every tensor from it; loading the saved policy does not re-read it."""
    source = tiny(seed=0)
    ckpt = write_checkpoint(tmp_path / "pi0_tiny", pi0_state_dict(source))
    torch.manual_seed(1)
    cfg = CompVLAConfig.tiny(device="cpu", variant=variant, init_from_pi0=str(ckpt)).default_features(CAMERAS)
    policy = CompVLAPolicy(cfg)
    assert policy.init_report is not None and policy.init_report.missing == []
    want = source.model.state_dict()
    got = policy.model.state_dict()
    for k in want:
        if not is_compvla_only(k):
            assert torch.equal(got[k], want[k]), k
    assert bool(policy.init_report.copied) == (variant == "compvla")  # the compliance expert, when there is one

    policy.save_pretrained(tmp_path / "saved")
    for f in ckpt.iterdir():
        f.unlink()  # the pi0 checkpoint is gone: loading must not need it
    loaded = CompVLAPolicy.from_pretrained(tmp_path / "saved")
    assert loaded.init_report is None and loaded.config.init_from_pi0 == str(ckpt)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in loaded.state_dict().items())
