"""`FrankaAssemblyEnv`: a Franka Panda assembling furniture in MuJoCo, FurnitureBench-style, at 10 Hz."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from sim_envs.robot import (
    CONTROL_HZ,
    NEUTRAL_QUAT,
    PHYSICS_TIMESTEP,
    PandaArm,
    build_model,
    quat_conj,
    quat_mul,
    quat_to_rotvec,
    rotvec_to_quat,
)
from sim_envs.tasks import TASKS, make_task
from sim_envs.tasks.base import RANDOMNESS_LEVELS

VALID_TASKS = tuple(TASKS)
VALID_RANDOMNESS = RANDOMNESS_LEVELS
VALID_OBS_TYPES = ("state", "pixels", "pixels_state")

POSITION_SCALE = 0.02  # m of TCP motion per step for an action component of 1
MAX_ROTATION = 0.4  # rad: the largest rotation one step's delta quaternion may request
AGENT_POS_DIM = 21  # see the class docstring
# What the observation means, stored with every recording (sim_envs.record), so that a dataset recorded under
# another convention is refused rather than mixed with this env's observations. 1: part quaternions as
# simulated; 2: axisymmetric parts (a leg, a bulb) without their spin about their own axis.
OBSERVATION_VERSION = 2
MAX_TARGET_LEAD = 0.05  # m: the position target never runs further than this ahead of the TCP
WORKSPACE_LOW = np.array([0.2, -0.45, 0.012])
WORKSPACE_HIGH = np.array([0.8, 0.45, 0.5])
DEPTH_FAR = 2.0  # m: depth images are clipped to this range
PART_BOUNDS = np.array([1.5, 1.5, 1.5])  # parts outside |x|,|y|,z < these (or below the floor) were flung away
MAX_PART_SPEED = 5.0  # m/s
_BAD_PHYSICS_WARNINGS = [
    int(mujoco.mjtWarning.mjWARN_BADQACC),
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
]


class FrankaAssemblyEnv(gym.Env):
    """Franka Panda furniture assembly (FurnitureBench task design) in MuJoCo, 10 Hz Cartesian control.

    Action: float32 array of shape (8,) in [-1, 1]; values outside are clipped, a wrong shape or a
    non-finite value raises ValueError.
      - [0:3] delta TCP position in the world frame, 1.0 = 2 cm per step (POSITION_SCALE). The
        position target accumulates these deltas, stays inside the workspace box and at most 5 cm ahead
        of the actual TCP (so pushing against an obstacle does not wind up).
      - [3:7] delta orientation, a quaternion (w, x, y, z) of a rotation about world axes through the TCP
        applied to the orientation target; identity (1, 0, 0, 0) keeps the orientation. It is normalised
        (an all-zero quaternion means identity) and its angle is clipped to 0.4 rad per step.
      - [7] gripper: -1 = fully open (80 mm), +1 = closed; values between set a proportional width
        target (width = 80 mm * (1 - a) / 2), squeezing whatever is in between.
    The Cartesian target is turned into joint targets by damped-least-squares IK and the joint servo
    setpoints are interpolated over the 16 physics substeps (6.25 ms each) of a control step.

    Observation (obs_type): "state" -> {"agent_pos": (21,) TCP position (3), TCP orientation (4, w x y z,
    relative to the neutral fingers-down pose, so (1, 0, 0, 0) at home; w >= 0), TCP linear velocity (3),
    angular velocity (3), gripper width (1), commanded TCP position (3) and orientation (4, same frame):
    the controller's target, which the actions move (a real Franka reports it too, as its desired pose);
    without it the pose the arm is pushing towards in contact is hidden; "environment_state": (7 * n_parts,) part positions and
    quaternions (w >= 0) in task.part_names order; an axisymmetric part's quaternion is its tilt alone, without
    its spin about its own axis (tasks.base.without_twist)}; "pixels" -> {"pixels": {"front", "wrist"}: uint8
    (S, S, 3) [+ "front_depth", "wrist_depth": float32 (S, S, 1) metres, clipped to 2 m, when use_depth]};
    "pixels_state" -> both.

    Reward: the number of phases completed at this step (sparse, FurnitureBench-style). info carries
    is_success, phases_completed, num_phases, assembled_parts (dict part -> bool) and physics_failure.
    An episode terminates on success or on a physics failure (non-finite state, MuJoCo instability
    warning, a part flung out of the workspace); it is truncated at max_episode_steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "one_leg",
        randomness: str = "low",
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        image_size: int = 224,
        use_depth: bool = False,
        max_episode_steps: int | None = None,
    ):
        _check_choice("task", task, VALID_TASKS)
        _check_choice("randomness", randomness, VALID_RANDOMNESS)
        _check_choice("obs_type", obs_type, VALID_OBS_TYPES)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Unsupported render_mode {render_mode!r}; valid: 'rgb_array' (or None)")
        if int(image_size) != image_size or not 16 <= image_size <= 1024:
            raise ValueError(f"image_size must be an integer in [16, 1024], got {image_size!r}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")

        self.task, self.randomness, self.obs_type = task, randomness, obs_type
        self.render_mode, self.image_size, self.use_depth = render_mode, int(image_size), bool(use_depth)
        self.assembly = make_task(task)
        self.task_description = self.assembly.description
        self._max_episode_steps = int(max_episode_steps or self.assembly.max_episode_steps)

        self.model = build_model(self.assembly.mjcf(), self.image_size)
        self.data = mujoco.MjData(self.model)
        self.arm = PandaArm(self.model, self.data)
        self.assembly.bind(self.model, self.data)
        self.n_substeps = round(1.0 / (CONTROL_HZ * PHYSICS_TIMESTEP))
        self._renderer: mujoco.Renderer | None = None
        self._depth_renderer: mujoco.Renderer | None = None

        self.action_space = spaces.Box(-1.0, 1.0, (8,), np.float32)
        self.observation_space = spaces.Dict(self._observation_spaces())

        self._elapsed_steps = 0
        self._phases_completed = 0
        self._physics_failure = False
        self._target_pos = np.zeros(3)
        self._target_rel_quat = np.array([1.0, 0.0, 0.0, 0.0])

    # ----- spaces ---------------------------------------------------------------------------------
    def _observation_spaces(self) -> dict[str, spaces.Space]:
        out: dict[str, spaces.Space] = {}
        if self.obs_type in ("state", "pixels_state"):
            n = len(self.assembly.part_names)
            out["agent_pos"] = spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), np.float32)
            out["environment_state"] = spaces.Box(-np.inf, np.inf, (7 * n,), np.float32)
        if self.obs_type in ("pixels", "pixels_state"):
            s = self.image_size
            cams: dict[str, spaces.Space] = {c: spaces.Box(0, 255, (s, s, 3), np.uint8) for c in ("front", "wrist")}
            if self.use_depth:
                for c in ("front", "wrist"):
                    cams[f"{c}_depth"] = spaces.Box(0.0, DEPTH_FAR, (s, s, 1), np.float32)
            out["pixels"] = spaces.Dict(cams)
        return out

    # ----- gym API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.arm.reset()
        self.assembly.reset(self.np_random, self.randomness)
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, self.n_substeps // 2)  # let the parts settle onto the table (50 ms)
        self._target_pos, quat = self.arm.ee_pose()
        self._target_rel_quat = quat_mul(quat, quat_conj(NEUTRAL_QUAT))
        self._elapsed_steps = 0
        self._phases_completed = 0
        self._physics_failure = False
        self._latch_phases()
        return self._observation(), self._info()

    def step(self, action):
        action = self._validate_action(action)
        self._apply_action(action)
        self._elapsed_steps += 1

        previous = self._phases_completed
        if self._detect_physics_failure():
            self._physics_failure = True
        else:
            self.assembly.update()
            self._latch_phases()
        info = self._info()
        terminated = info["is_success"] or self._physics_failure
        truncated = (not terminated) and self._elapsed_steps >= self._max_episode_steps
        reward = float(self._phases_completed - previous)
        return self._observation(), reward, bool(terminated), bool(truncated), info

    @property
    def tcp_target(self) -> tuple[np.ndarray, np.ndarray]:
        """The controller's current TCP target: position and orientation relative to the neutral pose."""
        return self._target_pos.copy(), self._target_rel_quat.copy()

    def render(self):
        return self._render_camera("front")

    def close(self):
        for r in (self._renderer, self._depth_renderer):
            if r is not None:
                r.close()
        self._renderer = self._depth_renderer = None

    # ----- control --------------------------------------------------------------------------------
    @staticmethod
    def _validate_action(action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (8,):
            raise ValueError(
                f"action must have shape (8,) = delta position (3), delta quaternion w x y z (4), gripper (1); "
                f"got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}; send finite values in [-1, 1]")
        return np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's call overhead is several times larger

    def _apply_action(self, a: np.ndarray) -> None:
        m, d, arm = self.model, self.data, self.arm
        ee_pos = d.site_xpos[arm.site]
        target = np.minimum(np.maximum(self._target_pos + POSITION_SCALE * a[:3], WORKSPACE_LOW), WORKSPACE_HIGH)
        lead = target - ee_pos
        lead_norm = math.sqrt(lead @ lead)
        if lead_norm > MAX_TARGET_LEAD:
            target = ee_pos + lead * (MAX_TARGET_LEAD / lead_norm)
        self._target_pos = target

        dq = a[3:7]
        norm = math.sqrt(dq @ dq)
        if norm > 1e-6:
            rotvec = quat_to_rotvec(dq / norm)
            angle = math.sqrt(rotvec @ rotvec)
            if angle > MAX_ROTATION:
                rotvec *= MAX_ROTATION / angle
            rel = quat_mul(rotvec_to_quat(rotvec), self._target_rel_quat)
            self._target_rel_quat = rel / math.sqrt(rel @ rel)

        q_goal = arm.solve_ik(self._target_pos, quat_mul(self._target_rel_quat, NEUTRAL_QUAT))
        # Setpoints interpolated linearly over the substeps (a once-per-step jump makes grasped parts
        # slip): the servos integrate this rate into their setpoints, reaching q_goal after the last one.
        d.ctrl[arm.arm_ctrl_slice] = (q_goal - d.act[arm.arm_act_slice]) / (self.n_substeps * m.opt.timestep)
        d.ctrl[arm.gripper_ctrl] = 0.5 * (1.0 - a[7])
        mujoco.mj_step(m, d, self.n_substeps)

    # ----- progress -------------------------------------------------------------------------------
    def _latch_phases(self) -> None:
        n = len(self.assembly.phase_names)
        while self._phases_completed < n and self.assembly.phase_done(self._phases_completed):
            self._phases_completed += 1

    def _detect_physics_failure(self) -> bool:
        d = self.data
        if d.warning.number[_BAD_PHYSICS_WARNINGS].any():
            return True
        if not math.isfinite(d.qpos.sum() + d.qvel.sum()):  # a NaN or inf anywhere propagates into the sum
            return True
        pos = d.xpos[self.assembly.part_bodies]
        if (np.abs(pos) > PART_BOUNDS).any() or (pos[:, 2] < -0.1).any():
            return True
        return bool((self.assembly.part_speeds() > MAX_PART_SPEED).any())

    def _info(self) -> dict:
        parts = self.assembly.assembled_parts() if not self._physics_failure else dict.fromkeys(self.assembly.part_names, False)
        num_phases = len(self.assembly.phase_names)
        success = (not self._physics_failure) and self._phases_completed == num_phases and all(parts.values())
        return {
            "is_success": bool(success),
            "phases_completed": int(self._phases_completed),
            "num_phases": num_phases,
            "assembled_parts": parts,
            "physics_failure": bool(self._physics_failure),
        }

    # ----- observations ---------------------------------------------------------------------------
    def _observation(self) -> dict:
        obs = {}
        if self.obs_type in ("state", "pixels_state"):
            pos, quat = self.arm.ee_pose()
            rel = quat_mul(quat, _NEUTRAL_CONJ)
            lin, ang = self.arm.ee_velocity()
            agent = np.empty(AGENT_POS_DIM)
            agent[:3], agent[3:7], agent[7:10], agent[10:13] = pos, rel if rel[0] >= 0 else -rel, lin, ang
            agent[13] = self.arm.gripper_width()
            target = self._target_rel_quat
            agent[14:17], agent[17:21] = self._target_pos, target if target[0] >= 0 else -target
            env_state = self.assembly.part_poses().reshape(-1)
            obs["agent_pos"] = _finite_float32(agent)
            obs["environment_state"] = _finite_float32(env_state)
        if self.obs_type in ("pixels", "pixels_state"):
            cams = {c: self._render_camera(c) for c in ("front", "wrist")}
            if self.use_depth:
                for c in ("front", "wrist"):
                    cams[f"{c}_depth"] = self._render_depth(c)
            obs["pixels"] = cams
        return obs

    def _render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def _render_depth(self, camera: str) -> np.ndarray:
        if self._depth_renderer is None:
            self._depth_renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            self._depth_renderer.enable_depth_rendering()
        self._depth_renderer.update_scene(self.data, camera=camera)
        depth = self._depth_renderer.render()
        return np.clip(np.nan_to_num(depth, nan=DEPTH_FAR), 0.0, DEPTH_FAR).astype(np.float32)[..., None]


_NEUTRAL_CONJ = quat_conj(NEUTRAL_QUAT)


def _finite_float32(x: np.ndarray) -> np.ndarray:
    """float32 copy with NaN/inf replaced (a blown-up state still yields a valid observation)."""
    return (x if np.isfinite(x).all() else np.nan_to_num(x)).astype(np.float32)


def _check_choice(name: str, value, valid: tuple) -> None:
    if value not in valid:
        raise ValueError(f"Unknown {name} {value!r}; valid values: {valid}")
