"""The scripted round_table expert (sim_envs.experts.round_table) in the round_table task.

One successful low-randomness episode (~600 control steps) is run once per module and shared by
the phase, success and hold-after-release tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_envs.env import FrankaAssemblyEnv
from sim_envs.experts import make_expert

# The expert state in which each phase (in order) is expected to be completed.
PHASE_STATES = (
    {"px_push", "py_push", "pc_push", "px_retreat", "py_retreat", "pc_retreat"},
    {"leg_lift"},
    {"leg_insert"},
    {"leg_screw_turn"},
    {"base_lift"},
    {"base_insert"},
    {"base_screw_turn"},
    {"base_release"},
)


def run_episode(env, expert, seed):
    """Run until the episode ends; returns (final info, [(step, expert state, phases_completed)])."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    trace = []
    for k in range(env._max_episode_steps):
        state = expert.state
        action = expert.act(obs)
        assert action.shape == (8,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        obs, _, terminated, truncated, info = env.step(action)
        trace.append((k, state, info["phases_completed"]))
        if terminated or truncated:
            break
    return info, trace


@pytest.fixture(scope="module")
def solved_low():
    env = FrankaAssemblyEnv(task="round_table", randomness="low", render_mode=None)
    expert = make_expert(env, seed=0)
    info, trace = run_episode(env, expert, seed=0)
    return env, expert, info, trace


def test_phases_are_detected_in_order_while_the_expert_runs(solved_low):
    _, _, info, trace = solved_low
    assert info["phases_completed"] == 8
    phases = [p for _, _, p in trace]
    assert all(b - a in (0, 1) for a, b in zip(phases, phases[1:]))  # one phase at a time, never back
    for phase, states in enumerate(PHASE_STATES):
        step, state, _ = next(t for t in trace if t[2] > phase)
        assert state in states, f"phase {phase} completed at step {step} in expert state {state!r}"


def test_expert_solves_low(solved_low):
    env, _, info, trace = solved_low
    assert info["is_success"] and all(info["assembled_parts"].values())
    assert not info["physics_failure"]
    assert len(trace) < env._max_episode_steps
    task = env.assembly
    for thread in task.threads:
        assert thread.engaged and thread.descent > thread.travel - 0.001


@pytest.mark.parametrize("level,seed", [("med", 1), ("high", 2)])
def test_expert_solves_med_and_high(level, seed):
    env = FrankaAssemblyEnv(task="round_table", randomness=level, render_mode=None)
    info, _ = run_episode(env, make_expert(env, seed=seed), seed=seed)
    assert info["is_success"], info


def test_assembly_holds_after_release(solved_low):
    """After the release the base stays screwed onto the leg and the leg into the tabletop, also when pulled."""
    env, expert, info, _ = solved_low
    assert info["is_success"]
    task = env.assembly
    obs = None
    for _ in range(20):  # the expert retreats upwards, away from the table
        obs, _, _, _, info = env.step(expert.act(obs))
    assert expert.state == "base_retreat" and all(info["assembled_parts"].values()) and task.released()
    # Pull the base up with three times its weight for a second: the threads hold and it springs back.
    env.data.xfrc_applied[task.base_body, 2] = 5.0
    for _ in range(10):
        obs, _, _, _, info = env.step(expert.act(obs))
    assert all(t.engaged and t.descent > t.travel - 0.002 for t in task.threads)
    env.data.xfrc_applied[task.base_body, 2] = 0.0
    for _ in range(10):
        obs, _, _, _, info = env.step(expert.act(obs))
    assert all(info["assembled_parts"].values())


def _expert_where(env, failure_mode, attribute, value):
    """An expert whose fault draw (from its seed) set `attribute` to `value`, e.g. the part it hits."""
    for seed in range(50):
        expert = make_expert(env, failure_mode=failure_mode, seed=seed)
        expert.reset()
        if getattr(expert, attribute) == value:
            return make_expert(env, failure_mode=failure_mode, seed=seed)
    raise AssertionError(f"no seed below 50 gives {failure_mode} {attribute}={value!r}")


@pytest.mark.parametrize(
    "failure_mode,attribute,value,unassembled",
    [
        ("noise_burst", "noise_state", "base_carry", "round_table_base"),
        ("missed_grasp", "faulty_part", "base", "round_table_base"),
        ("dropped_grasp", "faulty_part", "leg", "round_table_leg"),
        ("misalignment", "faulty_part", "base", "round_table_base"),
        ("early_stop", "stop_at", "base_screw_turn", "round_table_base"),
        ("skip_phase", "skip", "push", "round_table_top"),
    ],
)
def test_failure_modes_really_fail(failure_mode, attribute, value, unassembled):
    """Each fault leaves its part unassembled; the expert has finished, so more time would not help."""
    env = FrankaAssemblyEnv(task="round_table", randomness="low", render_mode=None, max_episode_steps=650)
    info, trace = run_episode(env, _expert_where(env, failure_mode, attribute, value), seed=0)
    assert not info["is_success"] and not info["physics_failure"]
    assert not info["assembled_parts"][unassembled]
    assert trace[-1][1] in ("base_retreat", "stopped")
