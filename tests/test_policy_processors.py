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
    std = torch.as_tensor(state["std"]).clamp(min=policy.config.state_std_floor)
    expected = (raw["observation.state"] - torch.as_tensor(state["mean"])) / (std + 1e-8)
    torch.testing.assert_close(batch["observation.state"], expected.float())
    action = stats["action"]  # standardised per dimension, without the floor of the state features
    expected_action = (raw["action"] - torch.as_tensor(action["mean"])) / (torch.as_tensor(action["std"]) + 1e-8)
    torch.testing.assert_close(batch["action"], expected_action.float())
    torch.testing.assert_close(post(batch["action"]), raw["action"], atol=1e-5, rtol=1e-5)


def test_near_constant_state_dims_are_divided_by_the_deviation_floor(point_dataset, tmp_path):
    """A dimension that barely moves in the data is not blown up: its deviation is floored, in training
    (preprocessor and the latent dataset's normaliser) and in the saved processor an evaluation loads."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_hdflow.processor_hdflow import make_hdflow_pre_post_processors, normalization_stats

    policy, _, _, meta = make_tiny(point_dataset)
    cfg = policy.config
    stats = {k: dict(v) for k, v in meta.stats.items()}
    std = torch.as_tensor(stats["observation.environment_state"]["std"]).clone().float()
    std[0] = 1e-5  # e.g. a part's height on the table
    stats["observation.environment_state"]["std"] = std
    floored = normalization_stats(cfg, stats)["observation.environment_state"]["std"]
    assert floored[0] == cfg.state_std_floor and torch.equal(floored[1:], std[1:].clamp(min=cfg.state_std_floor))
    assert torch.equal(torch.as_tensor(normalization_stats(cfg, stats)["action"]["std"]),
                       torch.as_tensor(stats["action"]["std"]))  # actions keep their statistics
    pre, post = make_hdflow_pre_post_processors(cfg, stats)
    raw = next(training_batches(point_dataset, cfg))
    mean = torch.as_tensor(stats["observation.environment_state"]["mean"]).float()
    jitter = dict(raw)
    jitter["observation.environment_state"] = raw["observation.environment_state"].clone()
    jitter["observation.environment_state"][..., 0] = mean[0] + 1e-3
    out = pre(dict(jitter))["observation.environment_state"][..., 0]
    torch.testing.assert_close(out, torch.full_like(out, 1e-3 / cfg.state_std_floor), rtol=1e-3, atol=1e-4)
    normalised = make_observation_normalizer(cfg, stats)(dict(jitter))
    torch.testing.assert_close(normalised["observation.environment_state"][..., 0], out)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, _ = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    torch.testing.assert_close(loaded(dict(jitter))["observation.environment_state"][..., 0], out)
    cfg.state_std_floor = 0.0
    unfloored = normalization_stats(cfg, stats)["observation.environment_state"]["std"]
    assert torch.equal(torch.as_tensor(unfloored).float(), std)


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
    std = torch.as_tensor(state["std"]).clamp(min=policy.config.state_std_floor)
    expected = (goal_state - torch.as_tensor(state["mean"])) / (std + 1e-8)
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
