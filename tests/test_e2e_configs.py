"""configs/*.json: every file parses with lerobot-train's own parser (TrainPipelineConfig via draccus).

Parsing is what `lerobot-train --config_path=configs/<name>.json` does before training; `validate()` is
the check lerobot-train runs next. A task that sim_envs does not implement yet cannot build its
`env` section (FrankaAssemblyEnvConfig checks the task), so its config is parsed without that section
and starts being parsed in full as soon as the task lands.
"""

import json
import sys
from pathlib import Path

import pytest

import lerobot_policy_hdflow  # noqa: F401  (registers the hdflow policy and the franka_assembly env)
from lerobot_hdflow.demo import CPU_POLICY_FLAGS

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
sys.path.insert(0, str(CONFIG_DIR))
import generate  # noqa: E402  (configs/generate.py writes the JSON files)

PAPER_INTERVALS = {"one_leg": 35, "lamp": 55, "round_table": 75, "cabinet": 75}
CONFIG_NAMES = sorted(generate.all_configs())


def parse(path: Path, tmp_path: Path):
    from lerobot.configs.train import TrainPipelineConfig

    cfg = TrainPipelineConfig.from_pretrained(str(path), cli_args=[f"--output_dir={tmp_path / 'out'}"])
    cfg.validate()
    return cfg


def test_every_task_and_obs_type_has_a_config():
    expected = {f"{task}_{obs}" for task in PAPER_INTERVALS for obs in ("state", "pixels_state")}
    assert expected | {"one_leg_state_cpu"} == set(CONFIG_NAMES)
    assert {p.stem for p in CONFIG_DIR.glob("*.json")} == set(CONFIG_NAMES)


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_committed_file_matches_the_generator(name):
    text = (CONFIG_DIR / f"{name}.json").read_text()
    assert text == generate.render(generate.all_configs()[name]), "run `python configs/generate.py`"


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_config_parses_with_lerobot_train(name, tmp_path):
    from lerobot_hdflow.configuration_hdflow import HDFlowConfig
    from sim_envs.lerobot_env_config import FrankaAssemblyEnvConfig

    path = CONFIG_DIR / f"{name}.json"
    raw = json.loads(path.read_text())
    task, obs_type = raw["env"]["task"], raw["env"]["obs_type"]
    cfg = parse(path, tmp_path)
    assert isinstance(cfg.env, FrankaAssemblyEnvConfig)
    assert (cfg.env.task, cfg.env.randomness, cfg.env.obs_type) == (task, "low", obs_type)
    assert cfg.env_eval_freq > 0 and cfg.eval.n_episodes >= cfg.eval.batch_size >= 1
    cameras = {k for k in cfg.env.features_map.values() if k.startswith("observation.images.")}
    if obs_type == "pixels_state":
        assert cameras == {f"observation.images.{c}{d}" for c in ("front", "wrist") for d in ("", "_depth")}
    else:
        assert not cameras
    assert isinstance(cfg.policy, HDFlowConfig)
    assert cfg.policy.num_subgoals == 20
    assert cfg.policy.push_to_hub is False
    assert cfg.dataset.repo_id == f"local/{task}_low_{obs_type}"
    assert 0 < cfg.policy.world_model_steps < cfg.steps
    if name.endswith("_cpu"):  # the demo's settings
        assert cfg.policy.device == "cpu" and cfg.policy.vision_backbone == "cnn"
        for flag, value in CPU_POLICY_FLAGS.items():
            assert getattr(cfg.policy, flag) == value, flag
    else:  # the paper's sizes (Appendix "Implementation Details")
        p = cfg.policy
        assert p.subgoal_interval == PAPER_INTERVALS[task] and p.use_rssm
        assert (p.stoch_num_vars, p.stoch_num_classes, p.deter_dim) == (32, 32, 1024)
        assert (p.planner_num_layers, p.planner_num_heads, p.planner_hidden_dim) == (4, 8, 512)
        assert (p.num_train_timesteps, p.num_inference_steps, p.ode_solver, p.ode_steps) == (1000, 100, "dopri5", 20)
        assert p.vision_backbone == "dinov2" and cfg.batch_size == 64 and p.optimizer_lr == 1e-4
