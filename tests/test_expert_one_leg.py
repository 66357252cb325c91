"""The scripted one_leg expert: phases are detected in order, it succeeds, and failure modes fail."""

import numpy as np
import pytest

from sim_envs.env import FrankaAssemblyEnv
from sim_envs.experts import FAILURE_MODES, make_expert


def rollout(env, expert, seed):
    obs, info = env.reset(seed=seed)
    expert.reset()
    phases, rewards = [info["phases_completed"]], []
    for _ in range(env._max_episode_steps):
        action = expert.act(obs)
        assert action.shape == (8,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        obs, reward, terminated, truncated, info = env.step(action)
        phases.append(info["phases_completed"])
        rewards.append(reward)
        if terminated or truncated:
            break
    return info, phases, rewards, terminated


def test_failure_modes_are_published():
    assert FAILURE_MODES == ("noise_burst", "missed_grasp", "dropped_grasp", "misalignment", "early_stop", "skip_phase")
    with pytest.raises(ValueError, match="missed_grasp"):
        make_expert(FrankaAssemblyEnv(), failure_mode="sneeze")


def test_expert_detects_every_phase_in_order_and_succeeds():
    env = FrankaAssemblyEnv(randomness="low")
    info, phases, rewards, terminated = rollout(env, make_expert(env, seed=0), seed=0)
    assert info["is_success"] and not info["physics_failure"]
    # lerobot-eval ends the episode on success and sums the rewards: one per phase as it completes.
    assert terminated and len(rewards) < env._max_episode_steps
    assert rewards == list(np.diff(phases).astype(float)) and sum(rewards) == info["phases_completed"] == 5
    assert info["assembled_parts"] == {"square_table_top": True, "square_table_leg": True}
    assert np.all(np.diff(phases) >= 0)
    assert set(range(6)) <= set(phases)  # 0, 1, ..., 5 each seen: every phase was detected on its own
    thread = env.assembly.engaged_thread
    assert thread is not None and thread.descent > 0.8 * thread.travel


@pytest.mark.parametrize("level, seed", [("med", 1), ("high", 0)])
def test_expert_succeeds_at_harder_randomisation(level, seed):
    env = FrankaAssemblyEnv(randomness=level)
    info, *_ = rollout(env, make_expert(env, seed=seed), seed=seed)
    assert info["is_success"], info


@pytest.mark.parametrize(
    ("mode", "phases_reached"),
    [("missed_grasp", 1), ("dropped_grasp", 2), ("misalignment", 2), ("early_stop", 3), ("skip_phase", 3)],
)
def test_failure_modes_really_fail(mode, phases_reached):
    env = FrankaAssemblyEnv(randomness="low", max_episode_steps=320)
    expert = make_expert(env, failure_mode=mode, seed=3)
    info, _, rewards, _ = rollout(env, expert, seed=0)
    assert not info["is_success"]
    assert not info["physics_failure"]  # a task failure, not a simulator one
    # The fault stops the assembly where it strikes, and the expert has finished: more time would not help.
    assert info["phases_completed"] == sum(rewards) == phases_reached
    assert not info["assembled_parts"]["square_table_leg"]
    assert expert.state in ("leg_retreat", "stopped")
