"""Closed-loop episodes: observe -> fit Z_t -> gradient MPC -> execute the first push -> repeat.

``run_episode`` is the main job of the workbench (``workbench episode --task split``). Per push it
records the camera frames, the fitted splats, the target (splats and regions), every candidate's
cost over the optimisation iterations, density slices (current / target / predicted), the chosen
plan's predicted rollout, the candidate pushes (dimmed) and the chosen push, and the executed
result with the cost before and after. The summary holds ``task, seed, success,
fraction_in_target, state_error, steps, wall_s, plan_s`` (per step) and the checkpoint id; each
step of its ``log`` also says how far the push truly moved the particles (``moved_max``, m, and
``moved_count``, particles moved more than 1 mm): a push with ``moved_count == 0`` touched nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from workbench.errors import DataError, PushError
from workbench.planning.config import MODEL_POLICIES

if TYPE_CHECKING:
    from workbench.sim.scene import PushResult

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_CHECKPOINT = ASSETS / "default-model.safetensors"
SHIPPED_PARTS = ("workbench", "assets", "default-model.safetensors")
MOVED_DISTANCE = 0.001  # m: a particle moved by a push (settling jitter of an untouched pile is ~0.3 mm)


def checkpoint_field(checkpoint) -> str:
    """The ``episode.checkpoint`` value that names ``checkpoint``: '' for the checkpoint shipped with
    the package, else the path as given. A path to the shipped file of this checkout is '' too, and so
    is one to the shipped file of a checkout that is not here (configs written before 2026-12-18
    recorded the absolute path of theirs): a saved ``config.toml`` then runs, and resumes, from any
    clone. (An evaluation's resume still compares the weights' hash with its trials'.)"""
    if not checkpoint:
        return ""
    p = Path(checkpoint)
    if p.exists():
        return "" if p.resolve() == DEFAULT_CHECKPOINT.resolve() else str(checkpoint)
    return "" if p.parts[-3:] == SHIPPED_PARTS else str(checkpoint)


def checkpoint_id(path: Path) -> str:
    """``<name>-<sha256 of the weights file, 12 hex>``: names a checkpoint unambiguously."""
    from workbench.dynamics.train import _resolve_checkpoint_path

    f = _resolve_checkpoint_path(path)
    name = f.parent.parent.name if f.parent.name == "checkpoints" else f.stem
    return f"{name}-{hashlib.sha256(f.read_bytes()).hexdigest()[:12]}"


def policy_streams(task_seed: int, policy_seed: int = 0) -> tuple[np.random.Generator, torch.Generator]:
    """The episode policy's random streams: numpy for the baselines, torch for the MPC's samples.
    ``policy_seed = 0`` gives the streams every committed row was made with; any other value another
    pair, independent of the task's own stream (pile and target come from ``make_task``)."""
    if policy_seed == 0:
        return np.random.default_rng([task_seed, 104729]), torch.Generator().manual_seed(int(task_seed))
    torch_seed = int(np.random.SeedSequence([task_seed, 104729, policy_seed]).generate_state(1, np.uint64)[0])
    return (np.random.default_rng([task_seed, 104729, policy_seed]),
            torch.Generator().manual_seed(torch_seed & 0x7FFF_FFFF_FFFF_FFFF))


def clip_push(u: np.ndarray, sim) -> np.ndarray:
    """Project a push onto the simulator's limits (workspace box, length range)."""
    x0, x1, y0, y1 = sim.workspace
    lo, hi = np.array([x0, y0]), np.array([x1, y1])
    s = np.clip(u[:2], lo, hi)
    d = u[2:] - s
    L = float(np.linalg.norm(d))
    if L < 1e-9:
        d, L = np.array([1.0, 0.0]), 0.0
    e = d / max(L, 1e-9)
    L = float(np.clip(L, sim.min_push_length, sim.max_push_length))
    end = np.clip(s + L * e, lo, hi)
    if np.linalg.norm(end - s) < sim.min_push_length:  # hit a wall: push the other way
        end = np.clip(s - sim.min_push_length * 1.01 * e, lo, hi)
    return np.concatenate([s, end])


def _outside_report(pos: np.ndarray, task, z) -> list[dict]:
    """The particles left outside the target at the end, farthest first: their index, distance (m) to
    the nearest target region, distance (m) to the nearest Gaussian of the last fit ("was it seen"),
    table-plane position ``xy`` (m) and ``in_hole`` (inside a ring's hole rather than beyond the target)."""
    idx = np.flatnonzero(~task.contains(pos[:, :2]))
    if len(idx) == 0:
        return []
    dist = task.distance(pos[idx, :2])
    g = _means(z)
    seen = (np.linalg.norm(pos[idx, None, :] - g[None], axis=-1).min(1) if len(g)
            else np.full(len(idx), np.inf))
    hole = task.in_hole(pos[idx, :2])
    order = np.argsort(-dist)
    return [{"particle": int(idx[i]), "distance": float(dist[i]), "nearest_gaussian": float(seen[i]),
             "xy": [float(pos[idx[i], 0]), float(pos[idx[i], 1])], "in_hole": bool(hole[i])} for i in order]


def oracle_select(scene, candidates: np.ndarray, task, tcfg) -> tuple[int, PushResult, list[float]]:
    """Try every candidate push on a snapshot of ``scene`` and keep the one whose true outcome has the
    lowest :func:`~workbench.sim.tasks.oracle_score` (a push that raises a physics issue ranks after every
    clean one). Leaves the scene in that outcome; returns (its index, its PushResult, every score)."""
    from workbench.sim.tasks import oracle_score

    if len(candidates) == 0:
        raise ValueError("oracle_select needs at least one candidate push")

    t0 = scene.sim_time
    base = scene.save_state()
    best = None  # (score, index, result, state id)
    scores: list[float] = []
    try:
        for k, u in enumerate(candidates):
            scene.restore_state(base, t0)
            res = scene.push(u)
            pos, _ = scene.particle_states()
            sc = oracle_score(pos, task, tcfg, res.issues)
            scores.append(sc)
            if best is None or sc < best[0]:
                if best is not None:
                    scene.drop_state(best[3])
                best = (sc, k, res, scene.save_state())
        scene.restore_state(best[3], t0 + best[2].sim_seconds)
    finally:
        scene.drop_state(base)
        if best is not None:
            scene.drop_state(best[3])
    return best[1], best[2], scores


def _save_transitions(out_dir, summary: dict, frames, pushes, part_pos, part_quat) -> Path:
    """This episode as one D_GS episode in ``out_dir`` (episode.transitions_dir), manifest rewritten."""
    from workbench.planning.transitions import transition_episode_name, write_transitions, write_transitions_manifest

    name = transition_episode_name(summary["task"], summary["seed"], summary["policy_seed"])
    meta = {"task": summary["task"], "seed": summary["seed"], "policy": summary["policy"],
            "policy_seed": summary["policy_seed"], "checkpoint": summary["checkpoint"],
            "success": summary["success"], "regions": summary["regions"],
            "interrupted": bool(summary.get("interrupted", False))}
    # a Ctrl-C between the appends of one push leaves the lists one apart: keep the complete pushes
    n = min(len(frames), len(part_pos), len(part_quat), len(pushes) + 1)
    frames, pushes, part_pos, part_quat = frames[:n], pushes[:n - 1], part_pos[:n], part_quat[:n]
    try:
        path = write_transitions(out_dir, name, frames, pushes, part_pos, part_quat, meta)
        write_transitions_manifest(out_dir)
    except OSError as e:
        raise DataError(f"{out_dir}: cannot write the episode's transitions ({e})") from None
    return path


def _means(z) -> np.ndarray:
    """The Gaussian means of Z as a float64 (N, 3) array (for the Chamfer readings on the fits)."""
    return z.means.detach().cpu().numpy().astype(np.float64)


def _startup_summary(recipe, policy: str, ckpt_id, regions, timings: dict, wall_s: float) -> dict:
    """The summary of an episode interrupted during its start-up (the scene, the task, the first fits):
    no push was made, no metric was measured (``None``), ``"interrupted": "start-up"``."""
    return {"task": recipe.task.name, "seed": recipe.task.seed, "policy": policy,
            "policy_seed": recipe.episode.policy_seed, "success": False, "fraction_in_target": None,
            "state_error": None, "region_fractions": None, "regions": regions, "steps": 0,
            "pushes_moving_nothing": 0, "wall_s": wall_s, "plan_s": [], "splat_s": list(timings["splat_s"]),
            "sim_s": [], "checkpoint": ckpt_id, "log": [], "interrupted": True, "interrupted_in": "start-up"}


class EpisodeInterrupted(KeyboardInterrupt):
    """Ctrl-C / SIGTERM during an episode: ``summary`` holds the pushes completed before it
    (``"interrupted": true``); the simulator and the recording were closed normally."""

    def __init__(self, summary: dict):
        super().__init__(f"episode interrupted after {summary['steps']} push(es)")
        self.summary = summary

    def __reduce__(self):  # crosses process pools (eval's workers) with its summary
        return type(self), (self.summary,)


def run_episode(recipe, checkpoint: str | Path | None = None, recorder=None, progress: bool = True,
                policy: str = "mpc") -> dict:
    """Run one closed-loop episode for ``recipe.task`` (name, seed); returns the summary dict.

    ``policy``: ``mpc`` (the method), ``random`` or ``heuristic`` (baselines, no model needed),
    ``sweep`` (the baseline of the same MPC with :class:`~workbench.dynamics.analytic.SweepDynamics`
    instead of the GNN; its "checkpoint" id names that model), or
    ``oracle`` (a diagnostic, not a method: the MPC plans as usual, then its chosen push and its K final
    candidates are each tried in the simulator itself and the one with the best true outcome is kept;
    an upper bound of what the planner's proposals allow with perfect foresight of one push; where
    the finisher chose without the MPC, ``plan.finish_skip_mpc``, its own candidates instead of the K).

    Ctrl-C / SIGTERM (a ``KeyboardInterrupt``) ends the episode after the pushes done so far: the
    scene and the recording are closed normally and :class:`EpisodeInterrupted` is raised with their
    summary (``"interrupted": true``); during start-up (the scene, the task, the first fits) with a
    summary of no pushes (``"interrupted_in": "start-up"``, the metrics ``None``).
    """
    from workbench.dynamics.analytic import SweepDynamics
    from workbench.dynamics.train import load_checkpoint
    from workbench.perception.fitting import fit_frame, warm_start
    from workbench.planning.density import density_slice_image
    from workbench.planning.finisher import PhysicsFinisher
    from workbench.planning.heuristics import FarthestToTargetPolicy, RandomPushPolicy
    from workbench.planning.mpc import GradientMPC
    from workbench.recording.layout import FINAL_FIT, FINAL_FIT_COLOR, PLAN, TARGET
    from workbench.sim.cameras import workspace_center
    from workbench.sim.scene import Scene
    from workbench.sim.tasks import chamfer_readings, make_task, task_metrics

    wall0 = time.perf_counter()
    sim, tcfg, pcfg, ecfg = recipe.sim, recipe.task, recipe.plan, recipe.episode
    ckpt_id = None
    model = None
    if policy == "sweep":
        model = SweepDynamics.for_sim(sim)
        ckpt_id = model.describe()
    elif policy in MODEL_POLICIES:
        checkpoint = checkpoint_field(checkpoint)
        ckpt = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not checkpoint and not ckpt.is_file():
            raise DataError(f"the checkpoint shipped with the package is missing: {ckpt}")
        model, ckpt_meta = load_checkpoint(ckpt)
        model.eval()
        ckpt_id = checkpoint_id(ckpt)
    rng, gen = policy_streams(tcfg.seed, ecfg.policy_seed)
    timings = {"splat_s": [], "plan_s": [], "sim_s": []}
    steps_log = []
    # the planner's own transitions (episode.transitions_dir): Z_t, u_t and the true particle states
    frames, pushes_done, part_pos, part_quat = [], [], [], []
    with contextlib.ExitStack() as stack:
        task = None
        try:  # Ctrl-C / SIGTERM during start-up (the scene, the task, the first fits): a summary that says so
            scene = stack.enter_context(Scene(sim, recipe.cameras))
            task = make_task(scene, tcfg, tcfg.seed)
            cams = scene.cameras
            bg = scene.render_background()
            background = (bg.rgb, bg.depth)
            bounds = sim.workspace
            rec = recorder if (recorder is not None and recorder.enabled) else None

            t0 = time.perf_counter()
            z_target, m_target = fit_frame(task.target_obs.rgb, task.target_obs.depth, cams, recipe.splat, bounds,
                                           background=background)
            obs = scene.render()
            z, m_fit = fit_frame(obs.rgb, obs.depth, cams, recipe.splat, bounds, background=background)
            timings["splat_s"].append(time.perf_counter() - t0)

            pcfg = pcfg.for_regions(len(task.regions))
            # one density field / query set for the planner and the logged costs
            planner = GradientMPC.for_sim(model, pcfg, sim)
            with torch.no_grad():
                d_target = planner.density(z_target).reshape(-1)

            def cost_of(g) -> float:
                with torch.no_grad():
                    return float(planner.cost(g, d_target).reshape(-1)[0])

            if rec:
                rec.log_workspace(sim.workspace, workspace_center(sim), sim.table_half_extent, sim.table_color)
                rec.log_cameras(cams)
                rec.log_regions(task.regions, static=True)
                rec.log_splats(z_target, path=f"{TARGET}/splats", static=True)
                rec.log_particles(task.target_positions, task.target_quats, sim.particle_size, path=f"{TARGET}/particles",
                                  static=True)
                rec.log_image("density/target", density_slice_image(z_target, bounds), colormap=True, static=True)
                for v, cam in enumerate(cams):
                    rec.log_image(f"{TARGET}/observation/{cam.name}", task.target_obs.rgb[v], jpeg=True, static=True)

            heur = FarthestToTargetPolicy() if policy == "heuristic" else RandomPushPolicy() if policy == "random" else None
            # the fitted target has a hole (plan.hole_weight, plan.init_nudge_where = "holes" act on it)
            target_hole = planner.target_has_hole(z_target)
            finisher = None
            if model is not None and pcfg.finish_stray > 0:  # end game: candidates simulated on the perceived state
                fcfg = pcfg.for_target(target_hole)  # finish_stray_hole, finish_samples_hole on a ring
                # (finish_goal_region, or finish_goal_region_hole on a ring: the task's target regions in
                # place of the fitted support)
                finisher = stack.enter_context(PhysicsFinisher(sim, recipe.cameras, fcfg,
                                                               region=task.contains if fcfg.finish_goal_region else None))
            centers = np.array([r.center() for r in task.regions])
            iter_base = 0
            pos, quat = scene.particle_states()
            metrics = task_metrics(pos, task, tcfg)
            # the state error on the planner's own fits Z_t (warm-started) against the target's fit
            target_means = _means(z_target)
            metrics["state_error_fit"] = chamfer_readings(target_means, _means(z))
            frames.append(z)
            part_pos.append(pos)
            part_quat.append(quat)
        except KeyboardInterrupt:  # the stack closes the scene (the recording, nothing on its timelines yet,
            regions = None if task is None else [r.name for r in task.regions]  # is dropped when it closes)
            raise EpisodeInterrupted(_startup_summary(recipe, policy, ckpt_id, regions, timings,
                                                      time.perf_counter() - wall0)) from None
        interrupted = False  # Ctrl-C / SIGTERM: stop after the pushes done so far, summarise them
        try:
            for step in range(ecfg.max_pushes + 1):
                cost_now = cost_of(z)
                if rec:
                    rec.set_time(push=step)
                    rec.log_observation(obs, cams, frame_index=step)
                    rec.log_splats(z)
                    rec.log_particles(pos, quat, sim.particle_size)
                    rec.log_image("density/current", density_slice_image(z, bounds), colormap=True)
                    rec.log_scalars("episode", {"cost": cost_now, "fraction_in_target": metrics["fraction_in_target"],
                                                "state_error": metrics["state_error"],
                                                "state_error_fit": metrics["state_error_fit"]["summed"]})
                if progress:
                    print(f"push {step:2d}: in-target {metrics['fraction_in_target']:.2f}  state error "
                          f"{metrics['state_error'] * 1000:.1f} mm  density cost {cost_now:.4g}", flush=True)
                if metrics["success"] or step == ecfg.max_pushes:
                    break
                t0 = time.perf_counter()
                plan = None
                finish = None
                if model is not None:
                    u = None
                    if finisher is not None:  # end game: how many objects are out, and whether to finish them
                        # (plan.finish_true_state, a diagnostic: the true poses instead of the estimate)
                        finish = finisher.assess(z, z_target, (pos, quat) if pcfg.finish_true_state else None)
                        if finish["engaged"] and pcfg.finish_skip_mpc:
                            u, finish = finisher.finish(finish, z_target, None)
                    if u is None:  # the gradient MPC (also when the finisher has no candidate of its own)
                        # shorter pushes on a nearly built ring (plan.hole_max_push_length, hole_cap_stray)
                        planner.set_push_length_limit(pcfg.max_push_length_for(
                            target_hole, sim.max_push_length, None if finish is None else finish["stray"]))
                        plan = planner.plan(z, z_target, gen)
                        u = clip_push(plan.action, sim)
                        if finish is not None and "index" not in finish:  # not yet simulated: with the MPC's push
                            u, finish = finisher.finish(finish, z_target, u)
                else:
                    u = heur.act(z.means.detach().numpy(), task.contains, centers, bounds, sim.max_push_length, rng)
                    u = clip_push(np.asarray(u, dtype=np.float64), sim)
                plan_s = time.perf_counter() - t0
                timings["plan_s"].append(plan_s)
                if progress and finish is not None and finish["engaged"]:
                    k, n = finish.get("index", -1), finish.get("num_candidates", 0)
                    j = k if finish.get("with_mpc") else k + 1  # 1-based among the finisher's own pushes
                    pick = "none" if k < 0 else "the MPC's push" if j == 0 else f"finishing push {j} of {n}"
                    out = (f"{finish['stray']}" if not finish.get("goal_stray") or finish["stray"]
                           else f"0 (of its tighter goal: {finish['goal_stray']})")
                    short = (f", {finish['short_parts']} region(s) short of their share" if finish.get("short_parts")
                             else "")
                    copies = finisher.cfg.finish_samples
                    each = f" on {copies} copies of the estimate each" if copies > 1 else ""
                    print(f"         finisher: {out} cube(s) estimated outside the target{short}, {n} "
                          f"finishing push(es) simulated{each} in {finish.get('finish_s', 0.0):.1f} s, chose {pick}",
                          flush=True)
                if rec and plan is not None:
                    hist = np.asarray(plan.cost_history)  # (N+1, K); NaN after a shorter retry round's last step
                    for i in range(hist.shape[0]):
                        rec.set_time(iter=iter_base + i)
                        for k in range(hist.shape[1]):
                            if not np.isnan(hist[i, k]):
                                rec.log_scalar(f"plan/candidate_{k:02d}", hist[i, k])
                    iter_base += hist.shape[0]
                    rec.set_time(push=step)
                    rec.log_push(plan.final_actions[:, 0].detach().numpy(), path=f"{PLAN}/candidates", color=(180, 180, 180, 90))
                    for h, zp in enumerate(plan.rollout[1:]):
                        rec.log_splats(zp, path=f"{PLAN}/rollout/t{h + 1}", color_override=(90, 160, 255, 160))
                    rec.log_image("density/predicted", density_slice_image(plan.rollout[-1], bounds), colormap=True)
                elif rec and finish is not None:  # the finisher chose without the MPC (plan.finish_skip_mpc)
                    rec.set_time(push=step)
                    for path in (f"{PLAN}/candidates", f"{PLAN}/rollout", "density/predicted"):  # no MPC plan this push
                        rec.clear(path)
                if rec and (plan is not None or finish is not None):  # the push the planner chose
                    rec.log_push(u, path=f"{PLAN}/chosen", color=(255, 200, 0), z=0.012, label=f"u{step}")
                if rec and finish is not None:  # the objects the finisher estimated and the pushes it simulated
                    objs = finish["objects"]
                    rec.log_particles(objs, np.tile([1.0, 0.0, 0.0, 0.0], (len(objs), 1)), sim.particle_size,
                                      path=f"{PLAN}/finisher/objects", colors=np.tile([0.3, 0.9, 0.4], (len(objs), 1)))
                    if len(finish["candidates"]):
                        rec.log_push(finish["candidates"], path=f"{PLAN}/finisher/candidates", color=(90, 230, 120, 110))
                    else:
                        rec.clear(f"{PLAN}/finisher/candidates")
                # the oracle's alternatives to the chosen push: the MPC's K final candidates, or where the
                # finisher chose without the MPC (plan.finish_skip_mpc) its own candidates
                alts = (plan.final_actions[:, 0].detach().numpy() if plan is not None
                        else finish["candidates"] if finish is not None else np.zeros((0, 4)))
                if finish is not None:
                    finish.pop("objects", None)
                    finish.pop("candidates", None)
                t0 = time.perf_counter()
                oracle = None
                pos_before = scene.particle_states()[0]
                try:
                    if policy == "oracle":  # the planner's choice first, then its alternatives
                        cands = [u] + [clip_push(np.asarray(c, dtype=np.float64), sim) for c in alts]
                        k, res, scores = oracle_select(scene, np.asarray(cands), task, tcfg)
                        u = cands[k]
                        oracle = {"index": k, "score": scores[k], "mpc_score": scores[0],
                                  "mpc_rank": int(np.sum(np.asarray(scores) < scores[0]))}
                    else:
                        res = scene.push(u)
                except PushError as e:  # the planner clips, so this means a bug: report it, do not crash
                    steps_log.append({"step": step, "push": u.tolist(), "error": str(e)})
                    break
                timings["sim_s"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                obs = scene.render()
                z, m_fit = fit_frame(obs.rgb, obs.depth, cams, recipe.splat, bounds, background=background,
                                     init=warm_start(recipe.splat, step + 1, z))
                timings["splat_s"].append(time.perf_counter() - t0)
                pos, quat = scene.particle_states()
                metrics = task_metrics(pos, task, tcfg)
                metrics["state_error_fit"] = chamfer_readings(target_means, _means(z))
                frames.append(z)
                pushes_done.append(u)
                part_pos.append(pos)
                part_quat.append(quat)
                cost_after = cost_of(z)
                moved = np.linalg.norm(pos - pos_before, axis=1)  # true motion: did the push touch anything?
                entry = {"step": step, "push": u.tolist(), "plan_s": plan_s, "cost_before": cost_now,
                         "cost_after": cost_after, "predicted_cost": float(plan.cost) if plan is not None else None,
                         "moved_max": float(moved.max()) if len(moved) else 0.0,
                         "moved_count": int((moved > MOVED_DISTANCE).sum()),
                         "fraction_in_target": metrics["fraction_in_target"], "state_error": metrics["state_error"],
                         "state_error_fit": metrics["state_error_fit"]["summed"],
                         "region_fractions": metrics["region_fractions"], "physics_issues": res.issues,
                         "splat_psnr": m_fit.get("psnr_mean")}
                if plan is not None:  # how the plan was found: optimisation rounds, coarse fallback used
                    entry["plan_rounds"] = int(plan.timings.get("rounds", 1))
                    entry["plan_fallback"] = bool(plan.timings.get("fallback", 0))
                    entry["plan_kind"] = plan.init_kinds[plan.best_index]  # the sampler kind that seeded the push
                    if planner.max_push_length < sim.max_push_length:  # planned under a ring's shorter limit
                        entry["plan_max_length"] = planner.max_push_length
                if oracle is not None:  # which candidate the simulator preferred, and where the MPC's choice ranked
                    entry["oracle"] = oracle
                if finish is not None:  # the finisher's estimate and choice (plan.finish_stray)
                    entry["finish"] = finish
                steps_log.append(entry)
                if rec:
                    rec.set_time(push=step)
                    rec.log_push(u, label=f"u{step}")
                    rec.log_scalars("episode", {"cost_before": cost_now, "cost_after": cost_after,
                                                "predicted_cost": entry["predicted_cost"], "plan_s": plan_s})
        except KeyboardInterrupt:
            interrupted = True
        # the state error on the Gaussians: h(O_final) fitted cold, as Z_target was, so that the same
        # scene reads (nearly) 0 -- the planner's warm-started fits drift by ~2 mm (state_error_fit)
        gauss, final_fit_s = None, None
        if not interrupted:
            try:
                t0 = time.perf_counter()
                z_final, _ = fit_frame(obs.rgb, obs.depth, cams, recipe.splat, bounds, background=background)
                final_fit_s = time.perf_counter() - t0
                gauss = chamfer_readings(target_means, _means(z_final))
                if rec:
                    rec.set_time(push=len(frames) - 1)
                    rec.log_splats(z_final, path=FINAL_FIT, color_override=FINAL_FIT_COLOR)
            except KeyboardInterrupt:
                interrupted = True
        outside = _outside_report(pos, task, z)
        if progress and outside:
            far = ", ".join(f"{o['distance'] * 1000:.1f}" for o in outside[:8])
            print(f"outside the target: {len(outside)} particle(s), {far}{' ...' if len(outside) > 8 else ''} mm "
                  f"from it", flush=True)
        batches = planner.num_batches(pcfg.num_samples)
        summary = {
            "task": tcfg.name,
            "seed": tcfg.seed,
            "policy": policy,
            "policy_seed": ecfg.policy_seed,
            "success": bool(metrics["success"]),
            "fraction_in_target": metrics["fraction_in_target"],
            "state_error": metrics["state_error"],
            # the final state's Chamfer distance under each reading of sim.tasks.CHAMFER_READINGS
            "state_error_readings": metrics["state_error_readings"],
            # the same readings between the Gaussian means of a cold fit of the last frame and of the
            # target's fit (None when interrupted), and on the planner's own last (warm-started) fit
            "state_error_gaussians": gauss,
            "state_error_fit": metrics["state_error_fit"],
            "final_fit_s": final_fit_s,
            "region_fractions": metrics["region_fractions"],
            "regions": [r.name for r in task.regions],  # redistribute: the pattern's name
            "target_hole": target_hole,
            "outside": outside,
            "steps": len([s for s in steps_log if "error" not in s]),
            "pushes_moving_nothing": sum(1 for s in steps_log if s.get("moved_count", 1) == 0),
            "wall_s": time.perf_counter() - wall0,
            "plan_s": timings["plan_s"],
            "splat_s": timings["splat_s"],
            "sim_s": timings["sim_s"],
            "checkpoint": ckpt_id,
            "plan": {"K": pcfg.num_samples, "N": pcfg.num_iters, "T": pcfg.horizon, "lr": pcfg.lr,
                     "retry_rounds": pcfg.retry_rounds, "batches": batches,
                     # at most this many objects out engage the finisher on this target (0 = off)
                     "finish_stray": finisher.cfg.finish_stray if finisher is not None else 0,
                     # copies of the estimate each finishing candidate was simulated on (a ring's finish_samples_hole)
                     "finish_samples": finisher.cfg.finish_samples if finisher is not None else 1,
                     # the finisher's goal: the task's region(s) (a ring's finish_goal_region_hole) or the fitted support
                     "finish_goal": ("region" if finisher.region is not None else "fitted") if finisher is not None else None,
                     # threads that ran the batches (the plan_s above depend on it, the pushes do not)
                     "batch_threads": planner.group_threads(batches),
                     # the planner's push-length limit on this target where it is shortened (a ring's
                     # plan.hole_max_push_length; each push's log says which limit it was planned under)
                     "max_push_length": pcfg.max_push_length_for(target_hole, sim.max_push_length)},
            "log": steps_log,
        }
        if interrupted:  # only the pushes logged above; the summary says so
            summary["interrupted"] = True
        if ecfg.transitions_dir and pushes_done:
            try:
                summary["transitions"] = str(_save_transitions(
                    ecfg.transitions_dir, summary, frames, pushes_done, part_pos, part_quat))
            except DataError as e:
                if not interrupted:
                    raise
                summary["transitions_error"] = str(e)  # interrupted: keep the partial summary, say what was lost
        if rec:
            rec.log_text("summary", "```json\n" + json.dumps({k: v for k, v in summary.items() if k != "log"}, indent=1)
                         + "\n```", static=True)
    if interrupted:
        raise EpisodeInterrupted(summary)
    return summary
