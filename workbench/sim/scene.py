"""The PyBullet tabletop: a table, a pile of small rigid particles and a planar pusher.

A :class:`Scene` owns one headless (DIRECT) physics client. Pushes ``u = (x0, y0, x1, y1)`` are
metres in the world table frame: the pusher appears above the start with its 10 cm long side
perpendicular to the motion, descends to just above the table, sweeps straight to the end at
``push_speed``, lifts away and is parked out of view, then the scene settles. The pusher is a
dynamic box driven by a fixed constraint (so contacts see its real velocity), held against gravity.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from workbench.sim.quiet import quiet_c_output  # noqa: I001 - imports pybullet silently first
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from workbench.errors import PushError
from workbench.geometry import PinholeCamera, xyzw_to_wxyz, wxyz_to_xyzw
from workbench.sim.cameras import (
    Observation,
    gl_projection_matrix,
    gl_view_matrix,
    linearize_depth,
    make_rig,
    workspace_center,
)
from workbench.sim.config import CameraConfig, SimConfig

TABLE_THICKNESS = 0.02
PARK_POSITION = (0.0, 0.0, -1.0)  # under the table, hidden from every camera


@dataclass
class PushResult:
    """What happened during one push."""

    push: np.ndarray  # (4,)
    sim_seconds: float
    wall_seconds: float
    pusher_path: np.ndarray  # (S, 3) pusher centre samples (every ~25 ms of sim time)
    pusher_yaw: float
    issues: list[str] = field(default_factory=list)

    @property
    def physics_ok(self) -> bool:
        return not self.issues


class Scene:
    """A tabletop scene with particles, a pusher and a camera rig."""

    def __init__(self, sim: SimConfig, cameras: CameraConfig):
        self.cfg = sim
        self.cam_cfg = cameras
        self.cameras: list[PinholeCamera] = make_rig(cameras, sim)
        with quiet_c_output():
            self.client = BulletClient(connection_mode=pb.DIRECT)
        c = self.client
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(1.0 / sim.physics_hz)
        c.setPhysicsEngineParameter(numSolverIterations=sim.solver_iterations, deterministicOverlappingPairs=1)
        center = workspace_center(sim)
        self.center = center
        half = sim.table_half_extent
        table_col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=[half, half, TABLE_THICKNESS / 2])
        table_vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=[half, half, TABLE_THICKNESS / 2],
                                        rgbaColor=[*sim.table_color, 1.0])
        self.table = c.createMultiBody(0, table_col, table_vis, [center[0], center[1], -TABLE_THICKNESS / 2])
        c.changeDynamics(self.table, -1, lateralFriction=sim.table_friction)
        self._make_pusher()
        self.particles: list[int] = []
        self._particle_index: dict[int, int] = {}
        self._views = [gl_view_matrix(cam) for cam in self.cameras]
        self._projs = [gl_projection_matrix(cam, cameras.near, cameras.far) for cam in self.cameras]
        self.sim_time = 0.0

    # ------------------------------------------------------------------ construction
    def _make_pusher(self) -> None:
        c, s = self.client, self.cfg
        he = [s.pusher_thickness / 2, s.pusher_length / 2, s.pusher_height / 2]
        col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=he)
        vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=he, rgbaColor=[0.2, 0.2, 0.25, 1.0])
        self.pusher = c.createMultiBody(1.0, col, vis, PARK_POSITION)
        c.changeDynamics(self.pusher, -1, lateralFriction=0.5)
        self.pusher_cid = c.createConstraint(self.pusher, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                             PARK_POSITION)
        self._pusher_max_force = 200.0

    def _particle_shapes(self):
        c, s = self.client, self.cfg
        if s.particle_shape == "cube":
            h = s.particle_size / 2
            col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=[h, h, h])
            return col, dict(shapeType=pb.GEOM_BOX, halfExtents=[h, h, h])
        if s.particle_shape == "sphere":
            col = c.createCollisionShape(pb.GEOM_SPHERE, radius=s.particle_size / 2)
            return col, dict(shapeType=pb.GEOM_SPHERE, radius=s.particle_size / 2)
        # capsule: an elongated "almond"; h is the cylinder part. Its collision shape is a row of
        # overlapping spheres along the axis (ridges < 0.2 mm deep at 1 cm): PyBullet's own
        # GEOM_CAPSULE against the box pusher launched capsules through the table on the first
        # push (every seed), while sphere contacts are as stable as the cubes'.
        r = s.particle_size / 2
        h = max(s.particle_size * s.particle_aspect - s.particle_size, 1e-4)
        n = max(2, int(math.ceil(h / (0.5 * r))) + 1)
        offsets = [[0.0, 0.0, float(z)] for z in np.linspace(-h / 2, h / 2, n)]
        col = c.createCollisionShapeArray([pb.GEOM_SPHERE] * n, radii=[r] * n, collisionFramePositions=offsets)
        return col, dict(shapeType=pb.GEOM_CAPSULE, radius=r, length=h)

    @property
    def particle_rest_height(self) -> float:
        """Height of a particle centre resting on the table."""
        return self.cfg.particle_size / 2

    def spawn_particles(self, positions: np.ndarray, quats_wxyz: np.ndarray, colors: np.ndarray) -> None:
        """Create (or re-create) the particles at the given poses."""
        c = self.client
        for b in self.particles:
            c.removeBody(b)
        self.particles, self._particle_index = [], {}
        col, visargs = self._particle_shapes()
        s = self.cfg
        for i, (p, q, rgb) in enumerate(zip(positions, quats_wxyz, colors)):
            vis = c.createVisualShape(rgbaColor=[*rgb, 1.0], **visargs)
            b = c.createMultiBody(s.particle_mass, col, vis, p.tolist(), wxyz_to_xyzw(q).tolist())
            c.changeDynamics(b, -1, lateralFriction=s.particle_friction, rollingFriction=1e-4, spinningFriction=1e-4)
            self.particles.append(b)
            self._particle_index[b] = i

    def random_pile(self, rng: np.random.Generator, center_xy: np.ndarray | None = None,
                    radius: float | None = None) -> None:
        """Spawn ``num_particles`` particles as a random pile and let it settle."""
        s = self.cfg
        x0, x1, y0, y1 = s.workspace
        m = s.pile_margin
        if center_xy is None:
            center_xy = np.array([rng.uniform(x0 + m, x1 - m), rng.uniform(y0 + m, y1 - m)])
        if radius is None:
            radius = rng.uniform(*s.pile_radius)
        pos = pack_points_in_disc(s.num_particles, center_xy, radius, s.particle_size * s.particle_aspect
                                  if s.particle_shape == "capsule" else s.particle_size, rng,
                                  z0=self.particle_rest_height)
        self.spawn_particles(pos, random_quats(rng, s.num_particles), particle_colors(s, rng))
        self.settle(max_seconds=2.0)

    def set_particle_states(self, positions: np.ndarray, quats_wxyz: np.ndarray) -> None:
        c = self.client
        for b, p, q in zip(self.particles, positions, quats_wxyz):
            c.resetBasePositionAndOrientation(b, p.tolist(), wxyz_to_xyzw(q).tolist())
            c.resetBaseVelocity(b, [0, 0, 0], [0, 0, 0])

    # ------------------------------------------------------------------ state
    def particle_states(self) -> tuple[np.ndarray, np.ndarray]:
        """(P,3) centres and (P,4) wxyz orientations."""
        c = self.client
        pos = np.zeros((len(self.particles), 3))
        quat = np.zeros((len(self.particles), 4))
        for i, b in enumerate(self.particles):
            p, q = c.getBasePositionAndOrientation(b)
            pos[i], quat[i] = p, xyzw_to_wxyz(np.asarray(q))
        return pos, quat

    def save_state(self) -> int:
        """Snapshot the whole physics state in memory (bodies, velocities, contacts); returns its id for
        :meth:`restore_state`. Used by the oracle policy to try pushes and take one back."""
        return int(self.client.saveState())

    def restore_state(self, state_id: int, sim_time: float | None = None) -> None:
        """Put the physics back to a :meth:`save_state` snapshot (``sim_time``: the clock to go with it)."""
        self.client.restoreState(stateId=state_id)
        if sim_time is not None:
            self.sim_time = sim_time

    def drop_state(self, state_id: int) -> None:
        self.client.removeState(state_id)

    def max_particle_speed(self) -> float:
        c = self.client
        if not self.particles:
            return 0.0
        return max(np.linalg.norm(c.getBaseVelocity(b)[0]) for b in self.particles)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.client.stepSimulation()
        self.sim_time += n / self.cfg.physics_hz

    def settle(self, max_seconds: float | None = None) -> float:
        """Step until every particle is slower than ``settle_speed``; returns simulated seconds."""
        max_seconds = self.cfg.settle_max_s if max_seconds is None else max_seconds
        hz = self.cfg.physics_hz
        chunk = max(1, hz // 20)
        t = 0.0
        self.step(chunk)
        t += chunk / hz
        while t < max_seconds and self.max_particle_speed() > self.cfg.settle_speed:
            self.step(chunk)
            t += chunk / hz
        return t

    def physics_issues(self) -> list[str]:
        """Unstable-physics checks: particles through the table, off the table, inside the pusher."""
        pos, _ = self.particle_states()
        issues = []
        s = self.cfg
        below = np.where(pos[:, 2] < -s.particle_size * 0.25)[0]
        if below.size:
            issues.append(f"{below.size} particle(s) fell through the table (e.g. #{below[0]})")
        off = np.where(np.abs(pos[:, :2] - self.center[:2]).max(axis=1) > s.table_half_extent)[0]
        if off.size:
            issues.append(f"{off.size} particle(s) left the table (e.g. #{off[0]})")
        return issues

    # ------------------------------------------------------------------ pushing
    def check_push(self, u) -> np.ndarray:
        """Validate a push; raise :class:`PushError` with a one-line reason if refused."""
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise PushError(f"a push is 4 finite numbers (x0, y0, x1, y1), got {u.tolist()}")
        x0, x1, y0, y1 = self.cfg.workspace
        eps = 1e-6
        for name, (x, y) in (("start", u[:2]), ("end", u[2:])):
            if not (x0 - eps <= x <= x1 + eps and y0 - eps <= y <= y1 + eps):
                raise PushError(f"push {name} ({x:.3f}, {y:.3f}) is outside the workspace {self.cfg.workspace}")
        length = float(np.linalg.norm(u[2:] - u[:2]))
        if length > self.cfg.max_push_length + eps:
            raise PushError(f"push length {length:.3f} m exceeds max_push_length {self.cfg.max_push_length} m")
        if length < self.cfg.min_push_length - eps:
            raise PushError(f"push length {length:.4f} m is below min_push_length {self.cfg.min_push_length} m")
        return u

    def _drive_pusher(self, target: np.ndarray, orn) -> None:
        self.client.changeConstraint(self.pusher_cid, target.tolist(), orn, maxForce=self._pusher_max_force)

    def push(self, u) -> PushResult:
        """Execute one push and settle. Raises PushError for refused pushes."""
        u = self.check_push(u)
        c, s = self.client, self.cfg
        wall0, sim0 = time.perf_counter(), self.sim_time
        start, end = u[:2], u[2:]
        d = end - start
        yaw = math.atan2(d[1], d[0]) if np.linalg.norm(d) > 1e-9 else 0.0
        orn = c.getQuaternionFromEuler([0, 0, yaw])
        z_push = s.pusher_clearance + s.pusher_height / 2
        z_lift = s.lift_height + s.pusher_height / 2
        above = np.array([start[0], start[1], z_lift])
        c.resetBasePositionAndOrientation(self.pusher, above.tolist(), orn)
        c.resetBaseVelocity(self.pusher, [0, 0, 0], [0, 0, 0])
        self._drive_pusher(above, orn)
        hz = s.physics_hz
        path: list[np.ndarray] = []
        sample_every = max(1, hz // 40)
        penetration = 0.0

        def move(a: np.ndarray, b: np.ndarray, speed: float) -> None:
            nonlocal penetration
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / speed * hz)))
            for k in range(1, n + 1):
                self._drive_pusher(a + (b - a) * (k / n), orn)
                self.step()
                if k % sample_every == 0 or k == n:
                    path.append(np.asarray(c.getBasePositionAndOrientation(self.pusher)[0]))
                    for cp in c.getContactPoints(bodyA=self.pusher):
                        if cp[2] != self.table:
                            penetration = min(penetration, cp[8])

        low_start = np.array([start[0], start[1], z_push])
        low_end = np.array([end[0], end[1], z_push])
        move(above, low_start, 2 * s.push_speed)
        move(low_start, low_end, s.push_speed)
        move(low_end, np.array([end[0], end[1], z_lift]), 2 * s.push_speed)
        c.resetBasePositionAndOrientation(self.pusher, PARK_POSITION, [0, 0, 0, 1])
        self._drive_pusher(np.array(PARK_POSITION), [0, 0, 0, 1])
        self.settle()
        issues = self.physics_issues()
        if penetration < -0.5 * s.particle_size:
            issues.append(f"pusher penetrated a particle by {-penetration * 1000:.1f} mm")
        return PushResult(u, self.sim_time - sim0, time.perf_counter() - wall0,
                          np.asarray(path) if path else np.zeros((0, 3)), yaw, issues)

    # ------------------------------------------------------------------ cameras
    def render(self, rng: np.random.Generator | None = None) -> Observation:
        """Capture every camera: RGB uint8, metric depth, particle-index mask."""
        c, cc = self.client, self.cam_cfg
        V, H, W = len(self.cameras), cc.height, cc.width
        rgb = np.zeros((V, H, W, 3), np.uint8)
        depth = np.zeros((V, H, W), np.float32)
        mask = np.full((V, H, W), -1, np.int16)
        lut = np.full(max(self._particle_index, default=0) + 2 + max(self.pusher, self.table), -1, np.int16)
        for b, i in self._particle_index.items():
            lut[b] = i
        for v in range(V):
            _, _, img, buf, seg = c.getCameraImage(
                W, H, viewMatrix=self._views[v], projectionMatrix=self._projs[v], shadow=0,
                lightDirection=[0.4, -0.3, 1.0], lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5,
                lightSpecularCoeff=0.05, renderer=pb.ER_TINY_RENDERER,
                flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            )
            img = np.asarray(img, np.uint8).reshape(H, W, 4)[..., :3]
            buf = np.asarray(buf, np.float32).reshape(H, W)
            seg = np.asarray(seg, np.int64).reshape(H, W)
            obj = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
            d = linearize_depth(buf, cc.near, cc.far)
            d[(buf >= 1.0) | (obj < 0)] = 0.0
            rgb[v], depth[v] = img, d
            mask[v] = np.where(obj >= 0, lut[np.clip(obj, 0, len(lut) - 1)], -1)
        if rng is not None and cc.rgb_noise_std > 0:
            rgb = np.rint(np.clip(rgb + rng.normal(0, cc.rgb_noise_std, rgb.shape), 0, 255)).astype(np.uint8)  # unbiased
        if rng is not None and cc.depth_noise_std > 0:
            valid = depth > 0
            depth = np.where(valid, depth + rng.normal(0, cc.depth_noise_std, depth.shape), 0).astype(np.float32)
        return Observation(rgb, depth, mask)

    def render_background(self) -> Observation:
        """The empty workspace (particles hidden) from every camera: a one-off calibration capture."""
        c = self.client
        saved = [c.getBasePositionAndOrientation(b) for b in self.particles]
        for k, b in enumerate(self.particles):
            c.resetBasePositionAndOrientation(b, [PARK_POSITION[0] + 0.02 * k, 0, PARK_POSITION[2]], [0, 0, 0, 1])
        obs = self.render()
        for b, (p, q) in zip(self.particles, saved):
            c.resetBasePositionAndOrientation(b, p, q)
            c.resetBaseVelocity(b, [0, 0, 0], [0, 0, 0])
        return obs

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # noqa: BLE001 - already disconnected
            pass

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- sampling helpers


def pack_points_in_disc(n: int, center_xy: np.ndarray, radius: float, size: float, rng: np.random.Generator,
                        z0: float) -> np.ndarray:
    """Non-overlapping particle centres in a cylinder over a disc, stacking layers when full."""
    pts: list[np.ndarray] = []
    min_d = size * 1.25
    layer, tries = 0, 0
    while len(pts) < n:
        r = radius * math.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * math.pi)
        p = np.array([center_xy[0] + r * math.cos(a), center_xy[1] + r * math.sin(a), z0 + layer * size * 1.3])
        if all(np.linalg.norm(p - q) >= min_d for q in pts[-400:]):
            pts.append(p)
            tries = 0
        else:
            tries += 1
            if tries > 200:
                layer, tries = layer + 1, 0
    return np.asarray(pts)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random yaw-only orientations (resting particles), wxyz."""
    yaw = rng.uniform(0, 2 * math.pi, n)
    return np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], axis=1)


def particle_colors(cfg: SimConfig, rng: np.random.Generator) -> np.ndarray:
    base = np.asarray(cfg.particle_color)
    jit = rng.uniform(-cfg.color_jitter, cfg.color_jitter, (cfg.num_particles, 3))
    return np.clip(base + jit, 0.0, 1.0)
