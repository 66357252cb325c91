"""The expert recorder: labels from the env, LeRobotDataset v3 output, determinism, overwrite safety."""

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from sim_envs.env import OBSERVATION_VERSION
from sim_envs.record import (
    EPISODE_SUCCESS,
    RECORDING_INFO,
    AttemptScheduler,
    EnvSettings,
    attempt_seeds,
    main,
    record,
)

STATE = EnvSettings(task="one_leg", randomness="low", obs_type="state")


def _columns(root, repo_id="local/test"):
    ds = LeRobotDataset(repo_id, root=root)
    data = ds.hf_dataset.with_format("numpy")
    return ds, {key: np.asarray(data[key]) for key in data.column_names}


def _per_episode(columns, key):
    episodes = columns["episode_index"]
    return [columns[key][episodes == e] for e in np.unique(episodes)]


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory):
    """One success and one failure at full episode length, recorded in-process."""
    root = tmp_path_factory.mktemp("rec") / "one_leg_low"
    summary = record(STATE, successes=1, failures=1, root=root, repo_id="local/test", seed=0, progress=False)
    return root, summary


def test_dataset_has_both_labels_from_env(state_dataset):
    root, summary = state_dataset
    ds, cols = _columns(root)
    assert ds.num_episodes == 2
    assert ds.fps == 10
    for key in ("observation.state", "observation.environment_state", "action", "next.reward", "next.done",
                "next.success", EPISODE_SUCCESS):
        assert key in ds.features
    assert ds.features["observation.state"]["shape"] == (21,)
    assert ds.features["action"]["shape"] == (8,)
    assert ds.features[EPISODE_SUCCESS] == {"dtype": "bool", "shape": (1,), "names": None}

    labels = []
    for flag, success, done in zip(_per_episode(cols, EPISODE_SUCCESS), _per_episode(cols, "next.success"),
                                   _per_episode(cols, "next.done"), strict=True):
        flag, success, done = flag.ravel(), success.ravel(), done.ravel()
        assert (flag == flag[0]).all(), "episode_success must be constant over an episode"
        assert flag[0] == success[-1], "the label is the env's is_success at the last step"
        assert done[-1] and not done[:-1].any()
        labels.append(bool(flag[0]))
    assert sorted(labels) == [False, True]
    assert [e["success"] for e in summary["episodes"]] == labels
    assert (root / RECORDING_INFO).exists()
    assert summary["observation_version"] == OBSERVATION_VERSION
    assert ds[0]["task"] == ds.meta.tasks.index[0]  # the task string is stored with every frame
    assert isinstance(ds[0]["task"], str) and ds[0]["task"]


def test_same_seed_same_data_with_workers(state_dataset, tmp_path):
    root, summary = state_dataset
    other = tmp_path / "again"
    record(STATE, successes=1, failures=1, root=other, repo_id="local/test", seed=0, num_workers=2,
           progress=False)
    _, a = _columns(root)
    _, b = _columns(other)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    again = json.loads((other / RECORDING_INFO).read_text())
    assert again["episodes"] == summary["episodes"]


def test_cli_with_workers_prints_no_runpy_warning(tmp_path):
    """``python -m sim_envs.record --num-workers 2`` (the demo's call) keeps stderr free of runpy's warning."""
    out = subprocess.run(
        [sys.executable, "-m", "sim_envs.record", "--task", "one_leg", "--randomness", "low", "--obs-type", "state",
         "--successes", "0", "--failures", "1", "--root", str(tmp_path / "ds"), "--repo-id", "local/test",
         "--num-workers", "2", "--max-episode-steps", "30"],
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "found in sys.modules" not in out.stderr, out.stderr


def test_refuses_to_overwrite_then_overwrites(state_dataset, tmp_path):
    root, _ = state_dataset
    target = tmp_path / "ds"
    target.mkdir()
    (target / "keep.txt").write_text("user data")
    args = ["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "0",
            "--failures", "1", "--max-episode-steps", "5", "--root", str(target), "--repo-id", "local/test"]
    with pytest.raises(SystemExit):
        main(args)
    assert (target / "keep.txt").read_text() == "user data"

    main([*args, "--overwrite"])
    assert not (target / "keep.txt").exists()
    ds, cols = _columns(target)
    assert ds.num_episodes == 1 and len(cols["index"]) == 5
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary directories left behind"


def test_refusal_message(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "x").write_text("")
    with pytest.raises(SystemExit):
        main(["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "1",
              "--failures", "0", "--root", str(tmp_path / "ds"), "--repo-id", "local/test"])
    assert "already exists and is not empty; pass --overwrite" in capsys.readouterr().err


def test_interrupted_recording_leaves_nothing(tmp_path, monkeypatch):
    import sim_envs.record as rec

    def boom(dataset, frames):
        raise KeyboardInterrupt

    monkeypatch.setattr(rec, "write_episode", boom)
    with pytest.raises(KeyboardInterrupt):
        record(EnvSettings("one_leg", "low", "state", max_episode_steps=5), 0, 1, tmp_path / "ds",
               "local/test", progress=False)
    assert list(tmp_path.iterdir()) == []


class _ScriptedSuccess(gym.Wrapper):
    """Ends every episode after 4 steps with is_success decided by the env seed, not by the expert."""

    def reset(self, *, seed=None, options=None):
        self._succeeds, self._t = seed % 3 == 0, 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        info = {**info, "is_success": self._succeeds and self._t == 4}
        return obs, reward, self._t == 4 and self._succeeds, self._t == 4, info


def test_labels_follow_env_not_intent(tmp_path, monkeypatch):
    settings = EnvSettings("one_leg", "low", "state")
    real_make = EnvSettings.make
    monkeypatch.setattr(EnvSettings, "make", lambda self: _ScriptedSuccess(real_make(self)))
    summary = record(settings, successes=2, failures=3, root=tmp_path / "ds", repo_id="local/test", seed=0,
                     progress=False)
    kept = summary["episodes"]
    assert sum(e["success"] for e in kept) == 2 and sum(not e["success"] for e in kept) == 3
    for e in kept + summary["discarded_attempts"]:
        assert e["success"] == (e["env_seed"] % 3 == 0)
    # Attempts are written in order; extra episodes of a full label are discarded, not relabelled.
    assert [e["attempt_index"] for e in kept] == sorted(e["attempt_index"] for e in kept)
    # The scripted wrapper ignores the expert: with seed 0 an attempted failure succeeds and attempted
    # successes fail, and they are kept under the label the env gave them.
    assert any(e["attempted_failure_mode"] is not None and e["success"] for e in kept)
    assert any(e["attempted_failure_mode"] is None and not e["success"] for e in kept)
    _, cols = _columns(tmp_path / "ds")
    assert [bool(f.ravel()[0]) for f in _per_episode(cols, EPISODE_SUCCESS)] == [e["success"] for e in kept]


def test_scheduler_is_deterministic_and_follows_quotas():
    modes = ("noise_burst", "early_stop")
    a, b = AttemptScheduler(7, modes), AttemptScheduler(7, modes)
    block = a.block(3, 2)
    assert block == b.block(3, 2)
    assert sum(x.failure_mode is None for x in block) == 3
    assert {x.failure_mode for x in block} - {None} <= set(modes)
    assert [x.index for x in a.block(0, 40)] == list(range(5, 5 + 16))  # blocks are capped
    assert all(x.failure_mode is not None for x in a.block(0, 2))
    assert len({x.env_seed for x in AttemptScheduler(7, modes).block(10, 0)}) == 10
    # Different base seeds give unrelated episodes, not the same ones shifted by one.
    seeds_7 = {attempt_seeds(7, k) for k in range(20)}
    assert not seeds_7 & {attempt_seeds(8, k) for k in range(20)}


def test_pixels_recording_writes_videos(tmp_path):
    settings = EnvSettings("one_leg", "low", "pixels_state", image_size=32, max_episode_steps=6)
    record(settings, successes=0, failures=1, root=tmp_path / "ds", repo_id="local/test", progress=False)
    ds = LeRobotDataset("local/test", root=tmp_path / "ds")
    assert set(ds.meta.video_keys) == {"observation.images.front", "observation.images.wrist"}
    assert ds.num_frames == 6
    item = ds[5]
    assert item["observation.images.front"].shape == (3, 32, 32)
    assert item["observation.images.wrist"].shape == (3, 32, 32)
    assert item["observation.state"].shape == (21,)
    assert not item[EPISODE_SUCCESS]


def test_depth_cameras_are_depth_videos(tmp_path):
    settings = EnvSettings("one_leg", "low", "pixels", image_size=32, use_depth=True, max_episode_steps=3)
    env = settings.make()
    try:
        env.reset(seed=0)
        expected_mm = 1000.0 * env.unwrapped._observation()["pixels"]["front_depth"][..., 0]
    finally:
        env.close()
    record(settings, successes=0, failures=1, root=tmp_path / "ds", repo_id="local/test", progress=False)
    ds = LeRobotDataset("local/test", root=tmp_path / "ds")
    assert set(ds.meta.depth_keys) == {"observation.images.front_depth", "observation.images.wrist_depth"}
    depth = ds[0]["observation.images.front_depth"].numpy()
    assert depth.shape == (1, 32, 32)
    # 12-bit log quantisation: a few mm of error at table distances (a few edge pixels are off by more).
    close = np.abs(depth[0] - expected_mm) <= 5.0 + 0.02 * expected_mm
    assert close.mean() > 0.98


def test_gives_up_cleanly_when_a_label_never_comes(tmp_path, capsys):
    # 5 steps are far too few to assemble anything: no success can come.
    with pytest.raises(SystemExit) as exc:
        main(["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "1",
              "--failures", "0", "--max-episode-steps", "5", "--max-attempts", "3", "--root", str(tmp_path / "ds"),
              "--repo-id", "local/test"])
    assert exc.value.code == 1
    assert "Gave up after 3 attempts with 0/1 successes" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
