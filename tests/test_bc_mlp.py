"""The plain behaviour-cloning baseline (`--policy.type=bc_mlp`): checks, fitting, save/load, processors."""

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_hdflow.bc_mlp import BCMLPConfig
from lerobot_hdflow.bc_mlp.modeling_bc_mlp import BCMLPPolicy

FEATURES = {"observation.state": PolicyFeature(FeatureType.STATE, (3,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (2,))}
ACTION = {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def make_config(**kwargs) -> BCMLPConfig:
    return BCMLPConfig(input_features=dict(FEATURES), output_features=dict(ACTION), device="cpu", **kwargs)


def test_lerobot_finds_the_policy_and_its_processors_by_name():
    assert PreTrainedConfig.get_choice_class("bc_mlp") is BCMLPConfig
    assert get_policy_class("bc_mlp") is BCMLPPolicy
    stats = {k: {"mean": torch.zeros(ft.shape), "std": 2 * torch.ones(ft.shape)} for k, ft in {**FEATURES, **ACTION}.items()}
    pre, post = make_pre_post_processors(make_config(), dataset_stats=stats)
    batch = pre({"observation.state": torch.full((3,), 4.0), "observation.environment_state": torch.zeros(2),
                 "action": torch.full((2,), 2.0)})
    torch.testing.assert_close(batch["observation.state"], torch.full((1, 3), 2.0), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(post(torch.ones(1, 2)), torch.full((1, 2), 2.0), rtol=1e-6, atol=1e-6)


def test_fits_a_linear_policy_and_acts_on_both_state_vectors():
    torch.manual_seed(0)
    weights = torch.randn(5, 2)
    policy = BCMLPPolicy(make_config(hidden_dim=64, num_layers=2, dropout=0.0))
    optimiser = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(300):
        state, env_state = torch.randn(64, 3), torch.randn(64, 2)
        batch = {"observation.state": state, "observation.environment_state": env_state,
                 "action": torch.cat([env_state, state], -1) @ weights}  # inputs in sorted key order
        loss, info = policy.forward(batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert info["mse"] < 0.05 * weights.square().sum(0).mean()  # far below the actions' variance
    policy.eval()
    obs = {"observation.state": torch.randn(4, 3), "observation.environment_state": torch.randn(4, 2)}
    action = policy.select_action(obs)
    assert action.shape == (4, 2)
    torch.testing.assert_close(policy.predict_action_chunk(obs)[:, 0], action)


def test_save_and_load_give_the_same_actions(tmp_path):
    torch.manual_seed(1)
    policy = BCMLPPolicy(make_config()).eval()
    policy.save_pretrained(tmp_path)
    loaded = BCMLPPolicy.from_pretrained(tmp_path).eval()
    obs = {"observation.state": torch.randn(2, 3), "observation.environment_state": torch.randn(2, 2)}
    torch.testing.assert_close(loaded.select_action(obs), policy.select_action(obs))


@pytest.mark.parametrize(("kwargs", "inputs", "message"), [
    ({"n_obs_steps": 2}, FEATURES, "n_obs_steps must be 1"),
    ({"dropout": 1.0}, FEATURES, "dropout"),
    ({}, {**FEATURES, "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 8, 8))}, "state vectors only"),
    ({}, {}, "needs observation.state or observation.environment_state"),
])
def test_bad_settings_and_features_are_named(kwargs, inputs, message):
    with pytest.raises(ValueError, match=message):
        config = BCMLPConfig(input_features=dict(inputs), output_features=dict(ACTION), device="cpu", **kwargs)
        BCMLPPolicy(config)
