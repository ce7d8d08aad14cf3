"""The one module that owns the Rerun layout: entity paths, timelines, blueprints.

Stages never call ``rerun`` directly; they hand data to a :class:`Recorder`, which decides where
it goes and how it is encoded (JPEG RGB, millimetre ``uint16`` depth, static things logged once).
Recordings are written headless to ``.rrd`` files and always closed with a footer — also on
Ctrl-C and on errors — because :class:`Recorder` is a context manager. A recording is written to
``<name>.partial.rrd`` beside its path and moved onto the path when closed, so an existing
recording at that path is only replaced by a complete one, by one interrupted after it began
logging on a timeline, or by one whose run failed after that; a run that fails before (bad input:
a missing checkpoint, an invalid task) leaves the old file as it was.

Entity tree (everything 3D lives under ``world``, z up, metres)::

    world/table                 static box of the table top
    world/workspace             static outline of the push workspace
    world/cameras/<cam>         Transform3D + Pinhole (static); .../rgb and .../depth images
    world/particles             ground-truth particles (Boxes3D), evaluation only
    world/pusher                the pusher box on the sim_time timeline
    world/push                  the executed push as an arrow
    world/target/regions        target region outlines (static per episode)
    world/target/particles      the target arrangement
    world/target/splats         Z_target
    world/splats                fitted Gaussians Z_t (Ellipsoids3D)
    world/final_fit             an episode's last frame fitted cold, as Z_target was (its state error on Gaussians)
    world/plan/candidates       candidate pushes (dimmed) and world/plan/chosen
    world/plan/rollout          predicted Gaussians of the chosen plan
    world/rollouts/<name>       open-loop predictions per checkpoint (compare)
    render/<cam>/{observed,rendered}   splat renders beside observations
    density/{current,target,predicted} horizontal density slices (images)
    metrics/...                 Scalars (losses, costs, errors)
    recipe                      the run's resolved recipe as TOML (static): the recording says what made it

Timelines: ``push`` (sequence: observation index t), ``sim_time`` (duration, seconds of physics),
``iter`` (sequence: optimisation iterations), ``step`` (sequence: training steps), ``episode``.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from workbench.data.atomic import check_writable_file
from workbench.errors import DataError
from workbench.geometry import PinholeCamera
from workbench.recording.config import RecordConfig

APP_ID = "gs_mpc_workbench"

TL_PUSH = "push"
TL_SIM = "sim_time"
TL_ITER = "iter"
TL_STEP = "step"
TL_EPISODE = "episode"

WORLD = "world"
CAMERAS = "world/cameras"
PARTICLES = "world/particles"
PUSHER = "world/pusher"
PUSH = "world/push"
TARGET = "world/target"
SPLATS = "world/splats"
FINAL_FIT = "world/final_fit"
PLAN = "world/plan"
ROLLOUTS = "world/rollouts"
RENDER = "render"
DENSITY = "density"
METRICS = "metrics"
RECIPE = "recipe"

PUSH_COLOR = (230, 40, 40)
CANDIDATE_COLOR = (200, 200, 200, 60)
TARGET_COLOR = (40, 200, 90)
FINAL_FIT_COLOR = (230, 90, 230, 140)


def camera_path(cam: PinholeCamera) -> str:
    return f"{CAMERAS}/{cam.name}"


def partial_path(path: str | Path) -> Path:
    """Where a :class:`Recorder` of ``path`` writes until it is closed (``<name>.partial.rrd``)."""
    path = Path(path)
    return path.with_name(path.stem + ".partial" + path.suffix)


class Recorder:
    """A headless Rerun recording written to ``path`` (``.rrd``); ``path=None`` records nothing."""

    def __init__(self, path: str | Path | None, kind: str = "collect", cfg: RecordConfig | None = None,
                 name: str | None = None, cameras: list[PinholeCamera] | None = None,
                 extra_views: dict | None = None, recipe=None):
        self.cfg = cfg or RecordConfig()
        self.path = Path(path) if path else None
        self.kind = kind
        self.cameras = cameras or []
        self._static_done: set[str] = set()
        self.rec = None
        self._timed = False  # anything logged on a timeline yet (the run has begun)
        if self.path is not None:
            check_writable_file(self.path, "recording")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._partial = partial_path(self.path)
            if self._partial.is_dir():
                raise DataError(f"recording {self.path}: {self._partial} (written until the run ends) is a directory")
            self.rec = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
            try:
                self.rec.save(str(self._partial), default_blueprint=blueprint(kind, self.cameras, **(extra_views or {})))
            except RuntimeError as e:
                self.rec = None
                raise DataError(f"recording {self.path}: cannot be written ({' '.join(str(e).split())})") from None
            self.rec.send_recording_name(name or kind)
            self.rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            if recipe is not None:
                self.log_recipe(recipe)

    # ------------------------------------------------------------------ lifecycle
    @property
    def enabled(self) -> bool:
        return self.rec is not None

    def close(self, keep: bool = True) -> None:
        """Write the footer and move the recording onto its path (``keep``) or delete it."""
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None
            if keep:
                self._partial.replace(self.path)
            else:
                self._partial.unlink(missing_ok=True)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(keep=exc_type is None or self._timed)

    # ------------------------------------------------------------------ time
    def set_time(self, **kw) -> None:
        """``push=t``, ``iter=i``, ``step=k``, ``episode=e`` (sequences) or ``sim_time=s`` (seconds)."""
        if self.rec is None:
            return
        self._timed = True
        for k, v in kw.items():
            if k == TL_SIM:
                self.rec.set_time(k, duration=float(v))
            else:
                self.rec.set_time(k, sequence=int(v))

    def reset_time(self) -> None:
        if self.rec is not None:
            self.rec.reset_time()

    def log(self, path: str, archetype, static: bool = False) -> None:
        if self.rec is not None:
            self.rec.log(path, archetype, static=static)

    def _once(self, key: str) -> bool:
        if key in self._static_done:
            return False
        self._static_done.add(key)
        return True

    # ------------------------------------------------------------------ scene
    def log_workspace(self, workspace: tuple[float, float, float, float], table_center: np.ndarray,
                      table_half: float, table_color) -> None:
        if self.rec is None or not self._once("workspace"):
            return
        x0, x1, y0, y1 = workspace
        z = 0.0005
        self.log(f"{WORLD}/workspace", rr.LineStrips3D(
            [[[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z], [x0, y0, z]]], colors=[(255, 255, 255)],
            radii=0.001), static=True)
        self.log(f"{WORLD}/table", rr.Boxes3D(
            centers=[[table_center[0], table_center[1], -0.005]], half_sizes=[[table_half, table_half, 0.005]],
            colors=[tuple(int(255 * c) for c in table_color)], fill_mode="solid"), static=True)

    def log_cameras(self, cameras: list[PinholeCamera]) -> None:
        if self.rec is None:
            return
        for cam in cameras:
            if not self._once(f"cam:{cam.name}"):
                continue
            T = cam.world_from_camera
            p = camera_path(cam)
            self.log(p, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
            self.log(p, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.05), static=True)

    def log_observation(self, obs, cameras: list[PinholeCamera], frame_index: int = 0,
                        masks: bool | None = None) -> None:
        """Camera images of one capture (RGB as JPEG, depth as uint16 millimetres)."""
        if self.rec is None or frame_index % self.cfg.every:
            return
        self.log_cameras(cameras)
        masks = self.cfg.masks if masks is None else masks
        for v, cam in enumerate(cameras):
            p = camera_path(cam)
            self.log(f"{p}/rgb", rr.Image(obs.rgb[v]).compress(jpeg_quality=self.cfg.jpeg_quality))
            if self.cfg.depth:
                mm = np.clip(np.nan_to_num(obs.depth[v]) * 1000.0, 0, 65535).astype(np.uint16)
                self.log(f"{p}/depth", rr.DepthImage(mm, meter=1000.0))
            if masks:
                self.log(f"{p}/mask", rr.SegmentationImage(obs.mask[v].astype(np.int32) + 1))

    def log_particles(self, positions: np.ndarray, quats_wxyz: np.ndarray, size: float, colors: np.ndarray | None = None,
                      path: str = PARTICLES, static: bool = False) -> None:
        if self.rec is None:
            return
        q = np.concatenate([quats_wxyz[:, 1:], quats_wxyz[:, :1]], axis=1)  # rerun wants xyzw
        cols = None if colors is None else (np.asarray(colors) * 255).astype(np.uint8)
        self.log(path, rr.Boxes3D(centers=positions, half_sizes=np.full((len(positions), 3), size / 2),
                                  quaternions=q, colors=cols, fill_mode="solid"), static=static)

    def log_pusher(self, center: np.ndarray, yaw: float, length: float, thickness: float, height: float) -> None:
        if self.rec is None:
            return
        q = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
        self.log(PUSHER, rr.Boxes3D(centers=[center], half_sizes=[[thickness / 2, length / 2, height / 2]],
                                    quaternions=[q], colors=[(60, 60, 70)], fill_mode="solid"))

    def clear(self, path: str) -> None:
        if self.rec is not None:
            self.rec.log(path, rr.Clear(recursive=True))

    def log_push(self, u: np.ndarray, path: str = PUSH, color=PUSH_COLOR, z: float = 0.01, label: str | None = None) -> None:
        if self.rec is None:
            return
        u = np.asarray(u, dtype=np.float64).reshape(-1, 4)
        origins = np.stack([u[:, 0], u[:, 1], np.full(len(u), z)], 1)
        vectors = np.stack([u[:, 2] - u[:, 0], u[:, 3] - u[:, 1], np.zeros(len(u))], 1)
        self.log(path, rr.Arrows3D(origins=origins, vectors=vectors, colors=[color], radii=0.002,
                                   labels=[label] * len(u) if label else None))

    def log_regions(self, regions, static: bool = False) -> None:
        if self.rec is None:
            return
        strips = [np.concatenate([line, np.full((len(line), 1), 0.001)], 1) for r in regions for line in r.outline()]
        self.log(f"{TARGET}/regions", rr.LineStrips3D(strips, colors=[TARGET_COLOR], radii=0.0015), static=static)

    # ------------------------------------------------------------------ gaussians
    def log_splats(self, g, path: str = SPLATS, color_override=None, static: bool = False, sigma: float = 2.0) -> None:
        """Gaussians as ellipsoids: half-sizes = ``sigma`` x scales, quaternions, colours."""
        if self.rec is None:
            return
        means = g.means.detach().cpu().numpy()
        quats = g.quats.detach().cpu().numpy()
        quats = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
        xyzw = np.concatenate([quats[:, 1:], quats[:, :1]], axis=1)
        if color_override is not None:
            cols = np.tile(np.asarray(color_override, dtype=np.uint8), (len(means), 1))
        else:
            rgb = np.clip(g.colors.detach().cpu().numpy(), 0, 1)
            a = np.clip(g.opacities.detach().cpu().numpy(), 0, 1)[:, None]
            cols = (np.concatenate([rgb, a], 1) * 255).astype(np.uint8)
        self.log(path, rr.Ellipsoids3D(centers=means, half_sizes=sigma * g.scales.detach().cpu().numpy(),
                                       quaternions=xyzw, colors=cols, fill_mode="solid"), static=static)

    def log_render(self, cam: PinholeCamera, rendered_rgb: np.ndarray, observed_rgb: np.ndarray | None = None) -> None:
        if self.rec is None:
            return
        self.log(f"{RENDER}/{cam.name}/rendered", rr.Image(_to_u8(rendered_rgb)).compress(jpeg_quality=self.cfg.jpeg_quality))
        if observed_rgb is not None:
            self.log(f"{RENDER}/{cam.name}/observed", rr.Image(_to_u8(observed_rgb)).compress(jpeg_quality=self.cfg.jpeg_quality))

    # ------------------------------------------------------------------ plots and images
    def log_scalar(self, name: str, value: float) -> None:
        if self.rec is not None:
            self.rec.log(f"{METRICS}/{name}", rr.Scalars(float(value)))

    def log_scalars(self, prefix: str, values: dict[str, float]) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.log_scalar(f"{prefix}/{k}", v)

    def log_image(self, path: str, image: np.ndarray, colormap: bool = False, jpeg: bool = False,
                  static: bool = False) -> None:
        """An RGB (or, with ``colormap``, scalar) image; ``jpeg`` compresses it like camera frames."""
        if self.rec is None:
            return
        img = rr.Image(_colorize(image) if colormap else _to_u8(image))
        self.log(path, img.compress(jpeg_quality=self.cfg.jpeg_quality) if jpeg else img, static=static)

    def log_recipe(self, recipe) -> None:
        """The resolved recipe (a :class:`~workbench.recipe.Recipe`), as TOML in a static document:
        ``workbench inspect REC.rrd --recipe > r.toml`` gives back a recipe that re-runs it."""
        from workbench.recipe import recipe_to_toml

        self.log_text(RECIPE, "```toml\n" + recipe_to_toml(recipe) + "```\n", static=True)

    def log_text(self, path: str, text: str, static: bool = False) -> None:
        if self.rec is not None:
            self.rec.log(path, rr.TextDocument(text, media_type="text/markdown"), static=static)


def _to_u8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _colorize(x: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """Scalar image to a viridis-like uint8 RGB image (no matplotlib needed)."""
    x = np.nan_to_num(np.asarray(x, dtype=np.float64))
    vmax = float(x.max()) if vmax is None else vmax
    t = np.clip(x / vmax, 0, 1) if vmax > 0 else np.zeros_like(x)
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
    pos = t * (len(stops) - 1)
    i = np.clip(pos.astype(int), 0, len(stops) - 2)
    f = (pos - i)[..., None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


# ---------------------------------------------------------------------- blueprints


def blueprint(kind: str, cameras: list[PinholeCamera], rollout_names: list[str] | None = None) -> rrb.Blueprint:
    """The default layout for a recording of a given stage."""
    cam_views = [rrb.Spatial2DView(origin=f"{CAMERAS}/{c.name}", name=c.name) for c in cameras]
    scene = rrb.Spatial3DView(origin=WORLD, name="scene")
    time_panel = rrb.TimePanel(state="collapsed")
    if kind == "collect":
        main = rrb.Horizontal(scene, rrb.Grid(*cam_views) if cam_views else rrb.Spatial2DView(origin=CAMERAS),
                              column_shares=[3, 2])
    elif kind == "splat":
        renders = [rrb.Spatial2DView(origin=f"{RENDER}/{c.name}", name=f"{c.name} observed|rendered") for c in cameras]
        main = rrb.Horizontal(
            rrb.Vertical(scene, rrb.TimeSeriesView(origin=f"{METRICS}", name="fit"), row_shares=[3, 1]),
            rrb.Grid(*renders) if renders else rrb.Spatial2DView(origin=RENDER), column_shares=[3, 2])
    elif kind == "train":
        main = rrb.Vertical(rrb.TimeSeriesView(origin=f"{METRICS}/train", name="train"),
                            rrb.TimeSeriesView(origin=f"{METRICS}/val", name="validation"))
    elif kind == "compare":
        names = rollout_names or []
        per = [rrb.Spatial3DView(origin=WORLD, name=n, contents=["+ $origin/**", f"- {ROLLOUTS}/**", f"+ {ROLLOUTS}/{n}/**",
                                                                    f"- {PARTICLES}/**"]) for n in names]
        main = rrb.Vertical(
            rrb.Horizontal(scene, *per),
            rrb.Horizontal(rrb.TimeSeriesView(origin=f"{METRICS}", name="errors"),
                           rrb.TextDocumentView(origin="tables", name="error table")),
            row_shares=[3, 1])
    elif kind == "episode":
        main = rrb.Horizontal(
            rrb.Vertical(scene, rrb.Grid(*cam_views) if cam_views else rrb.Spatial2DView(origin=CAMERAS), row_shares=[3, 1]),
            rrb.Vertical(
                rrb.Horizontal(rrb.Spatial2DView(origin=f"{DENSITY}/current", name="density now"),
                               rrb.Spatial2DView(origin=f"{DENSITY}/target", name="density target"),
                               rrb.Spatial2DView(origin=f"{DENSITY}/predicted", name="density predicted")),
                rrb.TimeSeriesView(origin=f"{METRICS}/plan", name="candidate costs (per iter)"),
                rrb.TimeSeriesView(origin=f"{METRICS}/episode", name="episode"),
                rrb.Tabs(rrb.TextDocumentView(origin="summary", name="summary"),
                         rrb.TextDocumentView(origin=RECIPE, name="recipe")),
            ),
            column_shares=[3, 2])
    else:
        main = scene
    return rrb.Blueprint(main, time_panel, collapse_panels=False)
