"""Pre- and post-processors of CompVLA, laid out like lerobot's pi0 processors.

Pre: rename -> batch dim -> newline after the instruction (PaliGemma) -> tokenise -> device ->
normalise state and the packed action (dataset statistics). Post: unnormalise the packed action
(twist, gripper, k, d, q) -> CPU. The tokenizer is the PaliGemma one (hub id or local directory)
or, for the tiny preset, one built locally (`tokenizer_compvla`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_compvla import CompVLAConfig
from .tokenizer_compvla import load_tokenizer


@dataclass
@ProcessorStepRegistry.register(name="compvla_tokenizer_processor")
class CompVLATokenizerProcessorStep(TokenizerProcessorStep):
    """lerobot's tokenizer step, resolving ``compvla:tiny`` to the locally built tokenizer.

    The name is saved with the pipeline (not the tokenizer object), so a saved tiny pipeline
    reloads without the hub."""

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name is not None:
            self.input_tokenizer = load_tokenizer(self.tokenizer_name)
            return
        super().__post_init__()

    def get_config(self) -> dict[str, Any]:
        config = super().get_config()
        if self.tokenizer_name is not None:
            config["tokenizer_name"] = self.tokenizer_name
        return config


def make_compvla_pre_post_processors(
    config: CompVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    from .modeling_compvla import floor_action_std

    if dataset_stats is not None:
        dataset_stats = floor_action_std(dataset_stats, config.action_min_std)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        Pi0NewLineProcessor(),
        CompVLATokenizerProcessorStep(
            tokenizer_name=config.tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
        steps.normalize,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
