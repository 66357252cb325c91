"""The scripted round_table expert (sim_envs.experts.round_table) in the round_table task.

One successful low-randomness episode (~600 control steps) is run once per module and shared by
the phase, success and hold-after-release tests.
"""

from __future__ import annotations

import pytest
from assembly_helpers import assert_phases_in_order, expert_where, run_episode, solve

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


@pytest.fixture(scope="module")
def solved_low():
    return solve("round_table")


def test_phases_are_detected_in_order_while_the_expert_runs(solved_low):
    _, _, info, trace = solved_low
    assert_phases_in_order(info, trace, PHASE_STATES)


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
    info, trace = run_episode(env, expert_where(env, failure_mode, attribute, value), seed=0)
    assert not info["is_success"] and not info["physics_failure"]
    assert not info["assembled_parts"][unassembled]
    assert trace[-1][1] in ("base_retreat", "stopped")
