"""The demo (and the success table) reuse an earlier recording only when it is finished, matches the env's
observations and was recorded with the seed and episode limit asked for (the folder's name says the rest)."""

import json
from dataclasses import asdict

import pytest

from lerobot_hdflow.demo import dataset_is_complete
from sim_envs.env import OBSERVATION_VERSION
from sim_envs.record import RECORDING_INFO, EnvSettings

ASKED = {"task": "one_leg", "randomness": "low", "seed": 0, "max_episode_steps": None}


def finished_recording(root, **summary):
    (root / "meta" / "episodes").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / RECORDING_INFO).write_text(json.dumps(summary))
    return root


def as_recorded(seed=0, max_episode_steps=None, **fields):
    """A summary as sim_envs.record writes it for the demo's one_leg low recording."""
    settings = asdict(EnvSettings("one_leg", "low", "state", max_episode_steps=max_episode_steps))
    return {"observation_version": OBSERVATION_VERSION, "seed": seed, "settings": settings, **fields}


def test_an_unfinished_recording_is_not_reused(tmp_path):
    assert not dataset_is_complete(tmp_path / "missing", **ASKED)
    (tmp_path / "partial" / "meta").mkdir(parents=True)
    assert not dataset_is_complete(tmp_path / "partial", **ASKED)


def test_a_finished_recording_with_the_asked_settings_is_reused(tmp_path):
    assert dataset_is_complete(finished_recording(tmp_path / "ds", **as_recorded()), **ASKED)
    limited = finished_recording(tmp_path / "short", **as_recorded(seed=3, max_episode_steps=400))
    assert dataset_is_complete(limited, **{**ASKED, "seed": 3, "max_episode_steps": 400})


def test_an_older_recording_is_refused_with_the_fix_and_left_alone(tmp_path):
    root = finished_recording(tmp_path / "ds", **{**as_recorded(), "observation_version": 1})
    before = (root / RECORDING_INFO).read_text()
    with pytest.raises(SystemExit, match=r"recorded with observation version 1 .* Move it away or delete it"):
        dataset_is_complete(root, **ASKED)
    assert (root / RECORDING_INFO).read_text() == before


@pytest.mark.parametrize(("asked", "named"), [({"seed": 1}, r"seed: recorded 0, asked 1"),
                                              ({"max_episode_steps": 300},
                                               r"settings\.max_episode_steps: recorded None, asked 300"),
                                              ({"task": "lamp"}, r"settings\.task: recorded 'one_leg', asked 'lamp'")])
def test_a_recording_made_with_other_settings_is_refused_and_left_alone(tmp_path, asked, named):
    """Its folder name does not tell seeds or episode limits apart: reusing it would train on another recording
    than the one asked for."""
    root = finished_recording(tmp_path / "ds", **as_recorded())
    before = (root / RECORDING_INFO).read_text()
    with pytest.raises(SystemExit, match=named + r"\. Move it away or delete it .* or pass the --seed and "
                                                 r"--max-episode-steps it was recorded with, or another --out"):
        dataset_is_complete(root, **{**ASKED, **asked})
    assert (root / RECORDING_INFO).read_text() == before
