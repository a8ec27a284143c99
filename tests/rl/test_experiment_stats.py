"""rl.stats: the intervals and tests of `kbs experiment`, against known values and scipy."""

import math

import numpy as np
import pytest
from scipy import stats as sps

from rl.stats import bootstrap_ratio, clean, compare, mann_whitney, mean_ci, welch


def test_mean_ci_of_a_known_sample():
    ci = mean_ci([1, 2, 3, 4, 5])
    # sd = sqrt(2.5); t_{0.975, 4} = 2.776445 (any t table); half = t * sd / sqrt(5)
    assert ci["n"] == 5 and ci["mean"] == 3.0
    assert ci["sd"] == pytest.approx(math.sqrt(2.5))
    assert ci["half"] == pytest.approx(2.776445 * math.sqrt(2.5) / math.sqrt(5), rel=1e-6)
    assert (ci["lo"], ci["hi"]) == pytest.approx((3 - ci["half"], 3 + ci["half"]))
    # a 90% interval is narrower; t_{0.95, 4} = 2.131847
    assert mean_ci([1, 2, 3, 4, 5], level=0.90)["half"] == pytest.approx(2.131847 * math.sqrt(0.5), rel=1e-6)


def test_mean_ci_drops_missing_values_and_says_so():
    assert mean_ci([None, float("nan"), 2.0, 4.0])["n"] == 2
    one = mean_ci([7.0, None])
    assert one["n"] == 1 and one["mean"] == 7.0 and one["half"] is None
    none = mean_ci([None, float("nan")])
    assert none["n"] == 0 and none["mean"] is None
    flat = mean_ci([0.25, 0.25, 0.25])
    assert flat["half"] == 0.0 and flat["lo"] == flat["hi"] == 0.25
    assert clean([1, None, float("inf"), "2"]) == [1.0, 2.0]


def test_welch_matches_scipy_and_the_formula():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 1, 7), rng.normal(0.8, 3, 11)
    w = welch(a, b)
    ref = sps.ttest_ind(a, b, equal_var=False)
    assert w["p"] == pytest.approx(ref.pvalue, rel=1e-12) and w["statistic"] == pytest.approx(ref.statistic)
    # Welch by hand: t = (ma - mb) / sqrt(va/na + vb/nb), Welch-Satterthwaite degrees of freedom
    va, vb, na, nb = a.var(ddof=1), b.var(ddof=1), len(a), len(b)
    se2 = va / na + vb / nb
    t = (a.mean() - b.mean()) / math.sqrt(se2)
    df = se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    assert w["p"] == pytest.approx(2 * sps.t.sf(abs(t), df), rel=1e-9)
    assert "Welch" in w["test"]


def test_welch_is_undefined_without_two_values_or_any_spread():
    assert welch([1.0], [2.0, 3.0])["p"] is None
    assert welch([1.0, 1.0], [2.0, 2.0])["p"] is None
    assert welch([1.0, 1.0], [2.0, 2.5])["p"] is not None


def test_mann_whitney_matches_scipy():
    a, b = [0.1, 0.3, 0.2, 0.5, 0.4], [0.6, 0.35, 0.7, 0.8]
    m = mann_whitney(a, b)
    ref = sps.mannwhitneyu(a, b, alternative="two-sided")
    assert m["p"] == pytest.approx(ref.pvalue) and m["statistic"] == ref.statistic
    assert mann_whitney([0.0, 0.0], [0.0, 0.0])["p"] == 1.0
    assert mann_whitney([], [1.0])["p"] is None
    both = compare(a, b)
    assert set(both) == {"welch", "mann_whitney"}


def test_bootstrap_ratio_is_deterministic_and_brackets_the_ratio():
    num, den = [350.0, 400.0, 300.0, 380.0], [40.0, 45.0, 50.0, 38.0]
    r = bootstrap_ratio(num, den)
    assert r["ratio"] == pytest.approx(np.mean(num) / np.mean(den))
    assert r["lo"] < r["ratio"] < r["hi"]
    assert bootstrap_ratio(num, den) == r  # seeded
    same = bootstrap_ratio([10.0, 10.0], [5.0, 5.0])
    assert same["ratio"] == same["lo"] == same["hi"] == 2.0
    assert bootstrap_ratio([10.0], [5.0])["lo"] is None
    assert bootstrap_ratio([1.0], [0.0])["ratio"] is None


def test_the_tables_note_says_when_each_test_prints_a_dash():
    """One seed a method: Welch's p is '-' and Mann-Whitney's 1; the note said both were '-' with fewer than two
    seeds (so the 1 read as a test that found nothing)."""
    from rl.experiment import aggregate, compare_rows, format_results

    def run(method, ase):
        s = {"ASR": 0.0, "ASST": None, "ASE": ase, "steps_to_capture": None, "train_steps": 10}
        return {"run": f"{method}-R-s0", "seed": 0, "mode": "R", "summary": s, "asr": [0.0], "steps_per_epoch": [None]}

    rows = aggregate([run("baseline", -92.8), run("adaptable", -93.2)], ["baseline", "adaptable"], ["R"])
    text = format_results(rows, "t", compare_rows(rows, "adaptable", "baseline"))
    assert "| R | ASE | -92.8 (n=1) | -93.2 (n=1) | - | 1 |" in text
    assert "Mann-Whitney's only with no value in a group" in text and "one seed against one" in text
