"""benchmarks/demo_time.py: the split of the demo's training phase into its two stages."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import demo_time  # noqa: E402


def timed(*lines):
    return [(t, text + "\n") for t, text in lines]


def test_train_phase_is_split_at_the_stage_switch():
    lines = timed((0.0, "=== record ==="), (40.0, "=== train ==="), (41.0, "INFO ... Creating policy"),
                  (100.0, "INFO 2026-12-13 16:18:06 g_hdflow.py:233 HDFlow stage 2: world model frozen; ..."),
                  (130.0, "=== eval ==="))
    times = demo_time.phase_times(lines, {"record": 39.5, "train": 89.0, "eval": 20.0})
    assert times == {"record": 39.5, "stage 1 (world model)": 60.0, "stage 2 (planners)": 29.0, "eval": 20.0}


def test_reused_dataset_has_no_record_phase():
    lines = timed((0.0, "=== train ==="), (5.0, "HDFlow stage 2: world model frozen"))
    assert list(demo_time.phase_times(lines, {"train": 8.0, "eval": 1.0})) == [
        "stage 1 (world model)", "stage 2 (planners)", "eval"]


def test_a_run_without_the_stage_switch_is_an_error():
    lines = timed((0.0, "=== train ==="), (5.0, "End of training"))
    with pytest.raises(ValueError, match="stage 2"):
        demo_time.phase_times(lines, {"train": 8.0, "eval": 1.0})
