"""HDFlow's errors on data it cannot learn from: each names the problem and the fix."""

import logging

import pytest
from test_policy_contract import make_tiny, observation, train_steps, training_batches


def test_missing_success_flag_names_the_feature_and_the_flag(dataset_factory):
    data = dataset_factory("no_flag", with_success_key=False, num_success=2, num_failed=1)
    with pytest.raises(ValueError, match=r"'episode_success'.*--policy\.success_key"):
        make_tiny(data)


def test_custom_success_key_is_looked_up(point_dataset):
    with pytest.raises(ValueError, match=r"no success flag 'is_good'"):
        make_tiny(point_dataset, success_key="is_good")


def test_no_failed_episode_needs_ebm_and_contrastive_switched_off(dataset_factory):
    data = dataset_factory("all_success", num_success=3, num_failed=0)
    with pytest.raises(ValueError, match=r"no failed episode.*use_ebm_guidance=false.*contrastive_weight=0"):
        make_tiny(data)
    # With both switched off the same data trains through both stages.
    policy, pre, _, _ = make_tiny(data, use_ebm_guidance=False, contrastive_weight=0.0)
    logs = train_steps(policy, pre, training_batches(data, policy.config), 4)
    assert logs[-1]["stage"] == 2.0 and "ebm_loss" not in logs[-1]  # no energy model: no term


def test_short_episodes_are_skipped_with_a_logged_count(dataset_factory, caplog):
    # Successes of 12, 4, 12 frames and failures of 12, 4 frames; subgoal_interval 4 needs 5 frames.
    data = dataset_factory("mixed_lengths", num_success=3, num_failed=2, episode_length=[12, 4, 12, 12, 4])
    policy, pre, _, _ = make_tiny(data)
    with caplog.at_level(logging.WARNING):
        logs = train_steps(policy, pre, training_batches(data, policy.config), 4)
    assert logs[-1]["stage"] == 2.0
    assert "Skipped 2 of 5 episodes shorter than subgoal_interval + 1 = 5 frames" in caplog.text
    assert policy._latent_data.lengths.tolist() == [12, 12, 12]


def test_no_episode_long_enough_is_an_error(dataset_factory):
    data = dataset_factory("short", num_success=2, num_failed=1, episode_length=6)
    with pytest.raises(ValueError, match=r"No episode is long enough for subgoal_interval=6.*--policy\.subgoal_interval"):
        make_tiny(data, subgoal_interval=6)


def test_nan_observation_is_reported_with_its_key(point_dataset):
    policy, pre, _, _ = make_tiny(point_dataset, stage1_windows="loader")
    batch = pre(next(training_batches(point_dataset, policy.config)))
    batch["observation.state"][0, 0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"observation.state.*NaN"):
        policy.forward(batch)


def test_nan_in_the_dataset_is_reported_with_its_key_when_windows_come_from_memory(dataset_factory):
    data = dataset_factory("nan_state", num_success=2, num_failed=1, nan_state_at=5)
    policy, pre, _, _ = make_tiny(data)
    assert policy.config.stage1_windows_from_memory
    with pytest.raises(ValueError, match=r"observation.state.*NaN"):
        policy.forward(pre(next(training_batches(data, policy.config))))


def test_mis_shaped_feature_is_reported(point_dataset):
    policy, pre, _, _ = make_tiny(point_dataset)
    batch = pre(next(training_batches(point_dataset, policy.config)))
    batch["observation.environment_state"] = batch["observation.environment_state"][..., :1]
    with pytest.raises(ValueError, match=r"observation.environment_state"):
        policy.forward(batch)


def test_missing_observation_at_inference_is_reported(point_dataset):
    policy, pre, _, _ = make_tiny(point_dataset)
    obs = pre(observation(point_dataset))
    del obs["observation.environment_state"]
    with pytest.raises(ValueError, match=r"missing features \['observation.environment_state'\]"):
        policy.select_action(obs)


def test_nan_observation_at_inference_is_reported_with_its_key(point_dataset):
    policy, pre, _, _ = make_tiny(point_dataset)
    obs = pre(observation(point_dataset))
    obs["observation.state"][0, 2] = float("nan")
    with pytest.raises(ValueError, match=r"observation.state.*NaN"):
        policy.select_action(obs)


def test_no_successful_episode_is_an_error(dataset_factory):
    data = dataset_factory("all_failed", num_success=0, num_failed=3)
    with pytest.raises(ValueError, match=r"no successful episode"):
        make_tiny(data)


def test_only_short_successes_are_an_error(dataset_factory):
    # The one success has 4 frames; subgoal_interval 4 needs 5.
    data = dataset_factory("short_success", num_success=1, num_failed=2, episode_length=[4, 12, 12])
    with pytest.raises(ValueError, match=r"no successful episode \(of at least 5 frames"):
        make_tiny(data)


def test_only_short_failures_stop_the_energy_model_with_the_fix(dataset_factory):
    data = dataset_factory("short_failures", num_success=2, num_failed=2, episode_length=[12, 12, 4, 4])
    policy, pre, _, _ = make_tiny(data)
    with pytest.raises(ValueError, match=r"No failed episode has at least subgoal_interval \+ 1 = 5.*use_ebm_guidance=false"):
        train_steps(policy, pre, training_batches(data, policy.config), 4)


def test_planner_stage_from_scratch_asks_for_a_stage_one_checkpoint(point_dataset):
    with pytest.raises(ValueError, match=r"training_stage='planner'.*--policy\.path"):
        make_tiny(point_dataset, training_stage="planner")


def test_planner_stage_on_a_world_model_with_another_idm_names_the_setting(point_dataset, tmp_path):
    """Stage 2 with the multi-step IDM on a stage-1 checkpoint trained with the one-step one: the IDM's input
    width differs, and the error says which weights and which setting, not torch's size mismatch."""
    policy, _, _, _ = make_tiny(point_dataset)
    policy.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"other shapes \['world_model\.inverse_dynamics\..*idm_target"):
        make_tiny(point_dataset, training_stage="planner", pretrained_path=str(tmp_path), idm_target="ahead",
                  idm_lookahead=3)
