"""Interval estimates for evaluation summaries.

* :func:`wilson_interval` — the Wilson score interval of a success rate ``k / n``. Unlike the
  normal ("Wald") interval it stays inside [0, 1] and is sensible for ``k = 0`` or ``k = n`` and
  for small ``n`` (20 trials).
* :func:`bootstrap_mean_interval` — a percentile bootstrap interval of a mean (the state error,
  which is skewed and bounded below), seeded so the same trials always give the same interval.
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
