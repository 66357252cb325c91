"""The demo reuses its earlier recording only when it is finished and matches the env's observations."""

import json

import pytest

from lerobot_hdflow.demo import dataset_is_complete
from sim_envs.env import OBSERVATION_VERSION
from sim_envs.record import RECORDING_INFO


def finished_recording(root, **summary):
    (root / "meta" / "episodes").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / RECORDING_INFO).write_text(json.dumps(summary))
    return root


def test_an_unfinished_recording_is_not_reused(tmp_path):
    assert not dataset_is_complete(tmp_path / "missing")
    (tmp_path / "partial" / "meta").mkdir(parents=True)
    assert not dataset_is_complete(tmp_path / "partial")


def test_a_finished_recording_of_this_observation_version_is_reused(tmp_path):
    assert dataset_is_complete(finished_recording(tmp_path / "ds", observation_version=OBSERVATION_VERSION))


def test_an_older_recording_is_refused_with_the_fix_and_left_alone(tmp_path):
    root = finished_recording(tmp_path / "ds")  # recorded before the version was stored: version 1
    before = (root / RECORDING_INFO).read_text()
    with pytest.raises(SystemExit, match=r"recorded with observation version 1 .* Move it away or delete it"):
        dataset_is_complete(root)
    assert (root / RECORDING_INFO).read_text() == before
