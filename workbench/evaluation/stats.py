"""Interval estimates for evaluation summaries.

* :func:`wilson_interval` — the Wilson score interval of a success rate ``k / n``. Unlike the
  normal ("Wald") interval it stays inside [0, 1] and is sensible for ``k = 0`` or ``k = n`` and
  for small ``n`` (20 trials).
* :func:`bootstrap_mean_interval` — a percentile bootstrap interval of a mean (the state error,
  which is skewed and bounded below), seeded so the same trials always give the same interval.
* :func:`mcnemar_exact` — whether two policies differ, from the seeds only one of them solved
  (a paired comparison on the same seeds); :func:`fisher_exact` — whether two success rates differ
  when the trials are not paired.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np


def z_value(confidence: float = 0.95) -> float:
    """Two-sided standard-normal quantile: 1.95996 for 95 %."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of the success probability from ``successes`` out of ``n`` trials.

    ``n = 0`` carries no information and gives ``(0.0, 1.0)``.
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    z = z_value(confidence)
    p = successes / n
    z2n = z * z / n
    denom = 1.0 + z2n
    center = (p + z2n / 2) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2n / (4 * n)) / denom
    # exact ends for k = 0 and k = n (rounding would otherwise leave 1e-17 gaps)
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return lo, hi


def bootstrap_mean_interval(values, confidence: float = 0.95, samples: int = 10_000,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (deterministic for a ``seed``).

    One value gives the degenerate interval ``(v, v)``; no values raise ``ValueError``.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError("bootstrap of an empty sample")
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap of non-finite values")
    if x.size == 1 or np.all(x == x[0]):
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = np.empty(samples)
    chunk = max(1, 2_000_000 // x.size)  # bound the index array to ~16 MB
    for i in range(0, samples, chunk):
        m = min(chunk, samples - i)
        means[i:i + m] = x[rng.integers(0, x.size, size=(m, x.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of a paired comparison: ``only_a`` seeds solved by A alone,
    ``only_b`` by B alone (the seeds both or neither solved carry no information). Under "A and B
    are the same policy" each discordant seed goes either way with probability 1/2."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2 ** n  # Binomial(n, 1/2)
    return min(1.0, 2.0 * tail)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact p-value that ``k1 / n1`` and ``k2 / n2`` share one success rate (the
    tables of the same margins no more likely than the observed one, summed)."""
    if not (0 <= k1 <= n1 and 0 <= k2 <= n2):
        raise ValueError(f"need 0 <= k <= n, got {k1}/{n1}, {k2}/{n2}")
    k, n = k1 + k2, n1 + n2
    if n1 == 0 or n2 == 0 or k == 0 or k == n:
        return 1.0

    def pmf(x: int) -> float:  # hypergeometric: x successes among the n1 of the first sample
        return math.comb(k, x) * math.comb(n - k, n1 - x) / math.comb(n, n1)

    observed = pmf(k1)
    lo, hi = max(0, k - n2), min(k, n1)
    return min(1.0, sum(p for p in (pmf(x) for x in range(lo, hi + 1)) if p <= observed * (1 + 1e-9)))
