"""Recipe sections of the simulator stage: ``[sim]``, ``[cameras]``, ``[task]``, ``[collect]``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from workbench.config import SEED_MAX, spec


@dataclass
class SimConfig:
    """PyBullet tabletop: particles, pusher, physics. Lengths in metres, masses in kg."""

    num_particles: int = spec(50, ge=1, le=1000, help="number of particles in the pile")
    particle_shape: Literal["cube", "sphere", "capsule"] = spec("cube", help="capsule = elongated 'almond'")
    particle_size: float = spec(0.01, gt=0.001, le=0.05, help="cube edge / sphere & capsule diameter")
    particle_aspect: float = spec(2.0, ge=1.0, le=5.0, help="capsule total length / diameter")
    particle_mass: float = spec(0.001, gt=0.0, help="kg per particle")
    particle_friction: float = spec(0.5, ge=0.0, le=2.0)
    particle_color: tuple[float, float, float] = spec((0.9, 0.55, 0.15), ge=0.0, le=1.0, help="RGB in [0,1]")
    color_jitter: float = spec(0.05, ge=0.0, le=0.5, help="per-particle RGB jitter (uniform +-)")
    table_color: tuple[float, float, float] = spec((0.35, 0.38, 0.42), ge=0.0, le=1.0)
    table_friction: float = spec(0.5, ge=0.0, le=2.0)
    table_half_extent: float = spec(0.5, gt=0.0, help="the table is a square slab this far from the workspace centre")
    workspace: tuple[float, float, float, float] = spec(
        (0.35, 0.65, -0.15, 0.15), help="x_min, x_max, y_min, y_max of the push workspace"
    )
    pile_radius: tuple[float, float] = spec((0.025, 0.045), gt=0.0, help="random initial pile radius range")
    pile_margin: float = spec(0.06, ge=0.0, help="initial pile centre stays this far inside the workspace")
    pusher_length: float = spec(0.10, gt=0.0, le=0.3)
    pusher_thickness: float = spec(0.008, gt=0.0)
    pusher_height: float = spec(0.04, gt=0.0)
    pusher_clearance: float = spec(0.001, ge=0.0, help="gap between pusher bottom and table while pushing")
    push_speed: float = spec(0.12, gt=0.0, le=1.0, help="m/s along the push (bounded for controllability)")
    lift_height: float = spec(0.06, gt=0.0, help="pusher appears / leaves this high above the table")
    max_push_length: float = spec(0.15, gt=0.0)
    min_push_length: float = spec(0.005, ge=0.0)
    physics_hz: int = spec(240, ge=60, le=2000)
    solver_iterations: int = spec(50, ge=1)
    settle_max_s: float = spec(1.5, gt=0.0, help="longest settle after a push")
    settle_speed: float = spec(0.005, gt=0.0, help="settled when every particle is slower than this (m/s)")

    def check(self) -> str | None:
        x0, x1, y0, y1 = self.workspace
        if not (x0 < x1 and y0 < y1):
            return f"workspace {self.workspace} must be (x_min < x_max, y_min < y_max)"
        if self.pile_radius[0] > self.pile_radius[1]:
            return "pile_radius must be (min, max)"
        if self.min_push_length > self.max_push_length:
            return "min_push_length must not exceed max_push_length"
        return None


@dataclass
class CameraConfig:
    """A ring of calibrated RGB-D cameras looking down at the workspace centre."""

    num_views: int = spec(4, ge=1, le=8)
    width: int = spec(128, ge=16, le=640)
    height: int = spec(128, ge=16, le=480)
    fov_y_deg: float = spec(40.0, gt=5.0, lt=120.0)
    distance: float = spec(0.5, gt=0.05, help="camera distance to the workspace centre")
    elevation_deg: float = spec(60.0, ge=10.0, le=90.0, help="angle above the table plane")
    azimuth_offset_deg: float = spec(0.0, help="azimuth of camera 0; the others are evenly spaced")
    near: float = spec(0.05, gt=0.0)
    far: float = spec(2.0, gt=0.0)
    rgb_noise_std: float = spec(0.0, ge=0.0, help="Gaussian RGB noise, in 0-255 units")
    depth_noise_std: float = spec(0.0, ge=0.0, help="Gaussian depth noise, metres")

    def check(self) -> str | None:
        return None if self.near < self.far else "near must be < far"


@dataclass
class Shape:
    """One piece of a target region, in table-plane coordinates relative to the region anchor.

    kinds: ``disc`` (radius), ``rect`` (size = (w, h), angle_deg), ``ring`` (inner_radius, radius),
    ``polyline`` (points, width: a band of that width around the segments).
    """

    kind: Literal["disc", "rect", "ring", "polyline"] = "disc"
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = spec(0.04, ge=0.0)
    inner_radius: float = spec(0.0, ge=0.0)
    size: tuple[float, float] = spec((0.05, 0.05), ge=0.0)
    angle_deg: float = 0.0
    points: list[tuple[float, float]] = spec(default_factory=list)
    width: float = spec(0.03, ge=0.0)

    def check(self) -> str | None:
        if self.kind == "ring" and self.inner_radius >= self.radius:
            return "ring needs inner_radius < radius"
        if self.kind == "polyline" and len(self.points) < 2:
            return "polyline needs at least 2 points"
        return None


@dataclass
class Pattern:
    """A named redistribute target: a union of shapes around the workspace centre."""

    name: str = "ring"
    shapes: list[Shape] = spec(default_factory=list)


def _default_patterns() -> list[Pattern]:
    return [
        Pattern("ring", [Shape(kind="ring", radius=0.075, inner_radius=0.045)]),
        Pattern("line", [Shape(kind="rect", size=(0.22, 0.045))]),
        Pattern("corner", [Shape(kind="polyline", points=[(-0.08, 0.05), (0.0, -0.04), (0.08, 0.05)], width=0.045)]),
    ]


@dataclass
class TaskConfig:
    """Task family, target generation and success metrics."""

    name: Literal["collect", "split", "redistribute"] = "split"
    seed: int = spec(0, ge=0, le=SEED_MAX)
    collect_radius: float = spec(0.05, gt=0.0, help="collect: radius of the target disc")
    split_radius: float = spec(0.04, gt=0.0, help="split: radius of each of the two discs")
    split_min_separation: float = spec(0.12, gt=0.0, help="split: min distance between the two disc centres")
    split_min_fraction: float = spec(0.3, ge=0.0, le=0.5, help="split: each region must hold this fraction")
    pattern: str = spec("random", help="redistribute: a pattern name from `patterns`, or 'random'")
    patterns: list[Pattern] = spec(default_factory=_default_patterns)
    target_margin: float = spec(0.01, ge=0.0, help="target regions stay this far inside the workspace")
    start_margin: float = spec(0.08, ge=0.0, help="the initial pile's centre stays this far inside the workspace "
                               "(8 cm: the edge of a 4.5 cm pile is 3.5 cm in, so it can be pushed from every "
                               "side); collection uses sim.pile_margin")
    target_jitter: float = spec(0.03, ge=0.0, help="redistribute: random shift of the pattern anchor")
    success_tolerance: float = spec(1.0, gt=0.0, le=1.0, help="fraction of particles that must be inside")

    def check(self) -> str | None:
        names = [p.name for p in self.patterns]
        if self.pattern != "random" and self.pattern not in names:
            return f"pattern {self.pattern!r} is not one of {names + ['random']}"
        return None


@dataclass
class CollectConfig:
    """Random-push data collection D_RGBD."""

    out: str = spec("data/collect", help="output directory")
    episodes: int = spec(4, ge=1, le=1_000_000)
    steps: int = spec(5, ge=1, help="pushes per episode")
    seed: int = spec(0, ge=0, le=SEED_MAX, help="base seed; episode e uses seed (seed, e)")
    workers: int = spec(1, ge=1, le=64)
    resume: bool = False
    touch_fraction: float = spec(0.9, ge=0.0, le=1.0, help="fraction of pushes aimed through the pile")
    approach_distance: tuple[float, float] = spec((0.02, 0.05), ge=0.0, help="start this far before a particle")
    push_length: tuple[float, float] = spec((0.04, 0.12), gt=0.0, help="sampled push length range")
    landing_fraction: float = spec(0.0, ge=0.0, le=1.0, help="fraction of pushes whose pusher may be put down on "
                                   "material (0 = never, as a person would push; the planner's end-game pushes "
                                   "in a ring's hole need it). 0 draws no extra random numbers")
