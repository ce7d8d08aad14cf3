"""End-game finisher: the last pushes chosen by simulating candidates on the *perceived* state.

With most material in place, the gradient MPC's learned model cannot rank the few pushes that
finish a target (on the ring's end states it ranks a scripted finisher's candidates at chance,
``benchmarks/bench_ring.py --rank``), while the simulator, reading the true state, finishes most of
them. This module closes that gap without reading the true state: it

1. **estimates the objects** from the fitted Gaussians Z_t (:func:`estimate_objects`: opacity-weighted
   k-means with one cluster per object, the number of objects known from the scene, each centre put
   on the table or on a second layer, overlaps relaxed apart in the plane; with ``finish_yaw`` each
   cluster's yaw from its smallest outline, :func:`estimate_yaws`, else random yaws);
2. finds the **target's support** from the fitted target Z_target (:class:`TargetSupport`: the grid
   columns, pitch ``finish_spacing``, where the target's sharp leak-field density exceeds ``leak_level``
   of its peak, closed by ``hole_seal``; signed distance to its edge) -- or, with ``finish_goal_region``,
   the task's target region(s) on that grid, the goal given as a shape;
3. proposes **finishing pushes** for the objects outside it (:func:`finishing_candidates`: the blade
   put down behind the object, centred on it or shifted along the blade, carried toward the nearest
   point well inside the support, long enough to leave it ``finish_depth`` inside the edge), and on a
   target of several parts (split's discs) with ``finish_transfers`` **transfer pushes** into a part
   short of its share (:func:`transfer_candidates`: the objects nearest to it, stray or in a part
   over its share, carried into it);
4. **simulates** every candidate (and the MPC's own push) on a physics scene built from the estimated
   objects and keeps the one whose simulated outcome is closest to the support
   (:meth:`PhysicsFinisher.choose`; the twin scenes, one per ``finish_workers`` process, are
   :mod:`workbench.planning.twin`'s).

It uses the same simulator as the task (a twin: same cube size, friction, pusher), which is what a
"physics model of the perceived state" means here; a real robot would need a calibrated simulator.
It engages only when at most ``plan.finish_stray`` objects are estimated outside the support (and,
with ``finish_transfers``, at least one is or a part is short of its share; the share shortfall is
part of the score with ``finish_share_weight``), and
costs one simulated push (a median 0.65 s under ``eval --workers 2`` on this machine) per candidate
and copy; its twin may be cheaper than the task's simulator (``finish_lift``, ``finish_iterations``: a
lower approach and fewer solver iterations, 0.35x the time, as close to the full twin's choice as the
full twin is to itself started 0.1 mm higher; ``benchmarks/bench_finisher_twin.py``; in closed loop
0.18 s per candidate and 70/100 *redistribute* trials against the full twin's 72/100). The default
recipe engages it at ``finish_stray = 3`` on the cheap twin, on one-region targets since schema 5 and
on *split* too, with its shares and transfers, since schema 6 (``finish_max_regions = 1`` is the
former; :meth:`PlanConfig.for_regions` drops the shares where the target is one region).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import torch

from workbench.errors import DataError
from workbench.perception.gaussians import Gaussians
from workbench.planning.density import GridDensityField, enclosed, erode_columns, flood_fill, support_columns
from workbench.threads import cpu_share


def estimate_objects(z: Gaussians, n: int, size: float, iters: int = 30, seed: int = 0, restarts: int = 2,
                     max_moves: int = 8, yaws: bool = False):
    """(n, 3) estimated centres of ``n`` objects of edge ``size`` from the fitted Gaussians ``z``.

    Opacity-weighted k-means on the Gaussians' means (``restarts`` k-means++ starts from a fixed seed,
    the lowest weighted inertia kept); each centre
    is then put at rest height on the table (``size / 2``) or, when its cluster's mean is above 1.25
    object heights (a cube's visible faces put a resting cube's mean near its top), on a second layer (``1.5 size``), and centres of one layer closer than ``size``
    are pushed apart in the plane (a physics scene must not start with interpenetrating bodies).
    With ``yaws`` it returns ((n, 3) centres, (n,) yaws from :func:`estimate_yaws`).
    """
    g = z.means.detach().cpu().numpy().astype(np.float64)
    w = z.opacities.detach().cpu().numpy().astype(np.float64).reshape(-1)
    keep = np.isfinite(g).all(1) & (w > 1e-3)
    g, w = g[keep], w[keep]
    if n <= 0:
        return (np.zeros((0, 3)), np.zeros(0)) if yaws else np.zeros((0, 3))
    if len(g) < n:
        raise DataError(f"the finisher cannot estimate {n} objects from a fit of {len(g)} Gaussians: lower "
                        f"sim.num_particles, raise splat.num_points or turn it off (plan.finish_stray = 0)")
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(restarts):  # k-means has local minima (two clusters in one cube, one over two): keep the best
        c, inertia = _split_merge(g, w, *_kmeans(g, w, n, rng, iters), iters, max_moves=max_moves)
        if best is None or inertia < best[1]:
            best = (c, inertia)
    c = best[0]
    out = c.copy()
    upper = c[:, 2] > 1.25 * size
    out[:, 2] = np.where(upper, 1.5 * size, 0.5 * size)
    out = relax_overlaps(out, size)
    return (out, estimate_yaws(g, c)) if yaws else out


def estimate_yaws(g: np.ndarray, c: np.ndarray, quantile: float = 100.0) -> np.ndarray:
    """(n,) yaw in [0, pi/2) of each cluster of the points ``g`` around the centres ``c`` (nearest
    centre): the rotation, on a 1 deg grid, whose axes give the smallest outline -- the sum of the
    points' widths along both axes, each between the ``100 - quantile``-th and ``quantile``-th
    percentiles (100: the smallest enclosing square; widths, so an off-centre estimate does not bias
    it). A cube's visible faces (its top, its sides) all lie inside its outline and the sides on it.
    On synthetic cube surfaces at random yaws (100 cubes, 24 points each) it is a median 0.3 deg off
    (90th percentile 0.5, worst 19), where the four-fold moment of the offsets was 2.7 / 7.6 / 25 deg
    and the 95th-percentile widths 0.5 / 15 / 36. On fits of ring end states, ~6 Gaussians per cube,
    it is a median 16 deg off against 22 deg for random yaws (``benchmarks/bench_finisher_yaw.py``):
    the fit is too sparse to outline a cube. A cluster with fewer than three points gets 0."""
    lab = _sqdist(g, c).argmin(1)
    a = np.radians(np.arange(90.0))
    e1 = np.stack([np.cos(a), np.sin(a)], 1)
    e2 = np.stack([-np.sin(a), np.cos(a)], 1)
    out = np.zeros(len(c))
    for k in range(len(c)):
        r = g[lab == k, :2] - c[k, :2]
        if len(r) < 3:
            continue
        p1, p2 = r @ e1.T, r @ e2.T
        lo, hi = 100.0 - quantile, quantile
        ext = (np.percentile(p1, hi, axis=0) - np.percentile(p1, lo, axis=0)
               + np.percentile(p2, hi, axis=0) - np.percentile(p2, lo, axis=0))
        out[k] = a[int(ext.argmin())]
    return out


def _sqdist(g: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(len(g), len(c)) squared distances, as |g|^2 - 2 g.c + |c|^2 (one matrix product: the k-means'
    cost; clipped at 0 against rounding)."""
    return ((g * g).sum(1)[:, None] - 2.0 * (g @ c.T) + (c * c).sum(1)[None]).clip(min=0.0)


def _kmeans(g: np.ndarray, w: np.ndarray, n: int, rng: np.random.Generator, iters: int) -> tuple[np.ndarray, float]:
    """Weighted Lloyd iterations from a k-means++ start; returns (centres (n, 3), weighted inertia)."""
    c = np.empty((n, 3))
    c[0] = g[rng.choice(len(g), p=w / w.sum())]
    d2 = ((g - c[0]) ** 2).sum(1)
    for k in range(1, n):  # the next centre drawn with probability ~ w * squared distance to the nearest
        p = w * d2
        c[k] = g[rng.choice(len(g), p=p / p.sum())] if p.sum() > 0 else g[rng.integers(len(g))]
        d2 = np.minimum(d2, ((g - c[k]) ** 2).sum(1))
    return _lloyd(g, w, c, iters)


def _lloyd(g: np.ndarray, w: np.ndarray, c: np.ndarray, iters: int) -> tuple[np.ndarray, float]:
    """Weighted Lloyd iterations from centres ``c`` (an empty cluster keeps its centre) until they stop
    moving; returns (centres, weighted inertia)."""
    n = len(c)
    for _ in range(iters):
        lab = _sqdist(g, c).argmin(1)
        mass = np.bincount(lab, weights=w, minlength=n)
        new = np.stack([np.bincount(lab, weights=w * g[:, j], minlength=n) for j in range(3)], 1)
        ok = mass > 0
        new[ok] /= mass[ok, None]
        new[~ok] = c[~ok]
        done = np.allclose(new, c, atol=1e-6)
        c = new
        if done:
            break
    return c, float((w * _sqdist(g, c).min(1)).sum())


def _split_merge(g: np.ndarray, w: np.ndarray, c: np.ndarray, inertia: float, iters: int,
                 max_moves: int, tries: int = 3) -> tuple[np.ndarray, float]:
    """Lloyd's local minima of equal, tightly packed objects are two clusters in one object and one over
    two: merge one of the ``tries`` closest pairs of centres, split one of the ``tries`` widest clusters
    along its main axis, re-run Lloyd; take the best such move while it lowers the inertia (at most
    ``max_moves`` moves)."""
    n = len(c)
    for _ in range(max_moves):
        if n < 3:
            break
        lab = _sqdist(g, c).argmin(1)
        sse = np.bincount(lab, weights=w * ((g - c[lab]) ** 2).sum(1), minlength=n)
        dc = np.linalg.norm(c[:, None] - c[None], axis=-1)
        dc[np.tril_indices(n)] = np.inf
        pairs = [np.unravel_index(int(f), dc.shape) for f in np.argsort(dc, axis=None)[:tries]]
        best = None
        for i, j in pairs:
            for k in [k for k in np.argsort(-sse) if k not in (i, j)][:tries]:
                pts, ww = g[lab == k], w[lab == k]
                if len(pts) < 2 or ww.sum() <= 0:
                    continue
                val, vec = np.linalg.eigh(np.atleast_2d(np.cov((pts - c[k]).T, aweights=ww)))
                step = vec[:, -1] * np.sqrt(max(val[-1], 1e-12))
                trial = c.copy()
                trial[i] = 0.5 * (c[i] + c[j])
                trial[j], trial[k] = c[k] + step, c[k] - step
                trial, t_inertia = _lloyd(g, w, trial, iters)
                if best is None or t_inertia < best[1]:
                    best = (trial, t_inertia)
        if best is None or best[1] >= inertia * (1 - 1e-9):
            break
        c, inertia = best
    return c, inertia


def relax_overlaps(pos: np.ndarray, size: float, iters: int = 50, gap: float = 1.02) -> np.ndarray:
    """Push apart, in the table plane, centres of one layer closer than ``gap * size`` (symmetric
    half-corrections, a few sweeps): a start state the physics scene can settle without explosions."""
    p = pos.copy()
    if len(p) < 2:
        return p
    layer = np.round(p[:, 2] / size - 0.5).astype(int)
    same = layer[:, None] == layer[None, :]
    np.fill_diagonal(same, False)
    want = gap * size
    for _ in range(iters):
        d = p[:, None, :2] - p[None, :, :2]
        r = np.linalg.norm(d, axis=-1)
        bad = same & (r < want)
        if not bad.any():
            break
        r_safe = np.where(r > 1e-9, r, 1.0)
        e = np.where((r > 1e-9)[..., None], d / r_safe[..., None], np.array([1.0, 0.0]))
        shift = np.where(bad, 0.5 * (want - r), 0.0)[..., None] * e
        p[:, :2] += shift.sum(1)
    return p


class TargetSupport:
    """The fitted target's support in the table plane, on a grid of pitch ``finish_spacing`` with the
    leak field's density (``PlanConfig``'s ``leak_scale``, ``leak_cutoff_sigmas``, ``leak_level``,
    ``query_heights``): the
    columns where the target's sharp density exceeds ``leak_level`` times its peak at some height,
    closed (dilation, then erosion) by a box of half-width ``seal`` (default ``hole_seal``): the target
    arrangement covers its region sparsely, and the gaps between its objects are inside too; then, with
    ``finish_goal_erode`` > 0, eroded by a box of that half-width.
    ``region`` (a function of (n, 2) points returning (n,) bools: the task's target regions, with
    ``finish_goal_region``) replaces those columns by the ones it contains; the parts' shares are still
    the target's."""

    def __init__(self, z_target: Gaussians, bounds, cfg, seal: float | None = None, region=None):
        seal = cfg.hole_seal if seal is None else seal
        self.grid = GridDensityField.over(bounds, cfg.finish_spacing, cfg.query_heights, cfg.query_margin,
                                          min_scale=cfg.leak_scale, cutoff_sigmas=cfg.leak_cutoff_sigmas)
        gr = self.grid
        X, Y = np.meshgrid(gr.xs.numpy(), gr.ys.numpy(), indexing="ij")
        cols = np.stack([X, Y], -1).reshape(-1, 2)
        if region is None:
            with torch.no_grad():
                d = gr(z_target.detach())[0]
            # closed: the gaps between a sparse target's objects are inside
            inside = support_columns(d, gr, cfg.leak_level, seal)
            # eroded: the support reaches past the target's objects by their half size and the spread
            self.inside = erode_columns(inside, gr, cfg.finish_goal_erode).numpy()
        else:
            self.inside = np.asarray(region(cols), dtype=bool).reshape(X.shape)
        flat = self.inside.reshape(-1)
        self.inside_cols, self.outside_cols = cols[flat], cols[~flat]
        self.pitch = min(gr.hx, gr.hy)
        # the columns on either side of the support's edge (8-neighbours of the other side): the
        # nearest inside column to a point outside, and the nearest outside one to a point inside,
        # is always one of them
        pad = np.pad(self.inside, 1, mode="edge")
        nb_in = np.zeros_like(self.inside)
        nb_out = np.zeros_like(self.inside)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                sh = pad[1 + dx: 1 + dx + self.inside.shape[0], 1 + dy: 1 + dy + self.inside.shape[1]]
                nb_in |= sh
                nb_out |= ~sh
        self._edge_in = cols[(self.inside & nb_out).reshape(-1)]
        self._edge_out = cols[(~self.inside & nb_in).reshape(-1)]
        self._deep: dict[tuple, np.ndarray] = {}
        # its parts (8-connected components: split's two discs) and the target's share of each, the
        # opacity-weighted fraction of the target's Gaussians over it; parts with less than
        # balance_min_share of it (stray fitted Gaussians) are not counted
        self.labels = np.zeros(self.inside.shape, dtype=np.int64)
        free = torch.from_numpy(self.inside)
        left = self.inside.copy()
        while left.any():
            seed = torch.zeros_like(free)
            seed[tuple(np.argwhere(left)[0])] = True
            part = flood_fill(seed, free).numpy()
            self.labels[part] = self.labels.max() + 1
            left &= ~part
        lab = self.labels_at(z_target.means.detach().numpy()[:, :2])
        w = z_target.opacities.detach().numpy().astype(np.float64)
        mass = np.array([w[lab == k].sum() for k in range(1, self.labels.max() + 1)])
        self.shares = mass / max(mass.sum(), 1e-12)
        keep = self.shares >= cfg.balance_min_share
        self.shares = np.where(keep, self.shares, 0.0)

    def labels_at(self, xy: np.ndarray) -> np.ndarray:
        """(n,) the support part each point's grid column lies in (1, 2, ...; 0 = outside)."""
        return self.labels[self._index(np.asarray(xy, dtype=np.float64).reshape(-1, 2))]

    def part_fractions(self, xy: np.ndarray) -> np.ndarray:
        """(P,) the fraction of the points ``xy`` inside each part 1..P of the support."""
        return self.fractions_of(self.labels_at(xy))

    def fractions_of(self, labels: np.ndarray) -> np.ndarray:
        """(P,) the fraction of the points with these :meth:`labels_at` inside each part 1..P."""
        labels = np.asarray(labels)
        return np.array([(labels == k).mean() if len(labels) else 0.0 for k in range(1, len(self.shares) + 1)])

    def short_parts(self, xy: np.ndarray, slack: float) -> list[int]:
        """The counted parts (1-based labels; at least two counted) holding a fraction of the points
        ``xy`` below the target's share less ``slack``: those :meth:`share_shortfall` charges."""
        return self.short_of(self.part_fractions(xy), slack) if len(xy) else []

    def short_of(self, fractions: np.ndarray, slack: float) -> list[int]:
        """:meth:`short_parts` from the parts' fractions (:meth:`part_fractions`) of a non-empty set."""
        if int((self.shares > 0).sum()) < 2:
            return []
        return [k + 1 for k in range(len(fractions)) if self.shares[k] > 0 and fractions[k] < self.shares[k] - slack]

    def nearest_deep(self, xy: np.ndarray, depth: float, part: int | None = None) -> np.ndarray:
        """(n, 2) the nearest support column at least ``depth`` inside the edge (the deepest column
        where none is that deep); with ``part``, the nearest such column of that part (1-based)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        key = (depth, part)
        deep = self._deep.get(key)
        if deep is None:
            cols = self.inside_cols
            if part is not None:
                cols = cols[self.labels_at(cols) == part]
                if len(cols) == 0:
                    raise ValueError(f"the support has no part {part}")
            sd = self.signed_distance(cols)
            deep = self._deep[key] = cols[sd <= -depth] if (sd <= -depth).any() else cols[[int(sd.argmin())]]
        return deep[np.sqrt(((xy[:, None] - deep[None]) ** 2).sum(-1)).argmin(1)]

    def share_shortfall(self, xy: np.ndarray, slack: float) -> float:
        """Sum over the support's counted parts (at least two) of how far the fraction of the points
        ``xy`` inside the part falls short of the target's share less ``slack`` (split's balance term's
        form, on object counts); 0 for a target in one part."""
        if int((self.shares > 0).sum()) < 2 or len(xy) == 0:
            return 0.0
        f = self.part_fractions(xy)
        return float(np.clip(self.shares - slack - f, 0.0, None)[self.shares > 0].sum())

    def _index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gr = self.grid
        ix = np.clip(np.round((xy[:, 0] - float(gr.xs[0])) / gr.hx).astype(int), 0, gr.nx - 1)
        iy = np.clip(np.round((xy[:, 1] - float(gr.ys[0])) / gr.hy).astype(int), 0, gr.ny - 1)
        return ix, iy

    def _column_inside(self, xy: np.ndarray) -> np.ndarray:
        return self.inside[self._index(xy)]

    @functools.cached_property
    def hole(self) -> np.ndarray:
        """(nx, ny) bool: the support's holes, outside columns that no chain of outside columns joins to
        the grid's edge (found on first use: only ``finish_hole_weight`` needs them)."""
        return enclosed(torch.from_numpy(~self.inside)).numpy()

    def in_hole(self, xy: np.ndarray) -> np.ndarray:
        """(n,) bool: whether each point lies in a hole of the support (its nearest grid column is
        outside the support and enclosed by it)."""
        return self.hole[self._index(np.asarray(xy, dtype=np.float64).reshape(-1, 2))]

    def signed_distance(self, xy: np.ndarray) -> np.ndarray:
        """(n,) metres from each point to the support's edge: > 0 outside (distance to the nearest
        inside column, less half a pitch), < 0 inside (minus the distance to the nearest outside column,
        less half a pitch). A point is inside when the grid column nearest to it is; the distances
        are taken over the columns along the edge, which hold the nearest ones."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(self.inside_cols) == 0:
            return np.full(len(xy), np.inf)
        inside = self._column_inside(xy)
        out = np.empty(len(xy))
        h = 0.5 * self.pitch
        for mask, edge, sign in ((inside, self._edge_out, -1.0), (~inside, self._edge_in, 1.0)):
            if not mask.any():
                continue
            if len(edge) == 0:  # the support covers the whole grid: nothing outside it
                out[mask] = -np.inf
                continue
            d = np.sqrt(((xy[mask, None, :] - edge[None]) ** 2).sum(-1)).min(1)
            out[mask] = sign * (d - h).clip(min=0.0)
        return out


def _carry_pushes(starts: np.ndarray, goals: np.ndarray, sim, offsets, backs) -> list[np.ndarray]:
    """Pushes that carry an object at each of ``starts`` (n, 2) to the matching ``goals`` (n, 2): the
    blade put down ``back`` behind it, shifted ``offset`` along the blade, pushed until the object's
    centre reaches the goal (the blade's face and half an object lie ``pusher_thickness / 2 + size / 2``
    ahead of its centre line); clipped to the simulator's limits (so at most ``max_push_length``)."""
    from workbench.planning.episode import clip_push

    ahead = 0.5 * sim.pusher_thickness + 0.5 * sim.particle_size
    out = []
    for p, q in zip(starts, goals):
        v = q - p
        dist = float(np.linalg.norm(v))
        if dist < 1e-6:
            continue
        e = v / dist
        side = np.array([-e[1], e[0]])
        for off in offsets:
            for back in backs:
                s = p - back * e + off * side
                length = max(dist + back - ahead, sim.min_push_length)
                out.append(clip_push(np.concatenate([s, s + length * e]), sim))
    return out


def finishing_candidates(objs: np.ndarray, support: TargetSupport, sim, depth: float, margin: float,
                         offsets=(0.0, 0.03, -0.03), backs=(0.012, 0.02), max_candidates: int = 24) -> np.ndarray:
    """(C, 4) pushes that carry each estimated object outside the support (signed distance > -``margin``)
    toward the nearest column ``depth`` inside it (:func:`_carry_pushes`). Objects farthest out first;
    at most ``max_candidates`` pushes (clipped to the simulator's limits)."""
    if len(objs) == 0:
        return np.zeros((0, 4))
    sd = support.signed_distance(objs[:, :2])
    out = np.flatnonzero(sd > -margin)
    out = out[np.argsort(-sd[out])]
    if len(out) == 0:
        return np.zeros((0, 4))
    goal = support.nearest_deep(objs[out, :2], depth)
    cands = _carry_pushes(objs[out, :2], goal, sim, offsets, backs)
    return np.asarray(cands[:max_candidates]).reshape(-1, 4)


def transfer_candidates(objs: np.ndarray, support: TargetSupport, sim, depth: float, slack: float,
                        per_part: int = 3, offsets=(0.0, 0.03, -0.03), backs=(0.012, 0.025),
                        max_candidates: int = 24) -> np.ndarray:
    """(C, 4) pushes into the support's parts that hold too few of the objects (:meth:`TargetSupport.
    short_parts`, split's disc below the target's share less ``slack``): for each such part, the
    ``per_part`` objects nearest to it among those outside every part and those of parts holding more
    than their share, each carried toward the nearest column ``depth`` inside the short part
    (:func:`_carry_pushes`; a push is at most ``max_push_length``, so a far object moves part of the
    way). The finishing candidates carry a stray object to the *nearest* part only; these fill the
    short one. Empty when no part is short; at most ``max_candidates`` pushes."""
    if len(objs) == 0:
        return np.zeros((0, 4))
    xy = objs[:, :2]
    lab = support.labels_at(xy)  # one lookup for the fractions, the short parts and the donors
    f = support.fractions_of(lab)
    short = support.short_of(f, slack)
    if not short:
        return np.zeros((0, 4))
    over = [k + 1 for k in range(len(f)) if f[k] > support.shares[k]]
    donors = np.flatnonzero((lab == 0) | np.isin(lab, over))
    cands: list[np.ndarray] = []
    for part in short:
        if len(donors) == 0:
            break
        goal = support.nearest_deep(xy[donors], depth, part=part)
        near = np.argsort(np.linalg.norm(goal - xy[donors], axis=1), kind="stable")[:per_part]
        cands += _carry_pushes(xy[donors[near]], goal[near], sim, offsets, backs)
    return np.asarray(cands[:max_candidates]).reshape(-1, 4)


def support_score(pos: np.ndarray, support: TargetSupport, margin: float, physics_issues=(),
                  share_weight: float = 0.0, share_slack: float = 0.1, hole_weight: float = 1.0) -> float:
    """How far a (simulated) state is from the support, in metres: the mean positive signed distance of
    the object centres (plus ``margin``) and 1 cm times the fraction outside, plus ``share_weight`` (m)
    times the parts' share shortfall (:meth:`TargetSupport.share_shortfall`, split's discs), plus 1 when
    the push raised physics issues -- :func:`~workbench.sim.tasks.oracle_score` with the fitted support
    for the region(s). ``hole_weight`` != 1 counts an object in a hole of the support
    (:meth:`TargetSupport.in_hole`) that many times in the mean distance and the fraction."""
    if len(pos) == 0:
        return 1.0 if physics_issues else 0.0
    xy = np.asarray(pos)[:, :2]
    sd = support.signed_distance(xy) + margin
    out = (sd > 0).astype(np.float64)
    dist = sd.clip(min=0.0)
    if hole_weight != 1.0:
        w = np.where(support.in_hole(xy), hole_weight, 1.0)
        out, dist = out * w, dist * w
    score = (1.0 if physics_issues else 0.0) + float(dist.mean()) + 0.01 * float(out.mean())
    if share_weight > 0:
        score += share_weight * support.share_shortfall(xy, share_slack)
    return score


class PhysicsFinisher:
    """Scores pushes by simulating them on a scene built from the estimated objects (see module doc).
    One instance per episode (from its first engaged push on it holds a second PyBullet client and,
    with ``finish_workers`` > 1, worker processes: :class:`~workbench.planning.twin.TwinPool`); call
    :meth:`close` (or use ``with``)."""

    def __init__(self, sim, cameras, cfg, bounds=None, region=None):
        from workbench.planning.twin import TwinPool

        self.sim, self.cfg = sim, cfg
        self.region = region  # the task's regions in place of the fitted support (finish_goal_region)
        self.bounds = sim.workspace if bounds is None else bounds
        self.twin = dataclasses.replace(sim, lift_height=cfg.finish_lift or sim.lift_height,
                                        solver_iterations=cfg.finish_iterations or sim.solver_iterations)
        share = cpu_share()
        self.pool = TwinPool(self.twin, cameras, cfg.finish_reach, min(cfg.finish_workers or share, share))
        self._support: tuple[torch.Tensor, TargetSupport] | None = None
        self._goal: tuple[torch.Tensor, TargetSupport] | None = None
        self.yaws: np.ndarray | None = None  # the last estimate's yaws (finish_yaw)
        self.quats: np.ndarray | None = None  # the last assessment's true orientations (finish_true_state)

    @property
    def share_slack(self) -> float:
        """The share a part may lack before the score charges it (the balance term's hinge, >= 0)."""
        return max(self.cfg.balance_slack, 0.0)

    @property
    def transfers(self) -> bool:
        """Whether transfer pushes are proposed, and a short part engages: they are scored on the shares."""
        return self.cfg.finish_transfers and self.cfg.finish_share_weight > 0

    def support(self, z_target: Gaussians) -> TargetSupport:
        """The counting support (``leak_level``): objects outside it are the stray ones that engage the finisher."""
        return self._cached_support("_support", z_target, self.cfg)

    def goal_support(self, z_target: Gaussians) -> TargetSupport:
        """The support the candidates aim into and are scored on: the counting one, or with
        ``finish_goal_level`` the tighter support of the density above that fraction of its peak (not
        with ``finish_goal_region``: the region is both)."""
        if self.cfg.finish_goal_level <= 0 or self.region is not None:
            return self.support(z_target)
        return self._cached_support("_goal", z_target, dataclasses.replace(self.cfg, leak_level=self.cfg.finish_goal_level))

    def _cached_support(self, slot: str, z_target: Gaussians, cfg) -> TargetSupport:
        """The :class:`TargetSupport` of ``z_target`` under ``cfg``, built once per target and kept in ``slot``."""
        t = z_target.means.detach()
        hit = getattr(self, slot)
        if hit is None or hit[0].shape != t.shape or not torch.equal(hit[0], t):
            hit = (t.clone(), TargetSupport(z_target, self.bounds, cfg, region=self.region))
            setattr(self, slot, hit)
        return hit[1]

    def objects(self, z: Gaussians) -> np.ndarray:
        """(n, 3) the estimated object centres; with ``finish_yaw`` their yaws are kept in ``self.yaws``."""
        est = estimate_objects(z, self.sim.num_particles, self.sim.particle_size, yaws=self.cfg.finish_yaw)
        objs, self.yaws = est if self.cfg.finish_yaw else (est, None)
        return objs

    def stray(self, z: Gaussians, z_target: Gaussians) -> tuple[np.ndarray, int]:
        """(estimated objects, how many lie outside the counting support)."""
        objs = self.objects(z)
        return objs, self._outside(self.support(z_target), objs)

    def goal_stray(self, objs: np.ndarray, z_target: Gaussians) -> int:
        """How many of the estimated objects ``objs`` lie outside the goal support."""
        return self._outside(self.goal_support(z_target), objs)

    def _outside(self, sup: TargetSupport, objs: np.ndarray) -> int:
        """How many of ``objs`` lie outside ``sup`` (less than ``finish_margin`` inside its edge)."""
        return int((sup.signed_distance(objs[:, :2]) > -self.cfg.finish_margin).sum())

    def variants(self, objs: np.ndarray, quats: np.ndarray | None = None,
                 yaws: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """The perceived states a candidate is simulated on: ``finish_samples`` copies of the estimate,
        each object at a random yaw (or at the estimated ``yaws``, (n,), in every copy) and, from the
        second copy on, moved by a random ``finish_jitter`` (m, std per axis) in the plane -- the
        estimate's error, so that a push is chosen for what it does to all of them, not to one lucky
        guess. Fixed seed: the same estimate gives the same copies. ``quats`` (n, 4) wxyz, when known,
        replace the first copy's orientations."""
        c = self.cfg
        rng = np.random.default_rng(7)
        out = []
        for k in range(c.finish_samples):
            yaw = rng.uniform(0.0, 0.5 * np.pi, len(objs))  # drawn either way: the same jitter stream
            if yaws is not None:
                yaw = np.asarray(yaws, dtype=np.float64)
            q = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], 1)
            if k == 0 and quats is not None:  # known orientations (a diagnostic with the true state)
                q = np.asarray(quats, dtype=np.float64)
            p = objs.copy()
            if k > 0 and c.finish_jitter > 0:
                p[:, :2] += rng.normal(0.0, c.finish_jitter, (len(p), 2))
                p = relax_overlaps(p, self.sim.particle_size)
            out.append((p, q))
        return out

    def choose(self, objs: np.ndarray, z_target: Gaussians, extra: np.ndarray | None = None,
               quats: np.ndarray | None = None, yaws: np.ndarray | None = None) -> dict:
        """Simulate the finishing candidates for ``objs`` (and the ``extra`` pushes, e.g. the MPC's
        choice, first) on each of :meth:`variants`; returns ``{"push", "index", "scores",
        "candidates", "score_now"}`` with the push of the lowest mean simulated :func:`support_score`
        (None when there is no candidate). The twin (:class:`~workbench.planning.twin.TwinPool`, over
        ``finish_workers`` processes) holds the objects a push cannot reach static in its simulation."""
        c = self.cfg
        sup = self.goal_support(z_target)
        cands = finishing_candidates(objs, sup, self.sim, c.finish_depth, c.finish_margin,
                                     max_candidates=c.finish_candidates)
        if self.transfers:  # and pushes that fill a part short of its share
            more = transfer_candidates(objs, sup, self.sim, c.finish_depth, self.share_slack,
                                       max_candidates=c.finish_candidates)
            cands = np.concatenate([cands.reshape(-1, 4), more])
        if extra is not None and len(extra):
            cands = np.concatenate([np.asarray(extra, dtype=np.float64).reshape(-1, 4), cands])
        scores = np.zeros((len(cands),))
        score_now = 0.0
        variants = self.variants(objs, quats, yaws)
        weights = (c.finish_share_weight, self.share_slack, c.finish_hole_weight)
        for pos, quat in variants:
            start, ends, issues = self.pool.run(pos, quat, cands)
            score_now += support_score(start, sup, c.finish_margin, (), *weights) / len(variants)
            for i, (end, bad) in enumerate(zip(ends, issues)):
                scores[i] += support_score(end, sup, c.finish_margin, bad, *weights) / len(variants)
        if len(cands) == 0:
            return {"push": None, "index": -1, "scores": [], "candidates": cands, "score_now": score_now}
        k = int(np.argmin(scores))
        return {"push": cands[k], "index": k, "scores": scores.tolist(), "candidates": cands, "score_now": score_now}

    def assess(self, z: Gaussians, z_target: Gaussians,
               truth: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
        """Estimate the objects from ``z`` and count those outside the target's support: ``{"stray",
        "engaged", "objects", "candidates", "assess_s"}``, ``engaged`` when 1 to ``finish_stray`` are
        outside (nothing simulated yet; :meth:`finish` does that). With ``finish_goal_level``, also
        ``goal_stray`` (the objects outside the goal support), and engaged too when none is outside the
        counting support but some are outside the goal one. ``truth`` = (positions (n, 3), wxyz
        orientations (n, 4)) replaces the estimate (``finish_true_state``, a diagnostic); :meth:`finish`
        then simulates its first copy at those orientations."""
        t0 = time.perf_counter()
        if truth is None:
            objs, self.quats = self.objects(z), None
        else:
            objs, self.quats, self.yaws = (np.array(truth[0], dtype=np.float64),
                                           np.array(truth[1], dtype=np.float64), None)
        n = self._outside(self.support(z_target), objs)
        info = {"stray": n, "engaged": 0 < n <= self.cfg.finish_stray, "objects": objs,
                "candidates": np.zeros((0, 4))}
        if self.transfers:  # a part short of its share engages it too
            info["short_parts"] = len(self.support(z_target).short_parts(objs[:, :2], self.share_slack))
            info["engaged"] = info["engaged"] or (n <= self.cfg.finish_stray and info["short_parts"] > 0)
        if self.cfg.finish_goal_level > 0:  # nothing out of the counting support: aim for the tighter one
            info["goal_stray"] = self.goal_stray(objs, z_target)
            info["engaged"] = info["engaged"] or (n == 0 and info["goal_stray"] > 0)
        info["assess_s"] = time.perf_counter() - t0
        return info

    def finish(self, info: dict, z_target: Gaussians, u_mpc: np.ndarray | None) -> tuple[np.ndarray | None, dict]:
        """The push to execute for an :meth:`assess` result: when engaged, the finishing candidates and
        the MPC's push ``u_mpc`` (first, when given) are simulated and the best is returned (the MPC's on
        a tie); otherwise ``u_mpc``. None when there is neither an MPC push nor a candidate. ``info``
        gains, when engaged, ``with_mpc`` (whether the MPC's push was among the simulated), ``index``
        (into the simulated pushes, 0 = the MPC's when given; -1 = none), ``score``,
        ``mpc_score`` (None without an MPC push), ``score_now`` (m, simulated :func:`support_score`),
        ``num_candidates`` (the finisher's own) and ``finish_s`` (the assessment's and the simulations'
        time, not the MPC's)."""
        t0 = time.perf_counter()
        if not info["engaged"]:
            return u_mpc, info
        extra = None if u_mpc is None else np.asarray(u_mpc, dtype=np.float64)[None]
        ch = self.choose(info["objects"], z_target, extra=extra, quats=self.quats, yaws=self.yaws)
        k, first = ch["index"], 0 if extra is None else 1
        push = u_mpc if ch["push"] is None else np.asarray(ch["push"], dtype=np.float64)
        info.update(candidates=ch["candidates"][first:], index=k, with_mpc=bool(first),
                    score=float(ch["scores"][k]) if k >= 0 else None,
                    mpc_score=float(ch["scores"][0]) if first else None, score_now=float(ch["score_now"]),
                    num_candidates=len(ch["candidates"]) - first,
                    finish_s=info.get("assess_s", 0.0) + time.perf_counter() - t0)
        return push, info

    def step(self, z: Gaussians, z_target: Gaussians, u_mpc: np.ndarray) -> tuple[np.ndarray, dict]:
        """:meth:`assess` then :meth:`finish` with the MPC's push ``u_mpc``: the push to execute and what
        the finisher did (``stray``, ``engaged``, ``objects`` and ``candidates`` (arrays, for the
        recording) and, when engaged, ``index`` (0 = the MPC's push), ``score``, ``mpc_score``,
        ``score_now``, ``num_candidates``, ``finish_s``)."""
        return self.finish(self.assess(z, z_target), z_target, u_mpc)

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> "PhysicsFinisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
