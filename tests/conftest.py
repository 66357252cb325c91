"""Shared fixtures: tiny synthetic LeRobotDatasets with successful and failed episodes.

The task is a 2-D point that must reach a goal at (0.8, 0.8). A successful episode's actions steer it to
the goal; a failed episode steers towards it for a while, then stalls (or drifts away). Actions are
8-D: the first two dimensions are the commanded velocity, the other six are small noise, so that the
action space has the franka env's width. Every frame carries ``episode_success`` (bool, shape (1,)),
constant over the episode. Written with ``LeRobotDataset.create`` into pytest's temporary directory,
so nothing touches the network.
"""

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# The suite runs with 2 pytest workers on 2 cores: one intra-op thread each avoids oversubscription.
torch.set_num_threads(1)
# ... and the CLI subprocesses the tests start inherit the same limit.
os.environ.setdefault("OMP_NUM_THREADS", "1")

GOAL = np.array([0.8, 0.8], dtype=np.float32)
ACTION_DIM = 8
IMAGE_SIZE = 32
TASK = "move the point to the goal"


@dataclass(frozen=True)
class TinyDataset:
    repo_id: str
    root: Path
    num_episodes: int
    num_failed: int
    episode_length: int


def _render(pos: np.ndarray) -> np.ndarray:
    """A 32x32 RGB frame: a bright blob at the point, a dim one at the goal."""
    img = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    for p, channel, value in ((pos, 0, 255), (GOAL, 1, 160)):
        c = np.clip(((p + 1) / 2 * (IMAGE_SIZE - 1)).round().astype(int), 0, IMAGE_SIZE - 1)
        img[max(c[1] - 1, 0) : c[1] + 2, max(c[0] - 1, 0) : c[0] + 2, channel] = value
    return img


def write_point_dataset(
    root: Path,
    *,
    num_success: int = 6,
    num_failed: int = 4,
    episode_length: int | list[int] = 24,
    with_image: bool = False,
    video: bool = False,
    with_success_key: bool = True,
    with_goal_keys: bool = False,
    nan_state_at: int | None = None,
    tasks: list[str] | None = None,
    seed: int = 0,
) -> TinyDataset:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "vx", "vy"]},
        "observation.environment_state": {"dtype": "float32", "shape": (2,), "names": ["gx", "gy"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]},
    }
    if with_goal_keys:  # a goal observation per frame: the state of the point resting at the goal
        features["observation.goal.state"] = {"dtype": "float32", "shape": (4,), "names": ["x", "y", "vx", "vy"]}
        features["observation.goal.environment_state"] = {"dtype": "float32", "shape": (2,), "names": ["gx", "gy"]}
    if with_success_key:
        features["episode_success"] = {"dtype": "bool", "shape": (1,), "names": None}
    if with_image:
        features["observation.images.front"] = {
            "dtype": "video" if video else "image",
            "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
            "names": ["height", "width", "channels"],
        }
    repo_id = f"local/{root.name}"
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=video)
    rng = np.random.default_rng(seed)
    num_episodes = num_success + num_failed
    lengths = [episode_length] * num_episodes if isinstance(episode_length, int) else list(episode_length)
    tasks = tasks or [TASK] * num_episodes  # one task string per episode
    for episode, length, task in zip(range(num_episodes), lengths, tasks, strict=True):
        success = episode < num_success
        pos = rng.uniform(-0.9, -0.3, size=2).astype(np.float32)
        vel = np.zeros(2, dtype=np.float32)
        stall_at = int(rng.integers(length // 4, length // 2 + 1))
        for t in range(length):
            to_goal = GOAL - pos
            command = np.clip(to_goal * 0.35, -0.2, 0.2)
            if not success and t >= stall_at:
                command = -0.05 * np.sign(to_goal)  # failures stall, then drift away from the goal
            action = np.concatenate([command / 0.2, 0.1 * rng.standard_normal(ACTION_DIM - 2)]).astype(np.float32)
            state = np.concatenate([pos, vel]).astype(np.float32)
            if nan_state_at == t and episode == 0:
                state[1] = np.nan
            frame = {
                "observation.state": state,
                "observation.environment_state": GOAL.copy(),
                "action": action,
                "task": task,
            }
            if with_goal_keys:
                frame["observation.goal.state"] = np.array([*GOAL, 0.0, 0.0], dtype=np.float32)
                frame["observation.goal.environment_state"] = GOAL.copy()
            if with_success_key:
                frame["episode_success"] = np.array([success], dtype=bool)
            if with_image:
                frame["observation.images.front"] = _render(pos)
            ds.add_frame(frame)
            vel = command.astype(np.float32)
            pos = (pos + vel).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return TinyDataset(repo_id, root, num_episodes, num_failed, max(lengths))


@pytest.fixture(scope="session")
def point_dataset(tmp_path_factory) -> TinyDataset:
    """State-only dataset: 6 successful and 4 failed episodes of 24 frames."""
    return write_point_dataset(tmp_path_factory.mktemp("data") / "point_state")


@pytest.fixture(scope="session")
def point_image_dataset(tmp_path_factory) -> TinyDataset:
    """Like `point_dataset`, plus a 32x32 RGB camera `observation.images.front`."""
    return write_point_dataset(tmp_path_factory.mktemp("data") / "point_image", with_image=True)


@pytest.fixture(scope="session")
def dataset_factory(tmp_path_factory):
    """Writes a dataset variant (e.g. without success flags, without failures) on demand."""

    def make(name: str, **kwargs) -> TinyDataset:
        return write_point_dataset(tmp_path_factory.mktemp("data") / name, **kwargs)

    return make


# Small sizes that keep HDFlow fast on a CPU while exercising every component.
TINY_POLICY_KWARGS = {
    "device": "cpu",
    "subgoal_interval": 4,
    "num_subgoals": 5,
    "vision_backbone": "cnn",
    "stoch_num_vars": 4,
    "stoch_num_classes": 4,
    "deter_dim": 32,
    "wm_hidden_dim": 32,
    "embed_dim": 16,
    "cnn_channels": 8,
    "cnn_image_size": 32,
    "decoder_image_size": 32,
    "sequence_length": 8,
    "planner_num_layers": 1,
    "planner_num_heads": 2,
    "planner_hidden_dim": 32,
    "ebm_num_layers": 1,
    "ebm_num_heads": 2,
    "ebm_hidden_dim": 32,
    "idm_hidden_dim": 32,
    "num_train_timesteps": 100,
    "num_inference_steps": 10,
    "manifold_k": 4,
    "ode_solver": "euler",
    "ode_steps": 4,
}


def tiny_policy_flags(**overrides) -> list[str]:
    """TINY_POLICY_KWARGS (plus overrides) as lerobot-train --policy.* flags."""
    kwargs = {**TINY_POLICY_KWARGS, **overrides}
    return [f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in kwargs.items()]
