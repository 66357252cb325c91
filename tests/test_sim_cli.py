"""Command-line tools of sim_envs: expert evaluation, rollout rendering, and their errors for bad names."""

import json

import numpy as np
import pytest
from PIL import Image

from sim_envs import evaluate_expert, record, render
from sim_envs.env import VALID_OBS_TYPES, VALID_RANDOMNESS, VALID_TASKS
from sim_envs.experts import FAILURE_MODES

RECORD = ["--task", "one_leg", "--randomness", "low", "--obs-type", "state", "--successes", "1", "--failures", "1",
          "--root", "unused", "--repo-id", "local/x"]
EVALUATE = ["--task", "one_leg", "--randomness", "low"]
RENDER = ["--task", "one_leg", "--randomness", "low", "--out", "unused.png"]


def _with(argv, option, value):
    argv = list(argv)
    if option in argv:
        argv[argv.index(option) + 1] = value
    else:
        argv += [option, value]
    return argv


@pytest.mark.parametrize(
    ("tool", "argv", "option", "bad", "valid"),
    [
        (record, RECORD, "--task", "chair", VALID_TASKS),
        (record, RECORD, "--randomness", "extreme", VALID_RANDOMNESS),
        (record, RECORD, "--obs-type", "rgb", VALID_OBS_TYPES),
        (evaluate_expert, EVALUATE, "--task", "chair", VALID_TASKS),
        (evaluate_expert, EVALUATE, "--failure-mode", "explode", FAILURE_MODES),
        (render, RENDER, "--randomness", "extreme", VALID_RANDOMNESS),
    ],
    ids=lambda v: v.__name__.split(".")[-1] if hasattr(v, "__name__") else None,
)
def test_bad_names_list_valid_ones(tool, argv, option, bad, valid, capsys):
    with pytest.raises(SystemExit) as exc:
        tool.main(_with(argv, option, bad))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: invalid choice: '{bad}' (choose from " in err, err
    listed = err.split("(choose from ")[1].split(")")[0]
    # Python versions differ in quoting the choices; the list itself must be complete.
    assert [v.strip("'") for v in listed.split(", ")] == list(valid)


def test_record_rejects_empty_quota(capsys, tmp_path):
    with pytest.raises(SystemExit):
        record.main(_with(_with(_with(RECORD, "--successes", "0"), "--failures", "0"), "--root", str(tmp_path / "d")))
    assert "not both 0" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_render_rejects_unknown_format(capsys, tmp_path):
    with pytest.raises(SystemExit):
        render.main(["--task", "one_leg", "--randomness", "low", "--out", str(tmp_path / "x.gif")])
    assert "--out must end in one of .mp4, .png" in capsys.readouterr().err


def test_evaluate_expert_json(tmp_path, capsys):
    out = tmp_path / "res" / "expert.json"
    evaluate_expert.main(["--task", "one_leg", "--randomness", "low", "--episodes", "2", "--seed", "5",
                          "--max-episode-steps", "30", "--json", str(out)])
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["seeds"] == [5, 6]
    assert [e["seed"] for e in result["per_episode"]] == [5, 6]
    assert result["success_rate"] == np.mean([e["success"] for e in result["per_episode"]])
    assert all(e["steps"] <= 30 for e in result["per_episode"])
    assert all(0 <= e["phases_completed"] <= e["num_phases"] for e in result["per_episode"])
    assert len(result["phase_reached_rate"]) == result["num_phases"]
    assert "success rate:" in printed and result["command"].startswith("python -m sim_envs.evaluate_expert")


def test_evaluate_is_reproducible_by_seed():
    settings = record.EnvSettings("one_leg", "med", "state", max_episode_steps=15)
    a = evaluate_expert.evaluate(settings, 2, seed=3, progress=False)
    b = evaluate_expert.evaluate(settings, 2, seed=3, progress=False)
    assert a["per_episode"] == b["per_episode"]


def test_render_png_grid_and_mp4(tmp_path):
    png = tmp_path / "grid.png"
    outcome = render.main(["--task", "one_leg", "--randomness", "med", "--out", str(png), "--image-size", "32",
                           "--max-episode-steps", "12", "--keyframes", "4"])
    assert outcome["steps"] == 12
    # 4 key frames of (32, 64): front | wrist, in a 2-column grid.
    assert np.asarray(Image.open(png)).shape == (64, 128, 3)

    import av

    mp4 = tmp_path / "video.mp4"
    render.main(["--task", "one_leg", "--randomness", "med", "--out", str(mp4), "--image-size", "32",
                 "--max-episode-steps", "8"])
    with av.open(str(mp4)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 9  # 8 steps -> 9 observations, the final one included
    assert frames[0].shape == (32, 64, 3)


def test_keyframes_include_phase_completions():
    phases = [0, 0, 1, 1, 1, 2, 2, 2, 2, 3]
    assert render.keyframe_indices(phases, 4) == [0, 2, 5, 9]
    chosen = render.keyframe_indices(phases, 6)
    assert len(chosen) == 6 and {0, 2, 5, 9} <= set(chosen)
