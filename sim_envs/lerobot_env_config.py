"""LeRobot ``EnvConfig`` for the Franka assembly suite (``--env.type=franka_assembly``).

    lerobot-eval --env.type=franka_assembly --env.task=one_leg --env.randomness=low \
        --env.obs_type=state --policy.path=<checkpoint>

The gymnasium ids are registered by ``sim_envs/__init__.py``, which Python imports before this module,
so LeRobot's forkserver workers (which unpickle this config) can always ``gym.make`` them.

Feature keys follow LeRobot's ``preprocess_observation``: ``agent_pos`` -> ``observation.state``,
``environment_state`` -> ``observation.environment_state``, camera ``pixels/<cam>`` ->
``observation.images.<cam>``. They are read from the env's own observation space, so they always match
what the env returns (state sizes depend on the task's number of parts).

Depth (``use_depth``): the env returns float32 metres under ``pixels/<cam>_depth``, but LeRobot's
``preprocess_observation`` accepts only uint8 images under ``pixels``. The eval envs are therefore
wrapped (:class:`DepthOutOfPixels`) to move depth to top-level ``<cam>_depth`` keys in millimetres, and
the env preprocessor (:class:`DepthImagesStep`) turns LeRobot's ``observation.<cam>_depth`` (B, H, W, 1)
into ``observation.images.<cam>_depth`` (B, 1, H, W), which is how a LeRobotDataset recorded with
``sim_envs.record --use-depth`` returns depth frames (its default unit is millimetres).
"""

import multiprocessing
from dataclasses import dataclass
from functools import lru_cache, partial

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ObservationProcessorStep, PolicyProcessorPipeline, ProcessorStepRegistry
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_PREFIX, OBS_STATE

from sim_envs import GYM_IDS

# Per-dimension names, written into dataset metadata by the recorder (layout from the env contract).
STATE_NAMES = [
    *(f"ee_pos_{a}" for a in "xyz"),
    *(f"ee_quat_{a}" for a in "wxyz"),
    *(f"ee_lin_vel_{a}" for a in "xyz"),
    *(f"ee_ang_vel_{a}" for a in "xyz"),
    "gripper_width",
    *(f"target_ee_pos_{a}" for a in "xyz"),
    *(f"target_ee_quat_{a}" for a in "wxyz"),
]
ACTION_NAMES = [
    *(f"delta_ee_pos_{a}" for a in "xyz"),
    *(f"delta_ee_quat_{a}" for a in "wxyz"),
    "gripper",
]
POSE_NAMES = [*(f"pos_{a}" for a in "xyz"), *(f"quat_{a}" for a in "wxyz")]
DEPTH_SUFFIX = "_depth"
MM_PER_M = 1000.0


def lerobot_key(env_key: str) -> str:
    """LeRobot feature key of a flattened env observation key (as ``preprocess_observation`` maps it)."""
    if env_key == "agent_pos":
        return OBS_STATE
    if env_key == "environment_state":
        return OBS_ENV_STATE
    if env_key.startswith("pixels/"):
        return f"{OBS_IMAGES}.{env_key.removeprefix('pixels/')}"
    if env_key.endswith(DEPTH_SUFFIX):  # moved out of "pixels" by DepthOutOfPixels
        return f"{OBS_IMAGES}.{env_key}"
    raise ValueError(f"Observation key {env_key!r} has no LeRobot mapping.")


def flat_observation_spaces(observation_space: gym.spaces.Dict) -> dict[str, gym.spaces.Box]:
    """``{"agent_pos": Box, "environment_state": Box, "pixels/front": Box, ...}`` of a Dict space."""
    flat = {}
    for key, space in observation_space.spaces.items():
        if isinstance(space, gym.spaces.Dict):
            flat.update({f"{key}/{cam}": cam_space for cam, cam_space in space.spaces.items()})
        else:
            flat[key] = space
    return flat


def flat_observation(observation: dict) -> dict:
    """Flatten one observation the same way as :func:`flat_observation_spaces`."""
    flat = {}
    for key, value in observation.items():
        if isinstance(value, dict):
            flat.update({f"{key}/{cam}": img for cam, img in value.items()})
        else:
            flat[key] = value
    return flat


def feature_type(env_key: str) -> FeatureType:
    if env_key == "agent_pos":
        return FeatureType.STATE
    if env_key == "environment_state":
        return FeatureType.ENV
    return FeatureType.VISUAL


@lru_cache(maxsize=16)
def env_spec(task: str, obs_type: str, image_size: int, use_depth: bool) -> dict:
    """Spaces, fps and episode limit of one env configuration, read from a throwaway instance."""
    from sim_envs.env import FrankaAssemblyEnv  # MuJoCo import deferred to first use

    env = FrankaAssemblyEnv(task=task, obs_type=obs_type, image_size=image_size, use_depth=use_depth)
    try:
        return {
            "observation_space": env.observation_space,
            "action_space": env.action_space,
            "fps": env.metadata["render_fps"],
            "max_episode_steps": env._max_episode_steps,
        }
    finally:
        env.close()


def _is_depth(space: gym.spaces.Box) -> bool:
    return space.dtype != np.uint8


class DepthOutOfPixels(gym.ObservationWrapper):
    """Moves float depth cameras from ``pixels`` to top-level ``<cam>_depth`` keys, in millimetres."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        spaces = dict(env.observation_space.spaces)
        cameras = dict(spaces.pop("pixels").spaces)
        self.depth_cameras = [cam for cam, space in cameras.items() if _is_depth(space)]
        for cam in self.depth_cameras:
            space = cameras.pop(cam)
            spaces[cam] = gym.spaces.Box(space.low * MM_PER_M, space.high * MM_PER_M, space.shape, np.float32)
        self.observation_space = gym.spaces.Dict({**spaces, "pixels": gym.spaces.Dict(cameras)})

    def observation(self, observation: dict) -> dict:
        observation = dict(observation)
        cameras = dict(observation.pop("pixels"))
        for cam in self.depth_cameras:
            observation[cam] = (cameras.pop(cam) * MM_PER_M).astype(np.float32)
        return {**observation, "pixels": cameras}


@ProcessorStepRegistry.register(name="franka_assembly_depth_images")
@dataclass
class DepthImagesStep(ObservationProcessorStep):
    """``observation.<cam>_depth`` (B, H, W, 1) -> ``observation.images.<cam>_depth`` (B, 1, H, W)."""

    def observation(self, observation: dict) -> dict:
        observation = dict(observation)
        for key in [k for k in observation if k.startswith(OBS_PREFIX) and k.endswith(DEPTH_SUFFIX)]:
            if key.startswith(f"{OBS_IMAGES}."):
                continue
            depth = observation.pop(key)
            observation[f"{OBS_IMAGES}.{key.removeprefix(OBS_PREFIX)}"] = depth.permute(0, 3, 1, 2).contiguous()
        return observation

    def transform_features(self, features):
        return features  # the policy features already name the depth images (see features_map)


def _make_depth_env(gym_id: str, disable_env_checker: bool, kwargs: dict) -> gym.Env:
    return DepthOutOfPixels(gym.make(gym_id, disable_env_checker=disable_env_checker, **kwargs))


def _check_choice(option: str, value, valid) -> None:
    if value not in valid:
        raise ValueError(f"{option}={value!r} is not valid. Valid values: {', '.join(map(str, valid))}.")


@EnvConfig.register_subclass("franka_assembly")
@dataclass
class FrankaAssemblyEnvConfig(EnvConfig):
    """MuJoCo Franka Panda furniture assembly (FurnitureBench-style), 10 Hz delta-EE control.

    ``episode_length=None`` keeps the task's own limit (one_leg 700 steps, lamp 1100, round_table and cabinet 1500); a number adds a
    gymnasium ``TimeLimit`` at that many steps. ``image_size`` and ``use_depth`` (front and wrist depth
    cameras, see the module docstring) only matter for the ``pixels`` and ``pixels_state`` types.
    """

    task: str = "one_leg"
    randomness: str = "low"
    obs_type: str = "state"
    image_size: int = 224
    use_depth: bool = False
    episode_length: int | None = None
    fps: int = 10
    render_mode: str = "rgb_array"

    def __post_init__(self):
        from sim_envs.env import VALID_OBS_TYPES, VALID_RANDOMNESS, VALID_TASKS

        _check_choice("--env.task", self.task, VALID_TASKS)
        if self.task not in GYM_IDS:
            raise ValueError(
                f"Task {self.task!r} exists in sim_envs.env but has no gymnasium id; add it to sim_envs.GYM_IDS."
            )
        _check_choice("--env.randomness", self.randomness, VALID_RANDOMNESS)
        _check_choice("--env.obs_type", self.obs_type, VALID_OBS_TYPES)
        _check_choice("--env.render_mode", self.render_mode, ["rgb_array"])
        if self.use_depth and self.obs_type == "state":
            raise ValueError("--env.use_depth=true needs cameras: use --env.obs_type=pixels or pixels_state.")
        if self.image_size <= 0:
            raise ValueError(f"--env.image_size must be positive, got {self.image_size}.")
        if self.episode_length is not None and self.episode_length <= 0:
            raise ValueError(
                f"--env.episode_length must be positive (or None for the task's limit), got {self.episode_length}."
            )

        spec = env_spec(self.task, self.obs_type, self.image_size, self.use_depth)
        if self.fps != spec["fps"]:
            raise ValueError(
                f"--env.fps={self.fps} does not match the simulator's control rate of {spec['fps']} Hz; "
                f"leave --env.fps at {spec['fps']}."
            )
        spaces = {
            (key.removeprefix("pixels/") if key.startswith("pixels/") and _is_depth(space) else key): space
            for key, space in flat_observation_spaces(spec["observation_space"]).items()
        }
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=spec["action_space"].shape)}
        self.features.update(
            {key: PolicyFeature(type=feature_type(key), shape=space.shape) for key, space in spaces.items()}
        )
        self.features_map = {ACTION: ACTION, **{key: lerobot_key(key) for key in spaces}}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        # Async workers come from the forkserver; with sim_envs preloaded there, the LeRobot import that
        # unpickling this config needs is paid once instead of once per worker.
        multiprocessing.set_forkserver_preload(["sim_envs"])
        if not self.use_depth:
            return super().create_envs(n_envs, use_async_envs)
        # Same vector env as LeRobot's default, with each env wrapped by DepthOutOfPixels.
        make_one = partial(_make_depth_env, self.gym_id, self.disable_env_checker, self.gym_kwargs)
        autoreset = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv([make_one] * n_envs, context="forkserver", **autoreset)
        else:
            vec = gym.vector.SyncVectorEnv([make_one] * n_envs, **autoreset)
        return {self.type: {0: vec}}

    def get_env_processors(self):
        steps = [DepthImagesStep()] if self.use_depth else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])

    @property
    def package_name(self) -> str:
        return "sim_envs"

    @property
    def gym_id(self) -> str:
        return GYM_IDS[self.task]

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {
            "randomness": self.randomness,
            "obs_type": self.obs_type,
            "image_size": self.image_size,
            "use_depth": self.use_depth,
            "render_mode": self.render_mode,
        }
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length  # consumed by gym.make -> TimeLimit
        return kwargs
