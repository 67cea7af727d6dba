"""Initialise CompVLA from a pi0 checkpoint in lerobot's format (paper Appendix A.1: "We initialize
the model weights from the pi0_base checkpoint ... The compliance expert is initialized by copying
the weights of the action expert.").

A pi0 checkpoint directory (the `lerobot/pi0_base` layout) holds `config.json` (type `pi0`) and
`model.safetensors` with lerobot pi0's parameter names, with or without the `model.` prefix of
`PI0Policy` (`paligemma_with_expert.paligemma.*`, `paligemma_with_expert.gemma_expert.*`,
`action_in_proj`, `action_out_proj`, `state_proj`, `action_time_mlp_in/out`; openpi's older
`time_mlp_in/out` are renamed as lerobot's own loader does). CompVLA names its pi0 modules
identically, so:

- every pi0 key is loaded into the same-named CompVLA tensor (shapes must match exactly);
- the compliance expert's transformer (`paligemma_with_expert.compliance_expert.*`) is a copy of
  the action expert's (`paligemma_with_expert.gemma_expert.model.*`), and the compliance
  projections and time MLP (`compliance_in_proj`, `compliance_out_proj`,
  `compliance_time_mlp_in/out`) are copies of the action path's (`action_in_proj`, ...): the
  same shapes and the same role (noisy chunk in, velocity out, flow time fused by an MLP);
- the VLM's token embedding, when the checkpoint stores only the tied LM head, is taken from it
  (as lerobot's pi0 loader does).

Nothing is left silently random: a CompVLA tensor that is neither loaded nor copied, a
checkpoint key CompVLA has no place for, or a shape mismatch raises `Pi0InitError`, unless the
key matches a pattern in `allow_missing` / `allow_unexpected` (fnmatch). The returned
`Pi0InitReport` lists what was loaded, copied, missing and unexpected; `str(report)` prints it.
The tensors are streamed from the safetensors file one by one (the 3.5B-parameter pi0_base
needs no second copy in memory).
"""

from __future__ import annotations

import fnmatch
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

PREFIX = "model."
VLM_EMBED = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
VLM_LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"
ACTION_EXPERT = "paligemma_with_expert.gemma_expert.model."
COMPLIANCE_EXPERT = "paligemma_with_expert.compliance_expert."
COPIED_PROJECTIONS = {
    "compliance_in_proj.": "action_in_proj.",
    "compliance_out_proj.": "action_out_proj.",
    "compliance_time_mlp_in.": "action_time_mlp_in.",
    "compliance_time_mlp_out.": "action_time_mlp_out.",
}
RENAMES = {"time_mlp_in.": "action_time_mlp_in.", "time_mlp_out.": "action_time_mlp_out."}


class Pi0InitError(ValueError):
    """The checkpoint does not account for every CompVLA tensor (or has keys CompVLA cannot take)."""


@dataclass
class Pi0InitReport:
    checkpoint: str
    loaded: list[str] = field(default_factory=list)  # CompVLA keys taken from the checkpoint
    copied: dict[str, str] = field(default_factory=dict)  # CompVLA key -> the CompVLA key it was copied from
    missing: list[str] = field(default_factory=list)  # neither loaded nor copied (allowed, else an error)
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys without a place (allowed, else an error)
    mismatched: list[str] = field(default_factory=list)  # "key: checkpoint shape vs CompVLA shape"
    loaded_params: int = 0
    copied_params: int = 0

    @property
    def ok(self) -> bool:
        return not self.mismatched

    def __str__(self) -> str:
        lines = [
            f"pi0 init from {self.checkpoint}:",
            f"  loaded     {len(self.loaded)} tensors ({self.loaded_params / 1e6:.2f}M values)",
            f"  copied     {len(self.copied)} tensors ({self.copied_params / 1e6:.2f}M values): the compliance "
            "expert and projections from the action expert and action path",
            f"  missing    {len(self.missing)} (allowed): {self.missing[:8]}{' ...' if len(self.missing) > 8 else ''}",
            f"  unexpected {len(self.unexpected)} (allowed): {self.unexpected[:8]}"
            f"{' ...' if len(self.unexpected) > 8 else ''}",
        ]
        return "\n".join(lines)


def _checkpoint_key(key: str) -> str:
    """A checkpoint key in CompVLAFlowMatching's naming (no `model.` prefix, lerobot's renames)."""
    key = key.removeprefix(PREFIX)
    for old, new in RENAMES.items():
        if key.startswith(old):
            return new + key[len(old) :]
    return key


def _matches(key: str, patterns) -> bool:
    return any(fnmatch.fnmatchcase(key, p) for p in patterns)


def _check_config(policy, root: Path) -> None:
    cfg_path = root / "config.json"
    if not cfg_path.is_file():
        raise Pi0InitError(f"{root}: no config.json (expected a lerobot pi0 checkpoint directory, e.g. pi0_base)")
    ckpt_cfg = json.loads(cfg_path.read_text())
    if ckpt_cfg.get("type", "pi0") != "pi0":
        raise Pi0InitError(f"{root}: config type {ckpt_cfg.get('type')!r}, expected 'pi0'")
    ours = policy.config
    for name in ("paligemma_variant", "action_expert_variant"):
        theirs, mine = ckpt_cfg.get(name), getattr(ours, name)
        if theirs is not None and mine != "custom" and theirs != mine:
            raise Pi0InitError(f"{root}: {name}={theirs!r} but this CompVLA has {name}={mine!r}")
    if ckpt_cfg.get("use_adarms") or ckpt_cfg.get("type") == "pi05":
        raise Pi0InitError(f"{root}: a pi0.5 (adaRMS) checkpoint does not fit CompVLA's pi0 experts")


def init_from_pi0(
    policy,
    checkpoint_dir: str | Path,
    *,
    allow_missing: tuple[str, ...] = (),
    allow_unexpected: tuple[str, ...] = (),
    copy_compliance: bool = True,
    verbose: bool = False,
) -> Pi0InitReport:
    """Load pi0's VLM and action expert into `policy` (a CompVLAPolicy) and copy the action expert
    into the compliance expert. Raises `Pi0InitError` unless every tensor is accounted for."""
    from safetensors import safe_open

    root = Path(checkpoint_dir)
    _check_config(policy, root)
    weights = root / "model.safetensors"
    if not weights.is_file():
        raise Pi0InitError(f"{root}: no model.safetensors")
    model = policy.model
    target = model.state_dict(keep_vars=True)  # the live parameters and buffers
    report = Pi0InitReport(checkpoint=str(root))
    loaded: set[str] = set()
    lm_head = None

    with safe_open(str(weights), framework="pt", device="cpu") as f:
        keys = list(f.keys())
        # Shapes first: nothing is written unless the whole checkpoint fits.
        for raw in keys:
            key = _checkpoint_key(raw)
            if key in target:
                shape = tuple(f.get_slice(raw).get_shape())
                if shape != tuple(target[key].shape):
                    report.mismatched.append(f"{key}: checkpoint {shape} vs CompVLA {tuple(target[key].shape)}")
        if report.mismatched:
            raise Pi0InitError(
                f"{root}: {len(report.mismatched)} shape mismatches (is this CompVLA of pi0's sizes?): "
                + "; ".join(report.mismatched[:5])
            )
        with torch.no_grad():
            for raw in keys:
                key = _checkpoint_key(raw)
                if key not in target:
                    report.unexpected.append(raw)
                    continue
                tensor = f.get_tensor(raw)
                target[key].copy_(tensor.to(target[key].dtype))
                if key == VLM_LM_HEAD:
                    lm_head = key
                loaded.add(key)
                report.loaded.append(key)
                report.loaded_params += tensor.numel()

    with torch.no_grad():
        if VLM_EMBED in target and VLM_EMBED not in loaded and lm_head is not None:
            target[VLM_EMBED].copy_(target[lm_head].to(target[VLM_EMBED].dtype))  # tied, as in lerobot's loader
            report.copied[VLM_EMBED] = lm_head
        if copy_compliance:
            for key in target:
                source = None
                if key.startswith(COMPLIANCE_EXPERT):
                    source = ACTION_EXPERT + key[len(COMPLIANCE_EXPERT) :]
                else:
                    for dst, src in COPIED_PROJECTIONS.items():
                        if key.startswith(dst):
                            source = src + key[len(dst) :]
                if source is None or key in loaded:
                    continue
                if source not in loaded:
                    continue  # its source was not in the checkpoint: reported as missing below
                if target[source].shape != target[key].shape:
                    raise Pi0InitError(f"cannot copy {source} {tuple(target[source].shape)} into {key}")
                target[key].copy_(target[source].to(target[key].dtype))
                report.copied[key] = source
                report.copied_params += target[key].numel()

    report.missing = sorted(k for k in target if k not in loaded and k not in report.copied)
    not_allowed_missing = [k for k in report.missing if not _matches(k, allow_missing)]
    not_allowed_unexpected = [k for k in report.unexpected if not _matches(k, allow_unexpected)]
    if not_allowed_missing or not_allowed_unexpected:
        raise Pi0InitError(
            f"{root}: not every key is accounted for: {len(not_allowed_missing)} CompVLA tensors would stay "
            f"random {not_allowed_missing[:5]}, {len(not_allowed_unexpected)} checkpoint keys unused "
            f"{not_allowed_unexpected[:5]} (pass allow_missing / allow_unexpected patterns to accept them)"
        )
    if verbose:
        print(report)
    return report
