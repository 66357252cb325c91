"""Two policies' lerobot-eval episodes compared pair by pair: the same env seeds, and checkpoints that share what one
training seed trains (e.g. HDFlow and HD at one seed share the world model, high level and energy model bit for bit
and differ in the low level). Episode i of both files must be the same env seed: the same --seed, --eval.n_episodes
and --eval.batch_size. Pairing removes the spread that env seeds and the shared parts add, which independent
counts (Fisher's test, `success_table.difference_interval`) keep.

Appends one section to a results file: per pair of eval_info files the episodes each solves, those only one of them
solves, McNemar's exact p (`success_table.paired_sign_test`) and the mean paired difference in phases completed;
then all pairs pooled, and a sign test over the pairs themselves (which of the two solves more episodes only it
solves, per pair), which does not take one pair's episodes as independent of each other. From three pairs on it also
ranks the pairs by each policy's solves (Spearman's rho, exact permutation p): a rho near 1 says that what the two
checkpoints of a pair share sets much of both counts, whatever separates the policies.

    python benchmarks/paired_episodes.py --names recipe HD \\
        --pair "seed 0" recipe_seed0.json hd_seed0.json --pair "seed 1" recipe_seed1.json hd_seed1.json \\
        --title "one_leg low: the recipe against HD" --results benchmarks/results/paired_episodes.md
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now  # noqa: E402
from success_table import eval_outcomes, paired_sign_test  # noqa: E402


def paired_row(label: str, first: Path, second: Path) -> dict:
    """One pair of eval_info files: each episode's success and phases, side by side."""
    (a, a_phases, _), (b, b_phases, _) = eval_outcomes([first]), eval_outcomes([second])
    if len(a) != len(b):
        raise SystemExit(f"{label}: {first} has {len(a)} episodes and {second} {len(b)}; paired files need the same "
                         "env seeds (the same lerobot-eval --seed, --eval.n_episodes and --eval.batch_size).")
    return {"label": label, "episodes": len(a), "both": sum(x and y for x, y in zip(a, b)),
            "first_only": sum(x and not y for x, y in zip(a, b)),
            "second_only": sum(y and not x for x, y in zip(a, b)),
            "phase_difference": sum(x - y for x, y in zip(a_phases, b_phases))}


def pooled(rows: list[dict]) -> dict:
    keys = ("episodes", "both", "first_only", "second_only", "phase_difference")
    return {"label": "**pooled**", **{k: sum(r[k] for r in rows) for k in keys}}


def pairs_ahead(rows: list[dict]) -> tuple[int, int]:
    """How many pairs the first policy leads in episodes only it solves, and how many the second leads (ties out)."""
    ahead = sum(r["first_only"] > r["second_only"] for r in rows)
    return ahead, sum(r["second_only"] > r["first_only"] for r in rows)


MAX_EXACT_PAIRS = 10  # 10! = 3.6 million orderings, seconds; beyond, no exact permutation p


def average_ranks(values: list[float]) -> list[float]:
    """Ranks from 1, ties sharing the mean of the ranks they span."""
    spans: dict[float, list[int]] = {}
    for rank, value in enumerate(sorted(values), start=1):
        spans.setdefault(value, []).append(rank)
    return [sum(spans[v]) / len(spans[v]) for v in values]


def spearman(xs: list[float], ys: list[float]) -> float | None:
    """Spearman's rho: Pearson's correlation of the average ranks; None where either side has a single value."""
    rx, ry = average_ranks(xs), average_ranks(ys)
    mx, my = sum(rx) / len(rx), sum(ry) / len(ry)
    sx = math.sqrt(sum((r - mx) ** 2 for r in rx))
    sy = math.sqrt(sum((r - my) ** 2 for r in ry))
    if sx == 0 or sy == 0:
        return None
    return sum((a - mx) * (b - my) for a, b in zip(rx, ry)) / (sx * sy)


def spearman_permutation_p(xs: list[float], ys: list[float]) -> float | None:
    """Two-sided exact p of Spearman's rho: the share of all orderings of ys whose |rho| reaches the observed one.
    Under a permutation the ranks' means and spreads stay put, so rho moves with the sum of rank products alone."""
    if len(xs) > MAX_EXACT_PAIRS or len(set(xs)) == 1 or len(set(ys)) == 1:  # rho undefined where one side is constant
        return None
    rx, ry = average_ranks(xs), average_ranks(ys)
    centre = sum(rx) * sum(ry) / len(rx)
    observed = abs(sum(a * b for a, b in zip(rx, ry)) - centre)
    hits = total = 0
    for perm in itertools.permutations(ry):
        total += 1
        hits += abs(sum(a * b for a, b in zip(rx, perm)) - centre) >= observed - 1e-9
    return hits / total


def format_p(p: float) -> str:
    """A p-value to three decimals, or to two significant figures below 0.001 (so that it never reads 0.000)."""
    return f"{p:.3f}" if p >= 0.001 else f"{p:.2g}"


def format_section(args: argparse.Namespace, rows: list[dict], started: tuple[str, dict]) -> str:
    first, second = args.names
    text = header(f"Paired episodes: {args.title}", started[1], command_line(), started[0])
    text += (f"| pair | {first} solves | {second} solves | both | {first} only | {second} only | exact p (McNemar) "
             f"| phases, {first} - {second} |\n" + "| --- " * 8 + "|\n")
    for r in [*rows, pooled(rows)] if len(rows) > 1 else rows:
        n, both = r["episodes"], r["both"]
        first_only, second_only = r["first_only"], r["second_only"]
        text += (f"| {r['label']} | {both + first_only}/{n} | {both + second_only}/{n} | {both} | {first_only} "
                 f"| {second_only} | {format_p(paired_sign_test(first_only, second_only))} "
                 f"| {r['phase_difference'] / n:+.2f} |\n")
    text += ("\nEpisodes solved by one policy only decide the test; phases: the mean over episodes of the paired "
             "difference in phases completed.")
    if len(rows) > 1:
        # Episodes of one pair share a checkpoint pair, so the pooled test's independence is optimistic; this is not.
        ahead, behind = pairs_ahead(rows)
        text += (f" By pair: {first} solves more of the episodes only one solves in {ahead} of {len(rows)} pairs, "
                 f"{second} in {behind}, ties in {len(rows) - ahead - behind} (exact sign test over the pairs, ties "
                 f"out: p = {format_p(paired_sign_test(ahead, behind))}).")
    if len(rows) > 2:
        text += " " + rank_sentence(rows, first, second)
    text += " Files:\n\n"
    text += "".join(f"- {label}: `{a}`, `{b}`\n" for label, a, b in args.pair) + "\n"
    return text


def rank_sentence(rows: list[dict], first: str, second: str) -> str:
    solves_first = [r["both"] + r["first_only"] for r in rows]
    solves_second = [r["both"] + r["second_only"] for r in rows]
    rho = spearman(solves_first, solves_second)
    if rho is None:
        return "Across pairs: one of the two solves the same number in every pair, so the pairs cannot be ranked."
    p = spearman_permutation_p(solves_first, solves_second)
    p_text = (f"exact permutation p = {format_p(p)}, two-sided" if p is not None
              else f"no exact p beyond {MAX_EXACT_PAIRS} pairs")
    return (f"Across pairs, the rank correlation of {first}'s and {second}'s solves per pair is Spearman's rho = "
            f"{rho:+.2f} ({p_text}; near +1: what a pair's checkpoints share sets much of both counts).")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--names", nargs=2, required=True, metavar=("FIRST", "SECOND"), help="the two policies' names")
    p.add_argument("--pair", nargs=3, action="append", required=True, metavar=("LABEL", "FIRST_JSON", "SECOND_JSON"),
                   help="a label and two eval_info.json files on the same env seeds; repeat for more pairs")
    p.add_argument("--title", required=True)
    p.add_argument("--results", type=Path, default=RESULTS_DIR / "paired_episodes.md")
    args = p.parse_args(argv)
    started = now(), machine_info()
    rows = [paired_row(label, Path(a), Path(b)) for label, a, b in args.pair]
    append_result(args.results, format_section(args, rows, started))


if __name__ == "__main__":
    main()
