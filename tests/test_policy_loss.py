"""CompVLA's training objective as App. A.1 states it.

L = L_a + L_c with squared norms summed over the channels (so a compliance channel weighs as
much as a motion channel), and tau ~ U(0, 1) (pi0's Beta(1.5, 1) kept as an option).
"""

import pytest
import torch
from test_policy_model import tiny_batch, tiny_policy

from services.policy.compvla import CompVLAConfig


@pytest.fixture(scope="module")
def policy():
    return tiny_policy()


def _loss_with(policy, monkeypatch, channel_a=None, channel_c=None):
    """policy.forward's loss when the experts' element-wise errors are 1 in one channel (every step)."""
    cfg = policy.config
    batch = tiny_batch(cfg)
    b, t = batch["action"].shape[:2]
    loss_a = torch.zeros(b, t, cfg.max_action_dim)
    loss_c = torch.zeros(b, t, cfg.max_compliance_dim)
    if channel_a is not None:
        loss_a[..., channel_a] = 1.0
    if channel_c is not None:
        loss_c[..., channel_c] = 1.0
    monkeypatch.setattr(policy.model, "forward", lambda *args, **kwargs: (loss_a, loss_c))
    loss, info = policy.forward(batch)
    return loss.item(), info


def test_every_channel_of_either_expert_weighs_the_same(policy, monkeypatch):
    motion, info_m = _loss_with(policy, monkeypatch, channel_a=0)  # twist omega_x
    gripper, _ = _loss_with(policy, monkeypatch, channel_a=6)
    compliance, info_c = _loss_with(policy, monkeypatch, channel_c=3)  # k_x
    displacement, _ = _loss_with(policy, monkeypatch, channel_c=11)  # d_z
    assert motion == pytest.approx(1.0) and gripper == pytest.approx(1.0)
    assert compliance == pytest.approx(motion) and displacement == pytest.approx(motion)
    assert info_m["loss_action"] == pytest.approx(1.0) and info_c["loss_compliance"] == pytest.approx(1.0)
    # Summed, not averaged: all 7 motion and 12 compliance channels give 7 + 12.
    cfg = policy.config
    full, _ = _loss_with(
        policy, monkeypatch, channel_a=slice(0, cfg.motion_dim), channel_c=slice(0, cfg.compliance_dim)
    )
    assert full == pytest.approx(cfg.motion_dim + cfg.compliance_dim)
    # The padding channels (and the condition channels of the compliance input) are no target.
    pad, _ = _loss_with(policy, monkeypatch, channel_a=31, channel_c=cfg.compliance_dim)
    assert pad == pytest.approx(0.0)


def test_flow_time_is_uniform_by_default_and_pi0s_beta_on_request(policy):
    torch.manual_seed(0)
    n = 200_000
    tau = policy.model.sample_time(n, "cpu")
    assert policy.config.time_sampling == "uniform"
    assert 0.0 <= tau.min() and tau.max() <= 1.0
    assert tau.mean().item() == pytest.approx(0.5, abs=0.005)
    for q in (0.1, 0.3, 0.7):
        assert (tau < q).float().mean().item() == pytest.approx(q, abs=0.005)  # U(0, 1)'s CDF
    beta = tiny_policy(time_sampling="beta").model.sample_time(n, "cpu")
    assert beta.mean().item() == pytest.approx(0.001 + 0.999 * 0.6, abs=0.005)  # Beta(1.5, 1) has mean 0.6
    assert (beta < 0.2).float().mean().item() == pytest.approx(((0.2 - 0.001) / 0.999) ** 1.5, abs=0.005)


def test_the_two_experts_draw_independent_flow_times(policy, monkeypatch):
    seen = {}

    def spy(images, img_masks, tokens, masks, state, actions, compliance, condition, noise_a, time_a, noise_c, time_c):
        seen["a"], seen["c"] = time_a, time_c
        return torch.zeros(*actions.shape), torch.zeros(*compliance.shape)

    monkeypatch.setattr(policy.model, "forward", spy)
    policy.forward(tiny_batch(policy.config))
    assert seen["a"].shape == seen["c"].shape and not torch.equal(seen["a"], seen["c"])


def test_unknown_time_sampling_is_a_clear_error():
    with pytest.raises(ValueError, match="time_sampling"):
        CompVLAConfig.tiny(time_sampling="logit_normal")
