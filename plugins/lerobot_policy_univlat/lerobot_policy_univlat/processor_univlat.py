"""The processors: LeRobot's normaliser for the state and the motion tokens (the skin is not
normalised: the policy applies the garment's own preprocessing), and one step of ours that adds
each training sample's episode skin baseline.

Pre:  rename -> batch dim -> univlat_skin_baseline -> device -> normalise state and action
Post: unnormalise the tokens -> cpu
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    TransitionKey,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import (
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from univlat.data.skin_fit import fit_skin
from univlat.model.lerobot_adapter import BASELINE_PREFIX
from univlat.tactile.layout import load_layout

from .configuration_univlat import STATE_KEY, UniVLaTConfig


@ProcessorStepRegistry.register("univlat_skin_baseline")
@dataclass
class SkinBaselineProcessorStep(ProcessorStep):
    """Adds `observation.tactile_baseline.<device>` (B, C) to a training batch: the baseline of
    the sample's episode (the mean of its first frames), looked up by `episode_index`.

    A frame-wise dataset cannot see an episode's first frames; our own loader takes the
    baseline from them, and so must this. Without `episode_index` (an env, a robot) the step
    does nothing: the policy calibrates online, or the observation brings its baseline."""

    devices: list[str] = field(default_factory=list)
    baselines: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)  # (E, C)

    def __call__(self, transition: dict) -> dict:
        obs = transition.get(TransitionKey.OBSERVATION)
        extra = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        index = extra.get("episode_index")
        if obs is None or index is None or not self.baselines:
            return transition
        index = torch.as_tensor(index).long().reshape(-1)
        obs = dict(obs)
        for d in self.devices:
            table = self.baselines[d]
            if int(index.max()) >= len(table) or int(index.min()) < 0:
                raise IndexError(f"univlat_skin_baseline: episode_index {index.tolist()} outside "
                                 f"the {len(table)} episodes fitted; the processor belongs to "
                                 "another dataset (rebuild it without --policy.path)")
            obs[BASELINE_PREFIX + d] = table[index.cpu()]
        out = dict(transition)
        out[TransitionKey.OBSERVATION] = obs
        return out

    def get_config(self) -> dict[str, Any]:
        return {"devices": list(self.devices)}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {d: t for d, t in self.baselines.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.baselines = {d: t.clone() for d, t in state.items()}

    def transform_features(self, features: dict) -> dict:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        for d, table in self.baselines.items():
            obs[BASELINE_PREFIX + d] = PolicyFeature(type=FeatureType.STATE,
                                                     shape=(table.shape[1],))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def make_univlat_pre_post_processors(
    config: UniVLaTConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """The dataset (its metadata) is read once for the episodes' baselines. LeRobot 0.6.1's
    trainer passes it to the policy only, which leaves it on the config for the processors."""
    layout = load_layout(config.layout)
    baselines: dict[str, torch.Tensor] = {}
    meta = dataset_meta or getattr(config, "_runtime_dataset_meta", None)
    if meta is not None and config.policy_config.use_tactile:
        fit = fit_skin(meta.root, layout, config.deadband, config.baseline_frames)
        baselines = {d: torch.from_numpy(t) for d, t in fit.baselines.items()}
    devices = list(layout.device_names) if config.policy_config.use_tactile else []
    pre = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        SkinBaselineProcessorStep(devices=devices, baselines=baselines),
        DeviceProcessorStep(device=config.device),
        # the skin (typed STATE by LeRobot) stays raw counts: only the state is normalised
        # among the observations, however a later run overrides `features`
        NormalizerProcessorStep(features={**config.input_features, **config.output_features},
                                norm_map=config.normalization_mapping, stats=dataset_stats,
                                normalize_observation_keys={STATE_KEY}),
    ]
    post = [
        UnnormalizerProcessorStep(features=config.output_features,
                                  norm_map=config.normalization_mapping, stats=dataset_stats),
        DeviceProcessorStep(device="cpu"),
    ]
    return (PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
                steps=pre, name=POLICY_PREPROCESSOR_DEFAULT_NAME),
            PolicyProcessorPipeline(steps=post, name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
                                    to_transition=policy_action_to_transition,
                                    to_output=transition_to_policy_action))
