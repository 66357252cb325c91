"""Observation encoders: modality routing, input validation, DINOv2 loading from a local path."""

import pytest
import torch

from lerobot_hdflow.encoders import IMAGENET_MEAN, IMAGENET_STD, Dinov2Encoder, ObservationEncoder, feature_kind
from lerobot_hdflow.world_model import WorldModel

FEATURES = {
    "observation.state": (5,),
    "observation.environment_state": (7,),
    "observation.images.front": (3, 24, 24),
    "observation.images.front_depth": (1, 24, 24),
}



def random_obs(batch=3, features=FEATURES):
    return {k: (torch.rand(batch, *s) if len(s) == 3 else torch.randn(batch, *s)) for k, s in features.items()}


def cnn_encoder(features=FEATURES, **kwargs):
    return ObservationEncoder(features, embed_dim=8, rgb_backbone="cnn", state_hidden_dim=16, cnn_channels=4,
                              cnn_image_size=16, **kwargs)


@pytest.fixture(scope="module")
def tiny_dinov2_path(tmp_path_factory):
    """A randomly initialised, tiny Dinov2Model saved with save_pretrained (no network)."""
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                          patch_size=14, image_size=28)
    path = tmp_path_factory.mktemp("tiny_dinov2")
    Dinov2Model(config).save_pretrained(path)
    return str(path)


def test_feature_kinds():
    assert feature_kind("observation.state", (14,)) == "state"
    assert feature_kind("observation.images.wrist", (3, 64, 64)) == "rgb"
    assert feature_kind("observation.images.wrist_depth", (1, 64, 64)) == "depth"
    with pytest.raises(ValueError, match="1 channel"):
        feature_kind("observation.images.front_depth", (3, 64, 64))
    with pytest.raises(ValueError, match="RGB"):
        feature_kind("observation.images.front", (4, 64, 64))
    with pytest.raises(ValueError, match="expected a state vector"):
        feature_kind("observation.weird", (2, 3))


def test_image_depth_and_state_keys_all_encoded():
    torch.manual_seed(0)
    enc = cnn_encoder()
    assert enc.kinds == {"observation.environment_state": "state", "observation.images.front": "rgb",
                         "observation.images.front_depth": "depth", "observation.state": "state"}
    obs = random_obs()
    e = enc(obs)
    assert e.shape == (3, 8 * len(FEATURES))
    # Each feature owns its embedding slice (sorted key order): changing it changes that slice only.
    for i, key in enumerate(enc.feature_shapes):
        changed = dict(obs)
        changed[key] = obs[key] * 0.5 + 0.25
        diff = (enc(changed) - e).abs().view(3, len(FEATURES), 8).amax(dim=(0, 2))
        assert diff[i] > 1e-4, key
        assert torch.all(diff[torch.arange(len(FEATURES)) != i] == 0), key


def test_nan_input_raises_naming_key():
    enc = cnn_encoder()
    obs = random_obs()
    obs["observation.environment_state"][1, 2] = float("nan")
    with pytest.raises(ValueError, match="observation.environment_state"):
        enc(obs)
    obs = random_obs()
    obs["observation.images.front_depth"][0, 0, 3, 3] = float("inf")
    with pytest.raises(ValueError, match="observation.images.front_depth"):
        enc(obs)


def test_bad_image_inputs_raise_clear_errors():
    enc = cnn_encoder()
    obs = random_obs()
    obs["observation.images.front"] = obs["observation.images.front"] * 2 - 1  # mean/std-normalised images
    with pytest.raises(ValueError, match=r"observation.images.front.*outside \[0, 1\].*IDENTITY"):
        enc(obs)
    obs = random_obs()
    obs["observation.images.front"] = (obs["observation.images.front"] * 255).to(torch.uint8)
    with pytest.raises(ValueError, match="dtype"):
        enc(obs)
    obs = random_obs()
    del obs["observation.state"]
    with pytest.raises(ValueError, match="missing.*observation.state"):
        enc(obs)
    obs = random_obs()
    obs["observation.state"] = obs["observation.state"][:, :3]
    with pytest.raises(ValueError, match="observation.state"):
        enc(obs)


def test_tiny_dinov2_loads_from_local_path_and_encodes(tiny_dinov2_path):
    torch.manual_seed(0)
    enc = ObservationEncoder(FEATURES, embed_dim=8, rgb_backbone="dinov2", dinov2_model=tiny_dinov2_path,
                             dinov2_image_size=28, state_hidden_dim=16, cnn_channels=4, cnn_image_size=16)
    assert enc.dinov2.out_dim == 32  # CLS + mean patch token of a 16-wide model
    enc.train()
    assert not enc.dinov2.backbone.training  # frozen backbone stays in eval mode
    assert not any(p.requires_grad for p in enc.dinov2.backbone.parameters())
    obs = random_obs()
    e = enc(obs)
    assert e.shape == (3, 8 * len(FEATURES)) and torch.isfinite(e).all()
    e.sum().backward()
    rgb_projection = enc.encoders[str(list(enc.feature_shapes).index("observation.images.front"))]
    assert rgb_projection[0].weight.grad.abs().sum() > 0


def test_dinov2_receives_imagenet_normalised_resized_images(tiny_dinov2_path):
    enc = Dinov2Encoder(tiny_dinov2_path, finetune=False, image_size=28)
    seen = {}
    enc.backbone.register_forward_pre_hook(lambda mod, args, kwargs: seen.update(kwargs), with_kwargs=True)
    images = torch.rand(2, 3, 56, 56)
    out = enc(images)
    pixels = seen["pixel_values"]
    assert pixels.shape == (2, 3, 28, 28)
    resized = torch.nn.functional.interpolate(images, size=(28, 28), mode="bilinear", antialias=True)
    expected = (resized - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    torch.testing.assert_close(pixels, expected)
    tokens = enc.backbone(pixel_values=expected).last_hidden_state
    torch.testing.assert_close(out, torch.cat([tokens[:, 0], tokens[:, 1:].mean(1)], dim=-1))


def test_dinov2_finetune_flag_lets_gradients_into_backbone(tiny_dinov2_path):
    enc = Dinov2Encoder(tiny_dinov2_path, finetune=True, image_size=28)
    enc.train()
    assert enc.backbone.training
    enc(torch.rand(2, 3, 28, 28)).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.backbone.parameters())


@pytest.mark.parametrize("name", ["/nonexistent/dinov2-dir", "hdflow-test-org/dinov2-not-in-cache"])
def test_missing_dinov2_weights_give_a_clear_error(name):
    with pytest.raises(FileNotFoundError, match=r"hf download facebook/dinov2-small.*save_pretrained"):
        ObservationEncoder(FEATURES, rgb_backbone="dinov2", dinov2_model=name)


def test_unknown_backbone_rejected():
    with pytest.raises(ValueError, match="dinov2"):
        ObservationEncoder(FEATURES, rgb_backbone="resnet")


def test_world_model_trains_with_tiny_dinov2(tiny_dinov2_path):
    torch.manual_seed(0)
    wm = WorldModel(FEATURES, 2, dinov2_model=tiny_dinov2_path, dinov2_image_size=28, stoch_vars=4,
                    stoch_classes=4, deter_dim=16, hidden_dim=16, embed_dim=8, cnn_channels=4, cnn_image_size=16,
                    decoder_image_size=16, idm_hidden_dim=16, contrastive_dim=8)
    obs = {k: v.unflatten(0, (2, 3)) for k, v in random_obs(6).items()}
    goal = {k: v[:, -1] for k, v in obs.items()}
    loss, terms = wm.loss(obs, torch.randn(2, 3, 2), torch.zeros(2, 3, dtype=torch.bool), goal,
                          torch.tensor([True, False]))
    loss.backward()
    assert torch.isfinite(loss) and terms["contrastive_active"] == 1.0


def test_inconsistent_batch_dims_rejected():
    enc = cnn_encoder()
    obs = random_obs()
    obs["observation.state"] = torch.randn(2, 5)
    with pytest.raises(ValueError, match="batch dims"):
        enc(obs)


def test_frozen_dinov2_chunking_gives_the_same_features(tiny_dinov2_path):
    images = torch.rand(5, 3, 28, 28)
    whole = Dinov2Encoder(tiny_dinov2_path, image_size=28, frozen_chunk_size=8)(images)
    chunked = Dinov2Encoder(tiny_dinov2_path, image_size=28, frozen_chunk_size=2)(images)
    torch.testing.assert_close(chunked, whole)
