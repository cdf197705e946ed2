"""Uni-VLaT as a LeRobot policy: `lerobot-train --policy.type univlat --policy.base DIR`.

LeRobot imports this package because the distribution's name starts with `lerobot_policy_`;
importing the three modules registers the config, and LeRobot finds the policy class and the
processor factory beside it by its naming convention.
"""

from .configuration_univlat import UniVLaTConfig, UniVLaTRecipeSchedulerConfig
from .modeling_univlat import UniVLaTPolicy
from .processor_univlat import SkinBaselineProcessorStep, make_univlat_pre_post_processors

__all__ = ["SkinBaselineProcessorStep", "UniVLaTConfig", "UniVLaTPolicy",
           "UniVLaTRecipeSchedulerConfig", "make_univlat_pre_post_processors"]
