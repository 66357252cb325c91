"""MuJoCo Franka Panda furniture-assembly environments, modelled on FurnitureBench.

Importing this package is cheap (no MuJoCo import): it registers the gymnasium ids below with string
entry points and the ``franka_assembly`` LeRobot ``EnvConfig``. The simulator itself lives in
``sim_envs.env`` and is imported only when an environment is made.

    >>> import gymnasium as gym
    >>> import sim_envs  # noqa: F401
    >>> env = gym.make("sim_envs/OneLeg-v0", randomness="low", obs_type="state")

LeRobot's async (forkserver) eval workers unpickle ``FrankaAssemblyEnvConfig``, which imports this
package first, so the ids are registered in every worker too.
"""

import gymnasium as gym

ENTRY_POINT = "sim_envs.env:FrankaAssemblyEnv"

# Task name (as in ``sim_envs.env.VALID_TASKS`` and ``--env.task``) -> gymnasium id. A task registered
# here before its implementation lands fails at ``gym.make`` with the env's list of valid tasks.
GYM_IDS = {
    "one_leg": "sim_envs/OneLeg-v0",
    "lamp": "sim_envs/Lamp-v0",
    "round_table": "sim_envs/RoundTable-v0",
    "cabinet": "sim_envs/Cabinet-v0",
}


def _register_gym_ids() -> None:
    for task, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            # No max_episode_steps here: the env truncates at its task's own limit, and
            # gym.make(..., max_episode_steps=N) still adds a shorter TimeLimit when asked.
            gym.register(id=gym_id, entry_point=ENTRY_POINT, kwargs={"task": task})


_register_gym_ids()

from sim_envs.lerobot_env_config import FrankaAssemblyEnvConfig  # noqa: E402  (needs GYM_IDS)

__all__ = ["ENTRY_POINT", "GYM_IDS", "FrankaAssemblyEnvConfig"]
