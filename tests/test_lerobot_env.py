"""Gymnasium registration and the ``franka_assembly`` LeRobot EnvConfig, driven through LeRobot's own
factory (plugin discovery -> make_env with the async vector env -> preprocess_observation)."""

import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim_envs
from sim_envs.env import VALID_TASKS
from sim_envs.lerobot_env_config import FrankaAssemblyEnvConfig

# Identity delta pose, gripper unchanged: a valid action whatever the controller does with it.
HOLD_ACTION = np.array([0, 0, 0, 1, 0, 0, 0, 0], dtype=np.float32)


def test_registered_ids():
    assert set(sim_envs.GYM_IDS) == set(VALID_TASKS)  # every task the env config accepts has a gym id
    assert sim_envs.GYM_IDS["one_leg"] == "sim_envs/OneLeg-v0"
    assert sim_envs.GYM_IDS["lamp"] == "sim_envs/Lamp-v0"
    for gym_id in sim_envs.GYM_IDS.values():
        assert gym.spec(gym_id).entry_point == "sim_envs.env:FrankaAssemblyEnv"


@pytest.mark.parametrize(("task", "gym_id"), list(sim_envs.GYM_IDS.items()), ids=list(sim_envs.GYM_IDS))
def test_gym_make_and_check_env(task, gym_id):
    env = gym.make(gym_id, randomness="low", obs_type="state")
    try:
        assert env.unwrapped.task == task
        assert isinstance(env.unwrapped.task_description, str) and env.unwrapped.task_description
        check_env(env.unwrapped, skip_render_check=True)
        obs, info = env.reset(seed=0)
        assert obs["agent_pos"].shape == (21,)
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(HOLD_ACTION)
        for key in ("is_success", "phases_completed", "num_phases", "physics_failure"):
            assert key in info
    finally:
        env.close()


def test_gym_make_episode_limit_override():
    env = gym.make("sim_envs/OneLeg-v0", randomness="low", obs_type="state", max_episode_steps=3)
    try:
        env.reset(seed=0)
        truncated = [env.step(HOLD_ACTION)[3] for _ in range(3)]
        assert truncated == [False, False, True]
    finally:
        env.close()


def test_config_features_state():
    cfg = FrankaAssemblyEnvConfig(task="one_leg", randomness="low", obs_type="state")
    assert cfg.type == "franka_assembly"
    assert cfg.fps == 10
    assert cfg.gym_id == "sim_envs/OneLeg-v0"
    assert cfg.features["action"].shape == (8,)
    assert cfg.features["agent_pos"].shape == (21,)
    env_state_dim = cfg.features["environment_state"].shape[0]
    assert env_state_dim > 0 and env_state_dim % 7 == 0  # pos + quat per part
    assert cfg.features_map == {
        "action": "action",
        "agent_pos": "observation.state",
        "environment_state": "observation.environment_state",
    }
    assert cfg.gym_kwargs["obs_type"] == "state" and cfg.gym_kwargs["randomness"] == "low"
    assert "max_episode_steps" not in cfg.gym_kwargs


def test_config_features_pixels():
    from lerobot.envs.utils import env_to_policy_features

    cfg = FrankaAssemblyEnvConfig(task="one_leg", obs_type="pixels", image_size=64, episode_length=50)
    assert set(cfg.features) == {"action", "pixels/front", "pixels/wrist"}
    policy_features = env_to_policy_features(cfg)
    assert policy_features["observation.images.front"].shape == (3, 64, 64)
    assert policy_features["observation.images.wrist"].shape == (3, 64, 64)
    assert cfg.gym_kwargs["max_episode_steps"] == 50 and cfg.gym_kwargs["image_size"] == 64

    both = FrankaAssemblyEnvConfig(task="one_leg", obs_type="pixels_state", image_size=64)
    assert set(env_to_policy_features(both)) == {
        "action",
        "observation.state",
        "observation.environment_state",
        "observation.images.front",
        "observation.images.wrist",
    }


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "chair"}, f"--env.task='chair' is not valid. Valid values: {', '.join(VALID_TASKS)}."),
        ({"randomness": "extreme"}, "--env.randomness='extreme' is not valid. Valid values: low, med, high"),
        ({"obs_type": "rgb"}, "--env.obs_type='rgb' is not valid. Valid values: state, pixels, pixels_state"),
        ({"fps": 30}, "--env.fps=30 does not match"),
        ({"episode_length": 0}, "--env.episode_length must be positive"),
        ({"obs_type": "state", "use_depth": True}, "--env.use_depth=true needs cameras"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        FrankaAssemblyEnvConfig(**kwargs)


def test_lerobot_make_env_async_after_plugin_discovery():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    assert "franka_assembly" in EnvConfig.get_known_choices()
    cfg = make_env_config("franka_assembly", task="one_leg", randomness="low", obs_type="pixels_state",
                          image_size=32, episode_length=5)
    envs = make_env(cfg, n_envs=2, use_async_envs=True)
    vec = envs["franka_assembly"][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        # lerobot-eval reads these from every worker; a missing one kills the async workers.
        assert vec.call("task") == ("one_leg", "one_leg")
        assert all(isinstance(d, str) and d for d in vec.call("task_description"))
        assert vec.call("_max_episode_steps") == (5, 5)

        obs, _ = vec.reset(seed=[0, 1])
        expected = {key: ft.shape for key, ft in env_to_policy_features(cfg).items() if key != "action"}
        for _ in range(5):
            batch = preprocess_observation(obs)
            assert {key: tuple(value.shape[1:]) for key, value in batch.items()} == expected
            assert all(value.shape[0] == 2 for value in batch.values())
            obs, reward, terminated, truncated, info = vec.step(np.stack([HOLD_ACTION, HOLD_ACTION]))
            assert "is_success" in info
        assert truncated.all()  # episode_length=5 -> TimeLimit
    finally:
        vec.close()


def test_lerobot_make_env_with_depth_matches_policy_features():
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = FrankaAssemblyEnvConfig(task="one_leg", obs_type="pixels", image_size=32, use_depth=True,
                                  episode_length=3)
    expected = {key: ft.shape for key, ft in env_to_policy_features(cfg).items() if key != "action"}
    assert expected == {
        "observation.images.front": (3, 32, 32),
        "observation.images.wrist": (3, 32, 32),
        "observation.images.front_depth": (1, 32, 32),
        "observation.images.wrist_depth": (1, 32, 32),
    }
    env_pre, _ = make_env_pre_post_processors(cfg, policy_cfg=None)
    vec = make_env(cfg, n_envs=2, use_async_envs=True)["franka_assembly"][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        obs, _ = vec.reset(seed=[0, 1])
        batch = env_pre(preprocess_observation(obs))
        assert {key: tuple(v.shape[1:]) for key, v in batch.items() if key.startswith("observation.")} == expected
        depth = batch["observation.images.front_depth"]
        # Millimetres, as LeRobotDataset decodes the recorder's depth videos; the table is within 2 m.
        assert depth.dtype.is_floating_point and 100 < float(depth.median()) < 2000
    finally:
        vec.close()


def _tiny_act_checkpoint(path):
    """A random state-only ACT policy saved like a lerobot-train checkpoint: a stand-in for any policy."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    env_cfg = FrankaAssemblyEnvConfig(task="one_leg", obs_type="state")
    shapes = {"observation.state": 21, "observation.environment_state": env_cfg.features["environment_state"].shape[0]}
    cfg = ACTConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (21,)),
                        "observation.environment_state": PolicyFeature(
                            FeatureType.ENV, (shapes["observation.environment_state"],))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (8,))},
        device="cpu", chunk_size=5, n_action_steps=5, dim_model=16, dim_feedforward=32, n_heads=2,
        n_encoder_layers=1, n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    stats = {key: {"mean": torch.zeros(n), "std": torch.ones(n), "min": -torch.ones(n), "max": torch.ones(n)}
             for key, n in {**shapes, "action": 8}.items()}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(path)


@pytest.mark.slow
def test_lerobot_eval_cli_with_async_envs(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    import av

    ckpt = tmp_path / "ckpt"
    _tiny_act_checkpoint(ckpt)
    out = tmp_path / "eval"
    cmd = [str(Path(sys.executable).with_name("lerobot-eval")), f"--policy.path={ckpt}", "--policy.device=cpu",
           "--env.type=franka_assembly", "--env.task=one_leg", "--env.randomness=low", "--env.obs_type=state",
           "--env.episode_length=6", "--env.image_size=64", "--eval.n_episodes=2", "--eval.batch_size=2",
           f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    videos = info["overall"]["video_paths"]
    assert len(videos) == 2
    with av.open(videos[0]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert frames[0].shape == (64, 64, 3)  # env.render(): the front camera
    assert len(frames) >= 6  # one frame per step (LeRobot trims the frames after done)
