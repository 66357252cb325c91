"""The lamp task (sim_envs.tasks.lamp) and its scripted expert (sim_envs.experts.lamp).

Episodes are expensive (~370 control steps each), so one successful low-randomness episode is run
once per module and shared by the phase, success and thread tests.
"""

from __future__ import annotations

import numpy as np
import pytest
from assembly_helpers import (
    assert_layout_is_seeded,
    assert_parts_near_nominal,
    assert_phases_in_order,
    expert_where,
    run_episode,
    solve,
)

from sim_envs.env import FrankaAssemblyEnv
from sim_envs.experts import make_expert
from sim_envs.tasks.lamp import (
    BASE_NOMINAL,
    BULB_NOMINAL,
    HOOD_NOMINAL,
    LampTask,
)

# The expert state in which each phase (in order) is expected to be completed.
PHASE_STATES = (
    {"px_push", "py_push", "px_retreat", "py_retreat"},
    {"bulb_lift"},
    {"bulb_insert"},
    {"screw_turn"},
    {"hood_lift"},
    {"hood_lower", "hood_release"},
    {"hood_release"},
)


@pytest.fixture(scope="module")
def solved_low():
    return solve("lamp")


def test_lamp_registered_with_its_contract():
    env = FrankaAssemblyEnv(task="lamp", render_mode=None)
    obs, info = env.reset(seed=0)
    assert env.task == "lamp" and "bulb" in env.task_description
    assert env._max_episode_steps == 1100
    assert info["num_phases"] == 7 and info["phases_completed"] == 0
    assert set(info["assembled_parts"]) == {"lamp_base", "lamp_bulb", "lamp_hood"}
    assert obs["environment_state"].shape == (21,)


def test_layout_is_seeded_and_follows_the_randomness_level():
    assert_layout_is_seeded("lamp")
    assert_parts_near_nominal("lamp", np.stack([BASE_NOMINAL, BULB_NOMINAL, HOOD_NOMINAL]))
    task = LampTask()
    for seed in range(20):
        base, bulb, hood = task.sample_layout(np.random.default_rng(seed), "high")
        assert 0.38 <= base[0] <= 0.52 and 0.02 <= base[1] <= 0.14
        assert all(p[1] < -0.14 or p[1] > 0.30 for p in (bulb, hood))  # outside the push corridor
        assert np.linalg.norm(bulb - hood) > 0.17


def test_phases_are_detected_in_order_while_the_expert_runs(solved_low):
    _, _, info, trace = solved_low
    assert_phases_in_order(info, trace, PHASE_STATES)


def test_expert_solves_low(solved_low):
    _, _, info, trace = solved_low
    assert info["is_success"] and all(info["assembled_parts"].values())
    assert not info["physics_failure"]
    assert len(trace) < 1100


@pytest.mark.parametrize("level,seed", [("med", 1), ("high", 2)])
def test_expert_solves_med_and_high(level, seed):
    env = FrankaAssemblyEnv(task="lamp", randomness=level, render_mode=None)
    info, _ = run_episode(env, make_expert(env, seed=seed), seed=seed)
    assert info["is_success"], info


def test_assembly_holds_after_release(solved_low):
    """After the release the bulb stays screwed in and the hood on the base, also when the bulb is tugged."""
    env, expert, info, _ = solved_low
    assert info["is_success"]
    task = env.assembly
    obs = None
    for _ in range(20):  # the expert retreats upwards, away from the lamp
        obs, _, _, _, info = env.step(expert.act(obs))
    assert expert.state == "hood_retreat" and all(info["assembled_parts"].values())
    assert task.thread.engaged and task.released()
    # Tug the bulb up with its own weight for a second: the thread holds it and it springs back.
    env.data.xfrc_applied[task.bulb_body, 2] = 0.5
    for _ in range(10):
        obs, _, _, _, info = env.step(expert.act(obs))
    assert task.thread.engaged and task.thread.descent > task.thread.travel - 0.002
    env.data.xfrc_applied[task.bulb_body, 2] = 0.0
    for _ in range(10):
        obs, _, _, _, info = env.step(expert.act(obs))
    assert all(info["assembled_parts"].values())


@pytest.mark.parametrize(
    "failure_mode,attribute,value,steps,phases_reached",
    [("dropped_grasp", "faulty_part", "bulb", 600, 2), ("early_stop", "stop_at", "bulb_lift", 300, 1)],
)
def test_failure_modes_really_fail(failure_mode, attribute, value, steps, phases_reached):
    """A dropped bulb, or a demonstrator who stops holding it, never gets the bulb into the socket."""
    env = FrankaAssemblyEnv(task="lamp", randomness="low", render_mode=None, max_episode_steps=steps)
    info, trace = run_episode(env, expert_where(env, failure_mode, attribute, value), seed=0)
    assert not info["is_success"] and not info["physics_failure"]
    assert info["phases_completed"] == phases_reached  # base pushed (and bulb lifted), never inserted
    assert not env.assembly.thread.engaged and not info["assembled_parts"]["lamp_bulb"]
    assert trace[-1][1] in ("hood_retreat", "stopped")  # the expert had finished: more time would not help
