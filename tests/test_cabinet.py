"""The cabinet task (sim_envs.tasks.cabinet) and its scripted expert (sim_envs.experts.cabinet).

A full episode is ~600 control steps, so one successful low-randomness episode is run once per module
and shared by the phase, success and hold-after-release tests. The rail and flip mechanics are also
tested on their own, from set-up states, so a failure points at the mechanism rather than the expert.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from assembly_helpers import (
    assert_layout_is_seeded,
    assert_phases_in_order,
    expert_where,
    run_episode,
    solve,
)
from gymnasium.utils.env_checker import check_env

import sim_envs  # noqa: F401  (registers the gym ids)
from sim_envs.env import VALID_TASKS, FrankaAssemblyEnv
from sim_envs.experts import make_expert
from sim_envs.tasks.cabinet import (
    BODY_HALF,
    BODY_NOMINAL,
    CORNER_LYING,
    CORNER_UPRIGHT,
    DOOR_HALF,
    DOOR_STAND_NOMINAL,
    ENTRANCE,
    LYING,
    TOP_HALF,
    TOP_STAND_NOMINAL,
    TOP_TO_PEG_END,
    UPRIGHT,
    CabinetTask,
)

# The expert state in which each phase (in order) is expected to be completed.
PHASE_STATES = (
    {"py_push", "py_retreat", "px_push", "px_retreat"},
    {"left_lift"},
    {"left_insert"},
    {"left_door_slide", "left_door_let_go", "left_door_press"},
    {"right_lift"},
    {"right_insert"},
    {"right_door_slide", "right_door_let_go", "right_door_press"},
    {"flip_tip", "flip_retreat"},
    {"top_lift"},
    {"top_insert"},
    {"screw_close", "screw_turn"},
)


@pytest.fixture(scope="module")
def solved_low():
    return solve("cabinet")


def test_cabinet_registered_with_its_contract():
    assert "cabinet" in VALID_TASKS
    env = gym.make("sim_envs/Cabinet-v0", randomness="low", obs_type="state", render_mode=None)
    obs, info = env.reset(seed=0)
    base = env.unwrapped
    assert base.task == "cabinet" and "door" in base.task_description
    assert base._max_episode_steps == 1500
    assert info["num_phases"] == 11 and info["phases_completed"] == 0
    assert set(info["assembled_parts"]) == set(CabinetTask.part_names)
    assert obs["environment_state"].shape == (28,) and obs["agent_pos"].shape == (21,)
    env.close()


def test_gymnasium_env_checker_passes():
    env = FrankaAssemblyEnv(task="cabinet", obs_type="pixels_state", image_size=32, use_depth=True)
    check_env(env, skip_render_check=False)
    env.close()


def test_layout_is_seeded_and_follows_the_randomness_level():
    assert_layout_is_seeded("cabinet")
    task = CabinetTask()
    nominal = {"cabinet_body": BODY_NOMINAL, **DOOR_STAND_NOMINAL, "cabinet_top": TOP_STAND_NOMINAL}
    for level, spread, yaw in (("low", 0.015, 0.0), ("med", 0.05, np.pi / 4)):
        for seed in range(5):
            for name, (xy, heading) in task.sample_layout(np.random.default_rng(seed), level).items():
                assert np.all(np.abs(xy - nominal[name]) <= spread) and abs(heading) <= yaw
    for seed in range(20):
        stands = list(task.sample_layout(np.random.default_rng(seed), "high").items())[1:]
        assert all(p[1] < -0.20 or p[1] > 0.35 for _, (p, _) in stands)  # outside the body's push corridor
        assert all(np.linalg.norm(a[1][0] - b[1][0]) > 0.17 for i, a in enumerate(stands) for b in stands[i + 1 :])


# ----- mechanics on their own ---------------------------------------------------------------------
def _lying_body_in_corner():
    env = FrankaAssemblyEnv(task="cabinet", randomness="low", render_mode=None)
    env.reset(seed=0)
    task = env.assembly
    task._place(0, CORNER_LYING + [0.0, 0.0, 1e-4], LYING)
    mujoco.mj_forward(env.model, env.data)
    return env, task


def _door_at_entrance(env, task, door, offset=(0.0, 0.0, 0.0)):
    """Put `door` with its leading edge just inside the rail entrance (plus an offset, body frame)."""
    rot, pos = task.body_rot(), env.data.xpos[task.body_body]
    centre = ENTRANCE + np.asarray(offset) + np.array([0.0, 0.001 - DOOR_HALF[1], 0.0])
    task._place(task.part_names.index(door), pos + rot @ centre, rot)
    mujoco.mj_forward(env.model, env.data)
    task.update()


IDLE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0])


def test_rails_engage_at_the_entrance_slide_home_and_latch():
    env, task = _lying_body_in_corner()
    for door in task.door_names:
        _door_at_entrance(env, task, door)
        rail = task.rails[door]
        assert rail.engaged and not rail.latched
        for _ in range(15):  # released in the vertical rail, the door slides home under its weight
            env.step(IDLE)
        assert rail.latched and task.door_home(door), rail.part_in_rail_frame()
    # Once latched, a door cannot be pulled back out of its rail.
    left = task.door_bodies["cabinet_door_left"]
    env.data.xfrc_applied[left, 2] = 2.0  # five times its weight, upwards, out of the entrance
    for _ in range(10):
        env.step(IDLE)
    assert task.door_home("cabinet_door_left")


def test_a_door_off_the_entrance_does_not_engage():
    env, task = _lying_body_in_corner()
    _door_at_entrance(env, task, "cabinet_door_left", offset=(0.0, 0.0, 0.015))  # 15 mm along the track's height
    for _ in range(10):
        env.step(IDLE)
    assert not task.rails["cabinet_door_left"].engaged and not task.door_home("cabinet_door_left")


def test_flip_tips_the_body_upright_with_its_doors_held():
    """The expert's flip alone, from the lying body in the corner with both doors home."""
    env, task = _lying_body_in_corner()
    for door in task.door_names:  # the left door first: it slides to the far end
        _door_at_entrance(env, task, door)
        for _ in range(15):
            env.step(IDLE)
    assert all(task.door_home(d) for d in task.door_names) and task.body_rot()[2, 2] < 0.1
    expert = make_expert(env, seed=0)
    expert.reset()
    expert.go("flip_above")
    obs = None
    for _ in range(120):
        obs, *_ = env.step(expert.act(obs))
        if expert.state == "ux_above":
            break
    assert expert.state == "ux_above"
    rot = task.body_rot()
    assert rot[:, 2] @ UPRIGHT[:, 2] > 0.99 and rot[:, 1] @ UPRIGHT[:, 1] > 0.99  # tipped 90 deg about its edge
    assert abs(env.data.xpos[task.body_body][2] - BODY_HALF[2]) < 0.003  # resting on its bottom face
    assert all(task.door_home(d) for d in task.door_names)


def test_top_thread_couples_rotation_to_descent():
    env = FrankaAssemblyEnv(task="cabinet", randomness="low", render_mode=None)
    env.reset(seed=0)
    task, m, d = env.assembly, env.model, env.data
    task._place(0, CORNER_UPRIGHT + [0.0, 0.0, 1e-4], UPRIGHT)
    mujoco.mj_forward(m, d)
    floor = d.xpos[task.body_body] + task.body_rot() @ [0.0, 0.0, BODY_HALF[2] - task.thread.floor_depth]
    task._place(3, floor + [0.0, 0.0, TOP_TO_PEG_END + 0.0003], task.body_rot())
    mujoco.mj_forward(m, d)
    task.update()
    assert task.thread.engaged
    hinge = m.jnt_qposadr[m.joint(f"{task.thread.name}_hinge").id]
    d.qpos[hinge] = -np.pi  # half a turn clockwise, the slide not following: the helix must restore it
    for _ in range(200):
        mujoco.mj_step(m, d)
    assert d.qpos[task.thread.slide_qpos] == pytest.approx(task.thread.pitch / (2 * np.pi) * d.qpos[hinge], abs=1e-3)
    assert task.thread.descent > 0.003


# ----- the expert ---------------------------------------------------------------------------------
def test_phases_are_detected_in_order_while_the_expert_runs(solved_low):
    _, _, info, trace = solved_low
    assert_phases_in_order(info, trace, PHASE_STATES)


def test_expert_solves_low(solved_low):
    _, _, info, trace = solved_low
    assert info["is_success"] and all(info["assembled_parts"].values())
    assert not info["physics_failure"] and len(trace) < 1500


def test_assembly_holds_after_release(solved_low):
    """Released, the top stays screwed on and the doors in their rails, also when the top is tugged."""
    env, _, info, _ = solved_low
    task = env.assembly
    assert info["is_success"]
    for k in range(20):  # open and retreat upwards
        lift = np.array([0.0, 0.0, 1.0 if k >= 4 else 0.0, 1.0, 0.0, 0.0, 0.0, -1.0])
        _, _, _, _, info = env.step(lift)
    assert all(info["assembled_parts"].values())
    assert task.hand_clear(task.part_geoms["cabinet_top"], min_width=2 * TOP_HALF[0] + 0.005)
    env.data.xfrc_applied[task.top_body, 2] = 0.5  # its own weight, upwards, for a second
    for _ in range(10):
        _, _, _, _, info = env.step(IDLE)
    assert task.thread.engaged and task.thread.descent > task.thread.travel - 0.002
    env.data.xfrc_applied[task.top_body, 2] = 0.0
    for _ in range(10):
        _, _, _, _, info = env.step(IDLE)
    assert all(info["assembled_parts"].values())


@pytest.mark.parametrize("level,seed", [("med", 1), ("high", 2)])
def test_expert_solves_med_and_high(level, seed):
    env = FrankaAssemblyEnv(task="cabinet", randomness=level, render_mode=None)
    info, _ = run_episode(env, make_expert(env, seed=seed), seed=seed)
    assert info["is_success"], info


@pytest.mark.parametrize(
    "failure_mode,attribute,value,steps,phases_reached",
    [
        ("missed_grasp", "faulty_part", "left", 300, 1),
        ("misalignment", "faulty_part", "right", 450, 5),
        ("dropped_grasp", "faulty_part", "top", 700, 9),
        ("early_stop", "stop_at", "flip_tip", 500, 7),
    ],
)
def test_failure_modes_really_fail(failure_mode, attribute, value, steps, phases_reached):
    """A missed door, a door lowered beside the entrance, a dropped top, a demonstrator who stops
    before tipping the body: none of them gets past the phase the fault hits (the part is grasped,
    never inserted)."""
    env = FrankaAssemblyEnv(task="cabinet", randomness="low", render_mode=None, max_episode_steps=steps)
    info, _ = run_episode(env, expert_where(env, failure_mode, attribute, value), seed=0)
    assert not info["is_success"] and not info["physics_failure"]
    assert info["phases_completed"] == phases_reached
