"""benchmarks/inference_sweep.py: each setting becomes lerobot-eval overrides on the same seeds, and its table."""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import inference_sweep  # noqa: E402


def sweep_args(**overrides):
    values = {"checkpoint": Path("ckpt"), "task": "one_leg", "randomness": "low", "episodes": 4, "batch_size": 2,
              "seed": 10_000, "label": "", "parallel": 2, **overrides}
    return argparse.Namespace(**values)


def test_a_setting_becomes_policy_overrides_and_the_seed_is_shared():
    args = sweep_args()
    plain = inference_sweep.eval_command(args, "", Path("out/a"))
    offset = inference_sweep.eval_command(args, "idm_target_offset=10, ode_steps=8", Path("out/b"))
    assert not any(a.startswith("--policy.") and a != "--policy.path=ckpt" and a != "--policy.device=cpu" for a in plain)
    assert offset[-2:] == ["--policy.idm_target_offset=10", "--policy.ode_steps=8"]
    assert offset[:-2] == [a.replace("out/a", "out/b") for a in plain]
    assert "--seed=10000" in plain and "--eval.n_episodes=4" in plain


def test_table_counts_episodes_by_phases_completed():
    rows = [{"setting": "(as saved)", "command": "c1", "seconds": 10.0, "success": 0.0, "phases": [1, 3, 3, 0]},
            {"setting": "idm_target_offset=5", "command": "c2", "seconds": 12.0, "success": 25.0, "phases": [5, 4, 1, 2]}]
    started = "2026-12-21T00:00:00+00:00", {**inference_sweep.machine_info(), "code": "abc1234", "load_average": (3.2, 1, 0)}
    text = inference_sweep.format_section(sweep_args(), rows, started)
    # The header's code and load are those the evaluations started with, not what the checkout holds at the end.
    assert "- date: 2026-12-21T00:00:00+00:00" in text and "- code: abc1234;" in text
    assert "load average at start 3.2, 1.0, 0.0" in text
    assert "| `(as saved)` | 0.0 | 1.75 | 0: 1, 1: 1, 2: 0, 3: 2, 4: 0, 5: 0 | 10 |" in text
    assert "| `idm_target_offset=5` | 25.0 | 3.00 | 0: 0, 1: 1, 2: 1, 3: 0, 4: 1, 5: 1 | 12 |" in text
    assert "- `c1`" in text and "- `c2`" in text and "2 setting(s) at a time" in text
