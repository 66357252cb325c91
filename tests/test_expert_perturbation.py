"""Perturbed demonstrations: the hand is pushed during coarse motions only, the script corrects it and
still assembles, and the recorder stores the executed (perturbed) actions with its settings."""

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from sim_envs.env import FrankaAssemblyEnv
from sim_envs.experts import Perturbation, make_expert
from sim_envs.record import RECORDING_INFO, main

COARSE = ("px_", "py_", "leg_above", "leg_down", "leg_lift", "leg_carry")


def run(env, expert, seed):
    obs, info = env.reset(seed=seed)
    expert.reset()
    for _ in range(env._max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return info


@pytest.mark.parametrize("kwargs, message", [
    ({"probability": 1.5}, "probability must be in"),
    ({"position_std": -0.1}, "stds must be >= 0"),
])
def test_perturbation_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Perturbation(**kwargs)


def test_pushed_only_in_coarse_stages_and_still_assembles(monkeypatch):
    env = FrankaAssemblyEnv(randomness="low")
    expert = make_expert(env, seed=3, perturbation=Perturbation(probability=0.3))
    pushes, calls = [], []
    apply = Perturbation.apply

    def spy(self, action, rng):
        out = apply(self, action, rng)
        calls.append(expert.state)
        if not np.array_equal(out, action):
            pushes.append(expert.state)
        return out

    monkeypatch.setattr(Perturbation, "apply", spy)
    info = run(env, expert, seed=3)
    assert info["is_success"], "the closed-loop script corrects the pushes and still assembles"
    assert set(calls) == set(s for s in calls if s.startswith(COARSE)), set(calls)
    assert {"px_push", "leg_carry"} <= set(pushes)
    assert 0.2 < len(pushes) / len(calls) < 0.4  # about `probability` of the coarse steps


def test_perturbation_leaves_the_failure_script_unchanged():
    env = FrankaAssemblyEnv(randomness="low")
    env.reset(seed=0)
    plain = make_expert(env, failure_mode="noise_burst", seed=11)
    pushed = make_expert(env, failure_mode="noise_burst", seed=11, perturbation=Perturbation())
    plain.reset(), pushed.reset()
    assert plain.noise_step == pushed.noise_step  # its own random stream: the fault is drawn as before


def test_recorder_stores_executed_actions_and_settings(tmp_path, capsys):
    common = ["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "0",
              "--failures", "1", "--repo-id", "local/test", "--max-episode-steps", "40"]
    main([*common, "--root", str(tmp_path / "plain")])
    main([*common, "--root", str(tmp_path / "pushed"), "--perturbation-probability", "0.5",
          "--perturbation-position-std", "0.2"])
    info = json.loads((tmp_path / "pushed" / RECORDING_INFO).read_text())
    assert info["perturbation"] == {"probability": 0.5, "position_std": 0.2, "rotation_std": 0.05}
    assert json.loads((tmp_path / "plain" / RECORDING_INFO).read_text())["perturbation"] is None
    plain, pushed = (np.asarray(LeRobotDataset("local/test", root=tmp_path / n).hf_dataset.with_format("numpy")["action"])
                     for n in ("plain", "pushed"))
    assert plain.shape == pushed.shape and not np.allclose(plain, pushed)
    with pytest.raises(SystemExit):
        main([*common, "--root", str(tmp_path / "bad"), "--perturbation-probability", "2"])
    assert "perturbation probability must be in [0, 1]" in capsys.readouterr().err


def test_recorder_rejects_a_negative_probability(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "0", "--failures", "1",
              "--repo-id", "local/test", "--root", str(tmp_path / "ds"), "--perturbation-probability", "-0.1"])
    assert "perturbation probability must be in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
