"""benchmarks/success_table.py: intervals, method flags, tables, resuming, and the harness end to end at a tiny budget."""

import json
import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import draccus
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import success_table  # noqa: E402

from lerobot_hdflow.configuration_hdflow import HDFlowConfig  # noqa: E402
from lerobot_hdflow.demo import CPU_POLICY_FLAGS  # noqa: E402

Z2 = success_table.Z_95 ** 2
METHOD_LABELS = {name: m.label for name, m in success_table.METHODS.items()}


def test_wilson_interval_matches_its_closed_forms():
    assert success_table.wilson_interval(0, 10) == pytest.approx((0.0, Z2 / (10 + Z2)))
    assert success_table.wilson_interval(10, 10) == pytest.approx((10 / (10 + Z2), 1.0))
    low, high = success_table.wilson_interval(25, 50)
    assert (low + high) / 2 == pytest.approx(0.5) and high - low == pytest.approx(
        2 * success_table.Z_95 * math.sqrt(0.25 / 50 + Z2 / (4 * 50**2)) / (1 + Z2 / 50))
    assert success_table.wilson_interval(9, 20) == pytest.approx((0.2582, 0.6579), abs=1e-4)
    # Exactly, not approximately: a bound a hair inside the rate would be a negative error bar in the plots.
    assert all(success_table.wilson_interval(0, n)[0] == 0.0 and success_table.wilson_interval(n, n)[1] == 1.0
               for n in range(1, 101))
    with pytest.raises(ValueError):
        success_table.wilson_interval(3, 2)


def test_difference_interval_matches_newcombes_worked_examples():
    # Newcombe (1998), "Interval estimation for the difference between independent proportions", method 10.
    for (s1, n1, s2, n2), expected in [((56, 70, 48, 80), (0.2, 0.0524, 0.3339)), ((9, 10, 3, 10), (0.6, 0.1705, 0.8090)),
                                       ((5, 56, 0, 29), (0.0893, -0.0381, 0.1926)),
                                       ((0, 10, 0, 20), (0.0, -0.1611, 0.2775))]:
        assert success_table.difference_interval(s1, n1, s2, n2) == pytest.approx(expected, abs=1e-4)
    diff, low, high = success_table.difference_interval(20, 20, 0, 20)
    assert diff == 1 and -1 <= low < 1 and high == pytest.approx(1.0)
    diff, low, high = success_table.difference_interval(7, 20, 3, 20)
    assert success_table.difference_interval(3, 20, 7, 20) == pytest.approx((-diff, -high, -low))  # sides swapped


def test_target_table_gives_each_hdflow_row_its_points_above_diffusion_policy_and_act():
    methods = [success_table.METHODS[name] for name in ("hdflow", "hd", "diffusion", "act", "bc_mlp")]
    cells = [("one_leg", "med"), ("lamp", "low")]
    rows = [{"method": m, "task": "one_leg", "level": "med", "successes": s, "episodes": n}
            for m, s, n in [("hdflow", 5, 40), ("hd", 10, 20), ("diffusion", 0, 20), ("bc_mlp", 0, 20)]]
    rows.append({"method": "hdflow", "task": "lamp", "level": "low", "successes": 0, "episodes": 20})
    text = success_table.format_target(rows, methods, cells)
    assert "| method | one_leg med | lamp low |" in text
    assert "| HDFlow (ours) | Diffusion Policy +12 [-5, +26] | not run |" in text
    assert "| HD: hierarchical diffusion | Diffusion Policy +50 [+24, +70] | not run |" in text
    assert "BC" not in text.split("|", 1)[1] and "Diffusion Policy (" not in text  # baselines are columns' words only
    rows.append({"method": "act", "task": "one_leg", "level": "med", "successes": 1, "episodes": 20})
    assert "| HDFlow (ours) | Diffusion Policy +12 [-5, +26]; ACT +8 [" in success_table.format_target(rows, methods, cells)
    assert success_table.format_target(rows[:1] + rows[3:4], methods, cells) == ""  # no baseline of the target ran
    from sim_bench_utils import machine_info

    runs = [{**r, "label": METHOD_LABELS[r["method"]], "seed": 0, "phases": 1.0, "eval_s_per_episode": 1.0,
             "train_s": 0, "eval_s": 0, "train_command": "t", "eval_command": "e"} for r in rows]
    section = success_table.format_section(success_table.parse_args(["main"]), runs, methods, cells,
                                           ("date", machine_info()), None, [])
    assert section.index("Phases completed") < section.index("Success points above") < section.index("Runs (")


def config_of(method: success_table.Method) -> HDFlowConfig:
    """The HDFlowConfig that a method's lerobot-train flags build, parsed as lerobot-train parses them (draccus)."""
    flags = [f"--{f.removeprefix('--policy.')}" for f in method.policy_flags(5000, 0.6, []) if f != "--policy.type=hdflow"]
    return draccus.parse(HDFlowConfig, args=[*flags, "--device=cpu"])


@pytest.mark.parametrize("name", [n for n, m in success_table.METHODS.items() if m.hdflow] + ["hdflow-K10", "hdflow-K30"])
def test_every_hdflow_row_is_a_valid_config_that_differs_from_the_recipe_only_where_named(name):
    method = success_table.resolve_methods("main", name, [])[0]
    config = config_of(method)
    assert config.world_model_steps == 3000
    for key, value in CPU_POLICY_FLAGS.items():
        expected = method.policy.get(key, value)
        assert getattr(config, key) == (getattr(HDFlowConfig, key) if expected is None else expected), key


def test_rows_name_their_variants_and_k_spans_the_same_plan():
    assert config_of(success_table.METHODS["fd"]).variant == "fd"
    assert config_of(success_table.METHODS["hdflow-no-contrastive"]).contrastive_weight == 0
    for k in (10, 20, 30):
        config = config_of(success_table.subgoal_method(k))
        assert config.num_subgoals == k and abs(config.num_subgoals * config.subgoal_interval - 400) <= k / 2
    # the recipe's own K is the hdflow row (its run folder and command), not a second training of it
    recipe = success_table.subgoal_method(20)
    assert recipe.name == "hdflow" and recipe.policy_flags(5000, 0.6, []) == \
        success_table.METHODS["hdflow"].policy_flags(5000, 0.6, [])
    both = success_table.resolve_methods("subgoals", "hdflow,hdflow-K20,hdflow-K10", [])
    assert [m.name for m in both] == ["hdflow", "hdflow-K10"]  # one row, one run folder
    args = success_table.parse_args(["subgoals", "--method-flag", "hdflow-K20:ode_steps=8", "--out", "o"])
    recipe_run, k10_run = success_table.plan_runs(args, both, [("one_leg", "low")])
    assert "--policy.ode_steps=8" in recipe_run.train_cmd and "--policy.ode_steps=8" not in k10_run.train_cmd
    with pytest.raises(SystemExit, match="unknown method 'hdflw'"):
        success_table.method_flags(["hdflw:ode_steps=8"])  # a typo is not dropped silently
    baseline = success_table.METHODS["act"].policy_flags(100, 0.6, ["chunk_size=10"])
    assert baseline[0] == "--policy.type=act" and baseline[-1] == "--policy.chunk_size=10"
    with pytest.raises(SystemExit, match="unknown method"):
        success_table.resolve_methods("main", "hdflow,nope", [])


def test_result_headers_name_the_torch_and_lerobot_that_ran():
    from importlib import metadata

    from sim_bench_utils import header, machine_info

    text = header("t", machine_info(), "cmd", "date")
    assert f"torch {metadata.version('torch')}, lerobot {metadata.version('lerobot')}, mujoco " in text


def test_table_has_intervals_episodes_and_phases_per_cell():
    methods = [success_table.METHODS["hdflow"], success_table.METHODS["bc_mlp"]]
    cells = [("one_leg", "low"), ("lamp", "low")]
    rows = [{"method": m.name, "task": t, "level": lv, "successes": s, "episodes": 20, "phases": p,
             "eval_s_per_episode": 10.0}
            for (m, (t, lv)), s, p in zip([(m, c) for m in methods for c in cells], [9, 0, 0, 20], [3.5, 1, 0.25, 4])]
    text = success_table.format_tables(rows, methods, cells)
    assert "| method | one_leg low | lamp low |" in text
    assert "| HDFlow (ours) | 45 [26, 66] (9/20) | 0 [0, 16] (0/20) |" in text
    assert "| BC (MLP, `bc_mlp`) | 0 [0, 16] (0/20) | 100 [84, 100] (20/20) |" in text
    assert "| HDFlow (ours) | 3.50 | 1.00 |" in text and "| BC (MLP, `bc_mlp`) | 0.25 | 4.00 |" in text
    planner = success_table.format_tables(rows, methods, cells, latency_ms={"hdflow": 88.4})
    assert "| HDFlow (ours) | 45 [26, 66] (9/20) | 0 [0, 16] (0/20) | 88 | 10 |" in planner
    assert "| BC (MLP, `bc_mlp`) | 0 [0, 16] (0/20) | 100 [84, 100] (20/20) | n/a | 10 |" in planner
    unfinished = success_table.format_tables(rows[:3], methods, cells, latency_ms={"hdflow": 88.4})
    assert "| BC (MLP, `bc_mlp`) | 0 [0, 16] (0/20) | not run | n/a | 10 |" in unfinished
    assert "| BC (MLP, `bc_mlp`) | 0.25 | not run |" in unfinished


def test_training_seeds_are_separate_runs_pooled_per_cell_with_each_seed_shown():
    args = success_table.parse_args(["ablation", "--seeds", "0,3", "--out", "o"])
    methods = [success_table.METHODS["hdflow"], success_table.METHODS["hdflow-no-ebm"]]
    runs = success_table.plan_runs(args, methods, [("one_leg", "low")])
    assert [(r.method.name, r.seed) for r in runs] == [("hdflow", 0), ("hdflow", 3), ("hdflow-no-ebm", 0),
                                                       ("hdflow-no-ebm", 3)]
    assert runs[1].train_dir == Path("o/runs/one_leg_low/hdflow_steps5000_bs32_seed3/train")
    assert "--seed=3" in runs[1].train_cmd and "--seed=30000" in runs[1].eval_cmd  # the same env seeds for both
    rows = [{"method": "hdflow", "task": "one_leg", "level": "low", "seed": seed, "successes": s, "episodes": 20,
             "phases": p, "eval_s_per_episode": e} for seed, s, p, e in [(0, 2, 3.0, 10.0), (3, 5, 4.0, 20.0)]]
    (cell,) = success_table.pool_seeds(rows)
    assert (cell["successes"], cell["episodes"], cell["phases"], cell["eval_s_per_episode"]) == (7, 40, 3.5, 15.0)
    assert cell["per_seed"] == [(0, 2, 20, 3.0), (3, 5, 20, 4.0)]
    text = success_table.format_tables([cell], methods[:1], [("one_leg", "low")], by_seed=True)
    assert "| HDFlow (ours) | 18 [9, 32] (7/40; seed 0: 2/20; seed 3: 5/20) |" in text
    assert "| HDFlow (ours) | 3.50 (seed 0: 3.00; seed 3: 4.00) |" in text
    assert "the same env seeds, so the pooled interval" in text
    one_seed = success_table.format_tables(success_table.pool_seeds(rows[:1]), methods[:1], [("one_leg", "low")])
    assert "| HDFlow (ours) | 10 [3, 30] (2/20) |" in one_seed and "pooled interval" not in one_seed
    assert "| HDFlow (ours) | 3.00 |" in one_seed
    for bad in ("0,x", "1,1"):
        with pytest.raises(SystemExit, match="--seeds"):
            success_table.parse_args(["main", "--seeds", bad])
    with pytest.raises(SystemExit, match="--seed is now two flags: --seeds .* and --record-seed"):
        success_table.parse_args(["main", "--seed", "1"])  # not argparse's abbreviation of --seeds


def test_readme_block_is_replaced_and_the_rest_kept(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# Results\n\nintro\n")
    success_table.replace_readme_block(readme, "main", "first ![p](main_success.png)\n", "success_table")
    success_table.replace_readme_block(readme, "planner", "planner table\n", "success_table")
    success_table.replace_readme_block(readme, "main", "second\n", "success_table")
    text = readme.read_text()
    assert text.startswith("# Results\n\nintro\n") and "first" not in text and "planner table" in text
    assert text.count("<!-- success_table:main -->") == 1 and "second" in text
    success_table.replace_readme_block(readme, "main", "third ![p](main_success.png)\n", "success_table")
    assert "](success_table/main_success.png)" in readme.read_text()


def test_figures_are_named_after_their_cells_and_date_so_a_later_section_keeps_an_earlier_ones():
    results, cells = Path("results"), [("one_leg", "low"), ("lamp", "low")]
    first = success_table.figure_path(results, "main", cells, "2026-12-22T09:30:44+00:00", "success")
    assert first == results / "main_one_leg_low_lamp_low_20261222T093044_success.png"
    assert success_table.figure_path(results, "main", cells, "2026-12-22T09:30:45+00:00", "success") != first
    assert success_table.figure_path(results, "main", [("one_leg", "med")], "2026-12-22T09:30:44+00:00",
                                     "success") != first
    # The stamp is the header's UTC date whatever offset the date carries.
    assert success_table.figure_path(results, "main", cells, "2026-12-22T10:30:44+01:00", "success") == first


def test_a_run_is_reused_only_when_its_command_is_the_same(tmp_path):
    folder, log = tmp_path / "train", tmp_path / "train.log"
    cmd = [sys.executable, "-c", f"import pathlib; pathlib.Path({str(folder)!r}).mkdir(); "
                                 f"pathlib.Path({str(folder / 'done')!r}).write_text('x')"]
    assert success_table.run_logged(cmd, folder / "done", folder, log, {}) > 0
    assert success_table.run_logged(cmd, folder / "done", folder, log, {}) == 0.0  # reused
    with pytest.raises(SystemExit, match="another command"):
        success_table.run_logged([*cmd[:2], cmd[2] + " "], folder / "done", folder, log, {})
    (folder / "done").unlink()
    with pytest.raises(SystemExit, match="incomplete"):
        success_table.run_logged(cmd, folder / "done", folder, log, {})


def section_figures(section: str) -> list[str]:
    """The PNG files a results section shows, in order."""
    return re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", section)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_main_and_planner_tables_at_a_tiny_budget(tmp_path, monkeypatch):
    """Recording, lerobot-train and lerobot-eval of a method pair, the files each table writes, and a planner
    table that reuses the main table's HDFlow run."""
    common = ["--cells", "one_leg:low", "--steps", "4", "--batch-size", "4", "--episodes", "2", "--episode-length",
              "20", "--successes", "2", "--failures", "1", "--perturbation", "0", "--max-episode-steps", "400",
              "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
              "--results-dir", str(tmp_path / "results" / "success_table"),
              # HDFlow's and FD's DDPM in 10 steps instead of 100: a test needs the harness, not good plans
              "--method-flag", "hdflow:num_inference_steps=10", "--method-flag", "fd:num_inference_steps=10"]
    rows = success_table.main(["main", "--methods", "hdflow,bc_mlp", "--trace-steps", "12", *common])
    results = tmp_path / "results" / "success_table"
    assert [(r["method"], r["episodes"]) for r in rows] == [("hdflow", 2), ("bc_mlp", 2)]
    for row in rows:
        raw_name = f"{row['method']}_steps4_bs4_seed0_eval_ep2_seed30000_len20.json"
        raw = json.loads((results / "main" / "one_leg_low" / raw_name).read_text())
        assert raw == json.loads(Path(row["eval_info"]).read_text()) and raw["overall"]["n_episodes"] == 2
        kept_command = (results / "main" / "one_leg_low" / raw_name).with_suffix(".command").read_text()
        assert kept_command == row["train_command"] + "\n"  # what --collected checks the recipe by
        assert shlex.split(row["train_command"])[0] == "lerobot-train" and "--steps=4" in row["train_command"]
        assert "--seed=30000" in row["eval_command"] and "--eval.n_episodes=2" in row["eval_command"]
    table = (results / "main.md").read_text()
    for row in rows:
        assert re.search(rf"\| {re.escape(METHOD_LABELS[row['method']])} \| \d+ \[\d+, \d+\] \({row['successes']}/2\) \|", table)
    stamp = re.search(r"- date: (\S+)", table).group(1).replace("-", "").replace(":", "")[:15]
    first_figures = section_figures(table)
    assert first_figures == [f"main_one_leg_low_{stamp}_success.png", f"main_one_leg_low_{stamp}_planned_subgoals.png"]
    first_bytes = [(results / png).read_bytes() for png in first_figures]
    assert all(b[:8] == b"\x89PNG\r\n\x1a\n" for b in first_bytes)

    # The table so far of a larger grid: ACT and training seed 1 have not run, and --finished-only runs neither.
    # Its header names the MUJOCO_GL the runs get (egl) when the caller's shell sets none.
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    so_far = success_table.main(["main", "--methods", "hdflow,act,bc_mlp", "--seeds", "0,1", "--finished-only",
                                 "--trace-steps", "12", *common])
    assert [(r["method"], r["seed"], r["train_s"], r["eval_s"]) for r in so_far] == [("hdflow", 0, 0, 0),
                                                                                      ("bc_mlp", 0, 0, 0)]
    section = (results / "main.md").read_text().split("# Success table")[-1]
    assert f"| {METHOD_LABELS['act']} | not run |" in section and "training seeds 0, 1" in section
    assert "MUJOCO_GL=egl" in section
    for row in so_far:  # a cell shows which seeds its count comes from, though only one has finished
        assert f"({row['successes']}/2; seed 0: {row['successes']}/2) |" in section
    # The new section on the same cell draws its own figures; the first section's stay as they were.
    assert not set(section_figures(section)) & set(first_figures)
    assert [(results / png).read_bytes() for png in first_figures] == first_bytes
    assert not (tmp_path / "out" / "runs" / "one_leg_low" / "act_steps4_bs4_seed0").exists()
    assert not (tmp_path / "out" / "runs" / "one_leg_low" / "hdflow_steps4_bs4_seed1").exists()

    planner = success_table.main(["planner", "--methods", "hdflow,fd", "--latency-repeats", "2", *common])
    assert planner[0]["train_s"] == 0.0 and planner[0]["eval_s"] == 0.0  # the main table's HDFlow run, reused
    assert planner[1]["train_s"] > 0
    section = (results / "planner.md").read_text()
    line = next(x for x in section.splitlines() if x.startswith("| FD: flat diffusion | "))
    assert float(line.split("|")[3]) > 0  # ms per planning step
    assert re.search(r"load average just before was \d+\.\d on \d+ cores", section)
    latency_plot = next(png for png in section_figures(section) if png.endswith("_latency_vs_success.png"))
    assert latency_plot.startswith("planner_one_leg_low_") and (results / latency_plot).is_file()
    readme = (results.parent / "README.md").read_text()
    assert "<!-- success_table:main -->" in readme and "<!-- success_table:planner -->" in readme
    assert f"](success_table/{latency_plot})" in readme


def recipe_command(method: str, **spelled: str) -> str:
    """The training command the harness gives `method` now at 5000 steps, with flags re-spelled as `spelled` says."""
    flags = success_table.METHODS[method].policy_flags(5000, 0.6, [])
    flags = [spelled.get(f.removeprefix("--policy.").split("=")[0], f) for f in flags]
    return shlex.join(["lerobot-train", *flags, "--policy.device=cpu", "--steps=5000"])


def keep_evaluation(folder: Path, name: str, successes: list[bool], phases: list[float], command: str | None = ""
                    ) -> None:
    """A kept eval_info file and the training command beside it (by default the method's current one; None: none)."""
    folder.mkdir(parents=True, exist_ok=True)
    info = {"per_task": [{"metrics": {"successes": successes, "sum_rewards": phases}}],
            "overall": {"eval_s": 10.0 * len(successes)}}
    (folder / name).write_text(json.dumps(info))
    if command is not None:
        (folder / name).with_suffix(".command").write_text((command or recipe_command(name.split("_steps")[0])) + "\n")


def test_collected_table_pools_every_kept_run_at_the_budget_and_says_what_it_left_out(tmp_path):
    results = tmp_path / "results" / "success_table"
    cell = results / "main" / "lamp_med"
    # Seed 0 evaluated as two halves of env seeds 30000-30019, and once more on the first ten (an overlap).
    keep_evaluation(cell, "hdflow_steps5000_bs32_seed0_eval_ep10_seed30000.json", [True] + [False] * 9, [2.0] * 10)
    keep_evaluation(cell, "hdflow_steps5000_bs32_seed0_eval_ep10_seed30010.json", [False] * 10, [1.0] * 10)
    keep_evaluation(cell, "hdflow_steps5000_bs32_seed0_eval_ep5_seed30000.json", [True] * 5, [7.0] * 5)
    # Seed 1's command spells the recipe's settings otherwise (true for True, 1e-3 for 0.001): the same recipe.
    keep_evaluation(cell, "hdflow_steps5000_bs32_seed1_eval_ep20_seed30000.json", [True] * 2 + [False] * 18, [3.0] * 20,
                    recipe_command("hdflow", idm_ema="--policy.idm_ema=true",
                                   optimizer_lr="--policy.optimizer_lr=1e-3"))
    # Seed 2 acted with the IDM's live weights (an earlier recipe); act seed 3 kept no command.
    keep_evaluation(cell, "hdflow_steps5000_bs32_seed2_eval_ep20_seed30000.json", [True] * 20, [7.0] * 20,
                    recipe_command("hdflow", idm_ema="--policy.idm_ema=False"))
    keep_evaluation(cell, "act_steps5000_bs32_seed3_eval_ep20_seed30000.json", [True] * 20, [7.0] * 20, None)
    keep_evaluation(cell, "act_steps5000_bs32_seed0_eval_ep20_seed30000.json", [False] * 20, [0.0] * 20)
    keep_evaluation(cell, "act_steps5000_bs32_seed1_eval_ep20_seed30000_session9.json", [True] * 20, [7.0] * 20)
    keep_evaluation(cell, "act_steps2000_bs32_seed1_eval_ep20_seed30000.json", [True] * 20, [7.0] * 20)
    keep_evaluation(cell, "act_steps5000_bs32_seed2_eval_ep20_seed30010.json", [True] * 20, [7.0] * 20)
    args = success_table.parse_args(["main", "--collected", "--episodes", "20", "--methods", "hdflow,act",
                                     "--cells", "lamp:med,one_leg:low", "--results-dir", str(results)])
    methods = success_table.resolve_methods("main", "hdflow,act", [])
    rows, counted, left_out = success_table.collect_rows(args, methods, [("lamp", "med"), ("one_leg", "low")])
    assert [(r["method"], r["seed"], r["successes"], r["episodes"], r["phases"]) for r in rows] == [
        ("hdflow", 0, 1, 20, 1.5), ("hdflow", 1, 2, 20, 3.0), ("act", 0, 0, 20, 0.0)]
    assert counted[0].endswith("`main/lamp_med/hdflow_steps5000_bs32_seed0_eval_ep10_seed30000.json` + "
                               "`main/lamp_med/hdflow_steps5000_bs32_seed0_eval_ep10_seed30010.json`")
    reasons = {line.split("`")[1].split("/")[-1]: line.split(": ", 1)[1] for line in left_out}
    assert reasons == {
        "hdflow_steps5000_bs32_seed0_eval_ep5_seed30000.json": "overlaps the env seeds of one counted",
        "act_steps5000_bs32_seed1_eval_ep20_seed30000_session9.json":
            "not named as a run's evaluation: a rerun or a variant kept beside one",
        "act_steps2000_bs32_seed1_eval_ep20_seed30000.json": "another budget: steps, batch or episode limit",
        "act_steps5000_bs32_seed2_eval_ep20_seed30010.json": "env seeds outside 30000-30019",
        "hdflow_steps5000_bs32_seed2_eval_ep20_seed30000.json":
            "trained with other policy settings than the method's current ones (idm_ema: false then, true now)",
        "act_steps5000_bs32_seed3_eval_ep20_seed30000.json":
            "no training command kept beside it (`act_steps5000_bs32_seed3_eval_ep20_seed30000.command`): its "
            "settings are unknown"}
    readme = results.parent / "README.md"
    readme.write_text("# Results\n\n<!-- success_table:main -->\nlatest run\n<!-- /success_table:main -->\n")
    success_table.main(["main", "--collected", "--episodes", "20", "--methods", "hdflow,act", "--cells", "lamp:med",
                        "--results-dir", str(results)])
    text = readme.read_text()
    assert "latest run" in text and text.count("<!-- success_table:main-collected -->") == 1
    assert "| HDFlow (ours) | 8 [3, 20] (3/40; seed 0: 1/20; seed 1: 2/20) |" in text
    assert "| HDFlow (ours) | 2.25 (seed 0: 1.50; seed 1: 3.00) |" in text
    assert "](success_table/main_collected_phases.png)" in text and (results / "main_collected_phases.png").is_file()
    assert "Left out:" in (results / "main_collected.md").read_text()
    assert "`success_table/main_collected.md`" in text  # named from the README's folder
    with pytest.raises(SystemExit, match="no kept evaluation"):
        success_table.main(["main", "--collected", "--cells", "one_leg:low", "--results-dir", str(results)])
    with pytest.raises(SystemExit, match="pass one"):
        success_table.parse_args(["main", "--collected", "--finished-only"])
