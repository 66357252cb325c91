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
    and ``config.normalization_mapping``. Output side: unnormalise actions, move them to the CPU.

    The static latent dataset of stage 2 normalises whole episodes with a `NormalizerProcessorStep`
    built from the same statistics and mapping (see `latent_dataset.make_observation_normalizer`), so
    the planners see the latents the policy sees at inference.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
