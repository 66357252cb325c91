"""benchmarks/paired_episodes.py: two policies' episodes on the same env seeds, compared pair by pair."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import paired_episodes  # noqa: E402
import success_table  # noqa: E402


def test_paired_sign_test_is_the_exact_binomial_tail_of_the_discordant_episodes():
    assert success_table.paired_sign_test(5, 0) == pytest.approx(2 / 2**5)
    assert success_table.paired_sign_test(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 2**12)
    assert success_table.paired_sign_test(2, 10) == success_table.paired_sign_test(10, 2)
    assert success_table.paired_sign_test(3, 3) == 1.0  # the two-sided tail is capped at 1
    assert success_table.paired_sign_test(0, 0) == 1.0  # no discordant episode: no evidence either way


def eval_info(path: Path, successes: list[bool], phases: list[float]) -> Path:
    path.write_text(json.dumps({"per_task": [{"metrics": {"successes": successes, "sum_rewards": phases}}],
                                "overall": {"eval_s": 1.0}}))
    return path


def test_pairs_count_episodes_only_one_policy_solves_and_pool_over_pairs(tmp_path):
    a0 = eval_info(tmp_path / "a0.json", [True, True, False, False], [5, 5, 3, 2])
    b0 = eval_info(tmp_path / "b0.json", [True, False, True, False], [5, 4, 5, 2])
    a1 = eval_info(tmp_path / "a1.json", [True, True, True, False], [5, 5, 5, 1])
    b1 = eval_info(tmp_path / "b1.json", [False, False, False, False], [3, 3, 3, 1])
    results = tmp_path / "paired.md"
    paired_episodes.main(["--names", "recipe", "HD", "--pair", "seed 0", str(a0), str(b0),
                          "--pair", "seed 1", str(a1), str(b1), "--title", "toy", "--results", str(results)])
    text = results.read_text()
    assert "| seed 0 | 2/4 | 2/4 | 1 | 1 | 1 | 1.000 | -0.25 |" in text
    assert "| seed 1 | 3/4 | 0/4 | 0 | 3 | 0 | 0.250 | +1.50 |" in text
    assert f"| **pooled** | 5/8 | 2/8 | 1 | 4 | 1 | {success_table.paired_sign_test(4, 1):.3f} | +0.62 |" in text
    # seed 0 is a tie (1 against 1), seed 1 goes to the recipe: one pair against none
    assert "recipe solves more of the episodes only one solves in 1 of 2 pairs, HD in 0, ties in 1" in text
    assert "p = 1.000)" in text


def test_files_with_different_episode_counts_are_refused(tmp_path):
    a = eval_info(tmp_path / "a.json", [True, False], [5, 2])
    b = eval_info(tmp_path / "b.json", [True, False, False], [5, 2, 1])
    with pytest.raises(SystemExit, match="same env seeds"):
        paired_episodes.main(["--names", "x", "y", "--pair", "seed 0", str(a), str(b), "--title", "t",
                              "--results", str(tmp_path / "r.md")])


def test_pairs_ahead_counts_each_pair_once_whatever_its_margin():
    rows = [{"first_only": 9, "second_only": 1}, {"first_only": 2, "second_only": 0},
            {"first_only": 0, "second_only": 1}, {"first_only": 1, "second_only": 1}]
    assert paired_episodes.pairs_ahead(rows) == (2, 1)


def test_average_ranks_share_ties():
    assert paired_episodes.average_ranks([10, 2, 7, 2]) == [4.0, 1.5, 3.0, 1.5]


def test_spearman_matches_its_closed_form_without_ties_and_its_permutation_p_counts_orderings():
    xs, ys = [10, 2, 7, 8, 3, 4], [15, 0, 14, 13, 5, 2]  # rank differences 0, 0, -1, 1, -1, 1
    assert paired_episodes.spearman(xs, ys) == pytest.approx(1 - 6 * 4 / (6 * 35))
    assert paired_episodes.spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    # Four pairs in the same order: only that ordering and its reversal reach |rho| = 1, 2 of 24.
    assert paired_episodes.spearman_permutation_p([1, 2, 3, 4], [5, 6, 7, 9]) == pytest.approx(2 / 24)
    assert paired_episodes.spearman([1, 2, 3], [4, 4, 4]) is None
    assert paired_episodes.spearman_permutation_p(list(range(11)), list(range(11))) is None  # beyond the exact limit


def test_three_pairs_or_more_are_ranked_by_their_solves(tmp_path):
    pairs = []
    for seed, (a, b) in enumerate([(1, 0), (2, 3), (4, 4)]):
        first = eval_info(tmp_path / f"a{seed}.json", [i < a for i in range(4)], [5 if i < a else 1 for i in range(4)])
        second = eval_info(tmp_path / f"b{seed}.json", [i < b for i in range(4)], [5 if i < b else 1 for i in range(4)])
        pairs += ["--pair", f"seed {seed}", str(first), str(second)]
    results = tmp_path / "paired.md"
    paired_episodes.main(["--names", "x", "y", *pairs, "--title", "t", "--results", str(results)])
    # solves 1, 2, 4 against 0, 3, 4: the same order, rho = 1; 2 of the 6 orderings reach it
    assert "solves per pair is Spearman's rho = +1.00 (exact permutation p = 0.333, two-sided;" in results.read_text()


def test_small_p_values_keep_their_digits():
    assert paired_episodes.format_p(0.0513) == "0.051"
    assert paired_episodes.format_p(0.00031) == "0.00031"  # not "0.000"
    assert paired_episodes.format_p(2 ** -20) == "9.5e-07"
