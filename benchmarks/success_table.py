"""The paper's success tables on our suite: HDFlow against LeRobot's baselines and against its own variants.

Every table is one command. It records the `state` dataset of each task/level cell once (the demo's recorder and
settings; a complete recording is reused, never overwritten), trains every method on it through `lerobot-train` with
the same step budget, batch size and seeds, evaluates every checkpoint through `lerobot-eval` on the same env seeds
and number of episodes, and writes to ``--results-dir`` (default benchmarks/results/success_table/):

- ``<table>.md``: the table in the paper's layout (methods x task/level: success % with its 95% Wilson interval and
  the episodes solved), phases completed per episode, where Diffusion Policy or ACT ran beside HDFlow rows each
  HDFlow row's success points above them with the difference's 95% interval (the target's measure), the budgets,
  every command, machine and date (appended: earlier sections stay); the same section replaces this table's block
  in benchmarks/results/README.md;
- ``<table>/<task>_<level>/<method>_steps<S>_bs<B>_seed<n>_eval_ep<E>_seed<e>[_len<L>].json``: each evaluation's
  raw eval_info.json, named after its run's folders (n the training seed, E episodes from env seed e), so runs with
  other budgets never replace each other's (with several ``--seeds`` each method is trained and evaluated once
  per seed, and a cell pools the seeds' episodes and lists each seed's count, the spread the pooled interval does
  not show);
- PNG plots, named after the table, the section's cells and its date (``<cells>_<date>`` e.g.
  ``one_leg_low_lamp_low_20261222T093044``), so that a later section never replaces the figures an earlier one
  shows: ``<table>_<cells>_<date>_success.png`` (bars with intervals); ``planner_<cells>_<date>_latency_vs_success.png``
  (planner table); ``main_<cells>_<date>_planned_subgoals.png`` (main table: one episode's planned subgoals against
  the path taken, see success_figures.planned_subgoals).

Tables (methods and default cells; ``--methods`` and ``--cells`` choose others):

- ``main``: HDFlow, LeRobot's Diffusion Policy (``diffusion``) and ACT (``act``), plain behaviour cloning
  (``bc_mlp``, ours: LeRobot has none), and HDFlow's variants hd, hf, fd; one_leg and lamp at low and med.
- ``planner``: hdflow, hd, hf, fd with success and ms per planning step (the paper's "Choice of Generative Model",
  on lamp low).
- ``ablation``: HDFlow with its components removed one after another, as in the paper: manifold projection, then
  EBM guidance, then the contrastive world-model loss (one_leg and lamp, low).
- ``subgoals``: HDFlow with K subgoals over the same plan span (H = span / K; ``--subgoal-counts``).

Sizes and settings. HDFlow runs the demo's CPU recipe (lerobot_hdflow.demo.CPU_POLICY_FLAGS); its variants change
only what the variant needs. LeRobot's baselines keep their defaults (optimiser, schedule, horizons) except the sizes
below, scaled for a 2-core CPU like HDFlow's, and Diffusion Policy samples with DDIM in 10 steps (100 DDPM steps per
8 actions on the CPU would take hours per table); ACT's chunk is 20 steps (2 s at the recordings' 10 fps, as ACT's
100 at 50 Hz). ``--method-flag METHOD:NAME=VALUE`` changes any of them. Evaluation seeds (``--eval-seed``, default
30000) are disjoint from the seeds HDFlow's CPU recipe was chosen on (10000, 20000: inference_sweep.md).

    python benchmarks/success_table.py main                                  # the 2 x 2 grid, all methods
    python benchmarks/success_table.py planner --cells one_leg:low --episodes 20
    python benchmarks/success_table.py main --methods hdflow,act --steps 2000 --episodes 10

A cell whose checkpoint or evaluation exists under ``--out`` with the same command is reused, so an interrupted
table resumes; one made by another command is an error (pass another --out), never overwritten. ``--finished-only``
writes the table of what has finished so far (the rest "not run") without recording, training or evaluating: for
a grid that takes days, or one still running. ``--collected`` writes the cumulative table of every evaluation kept
under ``--results-dir`` at the budget given (each training seed once, its halves pooled; reruns kept under another
name, and runs whose kept training command sets the policy otherwise than the method does now, are left out and
listed) to ``<table>_collected.md``, its bars of success and of phases completed, and its own README block: the table
over every session's runs of the current recipe, where each run's section shows only the runs it made.

    python benchmarks/success_table.py main --collected --episodes 20
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now  # noqa: E402

from lerobot_hdflow.configuration_hdflow import HDFlowConfig  # noqa: E402
from lerobot_hdflow.demo import (  # noqa: E402
    CPU_POLICY_FLAGS,
    dataset_is_complete,
    eval_command,
    hdflow_policy_flags,
    record_command,
    train_command,
)

Z_95 = 1.959963984540054  # the standard normal's 97.5% quantile
NOT_RUN = "not run"
TARGET_BASELINES = ("diffusion", "act")  # the target: HDFlow at least 20 points above each


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a success probability from `successes` of `n` Bernoulli trials."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 (or n) successes the bound is exactly 0 (1); rounding can put it a hair inside, above the rate itself.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    return low, 1.0 if successes == n else min(1.0, centre + half)


def difference_interval(successes: int, n: int, other_successes: int, other_n: int,
                        z: float = Z_95) -> tuple[float, float, float]:
    """p - p_other and its interval by Newcombe's hybrid score method (1998, method 10): each side's distance to
    its Wilson bound, combined in quadrature. Unlike the Wald interval (p - q +- z * its standard error) it stays
    inside [-1, 1] and keeps its width at 0 or 20 of 20, where the Wald interval shrinks to a point."""
    p, q = successes / n, other_successes / other_n
    (low, high), (other_low, other_high) = wilson_interval(successes, n, z), wilson_interval(other_successes, other_n, z)
    return (p - q, p - q - math.hypot(p - low, other_high - q), p - q + math.hypot(high - p, q - other_low))


def paired_sign_test(wins: int, losses: int) -> float:
    """Two-sided exact p for `wins` episodes solved by one policy only against `losses` solved by the other only, on
    the same env seeds (McNemar's exact test): with no difference each such episode goes either way with chance 1/2.
    Episodes both or neither solve say nothing about the difference, so they do not enter."""
    n, k = wins + losses, min(wins, losses)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0


@dataclass(frozen=True)
class Method:
    """A row of a table: how lerobot-train is told to build the policy."""

    name: str  # folder and --methods name
    label: str  # the table's row label
    policy: dict = field(default_factory=dict)  # --policy.NAME=VALUE (hdflow: on top of the CPU recipe)
    hdflow: bool = False

    def policy_flags(self, steps: int, world_model_fraction: float, extra: list[str]) -> list[str]:
        flags = hdflow_policy_flags(steps, world_model_fraction) if self.hdflow else []
        drop = {k for k, v in self.policy.items() if v is None}  # None: back to the config's default
        flags = [f for f in flags if f.removeprefix("--policy.").split("=")[0] not in drop]
        flags += [f"--policy.{k}={v}" for k, v in self.policy.items() if v is not None]
        return flags + [f"--policy.{e}" for e in extra]


def hdflow_method(name: str, label: str, **overrides) -> Method:
    return Method(name, label, overrides, hdflow=True)


def subgoal_method(k: int) -> Method:
    """HDFlow with K subgoals over the CPU recipe's plan span K x H (H = span / K, at least 1)."""
    span = HDFlowConfig.num_subgoals * CPU_POLICY_FLAGS["subgoal_interval"]
    h = max(1, round(span / k))
    if k == HDFlowConfig.num_subgoals:  # the recipe itself: the same run as the other tables' hdflow row
        return hdflow_method("hdflow", f"HDFlow, K = {k} (H = {h})")
    # What the recipe sets in steps is capped at H: each must stay within one segment.
    capped = {name: min(CPU_POLICY_FLAGS[name], h) for name in ("replan_interval", "idm_target_offset", "idm_lookahead")}
    return hdflow_method(f"hdflow-K{k}", f"HDFlow, K = {k} (H = {h})", num_subgoals=k, subgoal_interval=h, **capped)


METHODS = {m.name: m for m in [
    hdflow_method("hdflow", "HDFlow (ours)"),
    hdflow_method("hd", "HD: hierarchical diffusion", variant="hd"),
    hdflow_method("hf", "HF: hierarchical flow", variant="hf"),
    # fd has no subgoals to re-plan segments towards: it re-plans its whole flat trajectory every replan_interval.
    hdflow_method("fd", "FD: flat diffusion", variant="fd", segment_replan_interval=None, segment_clock=None),
    Method("diffusion", "Diffusion Policy (LeRobot `diffusion`)",
           {"type": "diffusion", "down_dims": "[64,128,256]", "noise_scheduler_type": "DDIM", "num_inference_steps": 10}),
    Method("act", "ACT (LeRobot `act`)",
           {"type": "act", "dim_model": 128, "n_heads": 4, "dim_feedforward": 512, "n_encoder_layers": 2,
            "chunk_size": 20, "n_action_steps": 20}),
    Method("bc_mlp", "BC (MLP, `bc_mlp`)", {"type": "bc_mlp"}),
    # Not in a table by default: the inverse dynamics model that also reads how far ahead its target is.
    hdflow_method("hdflow-multistep-idm", "HDFlow, multi-step IDM (`idm_target=ahead`)", idm_target="ahead"),
    hdflow_method("hdflow-no-projection", "w/o manifold projection", use_manifold_projection=False),
    hdflow_method("hdflow-no-ebm", "w/o manifold-aware EBM (nor projection)", use_manifold_projection=False,
                  use_ebm_guidance=False),
    hdflow_method("hdflow-no-contrastive", "w/o contrastive WM (nor EBM, projection)", use_manifold_projection=False,
                  use_ebm_guidance=False, contrastive_weight=0),
]}

TABLES = {
    "main": (["hdflow", "hd", "hf", "fd", "diffusion", "act", "bc_mlp"],
             ["one_leg:low", "one_leg:med", "lamp:low", "lamp:med"]),
    "planner": (["hdflow", "hd", "hf", "fd"], ["lamp:low"]),
    "ablation": (["hdflow", "hdflow-no-projection", "hdflow-no-ebm", "hdflow-no-contrastive"],
                 ["one_leg:low", "lamp:low"]),
    "subgoals": (None, ["one_leg:low", "lamp:low"]),  # methods from --subgoal-counts
}


def resolve_methods(table: str, names: str | None, subgoal_counts: list[int]) -> list[Method]:
    if names is None and table == "subgoals":
        return [subgoal_method(k) for k in subgoal_counts]
    chosen = []
    for name in (names.split(",") if names else TABLES[table][0]):
        if re.fullmatch(r"hdflow-K\d+", name):
            chosen.append(subgoal_method(int(name.removeprefix("hdflow-K"))))
        elif name in METHODS:
            chosen.append(METHODS[name])
        else:
            raise SystemExit(f"unknown method {name!r}; known: {sorted(METHODS)} or hdflow-K<number of subgoals>")
    unique: dict[str, Method] = {}  # one row per run: hdflow-K20 is hdflow
    for method in chosen:
        unique.setdefault(method.name, method)
    return list(unique.values())


def parse_cells(text: str) -> list[tuple[str, str]]:
    cells = []
    for item in text.split(","):
        task, sep, level = item.strip().partition(":")
        if not sep or level not in ("low", "med", "high"):
            raise SystemExit(f"--cells wants task:level items (level low, med or high), got {item!r}")
        cells.append((task, level))
    return cells


def method_flags(specs: list[str]) -> dict[str, list[str]]:
    flags: dict[str, list[str]] = {}
    for spec in specs:
        name, sep, flag = spec.partition(":")
        if not sep or "=" not in flag:
            raise SystemExit(f"--method-flag wants METHOD:NAME=VALUE, got {spec!r}")
        # A run's flags are looked up by its method's name: hdflow-K20 (the recipe's K) is hdflow; a typo is an error.
        flags.setdefault(resolve_methods("main", name, [])[0].name, []).append(flag)
    return flags


@dataclass
class Run:
    """One method on one cell at one training seed: its training and evaluation folders and commands."""

    method: Method
    task: str
    level: str
    seed: int  # lerobot-train's
    train_dir: Path
    checkpoint: Path
    eval_dir: Path
    train_cmd: list[str]
    eval_cmd: list[str]

    @property
    def info_path(self) -> Path:
        return self.eval_dir / "eval_info.json"

    def finished(self) -> bool:
        return (is_finished(self.train_cmd, self.checkpoint, self.train_dir)
                and is_finished(self.eval_cmd, self.info_path, self.eval_dir))


def data_root(args: argparse.Namespace, task: str, level: str) -> Path:
    return args.data_dir / f"{task}_{level}_s{args.successes}_f{args.failures}_p{args.perturbation:g}"


def plan_runs(args: argparse.Namespace, methods: list[Method], cells: list[tuple[str, str]]) -> list[Run]:
    runs, extra = [], method_flags(args.method_flag)
    for task, level in cells:
        root = data_root(args, task, level)
        for method, seed in [(m, s) for m in methods for s in args.seeds]:
            base = args.out / "runs" / f"{task}_{level}" / f"{method.name}_steps{args.steps}_bs{args.batch_size}_seed{seed}"
            train_dir = base / "train"
            flags = method.policy_flags(args.steps, args.world_model_fraction, extra.get(method.name, []))
            train_cmd = train_command(flags, f"local/{task}_{level}_bench", root, train_dir, args.steps,
                                      args.batch_size, seed)
            length = f"_len{args.episode_length}" if args.episode_length else ""
            eval_dir = base / f"eval_ep{args.episodes}_seed{args.eval_seed}{length}"
            checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
            eval_cmd = eval_command(checkpoint, task, level, args.episodes, args.eval_batch_size, eval_dir,
                                    args.eval_seed, args.episode_length)
            runs.append(Run(method, task, level, seed, train_dir, checkpoint, eval_dir, train_cmd, eval_cmd))
    return runs


def command_stamp(folder: Path) -> Path:
    return folder.parent / f"{folder.name}.command"


def is_finished(cmd: list[str], done: Path, folder: Path) -> bool:
    """Whether `cmd` has made `done` in `folder`; an error if another command made it."""
    if not done.exists():
        return False
    stamp, text = command_stamp(folder), shlex.join(cmd)
    if stamp.is_file() and stamp.read_text() == text:
        return True
    raise SystemExit(f"{folder} was made by another command than\n  {text}\npass a fresh --out to run this one.")


def run_logged(cmd: list[str], done: Path, folder: Path, log: Path, env: dict) -> float:
    """Run `cmd` unless `done` exists from the same command (then 0 s); its output goes to `log`."""
    if is_finished(cmd, done, folder):
        return 0.0
    stamp, text = command_stamp(folder), shlex.join(cmd)
    if folder.exists():
        raise SystemExit(f"{folder} exists but is incomplete (an interrupted run?); delete it to run it again.")
    folder.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(text)
    start = time.perf_counter()
    with log.open("w") as out:
        result = subprocess.run(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
    if result.returncode != 0:
        raise SystemExit(f"exit {result.returncode}: {text}\nsee {log}")
    return time.perf_counter() - start


def shown(cmd: list[str]) -> str:
    """A command as the tables print it: the console script by name, not by its venv path."""
    return shlex.join([Path(cmd[0]).name, *cmd[1:]])


def progress(message: str) -> None:
    """One timestamped line, written whole: parallel runs' lines must not interleave mid-line."""
    sys.stdout.write(f"[{now()}] {message}\n")
    sys.stdout.flush()


def execute(run: Run, env: dict) -> dict:
    progress(f"{run.task}/{run.level} {run.method.name} seed {run.seed}: training")
    train_s = run_logged(run.train_cmd, run.checkpoint, run.train_dir, run.train_dir.parent / "train.log", env)
    progress(f"{run.task}/{run.level} {run.method.name} seed {run.seed}: evaluating")
    eval_s = run_logged(run.eval_cmd, run.info_path, run.eval_dir, run.eval_dir.parent / f"{run.eval_dir.name}.log",
                        env)
    successes, phases, lerobot_eval_s = eval_outcomes([run.info_path])
    progress(f"{run.task}/{run.level} {run.method.name} seed {run.seed}: {sum(successes)} of {len(successes)} solved")
    return {"method": run.method.name, "label": run.method.label, "task": run.task, "level": run.level,
            "seed": run.seed, "successes": sum(successes), "episodes": len(successes), "phases": statistics.fmean(phases),
            "train_s": train_s, "eval_s": eval_s, "eval_s_per_episode": lerobot_eval_s / len(successes),
            "train_command": shown(run.train_cmd), "eval_command": shown(run.eval_cmd),
            "eval_info": str(run.info_path), "checkpoint": str(run.checkpoint)}


def eval_outcomes(infos: list[Path]) -> tuple[list[bool], list[float], float]:
    """The episodes of lerobot-eval's eval_info files, in order: success of each, phases completed in each (the env
    rewards each completed assembly phase with 1) and lerobot-eval's seconds in all."""
    successes, phases, seconds = [], [], 0.0
    for path in infos:
        info = json.loads(path.read_text())
        successes += [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
        phases += [float(r) for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
        seconds += info["overall"]["eval_s"]
    return successes, phases, seconds


# The name main() keeps a run's eval_info under: method, budget, training seed; episodes from env seed, episode limit.
KEPT_NAME = re.compile(r"(?P<method>.+?)_steps(?P<steps>\d+)_bs(?P<batch>\d+)_seed(?P<seed>\d+)"
                       r"_eval_ep(?P<episodes>\d+)_seed(?P<eval_seed>\d+)(?:_len(?P<length>\d+))?\.json")


class KeptEvaluation(NamedTuple):
    """A kept eval_info file: its run's method and training seed, and the env seeds start .. start + count - 1."""

    method: str
    seed: int
    start: int
    count: int
    path: Path


def kept_command(kept: Path) -> Path:
    """The lerobot-train command of a kept eval_info file's run, kept beside it."""
    return kept.with_suffix(".command")


def policy_settings(flags: list[str]) -> dict[str, str]:
    """--policy.NAME=VALUE flags as NAME: VALUE, spelled alike where they mean alike (True and true, 1e-3 and
    0.001); lerobot-train's device and Hub flags are not part of a method."""
    settings = {}
    for flag in flags:
        if not flag.startswith("--policy."):
            continue
        name, _, value = flag.removeprefix("--policy.").partition("=")
        if name not in ("device", "push_to_hub"):
            try:
                value = repr(float(value))
            except ValueError:
                value = value.lower() if value.lower() in ("true", "false") else value
            settings[name] = value
    return settings


def recipe_difference(kept: Path, current: dict[str, str]) -> str:
    """How the training command kept beside `kept` sets the policy otherwise than `current` (a method's
    policy_settings now) does ("" if not)."""
    lines = [line for line in kept_command(kept).read_text().splitlines() if line and not line.startswith("#")]
    then = policy_settings(shlex.split(lines[0]))
    return "; ".join(f"{name}: {then.get(name, 'unset')} then, {current.get(name, 'unset')} now"
                     for name in sorted(then.keys() | current.keys()) if then.get(name) != current.get(name))


def kept_evaluation(path: Path, args: argparse.Namespace, recipes: dict[str, dict[str, str]]
                    ) -> tuple[KeptEvaluation | None, str]:
    """A kept eval_info file's run when --collected counts it at this budget and the method's current flags (its
    kept training command sets the policy as `recipes`, each method's policy_settings now, say), else None and why
    not."""
    match = KEPT_NAME.fullmatch(path.name)
    if match is None:
        return None, "not named as a run's evaluation: a rerun or a variant kept beside one"
    start, count = int(match["eval_seed"]), int(match["episodes"])
    length = int(match["length"]) if match["length"] else None
    if match["method"] not in recipes:
        return None, "not one of the table's methods"
    if (int(match["steps"]), int(match["batch"]), length) != (args.steps, args.batch_size, args.episode_length):
        return None, "another budget: steps, batch or episode limit"
    if start < args.eval_seed or start + count > args.eval_seed + args.episodes:
        return None, f"env seeds outside {args.eval_seed}-{args.eval_seed + args.episodes - 1}"
    if not kept_command(path).is_file():
        return None, f"no training command kept beside it (`{kept_command(path).name}`): its settings are unknown"
    if difference := recipe_difference(path, recipes[match["method"]]):
        return None, f"trained with other policy settings than the method's current ones ({difference})"
    return KeptEvaluation(match["method"], int(match["seed"]), start, count, path), ""


def collect_rows(args: argparse.Namespace, methods: list[Method], cells: list[tuple[str, str]]
                 ) -> tuple[list[dict], list[str], list[str]]:
    """--collected: one row per method, cell and training seed from the eval_info files kept under
    --results-dir/<table>/<task>_<level>/ by every run so far (a seed's evaluations of disjoint env-seed ranges
    pooled: two halves of its episodes are one evaluation). Also each row's files and each other file with why it
    was left out (an evaluation overlapping one already counted: the earlier env seeds and longer run count)."""
    order = [m.name for m in methods]
    recipes = {m.name: policy_settings(m.policy_flags(args.steps, args.world_model_fraction, [])) for m in methods}
    rows, pooled, left_out = [], [], []
    for task, level in cells:
        folder = args.results_dir / args.table / f"{task}_{level}"
        kept: dict[tuple[str, int], list[KeptEvaluation]] = {}
        for path in sorted(folder.glob("*.json")):
            run, why = kept_evaluation(path, args, recipes)
            if run is None:
                left_out.append(f"`{path.relative_to(args.results_dir)}`: {why}")
            else:
                kept.setdefault((run.method, run.seed), []).append(run)
        for (name, seed), evaluations in sorted(kept.items(), key=lambda item: (order.index(item[0][0]), item[0][1])):
            counted, covered = [], args.eval_seed
            for run in sorted(evaluations, key=lambda e: (e.start, -e.count)):
                if run.start < covered:
                    left_out.append(f"`{run.path.relative_to(args.results_dir)}`: overlaps the env seeds of one "
                                    "counted")
                    continue
                counted.append(run.path)
                covered = run.start + run.count
            successes, phases, seconds = eval_outcomes(counted)
            label = next(m.label for m in methods if m.name == name)
            rows.append({"method": name, "label": label, "task": task, "level": level, "seed": seed,
                         "successes": sum(successes), "episodes": len(successes), "phases": statistics.fmean(phases),
                         "eval_s_per_episode": seconds / len(successes)})
            pooled.append(f"{label}, {task} {level}, seed {seed}: "
                          + " + ".join(f"`{p.relative_to(args.results_dir)}`" for p in counted))
    return rows, pooled, left_out


def pool_seeds(rows: list[dict]) -> list[dict]:
    """One row per method and cell: the episodes of its training seeds pooled, each seed's (seed, successes,
    episodes, phases) in "per_seed" (the spread between seeds, which the pooled interval does not show). Its checkpoint,
    commands, eval_info and seconds are its first seed's (the planner timing and the trace plot use that checkpoint)."""
    pooled: dict[tuple, dict] = {}
    for row in rows:
        key = (row["method"], row["task"], row["level"])
        if key not in pooled:
            pooled[key] = {**row, "per_seed": [], "phases": 0.0, "successes": 0, "episodes": 0, "eval_s_per_episode": 0.0}
        cell = pooled[key]
        cell["per_seed"].append((row["seed"], row["successes"], row["episodes"], row["phases"]))
        for name in ("phases", "eval_s_per_episode"):  # means over all the cell's episodes
            cell[name] += row[name] * row["episodes"]
        cell["successes"] += row["successes"]
        cell["episodes"] += row["episodes"]
    for cell in pooled.values():
        for name in ("phases", "eval_s_per_episode"):
            cell[name] /= cell["episodes"]
    return list(pooled.values())


def cell_name(task: str, level: str) -> str:
    return f"{task} {level}"


def success_percent(row: dict) -> tuple[float, float, float]:
    """A row's success rate and its 95% Wilson interval, in %."""
    low, high = wilson_interval(row["successes"], row["episodes"])
    return 100 * row["successes"] / row["episodes"], 100 * low, 100 * high


def success_text(row: dict, by_seed: bool = False) -> str:
    """`by_seed`: each training seed's count after the pooled one (a pooled row's "per_seed")."""
    rate, low, high = success_percent(row)
    spread = "".join(f"; seed {seed}: {s}/{n}" for seed, s, n, _ in row["per_seed"]) if by_seed else ""
    return f"{rate:.0f} [{low:.0f}, {high:.0f}] ({row['successes']}/{row['episodes']}{spread})"


def phases_text(row: dict, by_seed: bool = False) -> str:
    """Phases completed per episode; `by_seed`: each training seed's too (as success_text)."""
    text = f"{row['phases']:.2f}"
    if by_seed:
        text += " (" + "; ".join(f"seed {seed}: {phases:.2f}" for seed, _, _, phases in row["per_seed"]) + ")"
    return text


def table_head(columns: list[str]) -> str:
    """A markdown table's header and rule: a "method" column, then `columns`."""
    return "| method | " + " | ".join(columns) + " |\n" + "| --- " * (1 + len(columns)) + "|\n"


def format_tables(rows: list[dict], methods: list[Method], cells: list[tuple[str, str]],
                  latency_ms: dict[str, float] | None = None, by_seed: bool = False) -> str:
    """The success table (methods x cells), then phases completed per episode; planner table: + ms per step.
    A method/cell without a row (--finished-only) reads "not run". `by_seed` (rows from pool_seeds, several
    training seeds asked for): each cell also lists its seeds' counts, even when only one of them has finished."""
    by_key = {(r["method"], r["task"], r["level"]): r for r in rows}
    names = [cell_name(*c) for c in cells]
    extra = ["ms per planning step", "eval s per episode"] if latency_ms is not None else []

    def cell(m: Method, c: tuple[str, str], show) -> str:
        row = by_key.get((m.name, *c))
        return NOT_RUN if row is None else show(row)

    text = table_head(names + extra)
    for m in methods:
        cols = [cell(m, c, lambda r: success_text(r, by_seed)) for c in cells]
        if latency_ms is not None:
            own = [by_key[(m.name, *c)]["eval_s_per_episode"] for c in cells if (m.name, *c) in by_key]
            ms = latency_ms.get(m.name)  # finished HDFlow checkpoints only
            cols += ["n/a" if ms is None else f"{ms:.0f}", f"{statistics.fmean(own):.0f}" if own else NOT_RUN]
        text += f"| {m.label} | " + " | ".join(cols) + " |\n"
    text += "\nSuccess %, its 95% Wilson interval and the episodes solved."
    if by_seed:
        text += (" Training seeds: their episodes pooled, then each seed's count. Every seed is evaluated on the same "
                 "env seeds, so the pooled interval (which takes the episodes as independent) is narrower than what "
                 "another set of env seeds or training seeds would give: the seeds' counts show their spread.")
    text += "\n\nPhases completed per episode (the env rewards each completed assembly phase with 1):\n\n"
    text += table_head(names)
    for m in methods:
        text += f"| {m.label} | " + " | ".join(cell(m, c, lambda r: phases_text(r, by_seed)) for c in cells) + " |\n"
    return text + "\n"


def format_target(rows: list[dict], methods: list[Method], cells: list[tuple[str, str]]) -> str:
    """Each HDFlow row's success points above Diffusion Policy and ACT (issue 6's target: at least 20 above both),
    with the difference's 95% interval; "" when no cell has both an HDFlow row and one of them."""
    by_key = {(r["method"], r["task"], r["level"]): r for r in rows}
    ours = [m for m in methods if m.hdflow]
    baselines = [m for m in methods if m.name in TARGET_BASELINES]

    def cell(m: Method, c: tuple[str, str]) -> str:
        row = by_key.get((m.name, *c))
        parts = []
        for b in baselines:
            other = by_key.get((b.name, *c))
            if row is not None and other is not None:
                diff, low, high = difference_interval(row["successes"], row["episodes"], other["successes"],
                                                      other["episodes"])
                parts.append(f"{b.label.split(' (')[0]} {100 * diff:+.0f} [{100 * low:+.0f}, {100 * high:+.0f}]")
        return "; ".join(parts) or NOT_RUN

    body = {m.label: [cell(m, c) for c in cells] for m in ours}
    if all(entry == NOT_RUN for cols in body.values() for entry in cols):
        return ""
    text = ("Success points above the baselines of the target (HDFlow at least 20 above Diffusion Policy and above "
            "ACT), with the difference's 95% interval (Newcombe's score method; pooled rows count every training "
            "seed's episodes as independent, so their interval is too narrow):\n\n")
    text += table_head([cell_name(*c) for c in cells])
    return text + "".join(f"| {label} | " + " | ".join(cols) + " |\n" for label, cols in body.items()) + "\n"


def format_section(args: argparse.Namespace, rows: list[dict], methods: list[Method], cells: list[tuple[str, str]],
                   started: tuple[str, dict], latency_ms: dict[str, float] | None, plots: list[Path],
                   timing_load: float | None = None) -> str:
    """`started`: the date and the machine / code info (sim_bench_utils.machine_info) read when the runs began;
    `timing_load`: the 1-minute load average when the planning steps were timed."""
    date, info = started
    text = header(f"Success table `{args.table}`{': ' + args.label if args.label else ''}", info, command_line(), date)
    text += (f"- budget: {args.steps} lerobot-train steps at batch {args.batch_size}, training seed{'s' * (len(args.seeds) > 1)} "
             f"{', '.join(map(str, args.seeds))} "
             f"(HDFlow: {args.world_model_fraction:g} of the steps for stage 1); {args.episodes} lerobot-eval "
             f"episodes per cell and training seed, seed {args.eval_seed} (the same env seeds for every run), "
             f"episode limit {args.episode_length or 'the task default'}\n"
             f"- data: {args.successes} successful + {args.failures} failed `state` demonstrations per cell, "
             f"perturbation {args.perturbation:g} (the demo's recorder, seed {args.record_seed}), "
             f"under `{args.data_dir}`\n"
             f"- {args.parallel} run(s) at a time; training and evaluation took "
             f"{sum(r['train_s'] + r['eval_s'] for r in rows):.0f} s summed over the runs (reused runs count 0)\n\n")
    if latency_ms is not None:
        text += (f"ms per planning step: median of {args.latency_repeats} re-plans (high level + segment; fd: its flat "
                 "trajectory) from the first observation of the first evaluation seed, one thread, each method's "
                 f"first cell and training seed; the 1-minute load average just before was {timing_load:.1f} on "
                 f"{os.cpu_count()} cores (it lags: runs that just finished count in it; anything else running slows "
                 "the timing); eval s per episode: lerobot-eval's wall time per episode (with the other runs in "
                 "parallel).\n\n")
    pooled = pool_seeds(rows)
    text += format_tables(pooled, methods, cells, latency_ms, by_seed=len(args.seeds) > 1)
    text += format_target(pooled, methods, cells)
    text += "".join(f"![{p.stem}]({p.name})\n" for p in plots) + ("\n" if plots else "")
    text += (f"Runs ({args.parallel} at a time; seconds of training and evaluation, 0 when reused) and their commands:\n\n"
             + "".join(f"- {r['label']}, {r['task']} {r['level']}, seed {r['seed']}: {r['train_s']:.0f} s + "
                       f"{r['eval_s']:.0f} s\n"
                       f"  - `{r['train_command']}`\n  - `{r['eval_command']}`\n" for r in rows) + "\n")
    return text


def write_collected(args: argparse.Namespace, methods: list[Method], cells: list[tuple[str, str]]) -> list[dict]:
    """--collected: the table of every evaluation kept so far at this budget (the cumulative table; each run's own
    section stays in <table>.md), written to <table>_collected.md and its block in benchmarks/results/README.md,
    with bars of success and of phases completed. Records, trains and evaluates nothing."""
    run_rows, pooled, left_out = collect_rows(args, methods, cells)
    if not run_rows:
        raise SystemExit(f"--collected: no kept evaluation of these methods and cells at this budget under "
                         f"{args.results_dir / args.table}")
    import success_figures as figures  # noqa: PLC0415

    rows, out = pool_seeds(run_rows), args.results_dir
    plots = [figures.success_bars(rows, methods, cells, out / f"{args.table}_collected_success.png"),
             figures.success_bars(rows, methods, cells, out / f"{args.table}_collected_phases.png", phases=True)]
    text = header(f"Success table `{args.table}`: every run kept so far", machine_info(), command_line(), now())
    text += (f"- collected from: the eval_info files under `{out.name}/{args.table}/` at {args.steps} lerobot-train "
             f"steps, batch {args.batch_size}, episode limit {args.episode_length or 'the task default'}, env seeds "
             f"{args.eval_seed}-{args.eval_seed + args.episodes - 1} (a training seed evaluated on fewer shows its "
             f"count); nothing is trained or evaluated here\n"
             f"- the runs come from several sessions, each on its own recording made with the harness's recorder "
             f"settings: each run's section in `{out.name}/{args.table}.md` names its recording, commands, machine, "
             f"code and date\n"
             f"- counted only where the training command kept beside the file (`.command`) sets the policy as the "
             f"method's current flags do (the CPU recipe's for HDFlow and its variants): a table of one recipe\n\n")
    text += format_tables(rows, methods, cells, by_seed=True) + format_target(rows, methods, cells)
    text += "".join(f"![{p.stem}]({p.name})\n" for p in plots) + "\n"
    files = ("Evaluations counted:\n\n" + "".join(f"- {line}\n" for line in pooled)
             + ("\nLeft out:\n\n" + "".join(f"- {line}\n" for line in left_out) if left_out else "") + "\n")
    (out / f"{args.table}_collected.md").write_text(text + files)  # derived from the kept files: replaced each time
    replace_readme_block(out.parent / "README.md", f"{args.table}-collected",
                         text + f"Which files each cell counts: `{out.name}/{args.table}_collected.md`.\n\n", out.name)
    print(text + files)
    return run_rows


def figure_path(results_dir: Path, table: str, cells: list[tuple[str, str]], date: str, kind: str) -> Path:
    """A section's figure, named after its table, cells and date (ISO, as in its header), so that no later section
    replaces the figures an earlier one shows."""
    stamp = datetime.datetime.fromisoformat(date).astimezone(datetime.UTC).strftime("%Y%m%dT%H%M%S")
    return results_dir / f"{table}_{'_'.join(f'{task}_{level}' for task, level in cells)}_{stamp}_{kind}.png"


def replace_readme_block(readme: Path, table: str, section: str, folder: str) -> None:
    """Put `section` (its images in `folder`, next to `readme`) between this table's markers in the results README
    (appended when it has none yet)."""
    begin, end = f"<!-- success_table:{table} -->", f"<!-- /success_table:{table} -->"
    block = f"{begin}\n{section.replace('](', f']({folder}/')}{end}\n"
    text = readme.read_text() if readme.is_file() else ""
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end) + 1:]
    else:
        text += ("\n" if text else "") + block
    readme.write_text(text)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=sorted(TABLES))
    p.add_argument("--methods", default=None, help="comma-separated methods (default: the table's)")
    p.add_argument("--cells", default=None, help="comma-separated task:level cells (default: the table's)")
    p.add_argument("--subgoal-counts", default="10,20,30", help="K values of the subgoals table")
    p.add_argument("--method-flag", action="append", default=[], metavar="METHOD:NAME=VALUE",
                   help="extra --policy.NAME=VALUE for one method's lerobot-train, repeatable")
    p.add_argument("--steps", type=int, default=5000, help="lerobot-train steps of every method")
    p.add_argument("--world-model-fraction", type=float, default=0.6, help="HDFlow: share of --steps for stage 1")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seeds", default="0", help="comma-separated lerobot-train seeds: every method is trained "
                   "and evaluated once per seed, and each cell pools their episodes")
    p.add_argument("--seed", help=argparse.SUPPRESS)  # named, so that argparse does not take it for --seeds
    p.add_argument("--record-seed", type=int, default=0,
                   help="the recorder's seed (a recording made with another is an error, never reused)")
    p.add_argument("--episodes", type=int, default=50, help="lerobot-eval episodes per cell and training seed")
    p.add_argument("--eval-seed", type=int, default=30_000)
    p.add_argument("--eval-batch-size", type=int, default=1)
    p.add_argument("--episode-length", type=int, default=None, help="eval episode limit (default: the task's)")
    p.add_argument("--successes", type=int, default=200, help="successful demonstrations recorded per cell")
    p.add_argument("--failures", type=int, default=50, help="failed demonstrations recorded per cell")
    p.add_argument("--perturbation", type=float, default=0.3, help="the recorder's --perturbation-probability")
    p.add_argument("--max-episode-steps", type=int, default=None, help="recorded episode limit (default: task's)")
    p.add_argument("--parallel", type=int, default=2, help="runs (training + evaluation) at a time")
    p.add_argument("--latency-repeats", type=int, default=5)
    p.add_argument("--trace-steps", type=int, default=None, help="planned-subgoals plot: episode steps (default: all)")
    p.add_argument("--data-dir", type=Path, default=Path("outputs/bench_success/data"),
                   help="recordings (e.g. outputs/demo/data to reuse the demo's)")
    p.add_argument("--out", type=Path, default=Path("outputs/bench_success"))
    p.add_argument("--results-dir", type=Path, default=RESULTS_DIR / "success_table")
    p.add_argument("--label", default="")
    p.add_argument("--finished-only", action="store_true",
                   help="only tabulate the runs that have finished (the rest: 'not run'); records, trains and "
                        "evaluates nothing")
    p.add_argument("--collected", action="store_true",
                   help="tabulate every evaluation kept under --results-dir at this budget (--steps, --batch-size, "
                        "--eval-seed, --episodes), from every run so far: <table>_collected.md and its README block; "
                        "records, trains and evaluates nothing")
    args = p.parse_args(argv)
    if args.collected and args.finished_only:
        raise SystemExit("--collected reads the kept evaluations, --finished-only the runs under --out: pass one")
    if min(args.steps, args.episodes, args.batch_size, args.parallel) < 1:
        raise SystemExit("--steps, --episodes, --batch-size and --parallel must be >= 1")
    if args.seed is not None:
        raise SystemExit("--seed is now two flags: --seeds (lerobot-train's, e.g. 0,1,2) and --record-seed (the "
                         "recorder's; before, --seed set both)")
    try:
        args.seeds = [int(seed) for seed in args.seeds.split(",")]
    except ValueError:
        raise SystemExit(f"--seeds wants comma-separated integers, got {args.seeds!r}") from None
    if len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"--seeds names a seed twice: {args.seeds}")
    return args


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    counts = [int(k) for k in args.subgoal_counts.split(",")]
    methods = resolve_methods(args.table, args.methods, counts)
    cells = parse_cells(args.cells) if args.cells else parse_cells(",".join(TABLES[args.table][1]))
    if args.collected:
        return write_collected(args, methods, cells)
    os.environ.setdefault("MUJOCO_GL", "egl")  # here too, so the header names the setting the runs get
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    started = now(), machine_info()  # the code and the load the runs start with
    for task, level in [] if args.finished_only else cells:
        root = data_root(args, task, level)
        if not dataset_is_complete(root, task, level, args.record_seed, args.max_episode_steps,
                                   fix="pass --record-seed (and --max-episode-steps) as recorded, or another --data-dir"):
            progress(f"recording {root}")
            cmd = record_command(task, level, args.successes, args.failures, args.perturbation, root,
                                 f"local/{task}_{level}_bench", args.record_seed, args.parallel, args.max_episode_steps)
            if subprocess.run(cmd, env=env).returncode != 0:
                raise SystemExit(f"recording failed: {shlex.join(cmd)}")
    runs = plan_runs(args, methods, cells)
    if args.finished_only:
        runs = [run for run in runs if run.finished()]
        if not runs:
            raise SystemExit(f"--finished-only: no finished runs of these methods and cells under {args.out}")
    with ThreadPoolExecutor(args.parallel) as pool:
        run_rows = list(pool.map(lambda run: execute(run, env), runs))

    import success_figures as figures  # noqa: PLC0415  (matplotlib and the env only once there is something to draw)

    out = args.results_dir
    for row in run_rows:
        # Named after the run's folders (method, budget, training seed; episodes, env seed): a run with another
        # budget or episode count gets a file of its own instead of replacing this one's.
        info = Path(row["eval_info"])
        raw = out / args.table / f"{row['task']}_{row['level']}" / f"{info.parent.parent.name}_{info.parent.name}.json"
        raw.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(info, raw)
        kept_command(raw).write_text(row["train_command"] + "\n")  # what --collected checks the recipe by
    rows = pool_seeds(run_rows)  # the figures show cells (seeds pooled); the section lists every run
    latency_ms = timing_load = None

    def figure(kind: str) -> Path:
        return figure_path(out, args.table, cells, started[0], kind)

    plots = [figures.success_bars(rows, methods, cells, figure("success"))]
    if args.table == "planner":
        timing_load = os.getloadavg()[0]
        first = {}  # each method's first finished cell: its checkpoint, timed on that cell's env
        for row in rows:
            first.setdefault(row["method"], row)
        latency_ms = {m.name: figures.planning_ms(Path(r["checkpoint"]), r["task"], r["level"], args.eval_seed,
                                                args.latency_repeats)
                      for m in methods if m.hdflow and (r := first.get(m.name))}
        plots.append(figures.latency_vs_success(rows, methods, latency_ms, figure("latency_vs_success")))
    if args.table == "main" and "hdflow" in {r["method"] for r in rows}:
        first = next(r for r in rows if r["method"] == "hdflow")
        plots.append(figures.planned_subgoals(Path(first["checkpoint"]), first["task"], first["level"], args.eval_seed,
                                              args.trace_steps, figure("planned_subgoals")))
    section = format_section(args, run_rows, methods, cells, started, latency_ms, plots, timing_load)
    append_result(out / f"{args.table}.md", section)
    replace_readme_block(out.parent / "README.md", args.table, section, out.name)
    return run_rows


if __name__ == "__main__":
    main()
