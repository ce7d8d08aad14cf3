"""Tasks: initial scenes, target regions, target observations O_target, and metrics.

Given a recipe and a seed, :func:`make_task` builds the initial random pile and the target:
the region(s) and a target arrangement made by placing the *same* particles inside the region(s)
(settled by the simulator) and capturing every camera — the paper's O_target. Region geometry is
in the table plane (x, y); a particle counts as inside when its centre is.

Metrics (:func:`task_metrics`):

* ``fraction_in_target`` — fraction of particle centres inside the union of the regions;
* ``success`` — ``fraction_in_target >= success_tolerance`` (default 1.0 = every particle), and,
  for *split*, every region holds at least ``split_min_fraction`` of the particles;
* ``state_error`` — symmetric Chamfer distance in metres between the final particle centres A and
  the target arrangement B: ``mean_a min_b |a - b| + mean_b min_a |a - b|`` (3D, Euclidean);
* ``state_error_readings`` — the same distance under the other readings of "Chamfer distance" in
  use (the paper names the metric, not its formula): :func:`chamfer_readings`.

Episodes also report ``state_error_gaussians``: the same readings between the Gaussian means of a
cold fit of the last frame and of the target observation's fit (the observed "particles", about 300
per fit), and ``state_error_fit``: those of the planner's own warm-started fit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from workbench.errors import ConfigError
from workbench.sim.cameras import Observation
from workbench.sim.config import Pattern, Shape, SimConfig, TaskConfig
from workbench.sim.scene import Scene

TASKS = ("collect", "split", "redistribute")


@dataclass
class Region:
    """A union of shapes placed at ``anchor`` (absolute table-plane coordinates)."""

    shapes: list[Shape]
    anchor: np.ndarray  # (2,)
    name: str = ""

    def contains(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))[:, :2] - self.anchor
        inside = np.zeros(len(xy), bool)
        for s in self.shapes:
            inside |= shape_contains(s, xy)
        return inside

    def bbox(self) -> tuple[float, float, float, float]:
        los, his = [], []
        for s in self.shapes:
            lo, hi = shape_bbox(s)
            los.append(lo)
            his.append(hi)
        lo = np.min(los, axis=0) + self.anchor
        hi = np.max(his, axis=0) + self.anchor
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])

    def area(self, n: int = 20000) -> float:
        x0, x1, y0, y1 = self.bbox()
        rng = np.random.default_rng(0)
        pts = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], 1)
        return float(self.contains(pts).mean() * (x1 - x0) * (y1 - y0))

    def center(self) -> np.ndarray:
        """A representative point inside the region (the inside sample nearest the bbox centre)."""
        x0, x1, y0, y1 = self.bbox()
        g = np.stack(np.meshgrid(np.linspace(x0, x1, 41), np.linspace(y0, y1, 41)), -1).reshape(-1, 2)
        ins = g[self.contains(g)]
        mid = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        if len(ins) == 0:
            return mid
        return ins[np.argmin(np.linalg.norm(ins - mid, axis=1))]

    def in_hole(self, xy: np.ndarray) -> np.ndarray:
        """Whether each point lies outside the region in the hole of one of its ring shapes (closer
        to the ring's centre than its inner radius), the hole a blade must reach into."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))[:, :2]
        p = xy - self.anchor
        hole = np.zeros(len(p), bool)
        for s in self.shapes:
            if s.kind == "ring":
                hole |= np.linalg.norm(p - np.asarray(s.center), axis=1) < s.inner_radius
        return hole & ~self.contains(xy)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Table-plane distance (m) from each point to the region: 0 inside, else the exact
        distance to the nearest of its shapes (:func:`shape_distance`)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))[:, :2] - self.anchor
        return np.min([shape_distance(s, xy) for s in self.shapes], axis=0)

    def outline(self, n: int = 96) -> list[np.ndarray]:
        """Closed table-plane outlines (list of (k,2) arrays) for drawing."""
        out = []
        for s in self.shapes:
            for line in shape_outline(s, n):
                out.append(line + self.anchor)
        return out

    def to_dict(self) -> dict:
        return {"name": self.name, "anchor": self.anchor.tolist(), "shapes": [dataclasses.asdict(s) for s in self.shapes]}


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def shape_contains(s: Shape, xy: np.ndarray) -> np.ndarray:
    p = xy - np.asarray(s.center)
    if s.kind == "disc":
        return np.linalg.norm(p, axis=1) <= s.radius
    if s.kind == "ring":
        r = np.linalg.norm(p, axis=1)
        return (r <= s.radius) & (r >= s.inner_radius)
    if s.kind == "rect":
        q = p @ _rot(math.radians(s.angle_deg))  # rotate into the rect frame
        return (np.abs(q[:, 0]) <= s.size[0] / 2) & (np.abs(q[:, 1]) <= s.size[1] / 2)
    return _polyline_distance(s.points, p) <= s.width / 2  # polyline band


def _polyline_distance(points, p: np.ndarray) -> np.ndarray:
    """Distance from points p (N, 2) to the polyline through ``points`` (its centre line)."""
    pts = np.asarray(points, dtype=np.float64)
    d = np.full(len(p), np.inf)
    for a, b in zip(pts[:-1], pts[1:]):
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
        d = np.minimum(d, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return d


def shape_distance(s: Shape, xy: np.ndarray) -> np.ndarray:
    """Exact distance (m) from points (N, 2) in the shape's parent frame to the shape; 0 inside."""
    p = xy - np.asarray(s.center)
    if s.kind in ("disc", "ring"):
        r = np.linalg.norm(p, axis=1)
        d = r - s.radius
        if s.kind == "ring":
            d = np.maximum(d, s.inner_radius - r)
        return np.maximum(d, 0.0)
    if s.kind == "rect":
        q = np.abs(p @ _rot(math.radians(s.angle_deg))) - np.asarray(s.size) / 2
        return np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.maximum(_polyline_distance(s.points, p) - s.width / 2, 0.0)


def shape_bbox(s: Shape) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(s.center, dtype=np.float64)
    if s.kind in ("disc", "ring"):
        return c - s.radius, c + s.radius
    if s.kind == "rect":
        h = np.array(s.size) / 2
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h @ _rot(math.radians(s.angle_deg)).T + c
        return corners.min(0), corners.max(0)
    pts = np.asarray(s.points) + c
    return pts.min(0) - s.width / 2, pts.max(0) + s.width / 2


def shape_outline(s: Shape, n: int) -> list[np.ndarray]:
    c = np.asarray(s.center, dtype=np.float64)
    t = np.linspace(0, 2 * math.pi, n)
    circ = np.stack([np.cos(t), np.sin(t)], 1)
    if s.kind == "disc":
        return [c + s.radius * circ]
    if s.kind == "ring":
        return [c + s.radius * circ, c + s.inner_radius * circ]
    if s.kind == "rect":
        h = np.array(s.size) / 2
        sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * h
        return [sq @ _rot(math.radians(s.angle_deg)).T + c]
    pts = np.asarray(s.points, dtype=np.float64) + c
    left, right = [], []
    for i in range(len(pts)):
        a = pts[max(i - 1, 0)]
        b = pts[min(i + 1, len(pts) - 1)]
        d = (b - a) / max(np.linalg.norm(b - a), 1e-12)
        nrm = np.array([-d[1], d[0]]) * s.width / 2
        left.append(pts[i] + nrm)
        right.append(pts[i] - nrm)
    return [np.array(left + right[::-1] + [left[0]])]


# ---------------------------------------------------------------------- task instances


@dataclass
class TaskInstance:
    name: str
    seed: int
    regions: list[Region]
    init_positions: np.ndarray  # (P,3)
    init_quats: np.ndarray  # (P,4)
    target_positions: np.ndarray  # (P,3) settled target arrangement
    target_quats: np.ndarray
    target_obs: Observation

    def contains(self, xy: np.ndarray) -> np.ndarray:
        return np.any([r.contains(xy) for r in self.regions], axis=0)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (m) from each table-plane point to the nearest target region (0 inside)."""
        return np.min([r.distance(xy) for r in self.regions], axis=0)

    def in_hole(self, xy: np.ndarray) -> np.ndarray:
        """Whether each point lies outside every region and in the hole of a ring shape (:meth:`Region.in_hole`)."""
        return np.any([r.in_hole(xy) for r in self.regions], axis=0) & ~self.contains(xy)


def task_regions(cfg: TaskConfig, sim: SimConfig, rng: np.random.Generator, avoid_xy: np.ndarray | None = None
                 ) -> list[Region]:
    """Sample the target region(s) of a task inside the workspace."""
    x0, x1, y0, y1 = sim.workspace
    m = cfg.target_margin
    center = np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def sample_disc_anchor(r: float) -> np.ndarray:
        return np.array([rng.uniform(x0 + r + m, x1 - r - m), rng.uniform(y0 + r + m, y1 - r - m)])

    if cfg.name == "collect":
        r = cfg.collect_radius
        for _ in range(100):
            a = sample_disc_anchor(r)
            # the pile should not already be (mostly) in the target
            if avoid_xy is None or np.linalg.norm(a - avoid_xy) > r + 0.02:
                break
        return [Region([Shape(kind="disc", radius=r)], a, "target")]
    if cfg.name == "split":
        r = cfg.split_radius
        for _ in range(1000):
            a, b = sample_disc_anchor(r), sample_disc_anchor(r)
            if np.linalg.norm(a - b) >= max(cfg.split_min_separation, 2 * r + 0.01):
                break
        else:
            raise ValueError("could not place two split regions; lower split_min_separation")
        return [Region([Shape(kind="disc", radius=r)], a, "target_a"), Region([Shape(kind="disc", radius=r)], b, "target_b")]
    # redistribute
    patterns = {p.name: p for p in cfg.patterns}
    name = cfg.pattern if cfg.pattern != "random" else sorted(patterns)[rng.integers(len(patterns))]
    pat: Pattern = patterns[name]
    for _ in range(100):
        anchor = center + rng.uniform(-cfg.target_jitter, cfg.target_jitter, 2)
        reg = Region(pat.shapes, anchor, name)
        bx0, bx1, by0, by1 = reg.bbox()
        if bx0 >= x0 + m and bx1 <= x1 - m and by0 >= y0 + m and by1 <= y1 - m:
            return [reg]
    return [Region(pat.shapes, center, name)]


def num_target_regions(cfg: TaskConfig) -> int:
    """How many regions :func:`task_regions` makes for ``cfg`` without drawing them: two discs for
    split, one region for collect and for every redistribute pattern."""
    return 2 if cfg.name == "split" else 1


def target_may_have_hole(cfg: TaskConfig) -> bool:
    """Whether :func:`task_regions` can draw a target with a hole for ``cfg`` (a redistribute pattern
    in play with a ring or a polyline shape; collect's and split's discs have none)."""
    if cfg.name != "redistribute":
        return False
    pats = [p for p in cfg.patterns if cfg.pattern in ("random", p.name)]
    return any(s.kind in ("ring", "polyline") for p in pats for s in p.shapes)


MAX_LAYERS = 8  # a target arrangement stacked higher than this is a region too small for its particles


def arrange_in_regions(regions: list[Region], n: int, size: float, rng: np.random.Generator, z0: float
                       ) -> np.ndarray:
    """Non-overlapping particle centres spread over the regions (split evenly by area)."""
    areas = np.array([r.area() for r in regions])
    if not np.all(areas > 0):
        raise ConfigError(f"a target region has no area ({', '.join(r.name for r, a in zip(regions, areas) if a <= 0)})")
    counts = np.floor(n * areas / areas.sum()).astype(int)
    counts[: n - counts.sum()] += 1
    pts: list[np.ndarray] = []
    for reg, k in zip(regions, counts):
        x0, x1, y0, y1 = reg.bbox()
        min_d = size * 1.08
        placed: list[np.ndarray] = []
        layer, tries, room = 0, 0, False  # room: some draw of this layer lay in the region
        inset = size * 0.75
        while len(placed) < k:
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            ok_region = reg.contains(p[None])[0] and all(
                reg.contains((p + o)[None])[0] for o in inset * np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
            )
            room = room or ok_region
            q = np.array([p[0], p[1], z0 + layer * size * 1.05])
            # axis-aligned particles: Chebyshev spacing packs densely without interpenetration
            if ok_region and all(np.abs(q - o).max() >= min_d for o in placed):
                placed.append(q)
                tries = 0
            else:
                tries += 1
                if tries > 500:
                    if layer + 1 > MAX_LAYERS or not room:  # no room for one particle, or a tower
                        name = reg.name or "of the task"
                        raise ConfigError(f"target region {name} cannot hold {k} particles of {size * 1000:g} mm "
                                          f"(placed {len(placed)}): make it larger or use fewer particles")
                    layer, tries, room = layer + 1, 0, False
        pts.extend(placed)
    return np.asarray(pts)


def pile_and_regions(scene: Scene, cfg: TaskConfig, seed: int):
    """The first part of :func:`make_task`: the seed's random stream, the initial pile (placed in
    the scene) and the target region(s). Returns (rng, init_pos, init_quat, regions); the rng is
    left where make_task goes on drawing the target arrangement."""
    rng = np.random.default_rng([seed, 7919])
    x0, x1, y0, y1 = scene.cfg.workspace
    m = min(cfg.start_margin, 0.5 * (x1 - x0), 0.5 * (y1 - y0))
    scene.random_pile(rng, center_xy=np.array([rng.uniform(x0 + m, x1 - m), rng.uniform(y0 + m, y1 - m)]))
    init_pos, init_quat = scene.particle_states()
    regions = task_regions(cfg, scene.cfg, rng, avoid_xy=init_pos[:, :2].mean(0))
    return rng, init_pos, init_quat, regions


def make_task(scene: Scene, cfg: TaskConfig, seed: int) -> TaskInstance:
    """Build the initial pile and the target (regions, arrangement, O_target) for a seed.

    The scene is left in the initial state. Deterministic for a given (recipe, seed).
    """
    sim = scene.cfg
    rng, init_pos, init_quat, regions = pile_and_regions(scene, cfg, seed)
    size = sim.particle_size * (sim.particle_aspect if sim.particle_shape == "capsule" else 1.0)
    identity = np.tile([1.0, 0.0, 0.0, 0.0], (len(init_pos), 1))
    best = None
    for _ in range(5):  # re-draw the arrangement if settling spilled particles out of the regions
        tgt = arrange_in_regions(regions, len(init_pos), size, rng, scene.particle_rest_height)
        scene.set_particle_states(tgt, identity)
        scene.settle(max_seconds=1.0)
        pos, quat = scene.particle_states()
        frac = float(np.any([r.contains(pos[:, :2]) for r in regions], axis=0).mean())
        if best is None or frac > best[0]:
            best = (frac, pos, quat, scene.render())
        if frac >= 1.0:
            break
    _, tgt_pos, tgt_quat, target_obs = best
    scene.set_particle_states(init_pos, init_quat)
    return TaskInstance(cfg.name, seed, regions, init_pos, init_quat, tgt_pos, tgt_quat, target_obs)


def chamfer_np(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance (mean nearest-neighbour distance each way, summed), metres."""
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(d.min(1).mean() + d.min(0).mean())


CHAMFER_READINGS = {  # name -> (unit, what it is); every value in SI units (m, or m^2 for "squared")
    "summed": ("m", "mean nearest-neighbour distance each way, summed (state_error)"),
    "averaged": ("m", "mean nearest-neighbour distance each way, averaged"),
    "one_way": ("m", "mean nearest-neighbour distance from the target to the state"),
    "squared": ("m^2", "mean squared nearest-neighbour distance each way, summed (PyTorch3D's default)"),
    "rms": ("m", "root of the two mean squared nearest-neighbour distances, averaged"),
}


def chamfer_reading_unit(name: str) -> tuple[str, float]:
    """How to print reading ``name`` of :data:`CHAMFER_READINGS`: (unit label, factor from SI)."""
    return ("mm²", 1e6) if CHAMFER_READINGS[name][0] == "m^2" else ("mm", 1e3)


def chamfer_readings(target: np.ndarray, state: np.ndarray) -> dict[str, float]:
    """The Chamfer distance of two point sets under each reading of :data:`CHAMFER_READINGS`
    ("summed" is :func:`chamfer_np`, the workbench's ``state_error``)."""
    if len(target) == 0 or len(state) == 0:
        return {k: float("inf") for k in CHAMFER_READINGS}
    d = np.linalg.norm(np.asarray(target, np.float64)[:, None, :] - np.asarray(state, np.float64)[None, :, :], axis=-1)
    t2s, s2t = d.min(1), d.min(0)
    sq = float((t2s ** 2).mean() + (s2t ** 2).mean())
    return {"summed": float(t2s.mean() + s2t.mean()), "averaged": float(0.5 * (t2s.mean() + s2t.mean())),
            "one_way": float(t2s.mean()), "squared": sq, "rms": math.sqrt(0.5 * sq)}


def oracle_score(positions: np.ndarray, task: TaskInstance, cfg: TaskConfig, physics_issues=()) -> float:
    """How far a *true* state is from success, in metres (0 = every particle inside and, for split,
    every region filled): the mean distance of the particle centres to the target, plus 1 cm times
    the fraction of particles outside it, plus for split 10 cm per unit of each region's shortfall
    below ``split_min_fraction``; plus 1 (m) when the push that led there raised ``physics_issues``,
    so such an outcome ranks after every clean one. The score of the oracle policy, which reads the
    simulator's state; the planner never sees it."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    score = 1.0 if physics_issues else 0.0
    if len(xy) == 0:
        return score
    dist = task.distance(xy)
    score += float(dist.mean()) + 0.01 * float((dist > 0).mean())
    if cfg.name == "split":
        score += 0.1 * sum(max(0.0, cfg.split_min_fraction - float(r.contains(xy).mean())) for r in task.regions)
    return score


def task_metrics(positions: np.ndarray, task: TaskInstance, cfg: TaskConfig) -> dict:
    per_region = [r.contains(positions[:, :2]) for r in task.regions]
    inside = np.any(per_region, axis=0)
    frac = float(inside.mean()) if len(inside) else 0.0
    region_fracs = [float(m.mean()) for m in per_region]
    success = frac >= cfg.success_tolerance - 1e-9
    if cfg.name == "split":
        success = success and all(f >= cfg.split_min_fraction for f in region_fracs)
    readings = chamfer_readings(task.target_positions, positions)
    return {
        "success": bool(success),
        "fraction_in_target": frac,
        "region_fractions": region_fracs,
        "state_error": readings["summed"],  # = chamfer_np(positions, target), from the one distance matrix
        "state_error_readings": readings,
    }
