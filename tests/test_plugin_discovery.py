"""LeRobot finds the plugin the way its CLIs do: by the installed distribution's name, with nothing of ours imported."""

import json
import subprocess
import sys

DISCOVER = """
import json, sys
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins
ours = ("lerobot_policy_hdflow", "lerobot_hdflow", "sim_envs")
before = [m for m in ours if m in sys.modules]
register_third_party_plugins()
print(json.dumps({"before": before, "policies": sorted(PreTrainedConfig.get_known_choices()),
                  "envs": sorted(EnvConfig.get_known_choices())}))
"""


def test_lerobot_discovers_the_policies_and_the_env_by_the_distribution_name():
    result = subprocess.run([sys.executable, "-c", DISCOVER], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    found = json.loads(result.stdout.strip().splitlines()[-1])
    assert found["before"] == []
    assert {"hdflow", "bc_mlp"} <= set(found["policies"])
    assert "franka_assembly" in found["envs"]
