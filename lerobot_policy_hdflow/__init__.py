"""Entry point for LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_``; importing
this module registers the ``hdflow`` policy config and the ``franka_assembly`` env config.
"""

import lerobot_hdflow  # noqa: F401  (registers HDFlowConfig)
import sim_envs  # noqa: F401  (registers the gymnasium envs and the franka_assembly EnvConfig)
