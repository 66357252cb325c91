"""HDFlow's processors and goal handling: LeRobot normalisation steps, goal observations."""

import torch
from conftest import GOAL
from test_policy_contract import make_tiny, observation, train_steps, training_batches

from lerobot_hdflow.latent_dataset import make_observation_normalizer


def test_preprocessor_normalises_inputs_and_actions_and_postprocessor_undoes_it(point_dataset):
    policy, pre, post, meta = make_tiny(point_dataset)
    raw = next(training_batches(point_dataset, policy.config))
    batch = pre(dict(raw))
    stats = meta.stats
    state = stats["observation.state"]
    expected = (raw["observation.state"] - torch.as_tensor(state["mean"])) / (torch.as_tensor(state["std"]) + 1e-8)
    torch.testing.assert_close(batch["observation.state"], expected.float())
    lo, hi = torch.as_tensor(stats["action"]["min"]), torch.as_tensor(stats["action"]["max"])
    assert batch["action"].min() >= -1 - 1e-5 and batch["action"].max() <= 1 + 1e-5
    torch.testing.assert_close(post(batch["action"]), raw["action"], atol=1e-5, rtol=1e-5)
    assert torch.all(hi >= lo)


def test_latent_dataset_normaliser_matches_the_preprocessor(point_dataset):
    policy, pre, _, meta = make_tiny(point_dataset)
    raw = next(training_batches(point_dataset, policy.config))
    normalised = make_observation_normalizer(policy.config, meta.stats)(dict(raw))
    batch = pre(dict(raw))
    for key in ("observation.state", "observation.environment_state", "action"):
        torch.testing.assert_close(normalised[key], batch[key])


def test_goal_keys_are_normalised_like_the_observation_and_condition_the_plan(dataset_factory):
    data = dataset_factory("goal_keys", with_goal_keys=True)
    policy, pre, _, meta = make_tiny(data)
    assert policy.config.goal_features == {
        "observation.goal.state": "observation.state",
        "observation.goal.environment_state": "observation.environment_state",
    }
    assert "observation.goal.state" not in policy.world_model.feature_shapes
    logs = train_steps(policy, pre, training_batches(data, policy.config), 4)
    assert logs[-1]["stage"] == 2.0
    policy.eval()
    obs = pre(observation(data, batch_size=2))
    state = meta.stats["observation.state"]
    goal_state = torch.tensor([*GOAL, 0.0, 0.0])
    expected = (goal_state - torch.as_tensor(state["mean"])) / (torch.as_tensor(state["std"]) + 1e-8)
    torch.testing.assert_close(obs["observation.goal.state"][0], expected.float())
    goal = policy._goal_latent(obs, 2)
    goal_obs = {k: obs[g] for g, k in policy.config.goal_features.items()}
    torch.testing.assert_close(goal, policy.world_model.encode_goal(goal_obs))
    assert policy.select_action(obs).shape == (2, 8)


def test_goal_keys_must_cover_every_observation_feature():
    import pytest
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_hdflow.configuration_hdflow import HDFlowConfig

    config = HDFlowConfig(device="cpu")
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (2,)),
        "observation.goal.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (8,))}
    with pytest.raises(ValueError, match=r"missing \['observation.goal.environment_state'\]"):
        config.validate_features()


def test_preprocessor_names_features_the_checkpoint_was_not_trained_on(point_dataset, tmp_path):
    import pytest
    from lerobot.policies.factory import make_pre_post_processors

    policy, pre, post, _ = make_tiny(point_dataset)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, _ = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path))
    for pipeline in (pre, loaded):
        obs = observation(point_dataset)
        obs["observation.environment_state"] = torch.zeros(1, 3)
        with pytest.raises(ValueError, match=r"'observation.environment_state' has shape \(1, 3\).*checkpoint was trained"):
            pipeline(obs)
        obs = observation(point_dataset)
        del obs["observation.state"]
        with pytest.raises(ValueError, match=r"no 'observation.state', but this HDFlow checkpoint was trained on it"):
            pipeline(obs)
