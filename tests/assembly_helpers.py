"""What the assembly-task tests share: expert episodes, phase traces, seeded fault draws and layouts."""

from __future__ import annotations

import itertools

import numpy as np

from sim_envs.env import FrankaAssemblyEnv
from sim_envs.experts import make_expert


def run_episode(env, expert, seed, steps=None):
    """Run until the episode ends (or `steps` steps); returns (final info, [(step, expert state, phases_completed)]).

    Every action must be a float32 8-vector within [-1, 1], as the env's action space says.
    """
    obs, info = env.reset(seed=seed)
    expert.reset()
    trace = []
    for k in range(steps or env._max_episode_steps):
        state = expert.state
        action = expert.act(obs)
        assert action.shape == (8,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        obs, _, terminated, truncated, info = env.step(action)
        trace.append((k, state, info["phases_completed"]))
        if terminated or truncated:
            break
    return info, trace


def solve(task: str, level: str = "low", seed: int = 0):
    """One plain-expert episode: (env, expert, final info, trace)."""
    env = FrankaAssemblyEnv(task=task, randomness=level, render_mode=None)
    expert = make_expert(env, seed=seed)
    info, trace = run_episode(env, expert, seed=seed)
    return env, expert, info, trace


def assert_phases_in_order(info, trace, phase_states) -> None:
    """Every phase was completed, one at a time, never undone, each in one of its expected expert states."""
    assert info["phases_completed"] == len(phase_states)
    phases = [p for _, _, p in trace]
    assert all(b - a in (0, 1) for a, b in itertools.pairwise(phases))
    for phase, states in enumerate(phase_states):
        step, state, _ = next(t for t in trace if t[2] > phase)
        assert state in states, f"phase {phase} completed at step {step} in expert state {state!r}"


def expert_where(env, failure_mode, attribute, value):
    """An expert whose fault draw (from its seed) set `attribute` to `value`, e.g. the part it hits."""
    for seed in range(50):
        expert = make_expert(env, failure_mode=failure_mode, seed=seed)
        expert.reset()
        if getattr(expert, attribute) == value:
            return make_expert(env, failure_mode=failure_mode, seed=seed)
    raise AssertionError(f"no seed below 50 gives {failure_mode} {attribute}={value!r}")


def part_xy(task: str, level: str, seed: int) -> np.ndarray:
    """(n_parts, 2) positions of the parts after a seeded reset."""
    env = FrankaAssemblyEnv(task=task, randomness=level, render_mode=None)
    env.reset(seed=seed)
    return env.assembly.part_poses()[:, :2].copy()


def assert_layout_is_seeded(task: str) -> None:
    assert np.array_equal(part_xy(task, "med", 3), part_xy(task, "med", 3))
    assert not np.allclose(part_xy(task, "med", 3), part_xy(task, "med", 4))


def assert_parts_near_nominal(task: str, nominal: np.ndarray) -> None:
    """low: every part within 1.5 cm of its nominal spot; med: within 5 cm (a few seeds each)."""
    for seed in range(3):
        assert np.all(np.abs(part_xy(task, "low", seed) - nominal) < 0.0155)
        assert np.all(np.abs(part_xy(task, "med", seed) - nominal) < 0.0505)
