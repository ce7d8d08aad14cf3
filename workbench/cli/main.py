"""``workbench``: a thin Typer shell over the stage APIs.

Every named option maps to a recipe field (shown in each option's help); any other field is set
with ``--set section.field=value``. Each output directory stores its resolved ``config.toml``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from workbench.cli.common import RecipeOpt, RecordOpt, SetOpt, echo_kv, resolve, stage

app = typer.Typer(
    name="workbench",
    help="Gaussian-splatting visual MPC of granular media: collect -> splat -> train -> episode / eval, "
    "every stage recorded to Rerun (.rrd).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.command()
@stage
def collect(
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
    episodes: int = typer.Option(None, help="collect.episodes"),
    steps: int = typer.Option(None, help="collect.steps (pushes per episode)"),
    out: Path = typer.Option(None, help="collect.out"),
    seed: int = typer.Option(None, help="collect.seed"),
    workers: int = typer.Option(None, help="collect.workers"),
    resume: bool = typer.Option(None, "--resume/--no-resume", help="collect.resume"),
    record: Path = RecordOpt,
):
    """Simulate random pushes and store D_RGBD = {(O_t, u_t, O_t+1)}."""
    from workbench.recording.layout import Recorder
    from workbench.sim.cameras import make_rig
    from workbench.sim.collect import collect as run

    r = resolve(recipe, sets, "collect",
                collect=dict(episodes=episodes, steps=steps, out=str(out) if out else None, seed=seed,
                             workers=workers, resume=resume),
                record=dict(path=str(record) if record else None))
    with Recorder(r.record.path or None, "collect", r.record, name=f"collect {r.collect.out}",
                  cameras=make_rig(r.cameras, r.sim)) as rec:
        summary = run(r, recorder=rec)
    echo_kv(f"collected into {r.collect.out}", summary)


@app.command("recipe")
@stage
def show_recipe(
    recipe: Path = RecipeOpt,
    sets: list[str] = SetOpt,
):
    """Print the fully resolved recipe (defaults + file + overrides) as TOML."""
    from workbench.recipe import recipe_to_toml

    typer.echo(recipe_to_toml(resolve(recipe, sets, None)))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
