"""``workbench``: a thin Typer shell over the stage APIs.

Every named option maps to a recipe field (shown in each option's help); any other field is set
with ``--set section.field=value``. Each output directory stores its resolved ``config.toml``.
"""

from __future__ import annotations

import statistics

from pathlib import Path

import typer

from workbench.cli.common import PolicySeedOpt, RecipeOpt, RecordOpt, SetOpt, echo_kv, raise_missing, resolve, stage

app = typer.Typer(
    name="workbench",
    help="Gaussian-splatting visual MPC of granular media: collect -> splat -> train -> episode / eval, "
    "every stage recorded to Rerun (.rrd).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


# the recipe in recipes/ each command resolves on when given no --recipe (None: the built-in defaults)
RECIPE_COMMANDS = {"collect": "collect", "splat": "splat", "train": "train", "rollout": None,
                   "compare": None, "episode": "episode", "eval": "eval"}


@app.command()
@stage
def collect(
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    episodes: int = typer.Option(None, help="collect.episodes"),
    steps: int = typer.Option(None, help="collect.steps (pushes per episode)"),
    out: str = typer.Option(None, help="collect.out"),
    seed: int = typer.Option(None, help="collect.seed"),
    workers: int = typer.Option(None, help="collect.workers"),
    resume: bool = typer.Option(None, "--resume/--no-resume", help="collect.resume"),
    record: str = RecordOpt,
):
    """Simulate random pushes and store D_RGBD = {(O_t, u_t, O_t+1)}."""
    from workbench.recording.layout import Recorder
    from workbench.sim.cameras import make_rig
    from workbench.sim.collect import collect as run

    r = resolve(recipe, sets, RECIPE_COMMANDS["collect"],
                collect=dict(episodes=episodes, steps=steps, out=out, seed=seed,
                             workers=workers, resume=resume),
                record=dict(path=record))
    with Recorder(r.record.path or None, "collect", r.record, name=f"collect {r.collect.out}",
                  cameras=make_rig(r.cameras, r.sim), recipe=r) as rec:
        summary = run(r, recorder=rec)
    echo_kv(f"collected into {r.collect.out}", summary)


@app.command()
@stage
def splat(
    data_dir: Path = typer.Argument(..., help="a D_RGBD directory written by `workbench collect`"),
    out: str = typer.Option(None, help="splat.out (the D_GS directory)"),
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    workers: int = typer.Option(None, help="splat.workers"),
    resume: bool = typer.Option(None, "--resume/--no-resume", help="splat.resume"),
    record: str = RecordOpt,
):
    """Fit Gaussians to every frame: D_RGBD -> D_GS = {(Z_t, u_t, Z_t+1)}."""
    from workbench.data.rgbd import RGBDDataset
    from workbench.perception.splat import splat as run
    from workbench.recording.layout import Recorder

    r = resolve(recipe, sets, RECIPE_COMMANDS["splat"], splat=dict(out=out, workers=workers, resume=resume),
                record=dict(path=record))
    cams = RGBDDataset(data_dir).cameras
    with Recorder(r.record.path or None, "splat", r.record, name=f"splat {data_dir}", cameras=cams, recipe=r) as rec:
        summary = run(data_dir, r, recorder=rec)
    echo_kv(f"splatted {data_dir} into {r.splat.out}", summary)


@app.command()
@stage
def train(
    gs_dirs: list[Path] = typer.Argument(..., help="one or more D_GS directories written by `workbench splat`, "
                                             "read as one dataset (train.extra_data adds more)"),
    out: str = typer.Option(None, help="train.out (the run directory)"),
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    epochs: int = typer.Option(None, help="train.epochs"),
    resume: bool = typer.Option(None, "--resume/--no-resume", help="train.resume"),
    record: str = RecordOpt,
):
    """Train the GNN dynamics f(Z_t, u_t) on D_GS; checkpoints under OUT/checkpoints."""
    from workbench.dynamics.train import train as run
    from workbench.recipe import save_resolved
    from workbench.recording.layout import Recorder

    for gs_dir in gs_dirs:
        if not Path(gs_dir).is_dir():
            raise_missing(gs_dir)
    r = resolve(recipe, sets, RECIPE_COMMANDS["train"], train=dict(out=out, epochs=epochs, resume=resume),
                record=dict(path=record))
    with Recorder(r.record.path or None, "train", r.record, name=f"train {r.train.out}", recipe=r) as rec:
        def on_metrics(step, metrics):
            rec.set_time(step=step)
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and k not in ("epoch", "step"):
                    rec.log_scalar(k if "/" in k else f"train/{k}", v)

        final = run(gs_dirs, r.train.out, r.model, r.train, on_metrics=on_metrics, resume=r.train.resume)
    save_resolved(r, r.train.out)
    echo_kv(f"trained {r.train.out}", {k: v for k, v in final.items() if isinstance(v, (int, float))})


DataOpt = typer.Option(None, "--data", help="rollout.data (a D_GS directory)")
EpisodeOpt = typer.Option(None, help="rollout.episode (episode index)")
StepsOpt = typer.Option(None, help="rollout.steps (pushes to roll out; 0 = the whole episode)")


@app.command()
@stage
def rollout(
    checkpoint: Path = typer.Argument(..., help="a checkpoint file or run directory"),
    data: str = DataOpt,
    episode: int = EpisodeOpt,
    steps: int = StepsOpt,
    record: str = RecordOpt,
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
):
    """Open-loop rollout of one checkpoint from an episode's Z_0 under its recorded pushes."""
    _compare("rollout", [checkpoint], data, episode, steps, record, recipe, sets)


@app.command()
@stage
def compare(
    checkpoints: list[Path] = typer.Argument(..., help="two or more checkpoints (files or run directories)"),
    data: str = DataOpt,
    episode: int = EpisodeOpt,
    steps: int = StepsOpt,
    record: str = RecordOpt,
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
):
    """Roll out several checkpoints side by side in ONE recording, with a per-step error table."""
    if len(checkpoints) < 2:
        from workbench.errors import ConfigError

        raise ConfigError(f"compare needs two or more checkpoints, got {len(checkpoints)} (one: `workbench rollout`)")
    _compare("compare", checkpoints, data, episode, steps, record, recipe, sets)


def _compare(command, checkpoints, data, episode, steps, record, recipe, sets):
    from workbench.data.atomic import check_writable_file, write_text_atomic
    from workbench.dynamics.rollout import error_table, load_gs_episode, record_rollouts, rollout_episode, table_path
    from workbench.dynamics.train import load_checkpoint
    from workbench.recording.layout import Recorder

    from workbench.errors import ConfigError

    r = resolve(recipe, sets, RECIPE_COMMANDS[command], record=dict(path=record),
                rollout=dict(data=data, episode=episode, steps=steps))
    if not r.rollout.data:
        raise ConfigError("rollout.data is not set: pass --data GS_DIR")
    if r.record.path:  # both checked before the rollouts
        check_writable_file(r.record.path, "recording")
    md = table_path(r.record.path) if r.record.path else None
    name, zs, pushes, particles = load_gs_episode(r.rollout.data, r.rollout.episode)
    if r.rollout.steps > len(pushes):
        typer.echo(f"note: {name} has {len(pushes)} push(es); rolling out {len(pushes)}, not "
                   f"rollout.steps = {r.rollout.steps}", err=True)
    rollouts = {}
    for i, ck in enumerate(checkpoints):
        model, meta = load_checkpoint(ck)
        label = _label(ck, i, rollouts)
        rollouts[label] = rollout_episode(model, name, zs, pushes, particles, r.rollout.steps or None)
    table = error_table(rollouts)
    typer.echo(table)
    if r.record.path:
        with Recorder(r.record.path, "compare", r.record, name=f"compare {name}",
                      extra_views={"rollout_names": list(rollouts)}, recipe=r) as rec:
            record_rollouts(rec, rollouts, zs, particles, pushes, r.sim.particle_size, table)
        write_text_atomic(md, table + "\n")
        typer.echo(f"recorded {r.record.path} (table: {md})")


def _label(ck: Path, i: int, taken: dict) -> str:
    p = Path(ck)
    base = p.name if p.is_dir() else (p.parent.parent.name if p.parent.name == "checkpoints" else p.stem)
    label = "".join(c if c.isalnum() or c in "-_" else "_" for c in base) or f"ckpt{i}"
    return label if label not in taken else f"{label}_{i}"


@app.command()
@stage
def episode(
    task: str = typer.Option(None, help="task.name: collect | split | redistribute"),
    seed: int = typer.Option(None, help="task.seed"),
    checkpoint: str = typer.Option(None, help="episode.checkpoint ('' = the checkpoint shipped with the package)"),
    policy: str = typer.Option(None, help="episode.policy: mpc | random | heuristic | sweep | oracle"),
    policy_seed: int = PolicySeedOpt,
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    record: str = RecordOpt,
    summary: str = typer.Option(None, help="episode.summary (JSON path)"),
):
    """Run one closed-loop MPC episode: observe, fit, plan, push, repeat."""
    from workbench.data.atomic import check_writable_file, write_json_atomic
    from workbench.planning.episode import EpisodeInterrupted, run_episode
    from workbench.recipe import save_resolved
    from workbench.recording.layout import Recorder
    from workbench.sim.cameras import make_rig

    r = resolve(recipe, sets, RECIPE_COMMANDS["episode"], task=dict(name=task, seed=seed),
                episode=dict(checkpoint=checkpoint, policy=policy,
                             policy_seed=policy_seed, summary=summary),
                record=dict(path=record))
    draw = f"-ps{r.episode.policy_seed}" if r.episode.policy_seed else ""  # another draw: not over seed 0's files
    rec_path = r.record.path or f"runs/episodes/{r.task.name}-seed{r.task.seed}{draw}.rrd"
    sum_path = Path(r.episode.summary or Path(rec_path).with_suffix(".json"))
    check_writable_file(sum_path, "summary")  # before the episode, not after it
    try:
        with Recorder(rec_path, "episode", r.record, name=f"episode {r.task.name} seed {r.task.seed}",
                      cameras=make_rig(r.cameras, r.sim), recipe=r) as rec:
            s = run_episode(r, r.episode.checkpoint or None, recorder=rec, policy=r.episode.policy)
    except EpisodeInterrupted as e:  # keep what was done: a partial summary next to the closed recording
        s = e.summary
    write_json_atomic(sum_path, s)
    save_resolved(r, sum_path.parent, name=sum_path.stem + ".config.toml")
    if s.get("interrupted"):
        when = "during start-up" if s.get("interrupted_in") == "start-up" else f"after {s['steps']} push(es)"
        kept = f", recording {rec_path}" if Path(rec_path).is_file() else " (no recording: no push had begun)"
        typer.echo(f"interrupted {when}: partial summary {sum_path} (\"interrupted\": true){kept}", err=True)
        raise typer.Exit(130)
    plan_s = s["plan_s"]
    echo_kv(f"episode {s['task']} seed {s['seed']}: {'SUCCESS' if s['success'] else 'not solved'}", {
        "fraction_in_target": s["fraction_in_target"], "state_error_m": s["state_error"],
        "state_error_gaussians_m": (s["state_error_gaussians"] or {}).get("summed"), "pushes": s["steps"],
        "pushes_moving_nothing": s["pushes_moving_nothing"], "wall_s": s["wall_s"],
        "median_plan_s": float(statistics.median(plan_s)) if plan_s else 0.0,
        "recording": rec_path, "summary": str(sum_path)})


def _interval(v) -> str:
    """A summary's confidence interval as the console prints it."""
    return f"[{v[0]:.4g}, {v[1]:.4g}]" if v else "-"


@app.command("eval")
@stage
def eval_cmd(
    task: str = typer.Option(None, help="task.name: collect | split | redistribute"),
    trials: int = typer.Option(None, help="eval.trials (trial i uses task seed eval.seed_offset + i; "
                                            "--set 'eval.seeds=[...]' names the seeds instead)"),
    checkpoint: str = typer.Option(None, help="episode.checkpoint ('' = the checkpoint shipped with the package)"),
    policy: str = typer.Option(None, help="episode.policy: mpc | random | heuristic | sweep | oracle"),
    policy_seed: int = PolicySeedOpt,
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    workers: int = typer.Option(None, help="eval.workers (parallel trials)"),
    resume: bool = typer.Option(None, "--resume/--no-resume", help="eval.resume (skip seeds already in trials.jsonl)"),
    record_dir: str = typer.Option(None, "--record-dir", help="eval.record_dir (one .rrd per trial)"),
    out: str = typer.Option(None, help="eval.out (result directory; {task} and {policy} are filled in)"),
):
    """Run N evaluation episodes; write trials.jsonl, config.toml and summary.json to OUT."""
    from workbench.evaluation.eval import evaluate

    r = resolve(recipe, sets, RECIPE_COMMANDS["eval"], task=dict(name=task),
                episode=dict(checkpoint=checkpoint, policy=policy,
                             policy_seed=policy_seed),
                eval=dict(trials=trials, workers=workers, resume=resume,
                          record_dir=record_dir, out=out))
    s = evaluate(r, r.episode.checkpoint or None, r.episode.policy, r.eval.out, r.eval.trials, r.eval.workers,
                 r.eval.resume, r.eval.record_dir or None)

    title = f"eval {s['task']} ({s['policy']}{', ' + s['checkpoint'] if s['checkpoint'] else ''}): " \
            f"{s['successes']}/{s['n']} solved"
    echo_kv(title, {
        "success_rate": s["success_rate"], "success_ci": _interval(s["success_ci"]),
        "state_error_m": s["state_error_mean"], "state_error_ci": _interval(s["state_error_ci"]),
        # on the fits' Gaussians (None for rows whose trials predate it)
        "state_error_gaussians_m": (s["state_error_gaussians_mean"] or {}).get("summed"),
        "fraction_in_target": s["fraction_in_target_mean"], "pushes_mean": s["steps_mean"],
        "s_per_trial": s["time_per_trial_s"], "median_plan_s": s["plan_s_median"],
        "errors": len(s["errors"]), "complete": s["complete"], "summary": f"{s['out']}/summary.json"})


@app.command("extend")
@stage
def extend_cmd(
    base: Path = typer.Argument(..., help="a complete `workbench eval` result directory (the base row)"),
    max_pushes: int = typer.Option(..., "--max-pushes", help="episode.max_pushes of the extended row (more than "
                                                             "the base row's)"),
    out: Path = typer.Option(..., "--out", help="eval.out of the extended row; the re-runs go to OUT/reruns"),
    workers: int = typer.Option(None, help="eval.workers (parallel re-runs; default: the base row's)"),
):
    """An eval row at a larger push budget: re-run only its failures; write the row to OUT.

    Resumable; each re-run must repeat its base trial push for push before it goes on."""
    from workbench.evaluation.extend import extend

    s = extend(base, max_pushes, out, workers)
    echo_kv(f"extended {base} to {max_pushes} pushes: {s['successes']}/{s['n']} solved "
            f"({s['reruns']} failures re-run)", {
                "success_rate": s["success_rate"], "success_ci": _interval(s["success_ci"]),
                "state_error_m": s["state_error_mean"], "pushes_mean": s["steps_mean"],
                "summary": f"{s['out']}/summary.json"})


@app.command("report")
@stage
def report_cmd(
    results: list[Path] = typer.Argument(..., help="result directories of `workbench eval` (or folders of them)"),
    out: Path = typer.Option(..., "--out", help="report directory (report.md and one PNG per ablation sweep)"),
):
    """Tables I/II (success rate, state error) and ablation plots from evaluation results."""
    from workbench.evaluation.report import report

    r = report(list(results), out)
    echo_kv(f"report {r.path}", {"results": r.results, "plots": ", ".join(p.name for p in r.plots) or "-"})


@app.command("inspect")
@stage
def inspect_cmd(
    recording: Path = typer.Argument(..., help="a .rrd file written by any workbench command"),
    push: int = typer.Option(None, "--push", help="with --png: the push (or frame) to export; default the last"),
    episode: int = typer.Option(None, "--episode", help="with --png, for a collection's recording: the episode; "
                                "default the last"),
    png: Path = typer.Option(None, "--png", help="write that push's camera frames, density slices and a top-down "
                             "plot of the scene to this directory as PNG"),
    check: bool = typer.Option(True, "--verify/--no-verify", help="also run `rerun rrd verify` on the file"),
    recipe: bool = typer.Option(False, "--recipe", help="print only the resolved recipe the run logged (TOML: "
                                "save it and pass it as --recipe to re-run)"),
):
    """What a recording holds, read back headless: entities, timelines, per-push metrics, images as PNG."""
    from workbench.errors import DataError
    from workbench.recording import inspect as ins

    rec = ins.read(recording)
    if recipe:
        text = rec.recipe()
        if text is None:
            raise DataError(f"{recording}: holds no recipe (recorded before the workbench logged them)")
        typer.echo(text, nl=False)
        return
    text = ins.describe(rec)
    files = ins.export_pngs(rec, png, push, episode) if png is not None else None  # fails before anything is printed
    typer.echo(text)
    if files is not None:
        typer.echo(f"\nwrote {len(files)} PNG file(s) to {png}")
    if check:
        ok, line = ins.verify(recording)
        typer.echo(f"rerun rrd verify: {line}")
        if not ok:
            raise DataError(f"{recording}: `rerun rrd verify` failed: {line}")


@app.command("recipe")
@stage
def show_recipe(
    command: str = typer.Argument(None, help="resolve as this command does when given no --recipe: on its "
                                  "recipe in recipes/ (collect, splat, train, episode, eval; rollout and "
                                  "compare have none); left out, on the built-in defaults"),
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
):
    """Print the fully resolved recipe (defaults + file + overrides) as TOML."""
    from workbench.errors import ConfigError
    from workbench.recipe import recipe_to_toml

    if command is not None and command not in RECIPE_COMMANDS:
        raise ConfigError(f"no command {command!r} to resolve a recipe for (one of: {', '.join(RECIPE_COMMANDS)})")
    default = RECIPE_COMMANDS.get(command) if command else None
    typer.echo(recipe_to_toml(resolve(recipe, sets, default)))


def main() -> None:
    """The console script: the Typer app with its usage errors (an unknown option or command, a
    value of the wrong type, a missing option) as one ``error:`` line and exit 2, as every other
    bad input; ``--help`` and the bare command's help as Typer prints them."""
    import sys

    try:  # typer (pinned) carries its own copy of click
        from typer._click import exceptions as cx
    except ImportError:  # pragma: no cover - a typer that uses click itself
        from click import exceptions as cx

    try:
        rv = app(standalone_mode=False)
    except cx.NoArgsIsHelpError as e:  # `workbench` with no arguments: its help
        typer.echo(e.ctx.get_help() if e.ctx else str(e))
        sys.exit(e.exit_code)
    except cx.UsageError as e:
        where = e.ctx.command_path if e.ctx else "workbench"
        typer.echo(f"error: {' '.join(e.format_message().split())} (see `{where} --help`)", err=True)
        sys.exit(e.exit_code)
    except cx.ClickException as e:
        typer.echo(f"error: {' '.join(e.format_message().split())}", err=True)
        sys.exit(e.exit_code)
    except typer.Abort:
        sys.exit(130)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()
