"""A DINOv2 checkpoint loads on a machine without the DINOv2 weights; training from scratch needs them.

The "pretrained DINOv2" is a tiny randomly initialised Dinov2Model saved to a temporary directory (the local
path HDFlow loads pretrained weights from); it is deleted before the checkpoint is loaded again, and tests run
with HF_HUB_OFFLINE=1, so nothing can come from the network or the HF cache.
"""

import shutil

import pytest
import torch
from test_policy_contract import make_tiny, observation

from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

BACKBONE = "world_model.encoder.dinov2.backbone."


def save_tiny_dinov2(path):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                          patch_size=14, image_size=28)
    model = Dinov2Model(config)
    model.save_pretrained(path)
    return {k: v.clone() for k, v in model.state_dict().items()}


def dinov2_policy(dataset, dinov2_path):
    return make_tiny(dataset, vision_backbone="dinov2", dinov2_path=str(dinov2_path), dinov2_image_size=28)


def backbone_state(policy):
    return {k.removeprefix(BACKBONE): v for k, v in policy.state_dict().items() if k.startswith(BACKBONE)}


def test_checkpoint_loads_without_the_dinov2_weights(point_image_dataset, tmp_path):
    pretrained = save_tiny_dinov2(tmp_path / "dinov2")
    policy, pre, _, _ = dinov2_policy(point_image_dataset, tmp_path / "dinov2")
    # Training from scratch starts from the pretrained weights, and the config records the backbone.
    for key, value in backbone_state(policy).items():
        assert torch.equal(value, pretrained[key]), key
    assert policy.config.dinov2_config["model_type"] == "dinov2"
    assert policy.config.dinov2_config["hidden_size"] == 16

    policy.eval()
    policy.save_pretrained(tmp_path / "checkpoint")
    shutil.rmtree(tmp_path / "dinov2")  # this machine no longer has the DINOv2 weights

    loaded = HDFlowPolicy.from_pretrained(tmp_path / "checkpoint")
    assert loaded.config.dinov2_config == policy.config.dinov2_config
    original, restored = policy.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for key, value in original.items():
        assert torch.equal(value, restored[key]), key
    obs = pre(observation(point_image_dataset))
    with torch.no_grad():
        assert torch.equal(policy.world_model.encoder(obs), loaded.world_model.encoder(obs))


def test_training_from_a_config_with_a_stored_backbone_still_loads_pretrained_weights(point_image_dataset, tmp_path):
    """A config copied from a checkpoint (dinov2_config set) trains from the pretrained weights, not fresh ones."""
    pretrained = save_tiny_dinov2(tmp_path / "dinov2")
    first, _, _, _ = dinov2_policy(point_image_dataset, tmp_path / "dinov2")
    stored = first.config.dinov2_config
    second, _, _, _ = make_tiny(point_image_dataset, vision_backbone="dinov2", dinov2_path=str(tmp_path / "dinov2"),
                                dinov2_image_size=28, dinov2_config=stored)
    for key, value in backbone_state(second).items():
        assert torch.equal(value, pretrained[key]), key


def test_training_from_scratch_without_the_weights_says_how_to_get_them(point_image_dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"hf download facebook/dinov2-small.*--policy.vision_backbone=cnn"):
        dinov2_policy(point_image_dataset, tmp_path / "no_dinov2_here")


def test_config_with_a_stored_backbone_round_trips_through_config_json(tmp_path):
    config = HDFlowConfig(dinov2_config={"model_type": "dinov2", "hidden_size": 16, "id2label": {"0": "LABEL_0"},
                                         "out_features": ["stage1"], "problem_type": None})
    config.save_pretrained(tmp_path)
    assert HDFlowConfig.from_pretrained(tmp_path).dinov2_config == config.dinov2_config
