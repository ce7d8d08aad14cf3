"""Baseline push policies that need no model: random pushes and a hand-written heuristic.

Both share one interface::

    policy.act(points, target_region_contains, target_center_points, bounds, max_push_length, rng,
               min_push_length=0.005) -> (4,) float64 push (x0, y0, x1, y1)

* ``points`` (N, 3) or (N, 2): particle positions or Gaussian means (world frame, metres);
* ``target_region_contains``: ``xy (P, 2) -> bool (P,)``, whether a table point is in the target;
* ``target_center_points`` (R, 2): the centres of the R target regions;
* ``bounds`` = (x_min, x_max, y_min, y_max) of the workspace; ``rng`` a ``np.random.Generator``.

Every returned push satisfies the simulator's limits (see :func:`workbench.planning.mpc.project_pushes`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from workbench.planning.mpc import project_pushes

Contains = Callable[[np.ndarray], np.ndarray]


def clip_push(u, bounds, max_push_length: float, min_push_length: float = 0.0) -> np.ndarray:
    """Project one push (4,) onto the workspace and length limits; (4,) float64."""
    t = torch.as_tensor(np.asarray(u, dtype=np.float64).reshape(4))
    return project_pushes(t, tuple(bounds), max_push_length, min_push_length).numpy()


def _xy(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"points must be (N, 2) or (N, 3), got {p.shape}")
    p = p[:, :2]
    return p[np.isfinite(p).all(1)]


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _centre(bounds) -> np.ndarray:
    x0, x1, y0, y1 = bounds
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


class RandomPushPolicy:
    """A random push through the material: a random particle, a random direction, starting
    ``approach`` (uniform in the range) behind the particle, a random length."""

    name = "random"

    def __init__(self, approach: tuple[float, float] = (0.02, 0.05), length: tuple[float, float] = (0.04, 0.12)):
        self.approach = approach
        self.length = length

    def act(self, points, target_region_contains: Contains, target_center_points, bounds, max_push_length: float,
            rng: np.random.Generator, min_push_length: float = 0.005) -> np.ndarray:
        xy = _xy(points)
        p = xy[rng.integers(len(xy))] if len(xy) else _centre(bounds)
        d = _unit(rng.uniform(0, 2 * np.pi))
        start = p - rng.uniform(*self.approach) * d
        end = start + rng.uniform(*self.length) * d
        return clip_push(np.concatenate([start, end]), bounds, max_push_length, min_push_length)


class FarthestToTargetPolicy:
    """Hand-written heuristic: take the particle farthest (from its nearest target-region centre)
    among those outside the target, and push it towards that centre, starting ``approach`` behind
    it and ending at the centre (shortened to the length limit, keeping the start).

    When every particle is already inside, it tidies up: the particle farthest from its centre
    gets a short push towards it (``tidy_length``)."""

    name = "farthest_to_target"

    def __init__(self, approach: float = 0.025, overshoot: float = 0.0, tidy_length: float = 0.02):
        self.approach = approach
        self.overshoot = overshoot
        self.tidy_length = tidy_length

    def act(self, points, target_region_contains: Contains, target_center_points, bounds, max_push_length: float,
            rng: np.random.Generator, min_push_length: float = 0.005) -> np.ndarray:
        xy = _xy(points)
        centres = np.asarray(target_center_points, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0 or len(centres) == 0:
            return RandomPushPolicy().act(points, target_region_contains, target_center_points, bounds,
                                          max_push_length, rng, min_push_length)
        inside = np.asarray(target_region_contains(xy), dtype=bool).reshape(-1)
        dist = np.linalg.norm(xy[:, None, :] - centres[None, :, :], axis=2)  # (N, R)
        nearest = dist.argmin(1)
        dmin = dist[np.arange(len(xy)), nearest]
        cand = np.flatnonzero(~inside) if (~inside).any() else np.arange(len(xy))
        i = cand[np.argmax(dmin[cand])]
        p, c = xy[i], centres[nearest[i]]
        v = c - p
        L = float(np.linalg.norm(v))
        d = v / L if L > 1e-9 else _unit(rng.uniform(0, 2 * np.pi))
        x0, x1, y0, y1 = bounds
        start = np.clip(p - self.approach * d, [x0, y0], [x1, y1])  # behind the particle, in the workspace
        if (~inside).any():
            end = c + self.overshoot * d
        else:
            end = p + min(self.tidy_length, L) * d
        # keep the start and shorten the push if it is too long
        v = end - start
        length = float(np.linalg.norm(v))
        if length > max_push_length:
            end = start + v * (max_push_length / length)
        u = np.concatenate([start, end])
        return clip_push(u, bounds, max_push_length, min_push_length)
