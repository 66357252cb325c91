"""`make datasets` (sim_envs.datasets) in miniature: two cells in parallel, the results table, no overwrites."""

import json
import shutil

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from sim_envs.datasets import main, select_cells
from sim_envs.record import EPISODE_SUCCESS, RECORDING_INFO

# 320 steps: the plain one_leg expert succeeds in about 300, a failure runs to the limit.
MINI = ["--tasks", "one_leg", "--levels", "low", "med", "--successes", "1", "--failures", "1",
        "--max-episode-steps", "320", "--jobs", "2", "--workers-per-cell", "1"]


@pytest.fixture(scope="module")
def mini_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("datasets")
    args = [*MINI, "--root", str(base / "ds"), "--results-dir", str(base / "results")]
    return base, args, main(args)


def _files(root):
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(root.rglob("*")) if p.is_file()}


def test_every_cell_is_a_dataset_with_its_labels(mini_run):
    base, _, results = mini_run
    for level in ("low", "med"):
        root = base / "ds" / f"one_leg_{level}"
        ds = LeRobotDataset(f"local/one_leg_{level}", root=root)
        assert ds.num_episodes == 2 and ds.features["observation.state"]["shape"] == (21,)
        data = ds.hf_dataset.with_format("numpy")
        flags, episodes = np.asarray(data[EPISODE_SUCCESS]).ravel(), np.asarray(data["episode_index"])
        labels = [bool(flags[episodes == e][0]) for e in range(2)]
        assert all((flags[episodes == e] == labels[e]).all() for e in range(2))  # constant per episode
        assert sorted(labels) == [False, True]
        recording = json.loads((root / RECORDING_INFO).read_text())
        assert [e["success"] for e in recording["episodes"]] == labels
        assert recording["settings"]["obs_type"] == "state" and recording["repo_id"] == f"local/one_leg_{level}"
        row = results["cells"][f"one_leg/{level}"]
        assert row["status"] == "recorded" and row["episodes_written"] == 2
        assert row["frames_written"] == ds.num_frames
        assert row["plain_attempts"] + row["failure_mode_attempts"] == row["attempts"] == recording["attempts"]


def test_results_table_is_written(mini_run):
    base, _, results = mini_run
    table = (base / "results" / "datasets.md").read_text()
    assert "| one_leg/low |" in table and "| one_leg/med |" in table
    assert "nproc" in table and "load average" in table and results["machine_at_start"]["code"] in table
    assert json.loads((base / "results" / "datasets.json").read_text())["cells"].keys() == {"one_leg/low", "one_leg/med"}


def test_rerun_skips_complete_cells_without_touching_them(mini_run, capsys):
    base, args, _ = mini_run
    before = _files(base)
    assert main(args) is None
    assert "one_leg/low: complete" in capsys.readouterr().out
    assert _files(base) == before


def test_a_foreign_folder_at_a_cell_is_an_error(tmp_path, capsys):
    (tmp_path / "ds" / "one_leg_low").mkdir(parents=True)
    (tmp_path / "ds" / "one_leg_low" / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        main([*MINI, "--root", str(tmp_path / "ds"), "--results-dir", str(tmp_path / "results")])
    assert "one_leg_low exists but is not a complete recording" in capsys.readouterr().err
    assert not (tmp_path / "ds" / "one_leg_med").exists()  # checked before anything was recorded


def test_a_cell_recorded_under_another_observation_convention_is_an_error(mini_run, tmp_path, capsys):
    """A complete cell from before OBSERVATION_VERSION 2 (no version stored) is refused, not mixed or re-recorded."""
    base, _, _ = mini_run
    old = tmp_path / "ds" / "one_leg_low"
    shutil.copytree(base / "ds" / "one_leg_low", old)
    info = json.loads((old / RECORDING_INFO).read_text())
    del info["observation_version"]
    (old / RECORDING_INFO).write_text(json.dumps(info))
    before = _files(old)
    with pytest.raises(SystemExit):
        main([*MINI, "--root", str(tmp_path / "ds"), "--results-dir", str(tmp_path / "results")])
    err = capsys.readouterr().err
    assert "one_leg_low cannot be reused" in err and "observation version 1" in err and "delete it" in err
    assert _files(old) == before


def test_a_cell_recorded_with_another_seed_is_an_error_that_names_it(mini_run, capsys):
    base, args, _ = mini_run
    before = _files(base)
    with pytest.raises(SystemExit):
        main([*args, "--seed", "7"])
    err = capsys.readouterr().err
    assert "other settings (seed: recorded 0, asked 7)" in err and "delete it" in err
    assert _files(base) == before


def test_cells_follow_the_paper():
    cells = [c.key for c in select_cells(["one_leg", "cabinet"], ["low", "med", "high"], cabinet_high=False)]
    assert cells == ["one_leg/low", "one_leg/med", "one_leg/high", "cabinet/low", "cabinet/med"]
    assert "cabinet/high" in [c.key for c in select_cells(["cabinet"], ["high"], cabinet_high=True)]
    with pytest.raises(ValueError, match="cabinet-high"):
        select_cells(["cabinet"], ["high"], cabinet_high=False)
