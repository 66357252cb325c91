"""The policy acts before its planners are trained (stage 1), e.g. in lerobot-train's periodic env eval.

LeRobot users evaluate during training with `--env_eval_freq`; an eval that falls in stage 1 must not stop
training. Before stage 2 there is no task goal latent and no manifold bank: the untrained planners plan
towards a zero latent without projection, and the policy says so once.
"""

import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ACTION_DIM, tiny_policy_flags
from test_policy_contract import make_tiny, observation

WARNING = "HDFlow acts before its planners were trained"


@pytest.mark.parametrize("variant", ["hdflow", "fd"])
def test_select_action_before_stage_two_acts_and_warns_once(point_dataset, variant, caplog):
    policy, pre, _, _ = make_tiny(point_dataset, variant=variant)
    assert not policy.planners_trained
    if policy.projector is not None:
        assert policy.projector.num_sequences == 0  # the bank is built at stage 2
    obs = pre(observation(point_dataset, batch_size=2))
    with caplog.at_level(logging.WARNING, logger="lerobot_hdflow.modeling_hdflow"):
        for _ in range(policy.config.subgoal_interval + 1):  # two replanning steps
            action = policy.select_action(obs)
            assert action.shape == (2, ACTION_DIM) and torch.isfinite(action).all()
        policy.reset()  # a new episode warns no more
        policy.select_action(obs)
    assert sum(WARNING in r.getMessage() for r in caplog.records) == 1


def test_goal_observation_is_used_before_stage_two(dataset_factory):
    data = dataset_factory("goal_keys_untrained", with_goal_keys=True)
    policy, pre, _, _ = make_tiny(data)
    policy.eval()  # deterministic latents
    obs = pre(observation(data))
    goal = {target: obs[key] for key, target in policy.config.goal_features.items()}
    with torch.no_grad():
        assert torch.equal(policy._goal_latent(obs, 1), policy.world_model.encode_goal(goal))


# --------------------------------------------------------------------------- through lerobot-train

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false",
       "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
# franka one_leg `state` observations: agent_pos 14, environment_state 2 parts x 7.
FRANKA_STATE_DIM, FRANKA_ENV_DIM = 21, 14


def write_franka_state_dataset(root: Path, episodes: int = 4, length: int = 12) -> str:
    """Random-walk episodes with the features of `--env.type=franka_assembly --env.obs_type=state`, half of
    them flagged successful: enough for stage 1 to train and for the env eval to feed the same features."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (FRANKA_STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (FRANKA_ENV_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "episode_success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    repo_id = f"local/{root.name}"
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(episodes):
        state = rng.standard_normal(FRANKA_STATE_DIM + FRANKA_ENV_DIM).astype(np.float32)
        for _ in range(length):
            action = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            state = state + 0.1 * rng.standard_normal(state.shape).astype(np.float32)
            ds.add_frame({"observation.state": state[:FRANKA_STATE_DIM].copy(),
                          "observation.environment_state": state[FRANKA_STATE_DIM:].copy(), "action": action,
                          "episode_success": np.array([episode % 2 == 0]), "task": "assemble one_leg"})
        ds.save_episode()
    ds.finalize()
    return repo_id


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_env_eval_during_stage_one_does_not_stop_training(tmp_path):
    root = tmp_path / "franka_state_tiny"
    repo_id = write_franka_state_dataset(root)
    out = tmp_path / "train"
    cmd = [LEROBOT_TRAIN, "--policy.type=hdflow", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
           f"--output_dir={out}", "--policy.device=cpu", "--policy.push_to_hub=false", "--num_workers=0",
           "--wandb.enable=false", "--batch_size=4", "--steps=4", "--log_freq=2", "--save_freq=4",
           "--policy.world_model_steps=10", "--env.type=franka_assembly", "--env.task=one_leg",
           "--env.obs_type=state", "--env.episode_length=5", "--env_eval_freq=2", "--eval.n_episodes=1",
           "--eval.batch_size=1", *tiny_policy_flags()]
    result = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=280)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    # Both evals fall in stage 1 (world_model_steps=10), and training goes on after the first one.
    assert "Eval policy at step 2" in output and "Eval policy at step 4" in output, output[-3000:]
    assert re.search(r"step:4 .*stage:1\.0", output), output[-3000:]
    assert output.count(WARNING) == 1, output[-3000:]
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
