"""HDFlowPolicy against LeRobot's policy contract, in process, on the tiny synthetic datasets."""

import copy
import logging
import math

import pytest
import torch
from conftest import ACTION_DIM, TASK, TINY_POLICY_KWARGS
from lerobot.configs import PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from lerobot_hdflow.inverse_dynamics import InverseDynamics
from lerobot_hdflow.latent_dataset import LatentDataset
from lerobot_hdflow.low_level_planner import retime_segment
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy


def make_tiny(dataset, **overrides):
    """A tiny HDFlow policy built the way lerobot-train builds it, with its processors and metadata."""
    meta = LeRobotDatasetMetadata(dataset.repo_id, root=dataset.root)
    config = HDFlowConfig(**{**TINY_POLICY_KWARGS, "world_model_steps": 3, **overrides})
    policy = make_policy(config, ds_meta=meta)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    return policy, pre, post, meta


def training_batches(dataset, config, batch_size=6, seed=0):
    data = LeRobotDataset(dataset.repo_id, root=dataset.root,
                          delta_timestamps=resolve_delta_timestamps(config, data_meta(dataset)))
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(seed))
    while True:
        yield from loader


def data_meta(dataset):
    return LeRobotDatasetMetadata(dataset.repo_id, root=dataset.root)


def train_steps(policy, pre, batches, steps, lr=1e-3):
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=lr)
    logs = []
    policy.train()
    for _ in range(steps):
        loss, terms = policy.forward(pre(next(batches)))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        logs.append(terms)
    return logs


def observation(dataset, frame=0, batch_size=1):
    """A raw observation dict (as lerobot-eval hands it to the preprocessor) of `batch_size` copies."""
    item = LeRobotDataset(dataset.repo_id, root=dataset.root)[frame]
    obs = {k: v[None].repeat(batch_size, *([1] * v.dim())) for k, v in item.items() if k.startswith("observation.")}
    obs["task"] = [item["task"]] * batch_size
    return obs


@pytest.fixture(scope="module")
def trained(point_dataset):
    """A tiny policy after 3 world-model steps and 3 planner steps (both stages, Algorithm 1)."""
    torch.manual_seed(0)
    policy, pre, post, meta = make_tiny(point_dataset)
    logs = train_steps(policy, pre, training_batches(point_dataset, policy.config), 6)
    policy.eval()
    return policy, pre, post, logs


def test_policy_class_is_found_by_name():
    assert get_policy_class("hdflow") is HDFlowPolicy
    assert PreTrainedConfig.get_choice_class("hdflow") is HDFlowConfig


def test_construction_with_paper_defaults(point_dataset):
    meta = data_meta(point_dataset)
    features = dataset_to_policy_features(meta.features)
    config = HDFlowConfig(device="cpu")
    config.output_features = {"action": features["action"]}
    config.input_features = {k: ft for k, ft in features.items() if k != "action"}
    policy = HDFlowPolicy(config)
    # Paper defaults: 32x32 categorical + 1024 deterministic latent, DiT 4 layers / 8 heads / 512 wide.
    assert policy.world_model.latent_dim == 2048
    assert config.num_train_timesteps == 1000 and config.num_inference_steps == 100
    assert (config.cfg_scale, config.ebm_guidance_scale, config.manifold_k) == (2.0, 0.1, 10)
    assert (config.lambda_hl, config.lambda_ll, config.lambda_ebm, config.lambda_proj) == (1.0, 1.0, 0.1, 0.05)
    assert (config.lambda_wm, config.lambda_idm, config.contrastive_weight) == (1.0, 0.1, 0.1)
    assert config.ode_solver == "dopri5" and config.ode_steps == 20
    assert len(policy.high_level.denoiser.backbone.blocks) == 4
    assert policy.energy_model is not None and policy.projector is not None


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"variant": "flat"}, "variant"),
        ({"training_stage": "stage2"}, "training_stage"),
        ({"ode_solver": "rk45"}, "ode_solver"),
        ({"variant": "hf", "use_ebm_guidance": True}, "diffusion high-level planner"),
        ({"variant": "fd", "use_manifold_projection": True}, "diffusion high-level planner"),
        ({"variant": "hd", "low_level_source": "held_start"}, "rectified-flow source"),
        ({"variant": "hd", "low_level_flow_prediction": "sample", "ode_solver": "euler"}, "rectified-flow option"),
        ({"low_level_flow_prediction": "x1"}, "low_level_flow_prediction"),
        ({"low_level_flow_prediction": "sample"}, "ode_solver=euler"),
        ({"subgoal_interval": 0}, "subgoal_interval"),
        ({"replan_interval": 50}, "replan_interval"),
        ({"segment_replan_interval": 35}, "segment_replan_interval"),
        ({"variant": "fd", "segment_replan_interval": 5}, "no subgoals"),
        ({"segment_clock": "wall"}, "segment_clock"),
        ({"segment_clock": "subgoal"}, "segment_replan_interval"),
        ({"projection_window": (0.7, 0.2)}, "projection_window"),
        ({"num_inference_steps": 2000}, "num_inference_steps"),
        ({"sequence_length": 1}, "sequence_length"),
        ({"prediction_type": "v_prediction"}, "prediction_type"),
        ({"planner_ema_decay": 1.0}, "planner_ema_decay"),
        ({"idm_lookahead": 0}, "idm_lookahead"),
        ({"idm_lookahead": 36}, "idm_lookahead.*subgoal_interval"),
        ({"idm_target_offset": 0}, "idm_target_offset"),
        ({"idm_target_offset": 36}, "idm_target_offset.*subgoal_interval"),
        ({"idm_target": "far"}, "idm_target"),
        ({"idm_target": "ahead"}, "idm_lookahead > 1"),
        ({"idm_target": "ahead", "idm_lookahead": 3, "idm_target_offset": 4}, ">= idm_target_offset"),
        ({"idm_lookahead_label": "last", "idm_lookahead": 3}, "idm_lookahead_label"),
        ({"idm_lookahead_label": "mean"}, "needs idm_lookahead > 1"),
        ({"idm_ema": True}, "idm_ema.*idm_lookahead > 1"),
        ({"idm_ema": True, "idm_lookahead": 3, "planner_ema_decay": 0.0}, "planner_ema_decay > 0"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HDFlowConfig(device="cpu", **kwargs)


def test_variant_switches_resolve_from_the_variant():
    assert HDFlowConfig(device="cpu").use_ebm_guidance is True
    hf = HDFlowConfig(device="cpu", variant="hf")
    assert (hf.use_ebm_guidance, hf.use_manifold_projection, hf.high_level_generator) == (False, False, "flow")
    fd = HDFlowConfig(device="cpu", variant="fd", subgoal_interval=35, num_subgoals=20)
    assert fd.plan_length == 700 and not fd.has_high_level
    # The rectified-flow low levels start from the segment held at its start (the literal reading); DDPM ones
    # from noise. An explicit choice is kept.
    assert [HDFlowConfig(device="cpu", variant=v).low_level_source for v in ("hdflow", "hf", "hd")] == [
        "held_start", "held_start", "gaussian"]
    assert fd.low_level_source == "gaussian"
    assert HDFlowConfig(device="cpu", low_level_source="gaussian").low_level_source == "gaussian"


def test_stage_one_windows_end_with_the_goal_frame(point_dataset):
    """The extra far-future index is clamped by LeRobot to the episode's last frame (the goal)."""
    config = HDFlowConfig(**TINY_POLICY_KWARGS, stage1_windows="loader")
    meta = data_meta(point_dataset)
    data = LeRobotDataset(point_dataset.repo_id, root=point_dataset.root,
                          delta_timestamps=resolve_delta_timestamps(config, meta))
    item = data[3]
    episode = LeRobotDataset(point_dataset.repo_id, root=point_dataset.root)
    last = episode[point_dataset.episode_length - 1]["observation.state"]
    assert item["observation.state"].shape == (config.sequence_length + 1, 4)
    assert torch.equal(item["observation.state"][-1], last)
    assert item["observation.state_is_pad"][-1]
    assert not item["observation.state_is_pad"][: config.sequence_length].any()


def test_stage_one_windows_from_memory_equal_the_loaders_windows(point_dataset):
    """Windows cut from the in-memory dataset (single-frame batches + `index`) are LeRobot's windows:
    same normalised frames, actions, padding and goal frame, also for windows running past an episode end."""
    policy, pre, _, meta = make_tiny(point_dataset, stage1_windows="loader")
    assert policy.config.observation_delta_indices is not None
    assert HDFlowConfig(**TINY_POLICY_KWARGS).observation_delta_indices is None  # the default: memory
    loader = LeRobotDataset(point_dataset.repo_id, root=point_dataset.root,
                            delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    single = LeRobotDataset(point_dataset.repo_id, root=point_dataset.root)
    length = point_dataset.episode_length
    indices = [0, 3, length - 2, length + 1, 2 * length - 1]  # starts near and at episode ends
    collate = torch.utils.data.default_collate
    from_batch = policy._windows_from_batch(pre(collate([loader[i] for i in indices])))
    from_memory = policy._windows_from_memory(pre(collate([single[i] for i in indices])))
    (obs_b, act_b, pad_b, goal_b), (obs_m, act_m, pad_m, goal_m) = from_batch, from_memory
    assert pad_b.any() and torch.equal(pad_b, pad_m)
    valid = ~pad_b
    for key in obs_b:
        torch.testing.assert_close(obs_m[key][valid], obs_b[key][valid])
        torch.testing.assert_close(goal_m[key], goal_b[key])
    torch.testing.assert_close(act_m[valid], act_b[valid])


def test_training_runs_both_stages_and_logs_every_term(trained):
    _, _, _, logs = trained
    assert [t["stage"] for t in logs] == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
    for key in ("wm", "recon", "kl", "idm", "contrastive"):
        assert key in logs[0]
    for key in ("hl_loss", "ll_loss", "ebm_loss", "projection_loss"):
        assert key in logs[-1] and math.isfinite(logs[-1][key])
    assert logs[-1]["projection_loss"] > 0 and logs[-1]["ebm_loss"] > 0


def test_world_model_is_frozen_in_stage_two(trained):
    policy = trained[0]
    assert not any(p.requires_grad for p in policy.world_model.parameters())
    assert all(p.requires_grad for p in policy.low_level.parameters())


def test_inverse_dynamics_is_left_alone_in_stage_two_by_default(trained):
    """idm_lookahead=1 (the paper): stage 2 has no IDM term (and the IDM is frozen with the world model, above)."""
    _, _, _, logs = trained
    assert all("idm_lookahead_loss" not in terms for terms in logs)


def test_stage_two_refits_the_inverse_dynamics_alone_on_lookahead_targets(point_dataset, monkeypatch):
    """idm_lookahead > 1: the IDM head trains in stage 2 (its term logged) on idm_lookahead_batch_size pairs per
    step, the rest of the world model stays frozen."""
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, idm_lookahead=3, idm_lookahead_batch_size=40)
    batches = training_batches(point_dataset, policy.config)
    train_steps(policy, pre, batches, 3)  # stage 1
    before = {k: v.clone() for k, v in policy.world_model.state_dict().items()}
    sampled = []
    original = LatentDataset.sample_lookahead_pairs

    def spy(self, batch_size, max_lookahead, successful_only, generator=None, label="first"):
        sampled.append((batch_size, max_lookahead, label))
        return original(self, batch_size, max_lookahead, successful_only, generator, label)

    monkeypatch.setattr(LatentDataset, "sample_lookahead_pairs", spy)
    logs = train_steps(policy, pre, batches, 3)
    assert sampled == [(40, 3, "first")] * 3
    policy.config.idm_lookahead_label = "mean"
    train_steps(policy, pre, batches, 1)
    assert sampled[-1] == (40, 3, "mean")
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "up to 3 steps ahead, labelled with the mean action over those steps" in card
    policy.config.idm_lookahead_label = "first"
    assert all(math.isfinite(terms["idm_lookahead_loss"]) and terms["idm_lookahead_loss"] > 0 for terms in logs)
    after = policy.world_model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("inverse_dynamics.") for k in changed), changed
    assert all(p.requires_grad for p in policy.world_model.inverse_dynamics.parameters())
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "refit in stage 2 on targets towards the latent up to 3 steps ahead" in card


def test_forward_leaves_the_batch_unchanged(point_dataset, trained):
    policy, pre, _, _ = trained
    batch = pre(next(training_batches(point_dataset, policy.config)))
    before = {k: v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v) for k, v in batch.items()}
    for stage in ("world_model", "planner"):
        policy.config.training_stage = stage
        try:
            policy.forward(batch)
        finally:
            policy.config.training_stage = "both"
        assert batch.keys() == before.keys()
        for key, value in before.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(batch[key], value), key
            else:
                assert batch[key] == value, key


@pytest.mark.parametrize("batch_size", [1, 3])
def test_select_action_returns_one_action_per_env_and_keeps_the_observation(point_dataset, trained, batch_size):
    policy, pre, post, _ = trained
    policy.reset()
    obs = pre(observation(point_dataset, batch_size=batch_size))
    before = {k: v.clone() for k, v in obs.items() if isinstance(v, torch.Tensor)}
    for _ in range(policy.config.subgoal_interval + 2):  # crosses one replanning step
        action = policy.select_action(obs)
        assert action.shape == (batch_size, ACTION_DIM)
        assert torch.isfinite(action).all()
    assert all(torch.equal(obs[k], v) for k, v in before.items())
    assert post(action).shape == (batch_size, ACTION_DIM)
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (batch_size, policy.config.subgoal_interval, ACTION_DIM)
    policy.reset()
    assert policy._filter_state is None and policy._segment is None


def test_select_action_works_under_inference_mode(point_dataset, trained):
    """lerobot-eval calls select_action inside torch.inference_mode(); energy guidance needs autograd."""
    policy, pre, _, _ = trained
    assert policy.energy_model is not None
    policy.reset()
    with torch.inference_mode():
        obs = pre(observation(point_dataset, batch_size=2))
        action = policy.select_action(obs)
        chunk = policy.predict_action_chunk(obs)
    assert action.shape == (2, ACTION_DIM) and chunk.shape == (2, policy.config.subgoal_interval, ACTION_DIM)


def test_replans_every_subgoal_interval(point_dataset, trained, monkeypatch):
    policy, pre, _, _ = trained
    policy.reset()
    calls = []
    original = policy._plan
    monkeypatch.setattr(policy, "_plan", lambda rows: (calls.append(rows.tolist()), original(rows)))
    obs = pre(observation(point_dataset, batch_size=2))
    for _ in range(2 * policy.config.subgoal_interval + 1):
        policy.select_action(obs)
    assert calls == [[0, 1]] * 3


def test_segment_replanning_calls_the_low_level_only_and_starts_from_the_current_latent(point_dataset, trained,
                                                                                       monkeypatch):
    policy, pre, _, _ = trained
    h = policy.config.subgoal_interval
    monkeypatch.setattr(policy.config, "segment_replan_interval", 2)
    policy.reset()
    high, low = [], []
    nets = policy.planning_networks()
    hl_sample, ll_sample = nets["high_level"].sample, nets["low_level"].sample
    monkeypatch.setattr(nets["high_level"], "sample", lambda *a, **k: (high.append(1), hl_sample(*a, **k))[1])
    monkeypatch.setattr(nets["low_level"], "sample",
                        lambda z_start, z_end, **k: (low.append((z_start.clone(), z_end.clone())),
                                                     ll_sample(z_start, z_end, **k))[1])
    obs = pre(observation(point_dataset, batch_size=2))
    for step in range(h + 1):
        policy.select_action(obs)
        if step == 2:  # the inner loop re-planned the segment: from the filtered latent, to the same subgoal
            assert len(high) == 1 and len(low) == 2
            torch.testing.assert_close(low[1][0], policy.planner_latents(policy._latent))
            torch.testing.assert_close(low[1][1], low[0][1])
            assert policy._segment_step.tolist() == [1, 1]
    # one high-level plan at steps 0 and h; segments at 0, 2, 4, ... below h, and with the new plan at h
    assert len(high) == 2
    assert len(low) == 2 + len(range(2, h, 2))


def test_subgoal_clock_retimes_re_planned_segments_to_reach_the_subgoal_on_time(point_dataset, trained, monkeypatch):
    """segment_clock=subgoal: a segment re-planned j steps after the high level chose its subgoal is the low
    level's sample walked in H - j steps; the high level's own segment (j = 0) is left as sampled."""
    policy, pre, _, _ = trained
    h = policy.config.subgoal_interval
    monkeypatch.setattr(policy.config, "segment_replan_interval", 1)
    monkeypatch.setattr(policy.config, "segment_clock", "subgoal")
    policy.reset()
    low_level = policy.planning_networks()["low_level"]
    ll_sample, sampled = low_level.sample, []
    monkeypatch.setattr(low_level, "sample", lambda *a, **k: (sampled.append(ll_sample(*a, **k)), sampled[-1])[1])
    obs = pre(observation(point_dataset, batch_size=2))
    for step in range(3):
        policy.select_action(obs)
        planned = policy.planner_latents.inverse(sampled[-1])
        expected = retime_segment(policy._plan_start, planned, torch.full((2,), h - step)) if step else planned
        torch.testing.assert_close(policy._segment, expected)
        if step:
            assert not torch.allclose(policy._segment, planned)
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert ("| Low level re-planned between high-level plans | every 1 step(s), from the current latent to the same "
            f"subgoal, walked in the steps left until {h} steps after its subgoal was chosen |") in card
    monkeypatch.setattr(policy.config, "segment_clock", "segment")
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert f"to the same subgoal, spanning {h} steps |" in card
    monkeypatch.setattr(policy.config, "segment_replan_interval", None)
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "| Low level re-planned between high-level plans | no: each segment is followed until the high" in card


def test_planners_work_on_standardised_latents(point_dataset, trained, monkeypatch):
    """Stage 2 fits the planners' per-dimension standardisation on the static latent dataset; at inference
    the planners get standardised start and goal latents and their samples come back in latent units."""
    policy, pre, _, _ = trained
    data = policy._latent_data
    torch.testing.assert_close(policy.planner_latents.mean, data.latents.mean(0))
    torch.testing.assert_close(policy.planner_latents.std, data.latents.std(0).clamp(min=1e-3))
    assert not torch.allclose(policy.planner_latents.std, torch.ones_like(policy.planner_latents.std))
    seen = {}
    low_level = policy.planning_networks()["low_level"]
    ll_sample = low_level.sample

    def record(z_start, z_end, **kwargs):
        seen["start"], seen["out"] = z_start.clone(), ll_sample(z_start, z_end, **kwargs)
        return seen["out"]

    monkeypatch.setattr(low_level, "sample", record)
    policy.reset()
    policy.select_action(pre(observation(point_dataset, batch_size=2)))
    torch.testing.assert_close(seen["start"], (policy._latent - policy.planner_latents.mean) / policy.planner_latents.std)
    torch.testing.assert_close(policy._segment, seen["out"] * policy.planner_latents.std + policy.planner_latents.mean)


def test_goal_comes_from_the_stored_task_goal(point_dataset, trained):
    policy, pre, _, _ = trained
    assert policy.config.goal_tasks == [TASK]
    obs = pre(observation(point_dataset, batch_size=2))
    assert torch.equal(policy._goal_latent(obs, 2), policy.task_goals[[0, 0]])


def test_save_and_load_round_trip_bit_exactly(point_dataset, trained, tmp_path):
    policy, pre, _, _ = trained
    policy.save_pretrained(tmp_path)
    loaded = HDFlowPolicy.from_pretrained(tmp_path)
    original, restored = policy.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for key, value in original.items():
        assert torch.equal(value, restored[key]), key
    assert loaded.config == policy.config  # every setting: the sizes, the samplers, the goal tasks of stage 2
    assert int(loaded.training_step) == 6 and loaded.stage == 2
    obs = pre(observation(point_dataset))
    actions = []
    for p in (policy, loaded):
        p.reset()
        torch.manual_seed(3)
        actions.append(p.select_action(obs))
    assert torch.equal(actions[0], actions[1])


def test_planning_uses_the_ema_of_the_stage_two_steps_only(trained):
    """3 world-model steps, then 3 planner steps: the average saw the planner steps alone (its first update copied
    the live weights, so it never holds the random initialisation) and inference plans with it."""
    policy = trained[0]
    ema = policy.planner_ema
    assert int(ema.num_updates) == 3
    nets, live = policy.planning_networks(), policy.stage2_networks()
    assert set(nets) == {"high_level", "low_level", "energy_model"}
    for name, net in nets.items():
        assert net is ema.averaged[name] and net is not live[name]
        assert not any(p.requires_grad for p in net.parameters())
        averaged, current = torch.cat([p.flatten() for p in net.parameters()]), torch.cat(
            [p.flatten() for p in live[name].parameters()])
        assert not torch.equal(averaged, current)  # lags the live weights (decays 0, 1/11, 2/12)


@pytest.mark.parametrize("idm_ema", [False, True])
def test_idm_ema_acts_with_the_average_of_the_refit_inverse_dynamics(point_dataset, idm_ema):
    """With idm_ema the planners' EMA also averages the IDM that stage 2 refits, and actions come from that average:
    disturbing the live IDM after training changes no action; without it, actions follow the live IDM."""
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, idm_lookahead=3, idm_lookahead_batch_size=40, idm_ema=idm_ema)
    train_steps(policy, pre, training_batches(point_dataset, policy.config), 6)
    policy.eval()
    live = policy.world_model.inverse_dynamics
    assert (policy.acting_inverse_dynamics() is not live) == idm_ema
    assert any(k.startswith("planner_ema.averaged.inverse_dynamics.") for k in policy.state_dict()) == idm_ema
    obs = pre(observation(point_dataset, batch_size=2))
    actions = []
    for disturb in (False, True):
        if disturb:
            with torch.no_grad():
                for p in live.parameters():
                    p.add_(0.5)
        policy.reset()
        torch.manual_seed(3)
        actions.append(policy.select_action(obs))
    assert torch.equal(actions[0], actions[1]) == idm_ema
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert ("actions come from its EMA" in card) == idm_ema


def test_planner_ema_off_plans_with_the_live_weights(point_dataset):
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, planner_ema_decay=0.0)
    train_steps(policy, pre, training_batches(point_dataset, policy.config), 4)
    assert policy.planner_ema is None
    assert not any(k.startswith("planner_ema.") for k in policy.state_dict())
    assert all(net is policy.stage2_networks()[name] for name, net in policy.planning_networks().items())
    assert "live weights (planner_ema_decay=0)" in str(policy.generate_model_card("local/point", "hdflow", None, None))


def test_checkpoint_saved_before_the_planner_ema_loads_and_plans_with_its_live_weights(point_dataset, trained,
                                                                                        tmp_path):
    from safetensors.torch import load_file, save_file

    policy, pre, _, _ = trained
    policy.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    save_file({k: v for k, v in load_file(weights).items() if not k.startswith("planner_ema.")}, weights)
    loaded = HDFlowPolicy.from_pretrained(tmp_path)
    assert not loaded.planner_ema.ready
    assert all(net is loaded.stage2_networks()[name] for name, net in loaded.planning_networks().items())
    for key, value in policy.state_dict().items():
        if not key.startswith("planner_ema."):
            assert torch.equal(value, loaded.state_dict()[key]), key
    save_file({k: v for k, v in load_file(weights).items() if not k.startswith("low_level.")}, weights)
    with pytest.raises(ValueError, match="missing.*low_level"):
        HDFlowPolicy.from_pretrained(tmp_path)


def test_model_card_describes_hdflow(trained):
    card = trained[0].generate_model_card("local/point", "hdflow", None, None)
    text = str(card)
    assert "HDFlow" in text and "rectified" in text.lower() and "--policy.path" in text
    assert "EMA (decay up to 0.999) over 3 stage-2 steps" in text
    assert "| Inverse dynamics reads at inference | the planned next latent |" in text


@pytest.mark.parametrize(("option", "value"), [("subgoal_reached_distance", 1e6), ("plan_drift_distance", 1e-9)])
def test_replanning_triggers_replan_at_every_step(point_dataset, trained, monkeypatch, option, value):
    """A subgoal counts as reached (huge tolerance) / the plan as drifted (zero tolerance) at every step."""
    policy, pre, _, _ = trained
    monkeypatch.setattr(policy.config, option, value)
    policy.reset()
    calls = []
    original = policy._plan
    monkeypatch.setattr(policy, "_plan", lambda rows: (calls.append(rows.tolist()), original(rows)))
    obs = pre(observation(point_dataset))
    for _ in range(3):
        policy.select_action(obs)
    assert calls == [[0]] * 3


def test_open_loop_idm_uses_the_planned_latents(point_dataset, trained, monkeypatch):
    policy, pre, _, _ = trained
    monkeypatch.setattr(policy.config, "idm_current_latent", "planned")
    policy.reset()
    obs = pre(observation(point_dataset))
    first = policy.select_action(obs)
    torch.testing.assert_close(first, policy.world_model.inverse_dynamics(policy._plan_start, policy._segment[:, 0]))
    second = policy.select_action(obs)
    torch.testing.assert_close(second, policy.world_model.inverse_dynamics(policy._segment[:, 0], policy._segment[:, 1]))


def test_idm_target_offset_reads_one_step_towards_the_latent_k_ahead(point_dataset, trained, monkeypatch):
    """idm_target_offset=k: a_t = IDM(z_t, z_t + (planned z_{t+k} - z_t) / k), k shortened at the segment's end."""
    policy, pre, _, _ = trained
    h, k = policy.config.subgoal_interval, 3
    monkeypatch.setattr(policy.config, "idm_target_offset", k)
    policy.reset()
    obs = pre(observation(point_dataset, batch_size=2))
    idm = policy.world_model.inverse_dynamics
    for step in range(h):
        action = policy.select_action(obs)
        z, ahead = policy._latent, min(step + k - 1, h - 1)
        offset = ahead - step + 1
        expected = idm(z, z + (policy._segment[:, ahead] - z) / offset)
        torch.testing.assert_close(action, expected)
        if offset > 1:  # the target is not the plain next latent (which offset 1, the default, reads)
            assert not torch.allclose(action, idm(z, policy._segment[:, step]))
    assert offset == 1  # the last step of a segment has only its end left to read
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "| Inverse dynamics reads at inference | one step towards the planned latent 3 steps ahead |" in card
    chunk = policy.predict_action_chunk(obs)  # open loop: action i starts from planned latent i - 1
    previous = torch.cat([policy._latent[:, None], policy._segment[:, :-1]], dim=1)
    for i in range(h):
        ahead = min(i + k - 1, h - 1)
        z = previous[:, i]
        torch.testing.assert_close(chunk[:, i], idm(z, z + (policy._segment[:, ahead] - z) / (ahead - i + 1)))


def test_multi_step_idm_is_refit_on_and_reads_the_latent_k_ahead_and_k(point_dataset, monkeypatch):
    """idm_target="ahead": stage 2 refits the IDM on (z_t, z_{t+k}, k) pairs, and at inference
    a_t = IDM(z_t, planned z_{t+k}, k), k shortened at the segment's end; also open loop (predict_action_chunk)."""
    torch.manual_seed(0)
    k = 3
    policy, pre, _, _ = make_tiny(point_dataset, idm_target="ahead", idm_lookahead=k, idm_target_offset=k,
                                  idm_lookahead_batch_size=40)
    batches = training_batches(point_dataset, policy.config)
    train_steps(policy, pre, batches, 3)  # stage 1
    before = {n: p.clone() for n, p in policy.world_model.inverse_dynamics.named_parameters()}
    sampled, read, labels = [], [], []
    original_pairs, original_error = LatentDataset.sample_lookahead_pairs, InverseDynamics.squared_error

    def pairs_spy(self, *args, **kwargs):
        labels.append(kwargs["label"])
        sampled.append(original_pairs(self, *args, **kwargs))
        return sampled[-1]

    def error_spy(self, z_t, z_target, actions, offset=None):
        read.append((z_target, offset))
        return original_error(self, z_t, z_target, actions, offset)

    monkeypatch.setattr(LatentDataset, "sample_lookahead_pairs", pairs_spy)
    monkeypatch.setattr(InverseDynamics, "squared_error", error_spy)
    logs = train_steps(policy, pre, batches, 3)
    assert all(math.isfinite(terms["idm_lookahead_loss"]) for terms in logs)
    assert len(read) == len(sampled) == 3  # the refit reads the latent k ahead itself and its k
    for pairs, (z_target, offset) in zip(sampled, read, strict=True):
        assert z_target is pairs["z_ahead"] and offset is pairs["offset"]
    assert any(not torch.equal(before[n], p) for n, p in policy.world_model.inverse_dynamics.named_parameters())
    # Mean labels go with it too (the one action that, held for k steps, covers the recorded k): accepted, used.
    policy.config.idm_lookahead_label = "mean"
    policy.config.__post_init__()
    train_steps(policy, pre, batches, 1)
    assert labels == ["first"] * 3 + ["mean"] and read[-1][0] is sampled[-1]["z_ahead"]
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "(a multi-step IDM), up to 3 steps ahead, labelled with the mean action over those steps" in card
    policy.config.idm_lookahead_label = "first"
    policy.eval()
    policy.reset()
    obs = pre(observation(point_dataset, batch_size=2))
    idm, h = policy.world_model.inverse_dynamics, policy.config.subgoal_interval
    for step in range(h):
        action = policy.select_action(obs)
        ahead = min(step + k - 1, h - 1)
        offset = torch.full((2,), ahead - step + 1)
        torch.testing.assert_close(action, idm(policy._latent, policy._segment[:, ahead], offset))
        if offset[0] > 1:  # the offset is read: the same latent as a one-step target gives another action
            assert not torch.allclose(action, idm(policy._latent, policy._segment[:, ahead]))
    card = str(policy.generate_model_card("local/point", "hdflow", None, None))
    assert "| Inverse dynamics reads at inference | the planned latent 3 steps ahead |" in card
    assert "the latent and its number of steps (a multi-step IDM), up to 3 steps ahead" in card
    chunk = policy.predict_action_chunk(obs)
    previous = torch.cat([policy._latent[:, None], policy._segment[:, :-1]], dim=1)
    for i in range(h):
        ahead = min(i + k - 1, h - 1)
        torch.testing.assert_close(chunk[:, i], idm(previous[:, i], policy._segment[:, ahead],
                                                    torch.full((2,), ahead - i + 1)))


@pytest.mark.parametrize("variant", ["hd", "hf", "fd"])
def test_ablation_variants_train_and_act(point_dataset, variant):
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, variant=variant)
    logs = train_steps(policy, pre, training_batches(point_dataset, policy.config), 5)
    assert logs[-1]["stage"] == 2.0 and math.isfinite(logs[-1]["loss"])
    assert (policy.high_level is None) == (variant == "fd")
    # Energy guidance and manifold projection act on a DDPM high level: on for hd, off for hf and fd.
    assert (policy.energy_model is not None) == (policy.projector is not None) == (variant == "hd")
    policy.eval()
    obs = pre(observation(point_dataset, batch_size=2))
    assert policy.select_action(obs).shape == (2, ACTION_DIM)
    assert policy._segment.shape[1] == policy.config.subgoal_interval


def test_ode_tolerances_reach_both_flow_planners(point_dataset):
    """hf's high level integrates its subgoal flow with the same dopri5 settings as the low level."""
    policy, _, _, _ = make_tiny(point_dataset, variant="hf", ode_solver="dopri5", ode_rtol=0.02, ode_atol=0.003,
                                ode_max_evals=77)
    assert policy.high_level.flow_ode_tolerances == {"rtol": 0.02, "atol": 0.003, "max_evals": 77}
    low = policy.low_level
    assert (low.ode_rtol, low.ode_atol, low.ode_max_evals) == (0.02, 0.003, 77)


@pytest.mark.parametrize(
    ("overrides", "guided", "projected"),
    [({}, True, True), ({"use_ebm_guidance": False}, False, True), ({"use_manifold_projection": False}, True, False),
     ({"variant": "hf"}, False, False)],
    ids=["hdflow", "no-ebm", "no-projection", "hf"],
)
def test_planning_hands_the_energy_model_and_the_manifold_projection_to_the_high_level(point_dataset, monkeypatch,
                                                                                      overrides, guided, projected):
    """The ablation rows differ only through what _plan hands the subgoal sampler: check it at the policy level."""
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, **overrides)
    train_steps(policy, pre, training_batches(point_dataset, policy.config), 4)
    policy.eval()
    nets = policy.planning_networks()
    sampler = type(nets["high_level"])
    calls = []
    original = sampler.sample
    monkeypatch.setattr(sampler, "sample", lambda self, *a, **kw: (calls.append(kw), original(self, *a, **kw))[1])
    policy.reset()
    policy.select_action(pre(observation(point_dataset)))
    (kwargs,) = calls
    assert (kwargs["energy_model"] is not None) == guided
    if guided:
        assert kwargs["energy_model"] is nets["energy_model"]
        assert kwargs["ebm_scale"] == policy.config.ebm_guidance_scale
    assert (kwargs["projector"] is not None) == projected
    if projected:
        assert kwargs["projector"] is policy.projector and policy.projector.num_sequences > 0


def test_each_task_plans_towards_its_own_goal_and_an_unknown_one_is_an_error(dataset_factory):
    tasks = ["push the point", "pull the point"]
    data = dataset_factory("two_tasks", num_success=4, num_failed=2, tasks=tasks * 3)
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(data)
    train_steps(policy, pre, training_batches(data, policy.config), 4)
    policy.eval()
    assert sorted(policy.config.goal_tasks) == sorted(tasks)
    assert not torch.equal(policy.task_goals[0], policy.task_goals[1])
    obs = pre({**observation(data, batch_size=2), "task": tasks[::-1]})
    order = [policy.config.goal_tasks.index(t) for t in tasks[::-1]]
    assert torch.equal(policy._goal_latent(obs, 2), policy.task_goals[order])
    with pytest.raises(ValueError, match=r"Cannot pick a goal.*'stack the point'.*training tasks"):
        policy.select_action(pre({**observation(data), "task": ["stack the point"]}))


def test_an_unknown_task_with_one_training_task_warns_and_plans_towards_its_goal(point_dataset, trained, caplog):
    policy, pre, _, _ = trained
    obs = pre({**observation(point_dataset), "task": ["another task"]})
    with caplog.at_level(logging.WARNING):
        goal = policy._goal_latent(obs, 1)
    assert "Task 'another task' is not one the policy was trained on" in caplog.text
    assert torch.equal(goal, policy.task_goals[[0]])
