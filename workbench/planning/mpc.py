"""Gradient-based visual MPC over Gaussian states (the paper's Algorithm 1).

``GradientMPC.plan(z0, z_target)`` samples K push sequences of horizon T near the material, rolls
all K out together through the dynamics f (one *batched* call per horizon step: the K candidates
are the K scenes of one batched :class:`Gaussians`), scores c(Z_T, Z_target) with the density-field
cost of :mod:`workbench.planning.density` (by default plus the *leak term*: the material of Z_0
not predicted inside the target's sharp support, see ``PlanConfig.leak_weight``; on targets of
several regions the *balance term*: each region's shortfall of mass share in its Voronoi cell, see
``PlanConfig.balance_weight``), and takes N Adam
steps on every sequence at once; the best (sequence, iterate) seen is returned. The K candidates
are split into ``candidate_groups`` such batches (2 by default), optimised side by side on threads
where the process has the CPUs for it: the candidates never interact, so this only changes float
rounding, and a 2-core machine plans in about two thirds of the time.

Pushes are ``u = (x0, y0, x1, y1)`` in metres and are optimised directly in those units (so an
Adam step moves an end point by about ``lr`` metres), with a projection onto the simulator's limits
after every step: both end points inside the workspace (``bounds = (x_min, x_max, y_min, y_max)``,
shrunk by a 10 um safety margin) and ``min_push_length <= |end - start| <= max_push_length``. Every
sequence that is ever evaluated -- hence the returned one -- satisfies the limits.

Where the pusher is put down: the simulator lowers the blade at the push start, and a blade put
down on cubes pins them into the table -- physics the dynamics never saw in training (collection
never lands on material). The objective therefore adds ``landing_weight * c(Z_0, Z_target) *
landing(u)`` (:meth:`GradientMPC.landing`: the soft, opacity-weighted count of Gaussians under the
put-down blade, saturated at ``landing_count``), so a landing push scores no better than not pushing
at all and the gradient moves its start off the material. ``PlanResult.cost`` includes this term,
and the optional length penalty (``length_penalty * c(Z_0) * excess length``, see
:meth:`GradientMPC.length_excess`), which prefers a shorter push where the model's promise is equal.

The dynamics is any callable ``f(z: Gaussians with num_scenes = K, u: (K, 4)) -> Gaussians`` that is
differentiable in ``u``: the GNN (:class:`~workbench.dynamics.model.GaussianDynamics`), or the analytic
:class:`~workbench.dynamics.analytic.SweepDynamics` (the ``sweep`` baseline, and the tests' stand-in).
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from workbench.perception.gaussians import Gaussians
from workbench.planning.config import PlanConfig
from workbench.planning.density import (Bounds, GridDensityField, balance_cost, density_cost, flood_fill,
                                       grid_box_mean, leak_cost, outside_weights, target_cells, target_holes)
from workbench.threads import cpu_share, torch_threads

Dynamics = Callable[[Gaussians, torch.Tensor], Gaussians]

LIMIT_MARGIN = 1e-5  # metres: projected pushes stay this far inside the simulator's limits
INIT_KINDS = ("transfer", "through_gaussian", "through_centroid", "rebalance", "nudge", "chord")


# ---------------------------------------------------------------------------- limits


@torch.no_grad()
def project_pushes(u: torch.Tensor, bounds: Bounds, max_push_length: float, min_push_length: float = 0.0,
                   margin: float = LIMIT_MARGIN) -> torch.Tensor:
    """Project pushes (..., 4) onto the feasible set: both end points inside ``bounds`` (shrunk by
    ``margin``), length in [min_push_length, max_push_length] (tightened by ``margin``).

    Too long: the end point slides towards the start along the push (stays inside: the workspace
    is convex). Too short: the push is extended symmetrically about its midpoint, which is first
    pulled far enough inside. Non-finite pushes become a minimal push at the workspace centre.
    """
    x0, x1, y0, y1 = bounds
    lo = u.new_tensor([x0 + margin, y0 + margin])
    hi = u.new_tensor([x1 - margin, y1 - margin])
    u = u.clone()
    bad = ~torch.isfinite(u).all(-1)
    if bad.any():
        c = (lo + hi) / 2
        u[bad] = torch.cat([c, c]).to(u.dtype)
    s = torch.maximum(torch.minimum(u[..., :2], hi), lo)
    e = torch.maximum(torch.minimum(u[..., 2:], hi), lo)
    lmax = max(max_push_length - margin, 0.0)
    lmin = min(max(min_push_length + margin, 0.0), lmax) if min_push_length > 0 else 0.0
    d = e - s
    L = d.norm(dim=-1, keepdim=True)
    long_ = L > lmax
    e = torch.where(long_, s + d * (lmax / L.clamp_min(1e-12)), e)
    if lmin > 0:
        d = e - s
        L = d.norm(dim=-1, keepdim=True)
        short = L < lmin
        if short.any():
            unit = torch.where(L > 1e-9, d / L.clamp_min(1e-12), torch.zeros_like(d) + u.new_tensor([1.0, 0.0]))
            half = 0.5 * lmin
            mid = torch.maximum(torch.minimum((s + e) / 2, hi - half), lo + half)
            s = torch.where(short, mid - unit * half, s)
            e = torch.where(short, mid + unit * half, e)
    return torch.cat([s, e], -1)


def pushes_feasible(u: torch.Tensor, bounds: Bounds, max_push_length: float, min_push_length: float = 0.0,
                    eps: float = 1e-6) -> bool:
    """Whether every push in (..., 4) passes the simulator's checks (with its 1e-6 tolerance)."""
    u = u.detach().to(torch.float64).reshape(-1, 4)
    x0, x1, y0, y1 = bounds
    inside = ((u[:, [0, 2]] >= x0 - eps) & (u[:, [0, 2]] <= x1 + eps)
              & (u[:, [1, 3]] >= y0 - eps) & (u[:, [1, 3]] <= y1 + eps)).all()
    L = (u[:, 2:] - u[:, :2]).norm(dim=1)
    return bool(inside and torch.isfinite(u).all() and (L <= max_push_length + eps).all()
                and (L >= min_push_length - eps).all())


def push_frame(xy: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Coordinates of points ``xy`` (..., 2) in the frame of pushes ``u`` (..., 4), broadcast against
    each other: (along the push from its start, across it to the left, the push's length), each (...).
    The length is sqrt(|d|^2 + 1e-12): differentiable at a zero-length push."""
    d = u[..., 2:] - u[..., :2]
    length = torch.sqrt((d * d).sum(-1) + 1e-12)
    t = d / length[..., None]
    rel = xy - u[..., :2]
    return (rel * t).sum(-1), rel[..., 1] * t[..., 0] - rel[..., 0] * t[..., 1], length


# ---------------------------------------------------------------------------- result


@dataclass
class PlanResult:
    actions: torch.Tensor  # (T, 4) the chosen sequence
    cost: float  # its predicted cost c(Z_T, Z_target)
    cost_now: float  # c(Z_0, Z_target): the cost of not pushing at all
    cost_history: torch.Tensor  # (N + 1, K): row i = cost of every candidate before step i (row N: final;
    # a retry round of retry_iters < N steps is NaN below its row retry_iters)
    initial_actions: torch.Tensor  # (K, T, 4) after projection
    final_actions: torch.Tensor  # (K, T, 4) the last iterate of every candidate
    best_index: int  # candidate k of the chosen sequence
    best_iter: int  # iterate (row of cost_history) it was taken from
    rollout: list[Gaussians]  # [Z_0, Z_1, ..., Z_T] predicted under `actions` (single scenes)
    init_kinds: list[str]  # the heuristic that seeded every candidate
    plan_s: float  # wall time of plan()
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def action(self) -> np.ndarray:
        """The first push, (4,) float64, ready for the simulator."""
        return self.actions[0].detach().cpu().to(torch.float64).numpy()

    # aliases
    @property
    def best_sequence(self) -> torch.Tensor:
        return self.actions

    @property
    def best_cost(self) -> float:
        return self.cost

    @property
    def initial_sequences(self) -> torch.Tensor:
        return self.initial_actions

    @property
    def final_sequences(self) -> torch.Tensor:
        return self.final_actions


# ---------------------------------------------------------------------------- planner


@contextmanager
def frozen_parameters(module):
    """Turn off ``requires_grad`` of a torch module's parameters for the duration (restored after).

    The planner differentiates the cost with respect to the pushes only; with trainable
    parameters autograd would also build and run the weight gradients, and every tensor that
    depends on the weights alone -- e.g. the model's per-edge features, fixed by Z_0 -- would be
    part of the backward pass. Freezing leaves d cost / d u bit-identical and cuts a plan's time
    by about a quarter. Non-modules (e.g. :class:`~workbench.dynamics.analytic.SweepDynamics`) pass through."""
    params = [p for p in module.parameters() if p.requires_grad] if isinstance(module, torch.nn.Module) else []
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def _padded(z: Gaussians) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(S, Nmax, 3) means, (S, Nmax) opacities and (S, Nmax) validity of a (batched) Gaussians."""
    S = z.num_scenes if z.batch is not None else 1
    b = z.batch_vector()
    cnt = torch.bincount(b, minlength=S)
    nmax = int(cnt.max()) if len(b) else 0
    pos = torch.arange(len(b), device=z.device) - (torch.cumsum(cnt, 0) - cnt)[b]
    means = z.means.new_zeros(S, nmax, 3)
    opac = z.means.new_zeros(S, nmax)
    valid = torch.zeros(S, nmax, dtype=torch.bool, device=z.device)
    means[b, pos] = z.means.detach()
    opac[b, pos] = z.opacities.detach()
    valid[b, pos] = True
    return means, opac, valid


def _cat_histories(hists) -> torch.Tensor:
    """Candidate cost histories ``(iters + 1, K_i)`` side by side; shorter ones padded with NaN at the end."""
    rows = max(h.shape[0] for h in hists)
    return torch.cat([torch.nn.functional.pad(h, (0, 0, 0, rows - h.shape[0]), value=float("nan")) for h in hists], 1)


def _split_counts(k: int, mix) -> list[int]:
    w = np.asarray(mix, dtype=np.float64)
    w = w / w.sum()
    raw = w * k
    n = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - n))[: k - n.sum()]:
        n[i] += 1
    return n.tolist()


class GradientMPC:
    """K x N x T gradient MPC with a density-field cost (Algorithm 1, batched over K)."""

    @classmethod
    def for_sim(cls, dynamics: Dynamics, cfg: PlanConfig, sim) -> "GradientMPC":
        """The planner for a simulated scene: workspace, push-length limits and blade size from
        ``sim`` (a :class:`~workbench.sim.config.SimConfig`)."""
        return cls(dynamics, cfg, sim.workspace, sim.max_push_length, sim.min_push_length, sim.pusher_length,
                   sim.pusher_thickness)

    def __init__(self, dynamics: Dynamics, cfg: PlanConfig | None = None, bounds: Bounds = (0.35, 0.65, -0.15, 0.15),
                 max_push_length: float = 0.15, min_push_length: float = 0.005, pusher_length: float = 0.10,
                 pusher_thickness: float = 0.008):
        self.dynamics = dynamics
        self.pusher_length = float(pusher_length)
        self.pusher_thickness = float(pusher_thickness)
        self.cfg = cfg if cfg is not None else PlanConfig()
        self.bounds = tuple(float(b) for b in bounds)
        self.max_push_length = float(max_push_length)
        self.sim_max_push_length = self.max_push_length  # set_push_length_limit never goes beyond it
        self.min_push_length = float(min_push_length)
        c = self.cfg
        self.field = GridDensityField.over(self.bounds, c.query_spacing, c.query_heights, c.query_margin,
                                           min_scale=c.density_min_scale, cutoff_sigmas=c.density_cutoff_sigmas,
                                           cutoff_radius=c.density_cutoff_radius)
        self.fallback = None  # the planner of the fallback round: this one plus a coarse term
        if c.fallback_coarse_scale > 0:
            fb = dataclasses.replace(c, coarse_scale=c.fallback_coarse_scale, fallback_coarse_scale=0.0, retry_rounds=0)
            self.fallback = GradientMPC(dynamics, fb, bounds, max_push_length, min_push_length, pusher_length,
                                        pusher_thickness)
        self.coarse = None
        if c.coarse_scale > 0:
            self.coarse = GridDensityField.over(self.bounds, max(c.query_spacing, c.coarse_scale / 2), c.query_heights,
                                                c.query_margin, min_scale=c.coarse_scale,
                                                cutoff_sigmas=c.coarse_cutoff_sigmas)
        self.leak = None
        self._target_cache: dict[str, tuple[torch.Tensor, object]] = {}  # slot -> (target density, derived)
        if c.leak_weight > 0 or c.hole_weight > 0:
            self.leak = self._leak_grid()
        self._hole_grid = self.leak  # the grid that target_has_hole looks on (built on first use without a leak term)

    # -------------------------------------------------------------- pieces
    def project(self, u: torch.Tensor) -> torch.Tensor:
        return project_pushes(u, self.bounds, self.max_push_length, self.min_push_length)

    def density(self, z: Gaussians) -> torch.Tensor:
        """(num_scenes, M) density of z on the query grid; with a coarse term (``coarse_scale`` > 0)
        and a leak term (``leak_weight`` > 0) their fields' values follow the fine field's, in that
        order (M = M_fine + M_coarse + M_leak)."""
        parts = [f(z) for f in (self.field, self.coarse, self.leak) if f is not None]
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]

    def cost(self, z: Gaussians, d_target: torch.Tensor, mass0: float | None = None) -> torch.Tensor:
        """(num_scenes,) c(Z, Z_target) given the target's density ``d_target`` (M,) from :meth:`density`;
        ``mass0``: see :meth:`leak_mass` (None: the material of ``z`` itself)."""
        return self.cost_of_density(self.density(z), d_target, mass0)

    def leak_mass(self, z0: Gaussians) -> float | None:
        """M(Z_0) of the "mass" leak term: the mean density of a single scene over the leak grid --
        the material a plan starts from, which every candidate's Z_T is charged for unless it lies
        inside the target. None without that term."""
        if self.leak is None or self.cfg.leak_kind != "mass":
            return None
        with torch.no_grad():
            return float(self.leak(z0.detach())[0].mean())

    def cost_of_density(self, d: torch.Tensor, d_target: torch.Tensor, mass0: float | None = None) -> torch.Tensor:
        """mean_P |d - d_target|^2 on the fine grid (weighted 1 + ``outside_weight`` where the target
        has no material, when that is > 0), plus with a coarse term
        ``coarse_weight * (E_fine / E_coarse) * mean_Pc |d_c - d_target_c|^2``, E = mean square of
        the target's density at that scale, so that the sum keeps the fine cost's units; plus with a
        leak term ``leak_weight * E_fine / R * leak_cost(d_l, d_target_l, mass0)``
        (:func:`~workbench.planning.density.leak_cost`), R = the target's mean density on the leak
        grid (its mean square for ``leak_kind = "squared"``)."""
        c = self.cfg
        d_target = d_target.reshape(-1)
        mf = self.field.M
        w = outside_weights(d_target[:mf], c.outside_weight, c.outside_level) if c.outside_weight > 0 else None
        fine = density_cost(d[..., :mf], d_target[:mf], w)
        e_fine = float((d_target[:mf] ** 2).mean())
        cost, at = fine, mf
        if self.coarse is not None:
            tc = d_target[at: at + self.coarse.M]
            ratio = e_fine / max(float((tc ** 2).mean()), 1e-30)
            cost = cost + c.coarse_weight * ratio * density_cost(d[..., at: at + self.coarse.M], tc)
            at += self.coarse.M
        if c.balance_weight > 0:
            cells = self._cells(d_target[:mf])
            if cells is not None:
                slack = c.balance_slack if c.balance_slack >= 0 else None
                cost = cost + c.balance_weight * e_fine * balance_cost(d[..., :mf], *cells, slack)
        if self.leak is not None:
            tl = d_target[at: at + self.leak.M]
            ref = tl ** 2 if c.leak_kind == "squared" else tl
            ratio = e_fine / max(float(ref.mean()), 1e-30)
            cap = self._leak_cap(tl) if c.leak_kind == "capped" else None
            if c.leak_weight > 0:
                cost = cost + c.leak_weight * ratio * leak_cost(d[..., at: at + self.leak.M], tl, c.leak_level,
                                                                c.leak_kind, mass0, cap)
            if c.hole_weight > 0:  # material in the target's holes beyond the target's own fringe there,
                # in the units of the mass leak form (zero for the target itself)
                hole = self._holes(tl)
                if bool(hole.any()):
                    r_mass = e_fine / max(float(tl.mean()), 1e-30)
                    extra = (d[..., at: at + self.leak.M] - tl).clamp_min(0.0) * hole.to(d.dtype)
                    cost = cost + c.hole_weight * r_mass * extra.mean(-1)
        return cost

    def _per_target(self, slot: str, t: torch.Tensor, make):
        """``make(t)`` for the target density ``t``, kept in ``slot`` for the last target seen (it is
        the same through a plan and an episode)."""
        t = t.detach()
        key = self._target_cache.get(slot)
        if key is None or key[0].shape != t.shape or not torch.equal(key[0], t):
            key = self._target_cache[slot] = (t.clone(), make(t))
        return key[1]

    def _holes(self, d_target_leak: torch.Tensor) -> torch.Tensor:
        """(M_leak,) bool: the target's holes on the leak grid (:func:`~workbench.planning.density.target_holes`);
        ``d_target_leak`` is the target's density on ``self._hole_grid`` (the leak field, where the cost has one)."""
        c = self.cfg
        return self._per_target("holes", d_target_leak,
                                lambda t: target_holes(t, self._hole_grid, c.leak_level, c.hole_seal))

    def _leak_grid(self) -> GridDensityField:
        c = self.cfg
        return GridDensityField.over(self.bounds, c.leak_spacing, c.query_heights, c.query_margin,
                                     min_scale=c.leak_scale, cutoff_sigmas=c.leak_cutoff_sigmas)

    def set_push_length_limit(self, max_push_length: float) -> None:
        """Plan pushes at most ``max_push_length`` long from now on (``plan.hole_max_push_length`` on a ring),
        within [``min_push_length``, the simulator's limit given at construction]; the fallback round's too."""
        self.max_push_length = min(max(float(max_push_length), self.min_push_length), self.sim_max_push_length)
        if self.fallback is not None:
            self.fallback.set_push_length_limit(max_push_length)

    def target_has_hole(self, z_target: Gaussians) -> bool:
        """Whether the target has a hole on the leak grid (a grid of the leak field's settings is built
        for this when the cost has no leak field: it must not join the cost's fields)."""
        if self._hole_grid is None:
            self._hole_grid = self._leak_grid()
        with torch.no_grad():
            return bool(self._holes(self._hole_grid(z_target.detach())[0]).any())

    def _cells(self, d_target_fine: torch.Tensor):
        """The balance term's cells of the target (:func:`~workbench.planning.density.target_cells`)."""
        c = self.cfg
        return self._per_target("cells", d_target_fine, lambda t: target_cells(
            self.field.points64, t, c.query_spacing, c.balance_level, c.balance_min_share))

    def _leak_cap(self, d_target_leak: torch.Tensor) -> torch.Tensor:
        """The capped leak term's cap: the target's leak-field density smoothed over a
        ``leak_cap_width`` box."""
        return self._per_target("leak_cap", d_target_leak,
                                lambda t: grid_box_mean(t, self.leak, self.cfg.leak_cap_width))

    def landing(self, z: Gaussians, u: torch.Tensor) -> torch.Tensor:
        """(num_scenes,) soft count of Gaussians under the blade where push u (num_scenes, 4) puts it
        down, saturated at 1 for ``cfg.landing_count`` Gaussians; differentiable in u.

        The blade is put down at the push start, perpendicular to the push: a ``pusher_length`` x
        ``pusher_thickness`` rectangle, grown by ``cfg.landing_margin``. Membership is a product of
        sigmoids of softness 1 mm of the along / across coordinates, weighted by opacity.
        """
        cnt = self._blade_box_count(z, u, swept=False, margin=self.cfg.landing_margin, tau=0.001)
        return (cnt / self.cfg.landing_count).clamp(max=1.0)

    def _blade_box_count(self, z: Gaussians, u: torch.Tensor, swept: bool, margin: float, tau: float
                         ) -> torch.Tensor:
        """(num_scenes,) opacity-weighted soft count of the Gaussian centres in a rectangle of push u's
        frame, grown by ``margin``: the blade's footprint at the start (``swept=False``) or the whole
        rectangle the blade sweeps from its back face at the start to its front face at the end
        (``swept=True``); sigmoids of softness ``tau`` (m) of the along / across coordinates."""
        S = z.num_scenes if z.batch is not None else 1
        b = z.batch_vector()
        u = u.reshape(S, 4).to(z.dtype)
        a, w, L = push_frame(z.means.detach()[:, :2], u[b])
        ha = 0.5 * self.pusher_thickness + margin
        if swept:  # measured from the middle of the swept rectangle
            a = a - 0.5 * L
            ha = ha + 0.5 * L
        hw = 0.5 * self.pusher_length + margin
        m = (torch.sigmoid((ha - a.abs()) / tau) * torch.sigmoid((hw - w.abs()) / tau)) * z.opacities.detach()
        return torch.zeros(S, dtype=m.dtype, device=m.device).index_add_(0, b, m)

    def score(self, z0: Gaussians, u: torch.Tensor, d_target: torch.Tensor, cost_now: float,
              edges0=None, mass0: float | None = None) -> torch.Tensor:
        """(K,) planning objective of K sequences u (K, T, 4) from z0 repeated K times: c(Z_T, Z_target)
        plus ``landing_weight * cost_now * landing`` summed over the steps (each against that step's state).
        ``edges0``: the dynamics' prebuilt graph of z0 (see :meth:`_first_step_edges`); ``mass0``: see
        :meth:`leak_mass` (None: computed from z0)."""
        c = self.cfg
        if mass0 is None and self.leak is not None and c.leak_kind == "mass":
            mass0 = self.leak_mass(z0.scene(0) if z0.batch is not None else z0)
        z = z0
        pen = 0.0
        lpen = 0.0
        apen = 0.0
        for t in range(u.shape[1]):
            if c.landing_weight > 0:
                pen = pen + self.landing(z, u[:, t])
            gate = self.contact(z, u[:, t]) if c.contact_gate else None
            if gate is not None and c.contact_weight > 0:
                apen = apen + (1.0 - gate)
            if c.length_penalty > 0:
                lpen = lpen + self.length_excess(u[:, t])
            z = self.step(z, u[:, t], edges=edges0 if t == 0 else None, gate=gate)
        cost = self.cost(z, d_target, mass0)
        if c.landing_weight > 0:
            cost = cost + c.landing_weight * max(cost_now, 1e-12) * pen
        if c.length_penalty > 0:
            cost = cost + c.length_penalty * max(cost_now, 1e-12) * lpen
        if c.contact_gate and c.contact_weight > 0:
            cost = cost + c.contact_weight * max(cost_now, 1e-12) * apen
        return cost

    def length_excess(self, u: torch.Tensor) -> torch.Tensor:
        """(K,) how far pushes u (K, 4) exceed ``cfg.length_free``, as a fraction of the way from it to
        the maximum push length: 0 up to length_free, 1 at the maximum; differentiable in u."""
        free = min(self.cfg.length_free, self.max_push_length)
        span = max(self.max_push_length - free, 1e-6)
        d = u[..., 2:] - u[..., :2]
        L = torch.sqrt((d * d).sum(-1) + 1e-12)
        return (L - free).clamp_min(0.0) / span

    def rollout(self, z: Gaussians, u: torch.Tensor) -> list[Gaussians]:
        """[Z_0, ..., Z_T] for batched Z_0 (num_scenes = K) and u (K, T, 4): T batched calls of f."""
        out = [z]
        for t in range(u.shape[1]):
            z = self.step(z, u[:, t])
            out.append(z)
        return out

    def step(self, z: Gaussians, u: torch.Tensor, edges=None, gate: torch.Tensor | None = None) -> Gaussians:
        """One predicted push: f(z, u) for batched z and u (num_scenes, 4); with ``cfg.contact_gate``
        each scene's predicted change is scaled by :meth:`contact` (0: the blade touches nothing,
        so nothing moves; ``gate``: that value when the caller has it already)."""
        nxt = self.dynamics(z, u) if edges is None else self.dynamics(z, u, edges=edges)
        if not self.cfg.contact_gate:
            return nxt
        g = (self.contact(z, u) if gate is None else gate)[z.batch_vector()][:, None]
        q0, q1 = z.quats, nxt.quats
        q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)  # the same hemisphere as q0
        q = q0 + g * (q1 - q0)
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return nxt.replace(means=z.means + g * (nxt.means - z.means), quats=q)

    def contact(self, z: Gaussians, u: torch.Tensor) -> torch.Tensor:
        """(num_scenes,) how much push u (num_scenes, 4) touches z: the opacity-weighted soft count of
        Gaussian centres in the rectangle the blade sweeps (``pusher_length`` across, from the blade's
        back face at the start to its front face at the end), grown by ``cfg.contact_margin``, over
        ``cfg.contact_count``, saturated at 1; differentiable in u (sigmoids of softness 0.4 mm: a
        Gaussian 1.5 mm beyond the grown rectangle still counts 2 %)."""
        cnt = self._blade_box_count(z, u, swept=True, margin=self.cfg.contact_margin, tau=0.0004)
        return (cnt / self.cfg.contact_count).clamp(max=1.0)

    # -------------------------------------------------------------- initial samples
    @torch.no_grad()
    def sample_initial(self, z0: Gaussians, z_target: Gaussians, generator: torch.Generator | None = None
                       ) -> tuple[torch.Tensor, list[str]]:
        """K initial sequences (K, T, 4) "as a person would push", and the heuristic of each.

        Step 0 is drawn from z0; step t > 0 from each candidate's own state predicted (one
        batched call of f per step) under its steps < t.
        """
        c = self.cfg
        K, T = c.num_samples, c.horizon
        nudge, chord = c.init_nudge, c.init_chord
        holes = self._hole_parts(z_target) if chord > 0 else None  # its parts also say whether there is a hole
        if (nudge > 0 and c.init_nudge_where == "holes") or chord > 0:
            if not (len(holes["centre"]) > 0 if holes is not None else self.target_has_hole(z_target)):
                nudge, chord = (0.0 if c.init_nudge_where == "holes" else nudge), 0.0
        counts = _split_counts(K, (*c.init_mix, c.init_rebalance, nudge, chord))
        kinds = torch.cat([torch.full((n,), i, dtype=torch.long) for i, n in enumerate(counts)]).to(z0.device)
        u = z0.means.new_zeros(K, T, 4)
        z = z0.repeat(K)
        d_t = self.field(z_target)[0] if counts[3] else None
        holes = holes if counts[5] else None
        for t in range(T):
            means, opac, valid = _padded(z)
            d_now = None
            if d_t is not None:  # the scenes' densities (all equal to z0's at t = 0)
                d_now = self.field(z0).expand(K, -1) if t == 0 else self.field(z)
            u[:, t] = self.project(self._sample_step(means, opac, valid, z_target, kinds, generator, d_now, d_t,
                                                     holes))
            if t + 1 < T:
                z = self.step(z, u[:, t]).detach()
        return u, [INIT_KINDS[int(k)] for k in kinds]

    def _sample_step(self, means, opac, valid, z_target: Gaussians, kinds, gen, d_now=None, d_t=None, holes=None
                     ) -> torch.Tensor:
        """One push per scene (K, 4) from padded scene tensors (K, N, 3)/(K, N); ``d_now`` (K, M) and
        ``d_t`` (M,) are the fine field of the scenes and of the target (for the rebalance kind), ``holes``
        the target's holes (:meth:`_hole_parts`, for the chord kind)."""
        c = self.cfg
        K = means.shape[0]
        dev, dt = means.device, means.dtype
        x0, x1, y0, y1 = self.bounds
        rnd = lambda *s: torch.rand(*s, generator=gen, device=dev, dtype=dt)  # noqa: E731
        nrm = lambda *s: torch.randn(*s, generator=gen, device=dev, dtype=dt)  # noqa: E731
        centre = means.new_tensor([(x0 + x1) / 2, (y0 + y1) / 2])
        if means.shape[1] == 0:  # nothing to push: a placeholder "Gaussian" at the workspace centre
            means = torch.cat([centre, centre.new_tensor([0.005])]).expand(K, 1, 3)
            opac, valid = means.new_ones(K, 1), torch.ones(K, 1, dtype=torch.bool, device=dev)
        lmax, lmin = self.max_push_length, max(self.min_push_length, 1e-3)

        mat = valid & (opac >= 0.05)
        mat = torch.where(mat.any(1, keepdim=True), mat, valid)
        has = mat.any(1)  # (K,)
        xy = means[..., :2]
        wm = mat.to(dt)
        cnt = wm.sum(1).clamp_min(1.0)
        cen = (xy * wm[..., None]).sum(1) / cnt[:, None]  # (K, 2)
        cen = torch.where(has[:, None], cen, centre.expand(K, 2))
        rms = (((xy - cen[:, None]) ** 2).sum(-1) * wm).sum(1).div(cnt).sqrt()
        radius = (1.41 * rms).clamp(0.01, 0.1)

        def pick(w: torch.Tensor) -> torch.Tensor:
            """Row-wise index drawn with weights w (K, N); uniform over material where w is all 0."""
            w = torch.where(w.sum(1, keepdim=True) > 0, w, wm + (~has[:, None]).to(dt))
            return torch.multinomial(w, 1, generator=gen).squeeze(1)

        rows = torch.arange(K, device=dev)
        th = 2 * math.pi * rnd(K)
        rand_dir = torch.stack([torch.cos(th), torch.sin(th)], 1)
        app = c.approach_distance

        # through a random Gaussian, random direction
        p = xy[rows, pick(wm)]
        L1 = lmin + (lmax - lmin) * (0.2 + 0.8 * rnd(K))
        u_g = torch.cat([p - app * rand_dir, p - app * rand_dir + L1[:, None] * rand_dir], 1)

        # through the centroid, towards the target's centroid half of the time
        tgt = z_target.means.detach()[:, :2].to(dt)
        to_t = (tgt.mean(0) if len(tgt) else centre) - cen
        to_t = to_t / to_t.norm(dim=1, keepdim=True).clamp_min(1e-9)
        toward = (rnd(K) < 0.5) if len(tgt) else torch.zeros(K, dtype=torch.bool, device=dev)
        dc = torch.where(toward[:, None], to_t, rand_dir)
        back = radius + app
        L2 = back + radius * (0.5 + rnd(K)) + 0.01
        u_c = torch.cat([cen - back[:, None] * dc, cen - back[:, None] * dc + L2[:, None] * dc], 1)

        # stray material (far from the target) -> nearest unfilled part of the target
        if len(tgt):
            tol = 0.01
            d_mt = torch.cdist(xy.reshape(-1, 2), tgt).min(1).values.reshape(K, -1)  # (K, N)
            excess = (d_mt - tol).clamp_min(0) * wm
            a_i = pick(excess)
            a = xy[rows, a_i]
            d_tm = torch.cdist(tgt[None].expand(K, -1, -1), xy)  # (K, Nt, N)
            d_tm = torch.where(mat[:, None, :], d_tm, torch.full_like(d_tm, float("inf"))).min(2).values
            deficit = (d_tm - tol).clamp_min(0)
            deficit = torch.where(torch.isfinite(deficit), deficit, torch.ones_like(deficit))
            near = torch.exp(-(torch.cdist(a[:, None], tgt[None].expand(K, -1, -1))[:, 0]) / 0.05)
            wb = deficit * near
            wb = torch.where(wb.sum(1, keepdim=True) > 0, wb, near + 1e-12)
            bpt = tgt[torch.multinomial(wb, 1, generator=gen).squeeze(1)]
            dv = bpt - a
            dist = dv.norm(dim=1, keepdim=True)
            dtr = torch.where(dist > 1e-6, dv / dist.clamp_min(1e-9), rand_dir)
            u_t = torch.cat([a - app * dtr, bpt + 0.0 * dtr], 1)
        else:
            u_t = u_g

        # rebalance: from the largest surplus of density over the target's to the largest deficit
        u_r = u_c
        if d_now is not None and len(tgt) and bool((kinds == 3).any()):
            gi = self.field.nearest_index(means)  # (K, N)
            ok = gi >= 0
            gi = gi.clamp_min(0)
            diff = d_now.gather(1, gi) - d_t[gi]  # (K, N): current minus target at every Gaussian
            surplus = torch.where(ok & mat, diff.clamp_min(0), torch.zeros_like(diff))
            a = xy[rows, pick(surplus)]
            ti = self.field.nearest_index(z_target.means.detach().to(dt))  # (Nt,)
            tok = ti >= 0
            ti = ti.clamp_min(0)
            short = (d_t[ti][None] - d_now[:, ti]).clamp_min(0) * tok.to(dt)  # (K, Nt)
            short = torch.where(short.sum(1, keepdim=True) > 0, short, torch.ones_like(short))
            b = tgt[torch.multinomial(short, 1, generator=gen).squeeze(1)]
            dv = b - a
            dist = dv.norm(dim=1, keepdim=True)
            dr = torch.where(dist > 1e-6, dv / dist.clamp_min(1e-9), rand_dir)
            u_r = torch.cat([a - app * dr, b], 1)

        # nudge: a short push that carries a stray Gaussian onto the nearest target Gaussian
        u_n = u_c
        if len(tgt) and bool(((kinds == 4) | (kinds == 5)).any()):
            d_all = torch.cdist(xy, tgt[None].expand(K, -1, -1))  # (K, N, Nt)
            d_near, j_near = d_all.min(2)
            a_i = pick((d_near - 0.005).clamp_min(0) * wm)
            a = xy[rows, a_i]
            b = tgt[j_near[rows, a_i]]
            dv = b - a
            dist = dv.norm(dim=1, keepdim=True)
            dn = torch.where(dist > 1e-6, dv / dist.clamp_min(1e-9), rand_dir)
            u_n = self._nudge(a, dn, dist[:, 0], rnd(K), rnd(K), lmin)
            if c.nudge_tries > 1:  # more draws of each nudge; keep the one whose blade lands on the least
                R = c.nudge_tries - 1
                turn = math.radians(c.nudge_max_turn_deg) * (2 * rnd(R, K) - 1)
                cs, sn = torch.cos(turn), torch.sin(turn)
                dr = torch.stack([cs * dn[:, 0] - sn * dn[:, 1], sn * dn[:, 0] + cs * dn[:, 1]], -1)  # (R, K, 2)
                tries = torch.stack([u_n] + [self._nudge(a, dr[r], dist[:, 0], rnd(K), rnd(K), lmin)
                                             for r in range(R)])  # (1 + R, K, 4)
                w_mat = opac * wm  # material's opacity; padding and faint Gaussians weigh 0
                under = torch.stack([self._under_blade(means, w_mat, tr) for tr in tries])
                best = torch.argmin(under, 0)  # the first of equal counts: the unturned draw where it is clear
                u_n = tries[best, rows]

        # chord: a Gaussian in a hole carried out sideways, the blade along the line through the hole's centre
        u_h = u_n
        if holes is not None and bool((kinds == 5).any()):
            u_h = self._chord(means, wm, holes, u_n, rnd(K), rnd(K), rnd(K), pick, lmin)

        u = torch.where((kinds == 0)[:, None], u_t, torch.where((kinds == 1)[:, None], u_g,
                        torch.where((kinds == 2)[:, None], u_c, torch.where((kinds == 3)[:, None], u_r,
                                    torch.where((kinds == 4)[:, None], u_n, u_h)))))
        if c.init_jitter > 0:
            u = u + c.init_jitter * nrm(K, 4)
        return u

    def _nudge(self, a: torch.Tensor, dn: torch.Tensor, dist: torch.Tensor, r_back: torch.Tensor,
               r_off: torch.Tensor, lmin: float) -> torch.Tensor:
        """(K, 4) nudge pushes carrying the Gaussians at ``a`` (K, 2) by ``dist`` (K,) plus
        ``cfg.nudge_overshoot`` along the unit directions ``dn`` (K, 2): the blade put down 1.2-2 cm
        behind (``r_back`` in [0, 1)) at an offset of up to 30 % of its length along itself (``r_off``
        in [0, 1))."""
        side = torch.stack([-dn[:, 1], dn[:, 0]], 1)
        back = 0.012 + 0.008 * r_back
        off = (2 * r_off - 1) * 0.3 * self.pusher_length
        s = a - back[:, None] * dn + off[:, None] * side
        # the blade's face and half a cube lie ~9 mm ahead of its centre line
        L = (back + dist - 0.009 + self.cfg.nudge_overshoot).clamp_min(lmin)
        return torch.cat([s, s + L[:, None] * dn], 1)

    def _hole_parts(self, z_target: Gaussians) -> dict:
        """The target's holes on the leak grid, one entry per 8-connected part: ``label`` (M_leak,) long, the
        part of each grid point's column (-1 outside every hole), ``centre`` (H, 2) the centroid of each part's columns and ``reach`` (H,)
        how far from that centre a Gaussian is carried to leave the hole: the nearest target Gaussian
        (opacity >= 0.05) plus 3 mm. Kept for the last target seen."""
        if self._hole_grid is None:
            self._hole_grid = self._leak_grid()
        g = self._hole_grid
        with torch.no_grad():
            d = self._hole_grid(z_target.detach())[0]

        def make(t: torch.Tensor) -> dict:
            hole = self._holes(t).reshape(g.nx, g.ny, g.nz)[..., 0].cpu()
            label = torch.full(hole.shape, -1, dtype=torch.long)
            X, Y = torch.meshgrid(g.xs, g.ys, indexing="ij")
            tm = z_target.means.detach()[:, :2].to(torch.float64).cpu()
            tm = tm[(z_target.opacities.detach().reshape(-1).cpu() >= 0.05)] if len(tm) else tm
            centres, reach = [], []
            while bool((hole & (label < 0)).any()):
                seed = torch.nonzero(hole & (label < 0))[0]
                part = torch.zeros_like(hole)
                part[seed[0], seed[1]] = True
                part = flood_fill(part, hole)
                label[part] = len(centres)
                c = torch.stack([X[part].mean(), Y[part].mean()])
                centres.append(c)
                reach.append((tm - c).norm(dim=1).min() + 0.003 if len(tm) else torch.tensor(0.0, dtype=torch.float64))
            return {"label": label[..., None].expand(g.nx, g.ny, g.nz).reshape(-1), "centre": torch.stack(centres) if centres else torch.zeros(0, 2, dtype=torch.float64),
                    "reach": torch.stack(reach) if reach else torch.zeros(0, dtype=torch.float64)}

        return self._per_target("hole_parts", d, make)

    def _chord(self, means: torch.Tensor, wm: torch.Tensor, holes: dict, fallback: torch.Tensor,
               r_sign: torch.Tensor, r_off: torch.Tensor, r_back: torch.Tensor, pick, lmin: float) -> torch.Tensor:
        """(K, 4) chord pushes (``cfg.init_chord``): in each padded scene (``means`` (K, N, 3)) a Gaussian of the
        material ``wm`` (K, N) whose column lies in a hole of the target (``holes``: :meth:`_hole_parts`) is
        picked; with e_r the unit vector from the hole's centre to it at distance rho, the blade is laid along e_r -- its centre between the hole's
        centre and the point that leaves the Gaussian 5 mm from the blade's outer end (``r_off``) -- put down
        1.2-2 cm behind the Gaussian across e_r (``r_back``; either side, ``r_sign``) and moved across e_r until
        the Gaussian is ``reach`` from the centre (plus ``nudge_overshoot``). Scenes with nothing in a hole keep
        ``fallback`` (K, 4)."""
        xy, dev, dt = means[..., :2], means.device, means.dtype
        # off the grid clamps to an edge column, never part of a hole (holes do not reach the edge)
        gi = self._hole_grid.nearest_index(means).cpu()
        lab = torch.where(gi >= 0, holes["label"][gi.clamp_min(0)], torch.full_like(gi, -1)).to(dev)  # (K, N)
        w = wm * (lab >= 0).to(dt)
        any_in = w.sum(1) > 0
        if not bool(any_in.any()):
            return fallback
        rows = torch.arange(len(xy), device=dev)
        i = pick(w)
        p = xy[rows, i]
        part = lab[rows, i].clamp_min(0)
        c = holes["centre"].to(dev, dt)[part]
        reach = holes["reach"].to(dev, dt)[part]
        v = p - c
        rho = v.norm(dim=1)
        e_r = torch.where((rho > 1e-6)[:, None], v / rho.clamp_min(1e-9)[:, None], torch.ones_like(v) * math.sqrt(0.5))
        sign = torch.where(r_sign < 0.5, -1.0, 1.0).to(dt)
        e_t = sign[:, None] * torch.stack([-e_r[:, 1], e_r[:, 0]], 1)
        lo = rho - 0.5 * self.pusher_length + 0.005  # the blade's centre that leaves the Gaussian 5 mm from its end
        rho_c = torch.where(lo < 0, lo * r_off, lo)
        back = 0.012 + 0.008 * r_back
        s = c + rho_c[:, None] * e_r - back[:, None] * e_t
        t_exit = (reach ** 2 - rho ** 2).clamp_min(0.0).sqrt()
        L = (back - 0.009 + t_exit + self.cfg.nudge_overshoot).clamp_min(lmin)
        u = torch.cat([s, s + L[:, None] * e_t], 1)
        return torch.where(any_in[:, None], u, fallback)

    def _under_blade(self, means: torch.Tensor, weight: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(K,) weighted count of the padded scenes' Gaussian centres (K, N, 3) under the blade put down
        at the start of push u (K, 4), grown by ``cfg.landing_margin`` (the landing penalty's rectangle,
        hard-edged); padding has weight 0."""
        along, across, _ = push_frame(means[..., :2], u[:, None])
        along, across = along.abs(), across.abs()
        m = self.cfg.landing_margin
        inside = (along <= 0.5 * self.pusher_thickness + m) & (across <= 0.5 * self.pusher_length + m)
        return (inside.to(weight.dtype) * weight).sum(1)

    # -------------------------------------------------------------- Algorithm 1
    def plan(self, z0: Gaussians, z_target: Gaussians, generator: torch.Generator | None = None,
             warm_start: torch.Tensor | None = None) -> PlanResult:
        """Optimise K sequences for N steps and return the best. ``warm_start`` (T', 4), e.g. the
        previous plan shifted by one step, replaces the last sampled candidate.

        With ``retry_rounds`` > 0, a round whose best candidate is predicted no better than not
        pushing (``cost >= cost_now``) is followed by another round of K freshly sampled
        candidates (up to ``retry_rounds`` more); the best over all rounds is returned and the
        result's histories / candidates cover every round (K * rounds columns).

        With ``fallback_coarse_scale`` > 0, when still no candidate beats not pushing, one more round
        optimises K fresh samples on the cost plus a coarse term at that scale (see ``coarse_scale``)
        and its best is executed: the fine cost is flat for material far from the target, so the
        "least bad" push on it is arbitrary (it can shove a far pile off the table). That round's
        columns of ``cost_history`` are on its own objective; ``cost`` is the chosen push's
        objective on this planner's cost, and ``timings["fallback"]`` is 1."""
        if z0.batch is not None or z_target.batch is not None:
            raise ValueError("plan expects single (unbatched) scenes")
        with torch_threads(self.cfg.threads), frozen_parameters(self.dynamics):
            return self._plan(z0, z_target, generator, warm_start)

    def _first_step_edges(self, zK: Gaussians):
        """The graph, edge features and edge part of the messages of the K copies of Z_0, built once
        per optimisation when the dynamics can take them (``edges`` method, e.g.
        :class:`GaussianDynamics`; the weights are frozen while the planner runs): every first step
        of every iterate starts from the same Z_0. None otherwise."""
        build = getattr(self.dynamics, "edges", None)
        if build is None or getattr(getattr(self.dynamics, "cfg", None), "message_passing_steps", 1) == 0:
            return None
        with torch.no_grad():
            return build(zK, messages=True)

    def num_batches(self, k: int) -> int:
        """How many batches ``k`` candidates are optimised in: ``cfg.candidate_groups``, at most one per candidate."""
        return max(1, min(self.cfg.candidate_groups, k))

    def group_threads(self, groups: int) -> int:
        """Threads that run ``groups`` candidate batches: ``cfg.group_threads``, or (0) one per batch,
        at most :func:`~workbench.threads.cpu_share`."""
        n = self.cfg.group_threads or cpu_share()
        return max(1, min(n, groups))

    def _optimise(self, z0: Gaussians, u0: torch.Tensor, d_target: torch.Tensor, cost_now: float,
                  iters: int | None = None):
        """N projected Adam steps on K sequences u0 (K, T, 4), as ``cfg.candidate_groups`` independent
        batches (side by side on :meth:`group_threads` threads; every candidate's maths is the same,
        and the result does not depend on the threads). Returns the cost history (N + 1, K), each
        candidate's best cost, the iterate it came from, its sequence, and the last iterates.
        ``iters`` overrides ``cfg.num_iters`` (N) for this optimisation."""
        chunks = [ch for ch in torch.tensor_split(u0, self.num_batches(len(u0))) if len(ch)]
        if len(chunks) <= 1:
            return self._optimise_batch(z0, u0, d_target, cost_now, iters)
        n_threads = self.group_threads(len(chunks))
        if n_threads == 1:
            parts = [self._optimise_batch(z0, ch, d_target, cost_now, iters) for ch in chunks]
        else:
            # torch releases the GIL inside its kernels and runs each thread's backward on that thread
            with ThreadPoolExecutor(n_threads, thread_name_prefix="plan") as ex:
                parts = list(ex.map(lambda ch: self._optimise_batch(z0, ch, d_target, cost_now, iters), chunks))
        hist, best_cost, best_iter, best_u, u = zip(*parts)
        return torch.cat(hist, 1), torch.cat(best_cost), torch.cat(best_iter), torch.cat(best_u), torch.cat(u)

    def _optimise_batch(self, z0: Gaussians, u0: torch.Tensor, d_target: torch.Tensor, cost_now: float,
                        iters: int | None = None):
        """:meth:`_optimise` on one batch: N (or ``iters``) projected Adam steps on all of u0 (K', T, 4) together."""
        c = self.cfg
        K, N = u0.shape[0], (c.num_iters if iters is None else iters)
        u = u0.clone().requires_grad_(True)
        opt = torch.optim.Adam([u], lr=c.lr)
        zK = z0.repeat(K)
        edges0 = self._first_step_edges(zK)
        mass0 = self.leak_mass(z0)
        hist = torch.empty(N + 1, K, dtype=z0.dtype)
        best_cost = torch.full((K,), float("inf"), dtype=z0.dtype)
        best_iter = torch.zeros(K, dtype=torch.long)
        best_u = u0.clone()
        for i in range(N + 1):
            with torch.set_grad_enabled(i < N):
                cost = self.score(zK, u, d_target, cost_now, edges0, mass0)
            cd = cost.detach().cpu()
            hist[i] = cd
            score = torch.where(torch.isfinite(cd), cd, torch.full_like(cd, float("inf")))
            better = score < best_cost
            if better.any():
                best_cost = torch.where(better, score, best_cost)
                best_iter[better] = i
                best_u[better.to(u.device)] = u.detach()[better.to(u.device)]
            if i == N:
                break
            opt.zero_grad(set_to_none=True)
            torch.where(torch.isfinite(cost), cost, torch.zeros_like(cost)).sum().backward()
            if u.grad is not None:
                u.grad.nan_to_num_(0.0, 0.0, 0.0)
            if N > 1:  # cosine annealing lr -> lr * lr_decay
                f = c.lr_decay + (1 - c.lr_decay) * 0.5 * (1 + math.cos(math.pi * i / (N - 1)))
                for gr in opt.param_groups:
                    gr["lr"] = c.lr * f
            opt.step()
            with torch.no_grad():
                u.copy_(self.project(u))
        return hist, best_cost, best_iter, best_u, u.detach()

    def _plan(self, z0: Gaussians, z_target: Gaussians, generator: torch.Generator | None,
              warm_start: torch.Tensor | None) -> PlanResult:
        t_start = time.perf_counter()
        c = self.cfg
        T = c.horizon
        z0 = z0.detach()
        z_target = z_target.detach().to(z0.device, z0.dtype)
        with torch.no_grad():
            d_target = self.density(z_target)[0]
            cost_now = float(self.cost(z0, d_target)[0])
        init_s = opt_s = 0.0
        rounds = []  # (u0, kinds, hist, best_cost, best_iter, best_u, u_final) per round
        for r in range(1 + c.retry_rounds):
            t0 = time.perf_counter()
            u0, kinds = self.sample_initial(z0, z_target, generator)
            if warm_start is not None and r == 0:
                ws = warm_start.detach().to(u0.device, u0.dtype).reshape(-1, 4)[:T]
                u0[-1, : len(ws)] = self.project(ws)
                kinds[-1] = "warm"
            u0 = self.project(u0)
            t1 = time.perf_counter()
            iters = c.retry_iters if r > 0 and c.retry_iters > 0 else None
            hist, best_cost, best_iter, best_u, u = self._optimise(z0, u0, d_target, cost_now, iters)
            rounds.append((u0, kinds, hist, best_cost, best_iter, best_u, u))
            init_s, opt_s = init_s + t1 - t0, opt_s + time.perf_counter() - t1
            if float(best_cost.min()) < cost_now:  # a push predicted better than not pushing
                break
        u0s, kind_lists, hists, best_costs, best_iters, best_us, finals = zip(*rounds)
        u0, u, best_u = torch.cat(u0s), torch.cat(finals), torch.cat(best_us)
        kinds = [k for ks in kind_lists for k in ks]
        hist = _cat_histories(hists)  # retry rounds of other step counts (retry_iters): NaN after their last
        best_cost, best_iter = torch.cat(best_costs), torch.cat(best_iters)
        k = int(torch.argmin(best_cost)) if torch.isfinite(best_cost).any() else 0
        actions, cost = best_u[k].detach().clone(), float(best_cost[k])
        best_it = int(best_iter[k])

        rollout = None
        fell_back = self.fallback is not None and not cost < cost_now
        if fell_back:  # no push beats not pushing: one round on the cost with the coarse term, whose best is executed
            fb = self.fallback._plan(z0, z_target, generator, None)
            init_s, opt_s = init_s + fb.timings["init_s"], opt_s + fb.timings["optimise_s"]
            k, best_it = len(kinds) + fb.best_index, fb.best_iter
            u0, u = torch.cat([u0, fb.initial_actions]), torch.cat([u, fb.final_actions])
            hist = _cat_histories([hist, fb.cost_history])
            kinds = kinds + [f"coarse:{x}" for x in fb.init_kinds]
            actions, rollout = fb.actions, fb.rollout  # the same dynamics predicted it already
            with torch.no_grad():  # its objective on this planner's cost, as every other candidate's
                cost = float(self.score(z0.repeat(1), actions[None], d_target, cost_now)[0])

        t_roll = time.perf_counter()
        if rollout is None:
            with torch.no_grad():
                traj = self.rollout(z0.repeat(1), actions[None])
            rollout = [z0] + [s.scene(0).detach() for s in traj[1:]]
        t_end = time.perf_counter()
        return PlanResult(
            actions=actions, cost=cost, cost_now=cost_now, cost_history=hist,
            initial_actions=u0.detach().clone(), final_actions=u.detach().clone(), best_index=k,
            best_iter=best_it, rollout=rollout, init_kinds=kinds, plan_s=t_end - t_start,
            timings={"init_s": init_s, "optimise_s": opt_s, "rollout_s": t_end - t_roll,
                     "rounds": float(len(rounds) + fell_back), "fallback": float(fell_back)},
        )
