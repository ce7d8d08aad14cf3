"""Recipe sections ``[plan]`` and ``[episode]``: gradient MPC and closed-loop episodes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from workbench.config import SEED_MAX, spec


@dataclass
class PlanConfig:
    """Gradient MPC (Algorithm 1) over a density-field cost. Lengths in metres."""

    num_samples: int = spec(16, ge=1, help="K: action sequences optimised together (one batched rollout)")
    num_iters: int = spec(10, ge=0, help="N: Adam steps on every sequence")
    horizon: int = spec(1, ge=1, help="T: pushes per sequence")
    lr: float = spec(0.006, gt=0.0, help="Adam step size; pushes are optimised in metres, so ~ metres per step")
    lr_decay: float = spec(0.3, gt=0.0, le=1.0, help="cosine-anneal the step size to lr * lr_decay at the last step")
    # -- initial samples "as a person would push"
    init_mix: tuple[float, float, float] = spec(
        (0.5, 0.3, 0.2), ge=0.0,
        help="relative shares of initial pushes: (stray material -> unfilled target, "
             "through a random Gaussian in a random direction, through the pile centroid)",
    )
    retry_rounds: int = spec(2, ge=0, le=8, help="when no candidate is predicted better than not pushing, "
                             "optimise up to this many more rounds of K fresh samples and keep the best of all "
                             "(such 'least bad' pushes raised the observed cost in 65 % of redistribute and 72 % "
                             "of collect cases). Only for targets of at most retry_max_regions regions. "
                             "Redistribute seeds 0-39: 28/40 vs 24/40 without; 0 = off")
    retry_iters: int = spec(
        0, ge=0, help="Adam steps in each retry round (0 = num_iters, as the first round): fewer make the end "
                      "game's retry rounds cheaper. Redistribute seeds 0-49 at 5: 36/50 vs 41/50 and 37/50 for the "
                      "default's two draws, median replanning only 4 % lower (most pushes take one round)")
    retry_max_regions: int = spec(
        1, ge=0, help="retry rounds run only when the task's target has at most this many regions (0 = always). "
                      "On split (two discs) a push predicted slightly worse than not pushing is usually a "
                      "transfer between the discs that helps (67 % lowered the observed cost), and retries "
                      "replaced it with local touch-ups: split seeds 0-8, 5/9 with retries vs 8/9 without")
    init_rebalance: float = spec(
        0.0, ge=0.0, help="relative share (on init_mix's scale) of initial pushes from where the current density "
                          "most exceeds the target's to the target Gaussian where it falls most short, however "
                          "far apart: moves material between target regions (split, redistribute), which "
                          "nearby-target 'stray' pushes never do")
    init_nudge: float = spec(
        0.5, ge=0.0, help="relative share (on init_mix's scale) of short 'nudge' pushes: the blade put down 1.2-2 cm "
                          "behind a stray Gaussian (farther than 5 mm from every target Gaussian), at a random "
                          "offset along its length, carrying it onto the nearest target Gaussian (the end game: "
                          "the last cubes just outside a region)")
    init_nudge_where: Literal["always", "holes"] = spec(
        "holes", help="which targets get the nudge share: 'always', or 'holes' = only targets with a hole (see "
                      "hole_weight; a ring), so that every other target draws exactly the samples it draws with "
                      "init_nudge = 0. With hole_weight = 2 the 29 rings of redistribute seeds 0-99 give 4/29 "
                      "against 0/29 (a second draw of the samples: 0/29, but fewer stray cubes than without); on "
                      "the lines and corners of seeds 0-39 nudges on every target solved 24/30 against 23/30 "
                      "without (the same machine)")
    nudge_tries: int = spec(
        1, ge=1, le=64, help="each nudge sample is drawn this many times (its blade offset, its distance behind the "
                             "Gaussian and its direction turned by up to nudge_max_turn_deg) and the one whose "
                             "put-down blade covers the fewest Gaussians is kept (ties: the first, the unturned "
                             "draw), so that a nudge out of a ring's hole lands on a gap of the band instead of on "
                             "band cubes. 1 = the plain nudge, with no extra random numbers. 8 on the 29 rings of redistribute seeds "
                             "0-99: 3/29 solved, 144 stray cubes (the plain nudge's first draw: 4/29, 143; its second: 0/29, 235)")
    nudge_max_turn_deg: float = spec(40.0, ge=0.0, le=80.0,
                                     help="the largest turn of a retried nudge's direction (degrees)")
    nudge_overshoot: float = spec(0.0, ge=0.0, le=0.03,
                                  help="a nudge carries its stray Gaussian this much (m) past the nearest target "
                                       "Gaussian, deeper into the target (a cube delivered onto a target Gaussian at "
                                       "the region's edge is as likely to stop just outside). 0 = onto it. 6 mm on "
                                       "the 29 rings of redistribute seeds 0-99: 2/29 solved, 186 stray cubes (0: "
                                       "4/29, 143)")
    init_chord: float = spec(
        0.0, ge=0.0, help="relative share (on init_mix's scale) of 'chord' pushes, only on targets with a hole (a "
                          "ring): a Gaussian lying in the hole is carried out sideways -- the blade laid along the "
                          "line from the hole's centre through it (a chord of the hole, as near a diameter as still "
                          "covers the Gaussian) and moved across that line until the Gaussian has crossed the "
                          "hole's edge -- so a straight blade longer than the hole is wide reaches into the band "
                          "only at its two ends and moves band material along the band, not out of it. Scenes "
                          "with nothing in the hole get a nudge instead. 0 = none (no extra random numbers). 0.5 on the 29 rings of "
                          "redistribute seeds 0-99: 1/29 solved, 119 stray cubes (default: 4/29, 143; its second "
                          "draw 0/29, 235)")
    fallback_coarse_scale: float = spec(
        0.0, ge=0.0, help="> 0: when no candidate is predicted better than not pushing, optimise one more round "
                          "of K fresh samples on the cost plus a coarse term at this scale (m; see coarse_scale) "
                          "and execute its best. 0 = off")
    approach_distance: float = spec(0.025, ge=0.0, help="initial pushes start this far behind the material")
    init_jitter: float = spec(0.005, ge=0.0, help="std of the random offset of initial start/end points")
    # -- density field d(x) and cost c = mean_P |d - d_target|^2
    query_spacing: float = spec(
        0.01, gt=0.0, help="pitch of the query grid P over the workspace; keep it <= ~2.5 density_min_scale "
                           "or the sampled field aliases")
    query_heights: tuple[float, ...] = spec(
        (0.005,), help="heights (z) of the query grid layers; e.g. (0.005, 0.015) also sees a second layer")
    query_margin: float = spec(0.05, ge=0.0, help="the query grid extends this far beyond the workspace; keep it "
                               ">= splat.region_margin (4 cm), or pushing material off the grid lowers the cost")
    density_min_scale: float = spec(0.012, ge=0.0, help="s_min: covariance floor Sigma + s_min^2 I")
    density_cutoff_sigmas: float = spec(5.0, gt=0.0, help="k: a Gaussian's support is its m <= k ellipsoid")
    density_cutoff_radius: float = spec(0.0, ge=0.0, help="> 0: fixed support radius (m) instead of k sigma")

    outside_weight: float = spec(
        0.0, ge=0.0, help="> 0: query points where the target has no material (density <= outside_level x its "
                          "peak) count 1 + outside_weight times in the cost's mean, so material left outside the "
                          "target weighs more than shape differences inside it. 0 = the paper's uniform mean")
    outside_level: float = spec(0.05, gt=0.0, lt=1.0, help="fraction of the target's peak density below which a "
                                "query point is outside the target")

    # -- second, blurred density term (on by default): a signal for material far from the target
    coarse_scale: float = spec(
        0.04, ge=0.0, help="> 0: add a second density field with covariance floor s = coarse_scale (m) on a grid of "
                           "pitch coarse_scale / 2; its cost, normalised by the target's energy at each scale, is "
                           "added with coarse_weight. The fine cost alone is flat for material farther than ~3 "
                           "density_min_scale from the target, so a split disc far from the pile exerts no pull and "
                           "the nearer one is overfilled. 0 = off (the paper's single-scale cost)")
    coarse_weight: float = spec(1.0, ge=0.0, help="weight of the coarse term relative to the fine one")
    balance_weight: float = spec(
        8.0, ge=0.0, help="> 0: add balance_weight * E_fine * sum_c max(t_c - balance_slack - f_c, 0)^2 where the "
                          "target has two or more regions: the workspace is split into one cell per target region "
                          "(nearest region), f_c / t_c the state's / target's fraction of the fine field's mass in "
                          "cell c, E_fine = mean square of the target's fine density. Material pays as soon as it "
                          "crosses into the short region's cell, so a transfer longer than one push can start. "
                          "Split tuning seeds (2e6+i), discs >= 18 cm apart: 11/12 vs 2/12 without (symmetric form, "
                          "weight 2: 8/12). 0 = off")
    balance_slack: float = spec(
        0.1, help=">= 0: the balance term charges only a cell's shortfall beyond this share, "
                   "sum_c max(t_c - balance_slack - f_c, 0)^2, so it is silent once every region holds nearly its "
                   "share and the end game is left to the other terms (the symmetric form at weight 2 lost end games: "
                   "4/10 vs 9/10 on the first 10 evaluation seeds); < 0: the symmetric sum_c (f_c - t_c)^2")
    balance_level: float = spec(0.2, gt=0.0, lt=1.0, help="a target region is where its fine density exceeds this "
                                "fraction of its peak")
    balance_min_share: float = spec(0.1, ge=0.0, lt=1.0, help="target regions with less of its mass than this are "
                                    "not cells of the balance term (stray fitted Gaussians)")
    coarse_cutoff_sigmas: float = spec(3.0, gt=0.0, help="k of the coarse field")

    # -- sharp "leak" term (on by default): material just outside the target's support
    leak_weight: float = spec(
        1.0, ge=0.0, help="> 0: add a term for material outside the target, on a second, sharp density field "
                          "(floor leak_scale, grid pitch leak_spacing); its points where the target's sharp "
                          "density is below leak_level x its peak are 'outside'. The 12 mm fine field blurs a "
                          "region's edge by ~2 cm, so a cube a few mm outside costs about as much as one inside; "
                          "the sharp field's support ends near the edge of the target arrangement. Scaled by the "
                          "fine cost's target energy. 0 = off (the paper's cost)")
    leak_kind: Literal["mass", "squared", "capped"] = spec(
        "mass", help="mass: the material of Z_0 not predicted inside the target, (M(Z_0) - M_inside(Z_T)) / "
                     "M(target), M = mean density over the leak grid: moving, spreading, lifting or losing "
                     "material outside changes nothing; squared: mean of d^2 over the outside points / the "
                     "target's mean d^2, which also falls when material outside is spread out, lifted off the "
                     "query layer or pushed off the grid (far piles were scattered instead of brought in); "
                     "capped: the target's credit minus the state's, credit = mean over the inside points of "
                     "min(d, cap), cap = the target's sharp density smoothed over leak_cap_width: material "
                     "inside earns credit only up to the target's local density, so overfilling one split "
                     "region earns nothing and its surplus may leave it for free")
    leak_cap_width: float = spec(0.02, gt=0.0, help="capped leak term: width (m) of the box over which the "
                                 "target's sharp density is averaged into the cap (smooths the cube-sized lumps)")
    leak_scale: float = spec(0.004, gt=0.0, help="s_min of the leak field (m)")
    leak_spacing: float = spec(0.005, gt=0.0, help="pitch of the leak field's grid (m); <= ~2.5 leak_scale")
    leak_cutoff_sigmas: float = spec(3.0, gt=0.0, help="k of the leak field: a penalty needs no 5-sigma tails, and "
                                     "each Gaussian then visits ~2.5x fewer grid points")
    leak_level: float = spec(0.05, gt=0.0, lt=1.0, help="fraction of the target's sharp peak density below which "
                             "a leak-grid point is outside the target")
    hole_weight: float = spec(2.0, ge=0.0, help="> 0: charge material in the target's holes (its outside points on "
                              "the leak grid that no path of outside points joins to the grid's edge: a ring's "
                              "hole) this much more, as the leak term charges material outside, on top of it: a "
                              "one-push planner otherwise trades cubes carried into a hole, which the blade can "
                              "hardly reach again, for cubes brought in from beyond. 0 = off; no effect on "
                              "targets without a hole")
    hole_seal: float = spec(0.01, ge=0.0, help="the target's support is closed by a box of this half-width (m) "
                            "before its holes are found, so a hole is not lost through a narrow break in the band")
    hole_max_push_length: float = spec(
        0.0, ge=0.0, help="> 0: on a target whose fitted support has a hole (redistribute's ring), the planner's "
                          "pushes are at most this long (m) on the pushes where the finisher's object estimate "
                          "counts at most hole_cap_stray objects outside the target (the simulator's "
                          "max_push_length otherwise, elsewhere, and where this is longer). The model over-promises "
                          "long pushes through a nearly built ring: over three draws of the 29 rings, pushes of "
                          ">= 10 cm with <= 12 cubes estimated out lost a mean 4.2 cubes each for the target, "
                          "4-8 cm ones gained; with more out, long pushes gained. In closed loop (8 cm, the 29 "
                          "rings of policy seed 2) it does not help: 3/29 against 5/29, 4.6 cubes out against 4.3 "
                          "(the destructive pushes get shorter, not fewer). 0 = off")
    hole_cap_stray: int = spec(
        12, ge=0, help="hole_max_push_length applies where the finisher's object estimate counts at most this many "
                       "objects outside the target; 0 = on every push (also where the finisher is off: "
                       "finish_stray = 0 leaves no estimate). On every push, 8 cm: 0/6 rings of policy seed 2, "
                       "0.88 in target against 1/6 and 0.92 (stopped): the pile is spread into the band by "
                       "long pushes")
    candidate_groups: int = spec(
        2, ge=1, le=64, help="the K candidates are optimised as this many independent batches (K split evenly), "
                             "run side by side on up to group_threads threads. Every candidate's maths is the same; "
                             "the batch size changes float rounding only (~1e-8 m in the model's outputs). Idle "
                             "2-core machine: demo median replanning 1.59 s with 2 batches on 2 threads against "
                             "2.38 s for one batch of 16 (same hour, same pushes). 1 = one batch (the planner "
                             "before 2026-12-16)")
    group_threads: int = spec(
        0, ge=0, le=64, help="threads that run the candidate batches: 0 = one per batch, at most the CPUs this "
                             "process may keep busy (workbench eval gives each worker cpus // workers). The "
                             "threads never change the result, only how fast it comes")
    threads: int = spec(1, ge=0, le=64, help="torch intra-op threads while planning (0 = leave as is). With the "
                        "passive OpenMP waiting that workbench sets, 1 thread is faster than 2 (2.2 s vs 2.7 s "
                        "per plan, idle 2-core machine) and does not stall next to other processes")
    # -- where the pusher is put down
    landing_weight: float = spec(
        1.0, ge=0.0, help="a push whose pusher would be put down on material is scored as this many times the "
                          "cost of not pushing worse; 0 = off (the simulator pins such cubes into the table)")
    landing_margin: float = spec(0.006, ge=0.0, help="a Gaussian this close (m) to the put-down blade is under it. "
                                 "Against true footprints (benchmarks/bench_landing.py): 6 mm saturates every "
                                 "landing and 15 % of the pushes put down clear (most within 5 mm of a cube); "
                                 "2 mm saturates 97 % of the landings and none of the clear ones")
    landing_count: float = spec(3.0, gt=0.0, help="Gaussians under the blade at which the landing penalty is full")
    # -- pushes that touch nothing
    contact_gate: bool = spec(
        False, help="a push whose blade sweeps past every Gaussian (none within contact_margin of the swept "
                    "rectangle) moves nothing: the planner's prediction of it is Z unchanged, whatever the "
                    "model says (soft in u, sigmoids of softness 0.4 mm, so the gradient can still pull a "
                    "blade onto material). The model predicts motion for Gaussians a few mm beside the "
                    "blade, and the optimiser finds such "
                    "pushes: in the split demo 4 of 20 executed pushes moved no cube (<= 0.3 mm), each "
                    "predicted to lower the cost by 4-16 %")
    contact_margin: float = spec(0.0015, ge=0.0, help="contact gate: a Gaussian centre this close (m) to the swept "
                                 "rectangle is touched. Demo and a ring episode (40 pushes): the pushes that moved "
                                 "no cube had their nearest Gaussian 3.0-11.3 mm from it, the others 0-1.8 mm")
    contact_count: float = spec(0.5, gt=0.0, help="contact gate: opacity-weighted Gaussians in the swept rectangle "
                                "at which the push counts as fully touching (the gate is linear below it)")
    contact_weight: float = spec(0.0, ge=0.0, help="contact gate: a push that touches nothing is also scored this many "
                                 "times the cost of not pushing worse (as the landing penalty), so it is chosen only "
                                 "when every other candidate is predicted worse still; 0 = it scores as not pushing, "
                                 "and the planner picks it whenever every push that touches material is predicted "
                                 "to do harm")
    # -- how far the model is trusted
    length_penalty: float = spec(
        0.0, ge=0.0, help="> 0: a push longer than length_free is charged this fraction of the cost of not pushing, "
                          "rising linearly to the full fraction at the maximum push length (summed over the steps). "
                          "The model over-promises long pushes through placed material (trained on 4-12 cm pushes; "
                          "on redistribute, pushes of 9-15 cm after the third were predicted to lower the cost by "
                          "7-12 % of it more than they did, and on the ring they raised it in 46-68 % of cases), so "
                          "a shorter push with the same prediction is preferred. "
                          "0.15 raised the ring's fraction in target (0.84 vs 0.74, redistribute seeds 0-39) but "
                          "starved split of its long transfers between the discs, so it is off. 0 = off")
    length_free: float = spec(0.08, ge=0.0, help="pushes up to this long (m) pay no length penalty")
    # -- end-game finisher: candidates simulated on the perceived state (workbench.planning.finisher)
    finish_stray: int = spec(
        3, ge=0, help="> 0: when at most this many objects, estimated from the fitted Gaussians (k-means, one "
                      "cluster per object), lie outside the fitted target's support, the push is chosen by "
                      "simulating finishing candidates (each stray object carried toward the nearest point "
                      "inside the target) and the MPC's own choice on a physics scene built from those "
                      "estimates, keeping the best simulated outcome. Not the paper's method; only for targets "
                      "of at most finish_max_regions regions. 3 (the default, with the cheap twin: "
                      "finish_samples = 1, finish_lift = 0.025, finish_iterations = 20) on redistribute seeds "
                      "0-99: 73/100 solved against 59/100 with 0 (McNemar p = 0.001), engaged on 19 % of the "
                      "pushes, median replanning 1.07x the plain MPC's pushes (the object estimate that counts "
                      "the stray cubes, ~0.15 s). 8: 72/100 at a median 7.5 s (full twin), 70/100 at 4.4 s (cheap "
                      "twin; recipes/eval-finisher.toml, eval-finisher-cheap.toml). 0 = off: the gradient MPC alone")
    finish_stray_hole: int = spec(
        8, ge=0, help="> 0: on a target whose fitted support has a hole (redistribute's ring; the test of "
                      "hole_weight and init_nudge_where = 'holes'), the finisher engages with up to this many "
                      "objects estimated out instead of finish_stray. The ring's failures plateau with 4-13 cubes "
                      "out and the estimate counts ~2 more than are truly out there (4.5 where 2-3 are), so at "
                      "finish_stray = 3 it engages on a fifth of the ring's near misses (lines / corners: 70-90 %); "
                      "finish_stray = 8 solved 18/87 rings over three draws against 11/87 at 3, and 65/71 lines "
                      "and corners against 68/71. Rings only, with the default elsewhere (two draws): 7/58 rings "
                      "against the default's 10/58 on the same seeds, ~1 cube fewer out, ring median replanning "
                      "3.2 s against 2.1 s; with finish_samples_hole = 3 it is the default since schema 7 (see there). "
                      "0 = finish_stray everywhere (the default until schema 7)")
    finish_full_twin_hole: bool = spec(
        False, help="on a target whose fitted support has a hole (the ring), the finisher's twin is the full "
                    "simulator (finish_lift and finish_iterations as 0: the simulator's 6 cm lift and 50 solver "
                    "iterations) instead of the cheap one; every other target keeps the cheap twin. With "
                    "finish_stray_hole = 8, two draws of the 29 rings of redistribute seeds 0-99: 8/29 and 4/29 "
                    "against the default's 5/29 and 5/29 (rows 77 and 72 of 100 against 74 and 73), at 1.5-2x "
                    "the ring's replanning time, so it is off")
    finish_samples_hole: int = spec(
        3, ge=0, le=16, help="> 0: on a target whose fitted support has a hole (the ring), the finisher "
                             "simulates every candidate on this many copies of the estimate instead of "
                             "finish_samples (see there); every other target keeps finish_samples. With "
                             "finish_stray_hole = 8, six draws of the 29 rings of redistribute seeds 0-99: "
                             "39/174 against the default's 25/174 (McNemar p = 0.049) and the full twin's 34/174 "
                             "on the same draws; two more draws as a replication 14/58 against 7/58, so 53/232 "
                             "against 32/232 over eight (p = 0.006), ~73/100 on redistribute, at ~3x the "
                             "simulation where it engages (a median 5-8 s per engaged ring push); the default "
                             "since schema 7, with finish_stray_hole = 8. 0 = finish_samples everywhere (the "
                             "default until schema 7)")
    finish_max_regions: int = spec(
        0, ge=0, help="the finisher runs only where the task's target has at most this many regions; 0 = on every "
                      "target (the default since schema 6). 1 (schema 5) kept it off split, where without "
                      "finish_share_weight and finish_transfers its score ignores the per-disc share and it "
                      "fills the nearer disc (seeds 0-7, finish_stray = 8: 3/8 against 4/8 without)")
    finish_candidates: int = spec(24, ge=1, help="finisher: at most this many finishing pushes per step "
                                  "(6 per stray object, farthest first), besides the MPC's choice")
    finish_spacing: float = spec(0.0025, gt=0.0, help="finisher: pitch (m) of the grid of the target's support "
                                 "(the leak field's 5 mm is coarse for a cube that misses by a few mm)")
    finish_samples: int = spec(1, ge=1, le=16, help="finisher: every candidate is simulated on this many copies of "
                               "the estimated objects (random yaws; from the second on, positions moved by "
                               "finish_jitter) and scored by the mean outcome; that many times the simulation. More "
                               "copies on the ring only are measured under finish_samples_hole")
    finish_jitter: float = spec(0.0015, ge=0.0, help="finisher: std (m, per axis in the plane) of the copies' "
                                "position noise (the estimate is off by a median ~1.5 mm)")
    finish_reach: float = spec(0.025, ge=0.0, help="finisher: objects farther than this (m) from the blade's swept "
                               "rectangle are held static in a candidate's simulation")
    finish_depth: float = spec(0.007, ge=0.0, help="finisher: a push carries its object this far (m) inside the "
                               "support's edge")
    finish_margin: float = spec(0.0, ge=0.0, help="finisher: an object whose centre is less than this (m) inside "
                                "the fitted support counts as outside (the support is the sharp density's, "
                                "a few mm wider than the region). 0.003 counted 10-20 cubes of finished rings "
                                "as stray, more than finish_stray, so the finisher seldom engaged (2/11 rings "
                                "vs 5/11 at 0)")
    finish_hole_weight: float = spec(1.0, ge=1.0, le=10.0, help="finisher: an object in a hole of the target's "
                                     "support (outside it and enclosed by it: the inside of redistribute's ring) "
                                     "counts this many times in the simulated score. Such an object needs a push "
                                     "from inside the hole, where the 10 cm blade (wider than the ring's 9 cm "
                                     "hole) also sweeps the band, while one outside the outer edge is pushed back "
                                     "by a short push from outside; 1 weighs them alike, so a push that brings "
                                     "one in from the hole and leaves two just past the outer edge scores worse "
                                     "than doing nothing. Acts only on targets with a hole (for_target). 2 with "
                                     "the schema-7 default, three draws of the 29 rings of redistribute seeds "
                                     "0-99: 20/87 solved against 20/87 (12 each alone), 131 cubes left in the "
                                     "hole against 164 but 171 past the outer edge against 112 (outer strays are "
                                     "not cheap to clear), state error +0.5 mm; so it is off. 1 = off")
    finish_share_weight: float = spec(0.1, ge=0.0, help="finisher: > 0 adds this (m) times the share shortfall of "
                                      "the target support's parts to the simulated score (split: a disc holding less "
                                      "than the target's share less balance_slack of the objects); the finisher "
                                      "otherwise fills the nearest disc and can leave the other short. Only on "
                                      "targets of several regions (for_regions drops it on one). 0 = off")
    finish_transfers: bool = spec(True, help="finisher, with finish_share_weight > 0 (the shares its pushes are "
                                  "scored on; without it they do nothing) on a target of several "
                                  "parts (split's discs): also proposes pushes that carry the objects nearest a "
                                  "part short of its share (outside every part, or in a part over its share) into "
                                  "it, and engages also when no object is out but a part is short (at most "
                                  "finish_stray out). Its finishing pushes otherwise carry each stray object to the "
                                  "nearest disc only, and a split that ends 0.68 / 0.28 with two cubes out stays "
                                  "there. Only on targets of several regions (for_regions drops it on one)")
    finish_yaw: bool = spec(False, help="finisher: simulate the objects at yaws estimated from the fit (the rotation "
                            "of each cluster's smallest outline) instead of random ones. A median 0.3 deg off "
                            "on synthetic cube surfaces of 24 points, but 16 deg on fitted ring end states (~6 "
                            "Gaussians per cube; random yaws: 22 deg, benchmarks/bench_finisher_yaw.py): too few "
                            "Gaussians to see a cube's outline, so it is off")
    finish_lift: float = spec(0.025, ge=0.0, help="finisher: the twin's pusher comes down from and lifts to this "
                              "height (m) instead of sim.lift_height (6 cm); 0 = the simulator's. 0.025 clears "
                              "a second layer and cuts a simulated push to 0.70x (benchmarks/bench_finisher_twin.py)")
    finish_iterations: int = spec(20, ge=0, help="finisher: the twin's solver iterations per physics step instead "
                                  "of sim.solver_iterations (50); 0 = the simulator's. With finish_lift = 0.025, "
                                  "20 cuts a simulated push to 0.35x; on 8 ring end states its pick matched the "
                                  "full twin's 3/8 times, as often as a full twin whose pusher starts 0.1 mm "
                                  "higher (2/8): the pushes are chaotic (benchmarks/bench_finisher_twin.py)")
    finish_skip_mpc: bool = spec(False, help="finisher: when it engages, only its own candidates are simulated "
                                 "and the gradient MPC does not plan that push (it still plans when the finisher "
                                 "has no candidate); saves the MPC's time in the end game (an engaged push 1.2x "
                                 "a plain one instead of 2.3x), but solved 0 of the first 14 rings against 4 "
                                 "with the MPC's push among the candidates, so it is off")
    finish_true_state: bool = spec(False, help="finisher, a diagnostic (reads the simulator's true state: not a "
                                   "method): the objects it counts out and builds its twin from are the true "
                                   "poses instead of those estimated from the fitted Gaussians (the first copy "
                                   "at the true orientations, further copies jittered about them as about an "
                                   "estimate); the target's support stays the fitted one. What an exact object "
                                   "estimate would buy the finisher")
    finish_goal_region: bool = spec(False, help="finisher: the goal it counts objects out of, aims its candidates "
                                    "into and scores them on is the task's target region(s) -- the goal given as a "
                                    "shape in the table plane, as a user who draws it would give it -- instead of "
                                    "the support of the fitted target Gaussians, which reaches a few mm past the "
                                    "region in places and hugs the target's own cubes in others (40 % of the cubes "
                                    "failed rings leave out lie inside it: benchmarks/bench_support_misses.py). The "
                                    "gradient MPC still plans on Z_target alone. Not the paper's interface (its "
                                    "goal is a target observation); on every target it is off by default, on a "
                                    "ring finish_goal_region_hole (on since schema 8) sets it")
    finish_goal_region_hole: bool = spec(True, help="on a target whose fitted support has a hole (the ring), the "
                                         "finisher's goal is the task's target region(s), as with "
                                         "finish_goal_region there (see there); every other target keeps the "
                                         "fitted support. The gradient MPC plans on Z_target alone everywhere. "
                                         "Six draws of the 29 rings of redistribute seeds 0-99: 16, 10, 12, 14, "
                                         "10 and 9 of 29 against the schema-7 default's 4, 6, 10, 9, 7 and 3 "
                                         "(McNemar 44 to 12, p = 0.00002), so 473/600 against 441/600 on "
                                         "redistribute "
                                         "(benchmarks/bench_pooled.py --hole-rows); on lines and "
                                         "corners the region changed nothing measurable (68/71 against 69/71), "
                                         "so it is the ring's only. The default since schema 8; False = the "
                                         "paper's interface, the goal read from the target observation alone "
                                         "(recipes/eval-paper-goal.toml; the default until schema 8)")
    finish_goal_erode: float = spec(0.0, ge=0.0, le=0.02, help="finisher: > 0 = the fitted target's support it "
                                    "counts objects out of, aims its candidates into and scores them on is eroded "
                                    "by a box of this half-width (m, rounded to whole columns of finish_spacing): "
                                    "the support at leak_level reaches past the target's objects by their half "
                                    "size and the Gaussians' spread, so an object just outside the region is on it "
                                    "(on the 29 rings of redistribute seeds 0-99, 9 % of its columns lie outside "
                                    "the region, and 49 of the 108 cubes the schema-7 default's failures leave "
                                    "out lie inside it; eroded by one 2.5 mm column, 1.5 % and 6 of 108, "
                                    "missing 22 % of the region against 8 %: benchmarks/bench_goal_supports.py). The goal is still read from Z_target alone "
                                    "(unlike finish_goal_region), but the eroded support misses the band's "
                                    "edges where the target's cubes are sparse, so cubes inside the region count "
                                    "as out: 11 'out' at the end of rings with 5 out, and at finish_stray_hole = 8 it seldom "
                                    "engaged; at 16 it solved 0 of the first 7 rings (the default 0, the region "
                                    "goal 4 of those 7; 28 cubes left out against 21 and 8), so it is off. 0 = "
                                    "the support as fitted. Not with finish_goal_region (the region is not "
                                    "eroded; on a ring finish_goal_region_hole replaces it)")
    finish_goal_level: float = spec(0.0, ge=0.0, lt=1.0, help="finisher: > 0 = the support its candidates aim "
                                    "into and its simulated outcomes are scored on is the target's sharp density "
                                    "above this fraction of its peak (tighter than leak_level's, which still counts "
                                    "the stray objects that engage it), and it also engages when no object is out "
                                    "of the counting support but some are out of this one: the counting support "
                                    "reaches a few mm past the region, where 40 % of the cubes failed rings leave "
                                    "out lie (benchmarks/bench_support_misses.py). 0.15 on the 29 rings of redistribute "
                                    "seeds 0-99 (cheap twin): 3/29 solved against 5/29 at 0 (McNemar p = 0.73), "
                                    "130 cubes left out against 105, so it is off. 0 = the counting support")
    finish_workers: int = spec(0, ge=0, le=16, help="finisher: simulate the candidates on at most this many twins, "
                               "this process's and spawned processes (the same outcomes as one); 0 = as many as "
                               "the CPUs this process may keep busy (workbench.threads.cpu_share: both cores in a "
                               "single episode on 2 cores, one per trial under `workbench eval --workers 2`)")

    def for_regions(self, num_regions: int) -> "PlanConfig":
        """This section as the planner runs it on a target of ``num_regions`` regions: the retry rounds
        are dropped when there are more than ``retry_max_regions`` (> 0) of them, the finisher when there
        are more than ``finish_max_regions`` (> 0), the balance term and the finisher's shares
        (``finish_share_weight``, ``finish_transfers``) when there is only one (they are constant there)."""
        out = self
        if self.retry_rounds and 0 < self.retry_max_regions < num_regions:
            out = dataclasses.replace(out, retry_rounds=0)
        if self.finish_stray and 0 < self.finish_max_regions < num_regions:
            out = dataclasses.replace(out, finish_stray=0)
        if self.balance_weight and num_regions <= 1:
            out = dataclasses.replace(out, balance_weight=0.0)
        if (self.finish_share_weight or self.finish_transfers) and num_regions <= 1:  # no shares to keep
            out = dataclasses.replace(out, finish_share_weight=0.0, finish_transfers=False)
        return out

    def for_target(self, has_hole: bool) -> "PlanConfig":
        """This section as the finisher runs it on a fitted target with (``has_hole``) or without a
        hole: on a target with one, ``finish_stray_hole`` (> 0) replaces ``finish_stray`` and
        ``finish_full_twin_hole`` sets the full twin, ``finish_samples_hole`` (> 0) replaces
        ``finish_samples`` and ``finish_goal_region_hole`` sets ``finish_goal_region`` (the finisher off
        stays off); on a target without one ``finish_hole_weight``
        is 1 (it has nothing to weigh)."""
        if not has_hole and self.finish_hole_weight != 1.0:  # no hole, nothing to weigh
            return dataclasses.replace(self, finish_hole_weight=1.0)
        if not (self.finish_stray and has_hole):
            return self
        changes: dict = {}
        if self.finish_stray_hole:
            changes["finish_stray"] = self.finish_stray_hole
        if self.finish_full_twin_hole:
            changes.update(finish_lift=0.0, finish_iterations=0)
        if self.finish_samples_hole:
            changes["finish_samples"] = self.finish_samples_hole
        if self.finish_goal_region_hole:
            changes["finish_goal_region"] = True
        return dataclasses.replace(self, **changes) if changes else self

    def max_push_length_for(self, has_hole: bool, sim_max: float, stray: int | None = None) -> float:
        """The planner's push-length limit on a fitted target with (``has_hole``) or without a hole, at a
        push where the finisher's estimate counts ``stray`` objects out (None: no estimate):
        ``hole_max_push_length`` (> 0) on a ring where it is shorter than the simulator's ``sim_max``, when
        ``stray`` <= ``hole_cap_stray`` (or that is 0, or there is no estimate)."""
        late = self.hole_cap_stray == 0 or stray is None or stray <= self.hole_cap_stray
        if has_hole and late and 0 < self.hole_max_push_length < sim_max:
            return self.hole_max_push_length
        return sim_max

    def check(self) -> str | None:
        always = self.init_nudge if self.init_nudge_where == "always" else 0.0
        if sum(self.init_mix) + self.init_rebalance + always <= 0:
            return ("init_mix needs a positive share" + (" (the nudge share alone applies only to targets with a "
                                                          "hole)" if self.init_nudge > 0 else ""))
        if not self.query_heights:
            return "query_heights needs at least one height"
        if self.finish_goal_erode > 0 and self.finish_goal_region:
            return "finish_goal_erode erodes the fitted support, which finish_goal_region replaces: set one of them"
        return None


HOLE_FIELDS = {"finish_stray_hole": 0, "finish_full_twin_hole": False, "finish_samples_hole": 0,
               "finish_goal_region_hole": False}
"""The [plan] fields that :meth:`PlanConfig.for_target` folds into the finisher's settings on a target
with a hole (the ring), each with its value that changes nothing: a row that differs from another
only in them plans every target without a hole alike (``workbench.evaluation.compose``)."""

PLANNING_POLICIES = ("mpc", "oracle", "sweep")  # the episode policies that run the planner ([plan])
MODEL_POLICIES = ("mpc", "oracle")  # ... and those of them that plan with a checkpoint


@dataclass
class EpisodeConfig:
    max_pushes: int = spec(20, ge=1, help="stop after this many pushes (or on success); Ravens and Dyn-Res "
                           "allow 20. With 10: success 0.45 / 0.10 / 0.15 instead of 0.75 / 0.35 / 0.35 "
                           "(collect / split / redistribute, seeds 0-19, without the leak term)")
    policy: Literal["mpc", "random", "heuristic", "sweep", "oracle"] = spec(
        "mpc", help="mpc = gradient MPC with the GNN; random / heuristic = baselines without a model; sweep = the "
                    "same MPC with an analytic model instead of the GNN (the blade carries what it sweeps to its "
                    "front face; a baseline, no checkpoint); oracle = "
                    "a diagnostic: the MPC's choice and its K final candidates are each tried in the simulator "
                    "and the best true outcome is kept (reads the true state: an upper bound, not a method)")
    checkpoint: str = spec("", help="'' = the checkpoint shipped with the package")
    policy_seed: int = spec(0, ge=0, le=SEED_MAX, help="the policy's own random stream (the MPC's sampled pushes, the random and "
                            "heuristic baselines' draws); 0 = the stream of every committed row. Another value "
                            "replays the same task (pile, target, cameras) with other samples: repeated "
                            "trials of one seed measure how much of an outcome is the draw")
    summary: str = spec("", help="write the summary JSON here")
    transitions_dir: str = spec("", help="also write the episode's fits Z_0..Z_T, executed pushes and particle "
                                "states as one D_GS episode in this directory (workbench train reads it: the "
                                "planner's own transitions, DAgger-style); '' = off. Changes no push")
