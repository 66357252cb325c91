"""The round_table task (sim_envs.tasks.round_table): contract, layouts and the two threads' mechanics.

The thread tests drive the parts with external forces (no robot), so they check the mechanism alone:
a part set down on its thread engages, turns in along the helix under a torque, and once seated stays
seated when let go and when pulled.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from assembly_helpers import assert_layout_is_seeded, assert_parts_near_nominal
from gymnasium.utils.env_checker import check_env

import sim_envs  # noqa: F401  (registers the gymnasium ids)
from sim_envs.env import VALID_TASKS, FrankaAssemblyEnv
from sim_envs.tasks.round_table import (
    ASSEMBLED_TOP_XY,
    BASE_NOMINAL,
    LEG_HALF_LENGTH,
    LEG_NOMINAL,
    PUSH_CORRIDOR_Y,
    STUD_HEIGHT,
    TABLETOP_NOMINAL,
    TOP_HALF_THICKNESS,
    RoundTableTask,
)


def test_round_table_registered_with_its_contract():
    assert "round_table" in VALID_TASKS
    env = gym.make("sim_envs/RoundTable-v0", randomness="med", obs_type="state")
    obs, info = env.reset(seed=0)
    raw = env.unwrapped
    assert raw.task == "round_table" and "round tabletop" in raw.task_description
    assert raw._max_episode_steps == 1500
    assert info["num_phases"] == 8 and info["phases_completed"] == 0 and not info["is_success"]
    assert set(info["assembled_parts"]) == {"round_table_top", "round_table_leg", "round_table_base"}
    assert obs["environment_state"].shape == (21,) and obs["agent_pos"].shape == (21,)
    env.close()


def test_gymnasium_env_checker_passes():
    env = FrankaAssemblyEnv(task="round_table", randomness="high", render_mode=None)
    check_env(env, skip_render_check=True)


def test_pixel_observations_and_render():
    env = FrankaAssemblyEnv(task="round_table", obs_type="pixels_state", image_size=64)
    obs, _ = env.reset(seed=1)
    assert obs["pixels"]["front"].shape == (64, 64, 3) and obs["pixels"]["wrist"].dtype == np.uint8
    assert obs["environment_state"].shape == (21,)
    assert env.render().shape == (64, 64, 3)
    env.close()


def test_layout_is_seeded_and_follows_the_randomness_level():
    assert_layout_is_seeded("round_table")
    assert_parts_near_nominal("round_table", np.stack([TABLETOP_NOMINAL, LEG_NOMINAL, BASE_NOMINAL]))
    task = RoundTableTask()
    for seed in range(30):
        top, leg, base = task.sample_layout(np.random.default_rng(seed), "high")
        assert 0.42 <= top[0] <= 0.52 and 0.02 <= top[1] <= 0.14
        assert all(p[1] < PUSH_CORRIDOR_Y[0] or p[1] > PUSH_CORRIDOR_Y[1] for p in (leg, base))
        assert np.linalg.norm(leg - base) > 0.17


class Rig:
    """An env whose parts are moved by hand: set poses, push with forces, step the physics."""

    def __init__(self):
        self.env = FrankaAssemblyEnv(task="round_table", render_mode=None)
        self.env.reset(seed=0)
        self.task, self.model, self.data = self.env.assembly, self.env.model, self.env.data

    def run(self, steps: int, body: int | None = None, force=(0, 0, 0), torque_z: float = 0.0) -> None:
        d = self.data
        for _ in range(steps):
            if body is not None:
                d.xfrc_applied[body, :3] = force
                d.xfrc_applied[body, 5] = torque_z
            mujoco.mj_step(self.model, d)
            self.task.update()
        d.xfrc_applied[:] = 0.0


@pytest.fixture(scope="module")
def screwed():
    """Tabletop in the corner, leg set into the hole and screwed in, base set onto the leg and screwed on."""
    rig = Rig()
    task = rig.task
    task.place_part("round_table_top", [*ASSEMBLED_TOP_XY, TOP_HALF_THICKNESS], 0.3)
    task.place_part("round_table_leg", [*(ASSEMBLED_TOP_XY + 0.001), 2 * TOP_HALF_THICKNESS + LEG_HALF_LENGTH + 0.01])
    rig.run(200)
    stages = {"leg_engaged": task.leg_thread.engaged, "leg_seated_early": task.leg_assembled()}
    rig.run(600, task.leg_body, torque_z=-0.05)  # clockwise seen from above: screws in
    stages["leg_descent"] = task.leg_thread.descent
    rig.run(300)  # let go
    stages["leg_after_release"] = task.leg_assembled()
    top = task.leg_top()
    task.place_part("round_table_base", [top[0] + 0.001, top[1], top[2] + STUD_HEIGHT + 0.01], 0.2)
    rig.run(200)
    stages["base_engaged"], stages["base_seated_early"] = task.base_thread.engaged, task.base_assembled()
    rig.run(800, task.base_body, torque_z=-0.05)
    stages["base_descent"] = task.base_thread.descent
    rig.run(300)
    return rig, stages


def test_threads_engage_and_screw_in_along_the_helix(screwed):
    rig, stages = screwed
    assert stages["leg_engaged"] and not stages["leg_seated_early"]
    assert stages["leg_descent"] > rig.task.leg_thread.travel - 0.001
    assert stages["leg_after_release"]
    assert stages["base_engaged"] and not stages["base_seated_early"]
    assert stages["base_descent"] > rig.task.base_thread.travel - 0.001
    assert rig.task.assembled_parts() == {"round_table_top": True, "round_table_leg": True, "round_table_base": True}


def test_assembled_parts_stay_assembled_when_pulled(screwed):
    rig, _ = screwed
    task = rig.task
    rig.run(400, task.base_body, force=(0, 0, 5.0))  # pull the base up: the stud's thread holds it
    rig.run(400, task.leg_body, force=(0, 0, 3.0), torque_z=0.005)  # pull and gently twist the leg
    rig.run(200)
    assert task.leg_thread.engaged and task.base_thread.engaged
    assert all(task.assembled_parts().values())


def test_a_part_that_is_not_on_its_thread_does_not_engage():
    rig = Rig()
    task = rig.task
    task.place_part("round_table_top", [*ASSEMBLED_TOP_XY, TOP_HALF_THICKNESS])
    # the leg dropped 2 cm off the hole axis lands on the tabletop beside the hole
    task.place_part("round_table_leg", [ASSEMBLED_TOP_XY[0] + 0.02, ASSEMBLED_TOP_XY[1], 2 * TOP_HALF_THICKNESS + LEG_HALF_LENGTH + 0.01])
    rig.run(300)
    assert not task.leg_thread.engaged and not task.leg_assembled()
    assert task.leg_bottom()[2] > 2 * TOP_HALF_THICKNESS - 0.001  # resting on the tabletop, not sunk into it
    # the base set on the leg's top 1.5 cm off its axis rests on the stud beside the socket
    top = task.leg_top()
    task.place_part("round_table_base", [top[0] + 0.015, top[1], top[2] + STUD_HEIGHT + 0.01])
    rig.run(100)
    assert not task.base_thread.engaged
