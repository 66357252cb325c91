"""Pre- and post-processing pipelines of the HDFlow policy, built from LeRobot's own processor steps."""

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_hdflow import HDFlowConfig


def goal_aliased_stats(config: HDFlowConfig, dataset_stats: dict | None) -> dict | None:
    """Dataset statistics where each goal key (``observation.goal.<name>``) uses the statistics of the
    observation it stands for (``observation.<name>``), so goals are normalised like observations (a goal
    feature that is constant over the dataset would otherwise be divided by a zero deviation)."""
    if dataset_stats is None or not config.goal_features:
        return dataset_stats
    stats = dict(dataset_stats)
    for goal_key, target in config.goal_features.items():
        if target in dataset_stats:
            stats[goal_key] = dataset_stats[target]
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
    see `goal_aliased_stats`). Output side: unnormalise actions, move them to the CPU.

    The static latent dataset of stage 2 normalises whole episodes with a `NormalizerProcessorStep`
    built from the same statistics and mapping (see `latent_dataset.make_observation_normalizer`), so
    the planners see the latents the policy sees at inference.
    """
    steps = make_default_policy_processor_steps(config, goal_aliased_stats(config, dataset_stats))
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
