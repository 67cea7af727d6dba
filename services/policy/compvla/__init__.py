"""CompVLA as a LeRobot policy plugin (type ``compvla``): configuration, modeling, processors.

Importing this package registers the ``compvla`` config with lerobot (``--policy.type=compvla``);
lerobot resolves ``CompVLAPolicy`` and ``make_compvla_pre_post_processors`` from the sibling
``modeling_compvla`` / ``processor_compvla`` modules by its naming convention.
"""

from .configuration_compvla import CompVLAConfig
from .modeling_compvla import CompVLAPolicy
from .processor_compvla import make_compvla_pre_post_processors
from .tokenizer_compvla import TINY_TOKENIZER, build_tiny_tokenizer

__all__ = [
    "CompVLAConfig",
    "CompVLAPolicy",
    "make_compvla_pre_post_processors",
    "TINY_TOKENIZER",
    "build_tiny_tokenizer",
]
