"""Contract tests of FrankaAssemblyEnv (state observations unless a test needs pixels)."""

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim_envs.env import VALID_OBS_TYPES, VALID_RANDOMNESS, VALID_TASKS, FrankaAssemblyEnv
from sim_envs.robot import quat_mul
from sim_envs.tasks.base import without_twist
from sim_envs.tasks.one_leg import LEG_NOMINAL, TABLETOP_NOMINAL

IDENTITY = np.array([0, 0, 0, 1, 0, 0, 0, 0], np.float32)


@pytest.fixture(scope="module")
def env():
    e = FrankaAssemblyEnv(task="one_leg", randomness="low")
    yield e
    e.close()


def test_valid_choices_are_published():
    assert "one_leg" in VALID_TASKS
    assert VALID_RANDOMNESS == ("low", "med", "high")
    assert VALID_OBS_TYPES == ("state", "pixels", "pixels_state")


@pytest.mark.parametrize(
    "kwargs, listed",
    [({"task": "two_legs"}, "one_leg"), ({"randomness": "extreme"}, "med"), ({"obs_type": "rgb"}, "pixels_state")],
)
def test_unknown_arguments_name_the_valid_values(kwargs, listed):
    with pytest.raises(ValueError, match=listed):
        FrankaAssemblyEnv(**kwargs)


def test_gymnasium_env_checker_passes_on_the_raw_env(env):
    check_env(env, skip_render_check=True)


def test_attributes_lerobot_relies_on(env):
    assert env.task == "one_leg"
    assert isinstance(env.task_description, str) and len(env.task_description) > 10
    assert env.metadata == {"render_modes": ["rgb_array"], "render_fps": 10}
    assert env._max_episode_steps == 700
    assert FrankaAssemblyEnv(max_episode_steps=50)._max_episode_steps == 50
    assert env.action_space.shape == (8,) and env.action_space.dtype == np.float32
    assert env.observation_space["agent_pos"].shape == (21,)
    assert env.observation_space["environment_state"].shape == (14,)


def test_reset_observation_and_info(env):
    obs, info = env.reset(seed=0)
    assert obs["agent_pos"].dtype == np.float32 and obs["agent_pos"].shape == (21,)
    np.testing.assert_allclose(obs["agent_pos"][3:7], [1, 0, 0, 0], atol=1e-3)  # neutral orientation
    assert obs["agent_pos"][13] == pytest.approx(0.08, abs=2e-3)  # gripper starts open
    assert info == {
        "is_success": False,
        "phases_completed": 0,
        "num_phases": 5,
        "assembled_parts": {"square_table_top": False, "square_table_leg": False},
        "physics_failure": False,
    }


def test_seeding_is_deterministic_and_seeds_differ():
    a, b = FrankaAssemblyEnv(randomness="med"), FrankaAssemblyEnv(randomness="med")
    obs_a, _ = a.reset(seed=11)
    obs_b, _ = b.reset(seed=11)
    np.testing.assert_array_equal(obs_a["environment_state"], obs_b["environment_state"])
    action = np.array([0.5, -0.3, -0.2, 1, 0, 0, 0.2, 1], np.float32)
    for _ in range(3):
        obs_a, *_ = a.step(action)
        obs_b, *_ = b.step(action)
    np.testing.assert_array_equal(obs_a["agent_pos"], obs_b["agent_pos"])
    other, _ = a.reset(seed=12)
    assert np.abs(other["environment_state"] - obs_b["environment_state"]).max() > 1e-3


@pytest.mark.parametrize("level, spread", [("low", 0.015), ("med", 0.05)])
def test_randomisation_ranges(level, spread):
    env = FrankaAssemblyEnv(randomness=level)
    top, leg = [], []
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        top.append(obs["environment_state"][:2])
        leg.append(obs["environment_state"][7:9])
    top, leg = np.array(top), np.array(leg)
    assert np.abs(top - TABLETOP_NOMINAL).max() <= spread + 2e-3
    assert np.abs(leg - LEG_NOMINAL).max() <= spread + 2e-3
    assert np.abs(top - TABLETOP_NOMINAL).max() > spread / 3  # really randomised


def test_actions_move_the_tcp_as_documented(env):
    obs, _ = env.reset(seed=0)
    start = obs["agent_pos"][:3].copy()
    action = IDENTITY.copy()
    action[0] = 1.0  # +2 cm per step along x
    for _ in range(5):
        obs, *_ = env.step(action)
    for _ in range(3):
        obs, *_ = env.step(IDENTITY)
    np.testing.assert_allclose(obs["agent_pos"][:3] - start, [0.10, 0, 0], atol=5e-3)
    yaw = IDENTITY.copy()
    yaw[3:7] = [np.cos(0.1), 0, 0, np.sin(0.1)]  # 0.2 rad about world z
    for _ in range(3):
        obs, *_ = env.step(yaw)
    for _ in range(3):
        obs, *_ = env.step(IDENTITY)
    np.testing.assert_allclose(obs["agent_pos"][3:7], [np.cos(0.3), 0, 0, np.sin(0.3)], atol=1e-2)


def test_observation_reports_the_commanded_pose(env):
    """agent_pos[14:21] is the controller's target: exactly the accumulated actions, while the TCP lags."""
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["agent_pos"][14:21], obs["agent_pos"][[0, 1, 2, 3, 4, 5, 6]], atol=1e-5)
    start = obs["agent_pos"][14:17].copy()
    action = IDENTITY.copy()
    action[1] = 0.5  # +1 cm per step along y
    obs, *_ = env.step(action)
    np.testing.assert_allclose(obs["agent_pos"][14:17] - start, [0, 0.01, 0], atol=1e-6)
    assert obs["agent_pos"][1] - start[1] < 0.01 - 1e-3  # the TCP itself has not caught up yet
    pos, quat = env.tcp_target
    np.testing.assert_allclose(obs["agent_pos"][14:17], pos, atol=1e-6)
    np.testing.assert_allclose(obs["agent_pos"][17:21], quat * np.sign(quat[0]), atol=1e-6)


def _quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _body_z(q):
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, q)
    return rot.reshape(3, 3)[:, 2]


def test_without_twist_keeps_the_tilt_and_drops_the_spin():
    """The swing part of q = swing * twist: it maps world z where q maps the body z axis, has no z component,
    and does not change with a rotation about the body's own axis."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = _quat(rng.normal(size=3), rng.uniform(0, np.pi))
        spun = quat_mul(q, _quat([0, 0, 1], rng.uniform(-np.pi, np.pi)))  # the same body axis, another spin
        swing = without_twist(q)
        np.testing.assert_allclose(without_twist(spun * np.sign(spun[0])), swing, atol=1e-9)
        assert swing[0] >= 0 and swing[3] == 0 and np.linalg.norm(swing) == pytest.approx(1.0)
        np.testing.assert_allclose(_body_z(swing), _body_z(q), atol=1e-9)
    np.testing.assert_allclose(without_twist(_quat([0, 0, 1], 2.0)), [1, 0, 0, 0], atol=1e-12)
    upside_down = _quat([1, 0, 0], np.pi)  # the spin is undefined: returned as is
    np.testing.assert_allclose(without_twist(upside_down), upside_down)


def test_axisymmetric_parts_are_observed_without_their_spin(env):
    """The leg's heading at reset (random) and its turns while screwed are not in environment_state; its
    tilt is. The square tabletop keeps its full orientation."""
    env.reset(seed=0)
    task, d, m = env.assembly, env.data, env.model
    assert task.axisymmetric_parts == ("square_table_leg",)
    seen = []
    for yaw in (-2.5, 0.3, 1.9):
        task.place_part("square_table_leg", [0.48, -0.22, 0.05], yaw)
        task.place_part("square_table_top", [0.46, 0.07, 0.01], yaw)
        mujoco.mj_forward(m, d)
        seen.append(env._observation()["environment_state"])
    np.testing.assert_allclose([s[10:14] for s in seen], [[1, 0, 0, 0]] * 3, atol=1e-6)
    assert np.ptp([s[6] for s in seen]) > 0.5  # the tabletop's heading is observed
    adr = task.part_qpos[1]
    d.qpos[adr + 3 : adr + 7] = tilted = quat_mul(_quat([1, 0, 0], 0.6), _quat([0, 0, 1], 1.2))
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(env._observation()["environment_state"][10:14], _quat([1, 0, 0], 0.6), atol=1e-6)
    np.testing.assert_allclose(d.xquat[task.part_bodies[1]], tilted, atol=1e-6)  # the simulation is untouched


def test_gripper_sign(env):
    env.reset(seed=0)
    close = IDENTITY.copy()
    close[7] = 1.0
    for _ in range(5):
        obs, *_ = env.step(close)
    assert obs["agent_pos"][13] < 0.005


def test_bad_actions_raise_clear_errors(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(np.zeros(7, np.float32))
    bad = IDENTITY.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)


def test_out_of_bounds_actions_are_clipped():
    a, b = FrankaAssemblyEnv(), FrankaAssemblyEnv()
    a.reset(seed=1)
    b.reset(seed=1)
    big = np.array([7, -3, 2, 1, 0, 0, 0, 5], np.float32)
    obs_a, *_ = a.step(big)
    obs_b, *_ = b.step(np.clip(big, -1, 1))
    np.testing.assert_array_equal(obs_a["agent_pos"], obs_b["agent_pos"])


@pytest.mark.parametrize("corrupt", ["fling", "nan"])
def test_physics_blow_up_ends_the_episode_as_failure(corrupt):
    env = FrankaAssemblyEnv()
    env.reset(seed=0)
    leg_dof = env.model.jnt_dofadr[env.model.body_jntadr[env.assembly.leg_body]]
    if corrupt == "fling":
        env.data.qvel[leg_dof : leg_dof + 3] = [300.0, 0.0, 500.0]
    else:
        env.data.qvel[leg_dof] = np.nan
    obs, reward, terminated, truncated, info = env.step(IDENTITY)
    assert info["physics_failure"] and terminated and not info["is_success"]
    assert all(np.all(np.isfinite(v)) for v in obs.values())
    assert env.observation_space.contains(obs)
    env.reset(seed=0)  # the env is usable again after a reset
    _, _, terminated, _, info = env.step(IDENTITY)
    assert not info["physics_failure"] and not terminated


def test_truncation_at_the_episode_limit():
    env = FrankaAssemblyEnv(max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(IDENTITY)[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_pixel_observations_and_render():
    env = FrankaAssemblyEnv(obs_type="pixels_state", image_size=64, use_depth=True)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state", "pixels"}
    pix = obs["pixels"]
    assert set(pix) == {"front", "wrist", "front_depth", "wrist_depth"}
    assert pix["front"].shape == (64, 64, 3) and pix["front"].dtype == np.uint8
    assert pix["wrist_depth"].shape == (64, 64, 1) and pix["wrist_depth"].dtype == np.float32
    assert pix["front"].std() > 5  # a real image, not a blank frame
    assert 0.0 < pix["front_depth"].min() < pix["front_depth"].max() <= 2.0
    assert env.observation_space.contains(obs)
    frame = env.render()
    np.testing.assert_array_equal(frame, pix["front"])
    env.close()
    only_pixels = FrankaAssemblyEnv(obs_type="pixels", image_size=32)
    obs, _ = only_pixels.reset(seed=0)
    assert set(obs) == {"pixels"} and set(obs["pixels"]) == {"front", "wrist"}
    only_pixels.close()


def test_screw_thread_couples_rotation_to_descent(env):
    """Once engaged, the leg can only move along the helix: descent = pitch / 2pi * clockwise turn."""
    env.reset(seed=0)
    task, d, m = env.assembly, env.data, env.model
    thread = task.threads[0]
    hinge = m.jnt_qposadr[m.joint(f"{thread.name}_hinge").id]
    d.qpos[hinge] = -2.0
    d.qpos[thread.slide_qpos] = 0.0  # violates the coupling; the equality must restore it
    for _ in range(200):
        mujoco.mj_step(m, d)
    # The hinge's thread friction leaves a little residual strain in the soft equality.
    assert d.qpos[thread.slide_qpos] < -0.002
    assert d.qpos[thread.slide_qpos] == pytest.approx(thread.pitch / (2 * np.pi) * d.qpos[hinge], abs=1e-3)
