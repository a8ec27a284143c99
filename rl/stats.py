"""Statistics over seeds for `kbs experiment`: confidence intervals, two-sample tests, a bootstrap ratio.

Every function takes plain sequences of per-seed values; ``None`` and NaN entries (a seed with no
successful test episode has no ASST) are dropped first, and the number of values kept is returned
with the result, so a table can say over how many seeds a figure is.

- :func:`mean_ci`: the mean with a two-sided confidence interval from Student's t distribution
  (``mean ± t_{1-a/2, n-1} * sd / sqrt(n)``, sd with ddof 1); no interval for fewer than 2 values.
- :func:`welch`: Welch's unequal-variance t test (``scipy.stats.ttest_ind(equal_var=False)``), two-sided.
- :func:`mann_whitney`: the Mann-Whitney U test (``scipy.stats.mannwhitneyu``, two-sided; scipy
  picks the exact distribution for small samples without ties, else the normal approximation).
- :func:`bootstrap_ratio`: the ratio of two means with a percentile bootstrap interval, resampling
  each group's values (seeds) independently with replacement; seeded, so deterministic.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable

import numpy as np


def clean(xs: Iterable) -> list[float]:
    """The finite numbers of `xs` (None, NaN and inf dropped), as floats."""
    out = []
    for x in xs:
        if x is None:
            continue
        x = float(x)
        if math.isfinite(x):
            out.append(x)
    return out


def mean_ci(xs: Iterable, level: float = 0.95) -> dict:
    """{"n", "mean", "sd", "lo", "hi", "half"}: the t-distribution interval of the mean at `level`.

    n == 0: every field but n is None; n == 1: mean only (sd, lo, hi, half None); the interval of a
    sample with sd 0 is the point itself.
    """
    from scipy import stats

    v = clean(xs)
    n = len(v)
    out: dict = {"n": n, "mean": None, "sd": None, "lo": None, "hi": None, "half": None, "level": level}
    if n == 0:
        return out
    m = float(np.mean(v))
    out["mean"] = m
    if n < 2:
        return out
    sd = float(np.std(v, ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * sd / math.sqrt(n))
    out.update(sd=sd, lo=m - half, hi=m + half, half=half)
    return out


def _nan_to_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def welch(a: Iterable, b: Iterable) -> dict:
    """Welch's t test of mean(a) != mean(b), two-sided: {"test", "statistic", "p", "n_a", "n_b"}.

    p is None when it is undefined: fewer than 2 values in a group, or both groups without variance.
    """
    from scipy import stats

    a, b = clean(a), clean(b)
    out: dict = {"test": "Welch's t test (two-sided)", "statistic": None, "p": None, "n_a": len(a), "n_b": len(b)}
    if len(a) < 2 or len(b) < 2:
        return out
    if np.std(a) == 0 and np.std(b) == 0:
        return out  # no spread at all: t is undefined (scipy says nan)
    with warnings.catch_warnings():  # one group without spread: scipy warns of precision loss, the p is right
        warnings.simplefilter("ignore", RuntimeWarning)
        r = stats.ttest_ind(a, b, equal_var=False)
    out.update(statistic=_nan_to_none(r.statistic), p=_nan_to_none(r.pvalue))
    return out


def mann_whitney(a: Iterable, b: Iterable) -> dict:
    """The Mann-Whitney U test of a and b coming from one distribution, two-sided:
    {"test", "statistic" (U of a), "p", "n_a", "n_b"}; p None when a group is empty."""
    from scipy import stats

    a, b = clean(a), clean(b)
    out: dict = {"test": "Mann-Whitney U (two-sided)", "statistic": None, "p": None, "n_a": len(a), "n_b": len(b)}
    if not a or not b:
        return out
    if len(set(a) | set(b)) == 1:  # every value equal: no evidence either way
        out.update(statistic=len(a) * len(b) / 2, p=1.0)
        return out
    r = stats.mannwhitneyu(a, b, alternative="two-sided")
    out.update(statistic=_nan_to_none(r.statistic), p=_nan_to_none(r.pvalue))
    return out


def compare(a: Iterable, b: Iterable) -> dict:
    """Both tests of a vs b: {"welch": welch(a, b), "mann_whitney": mann_whitney(a, b)}."""
    a, b = list(a), list(b)
    return {"welch": welch(a, b), "mann_whitney": mann_whitney(a, b)}


def bootstrap_ratio(num: Iterable, den: Iterable, level: float = 0.95, n_boot: int = 10_000, seed: int = 0) -> dict:
    """mean(num) / mean(den) with a percentile bootstrap interval at `level`.

    Each resample draws len(num) values of num and len(den) values of den with replacement
    (independently: the groups are separate seeds' runs), and takes the ratio of their means;
    resamples whose denominator mean is 0 are dropped. {"ratio", "lo", "hi", "n_num", "n_den",
    "method"}; lo and hi None with fewer than 2 values in a group.
    """
    a, b = np.array(clean(num)), np.array(clean(den))
    out: dict = {
        "ratio": None,
        "lo": None,
        "hi": None,
        "n_num": len(a),
        "n_den": len(b),
        "level": level,
        "method": f"percentile bootstrap of the ratio of means, {n_boot} resamples of the seeds of each method",
    }
    if not len(a) or not len(b) or b.mean() == 0:
        return out
    out["ratio"] = float(a.mean() / b.mean())
    if len(a) < 2 or len(b) < 2:
        return out
    rng = np.random.default_rng(seed)
    ma = a[rng.integers(0, len(a), (n_boot, len(a)))].mean(1)
    mb = b[rng.integers(0, len(b), (n_boot, len(b)))].mean(1)
    ok = mb != 0
    r = ma[ok] / mb[ok]
    lo, hi = np.quantile(r, [(1 - level) / 2, (1 + level) / 2])
    out.update(lo=float(lo), hi=float(hi))
    return out
