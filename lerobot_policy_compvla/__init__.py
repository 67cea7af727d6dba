"""LeRobot plugin module of CompVLA: importing it registers ``--policy.type=compvla``.

lerobot's scripts import installed distributions named ``lerobot_policy_*`` at start-up
(`register_third_party_plugins`); this module is that distribution's only content. It imports
`services.policy.compvla`, whose configuration module registers ``CompVLAConfig`` with
``PreTrainedConfig``; lerobot then finds ``CompVLAPolicy`` (``modeling_compvla``) and
``make_compvla_pre_post_processors`` (``processor_compvla``) by its naming convention.
Without this distribution installed, pass ``--policy.discover_packages_path=services.policy.compvla``.
"""

from services.policy.compvla import CompVLAConfig, CompVLAPolicy, make_compvla_pre_post_processors

__all__ = ["CompVLAConfig", "CompVLAPolicy", "make_compvla_pre_post_processors"]
