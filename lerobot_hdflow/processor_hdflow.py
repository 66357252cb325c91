"""Pre- and post-processing pipelines of the HDFlow policy, built from LeRobot's own processor steps."""

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_hdflow import HDFlowConfig


@dataclass
@ProcessorStepRegistry.register(name="hdflow_feature_check")
class FeatureCheckProcessorStep(ObservationProcessorStep):
    """Checks that observations carry the features the checkpoint was trained on, with their shapes.

    Runs first in the preprocessor (after renaming), so evaluating a checkpoint on another task or
    observation type fails with the feature's name instead of a shape error deep inside normalisation.
    `features` maps each observation key to its per-frame shape; leading (batch, time) dims are free.
    """

    features: dict[str, list[int]] = field(default_factory=dict)

    def observation(self, observation):
        for key, shape in self.features.items():
            if key not in observation:
                raise ValueError(
                    f"The observation has no '{key}', but this HDFlow checkpoint was trained on it (trained "
                    f"inputs: {sorted(self.features)}; observation keys: {sorted(observation)}). Evaluate the "
                    "checkpoint on the task and observation type it was trained on."
                )
            got = tuple(getattr(observation[key], "shape", ()))
            if len(got) < len(shape) or list(got[len(got) - len(shape):]) != list(shape):
                raise ValueError(
                    f"'{key}' has shape {got}, but this HDFlow checkpoint was trained on '{key}' frames of shape "
                    f"{tuple(shape)}. Evaluate the checkpoint on the task and observation type it was trained on."
                )
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"features": self.features}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def normalization_stats(config: HDFlowConfig, dataset_stats: dict | None) -> dict | None:
    """The dataset statistics the policy normalises with.

    - Standard deviations of MEAN_STD-normalised state and environment features are floored at
      ``config.state_std_floor``: a dimension that barely moves in the data (a part's height on the table,
      the components of a quaternion that stays near identity) would otherwise turn sub-millimetre jitter
      into many standard deviations, which dominates the reconstruction loss and puts unseen inputs in
      front of the encoder at inference.
    - Each goal key (``observation.goal.<name>``) uses the statistics of the observation it stands for
      (``observation.<name>``), so goals are normalised like observations (a goal feature that is constant
      over the dataset would otherwise be divided by a zero deviation).
    """
    if dataset_stats is None:
        return None
    stats = dict(dataset_stats)
    floored_types = {FeatureType.STATE, FeatureType.ENV}
    for key, feature in config.input_features.items():
        mode = config.normalization_mapping.get(feature.type.value)
        if feature.type in floored_types and mode == NormalizationMode.MEAN_STD and key in stats:
            entry = dict(stats[key])
            std = torch.as_tensor(entry["std"], dtype=torch.float32)
            entry["std"] = std.clamp(min=config.state_std_floor)
            stats[key] = entry
    for goal_key, target in config.goal_features.items():
        if target in stats:
            stats[goal_key] = stats[target]
    return stats


def make_hdflow_pre_post_processors(
    config: HDFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build HDFlow's processors.

    Input side: rename observations (identity by default), add a batch dimension to unbatched
    observations, move to ``config.device``, normalise inputs and actions with the dataset statistics
    and ``config.normalization_mapping`` (goal keys with the statistics of the observation they stand for,
    with the deviation floor and goal aliasing of `normalization_stats`). Output side: unnormalise actions, move them to the CPU.

    A `FeatureCheckProcessorStep` right after renaming checks the world model's observation features
    and their shapes first (clear errors for checkpoints evaluated on other tasks or observation types).

    The static latent dataset of stage 2 normalises whole episodes with a `NormalizerProcessorStep`
    built from the same statistics and mapping (see `latent_dataset.make_observation_normalizer`), so
    the planners see the latents the policy sees at inference.
    """
    steps = make_default_policy_processor_steps(config, normalization_stats(config, dataset_stats))
    check = FeatureCheckProcessorStep(
        features={k: list(ft.shape) for k, ft in config.world_model_input_features.items()}
    )
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, check, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
