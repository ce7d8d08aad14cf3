"""Shared plumbing of the CLI: recipe resolution, clean errors, signal handling."""

from __future__ import annotations

import functools
import inspect
import signal
from pathlib import Path

import typer

from workbench.errors import WorkbenchError
from workbench.recipe import RECIPES_DIR, load_recipe

RecipeOpt = typer.Option(None, "--recipe", "-r", help="recipe TOML (defaults: the command's recipe in recipes/)")
SetOpt = typer.Option(None, "--set", "-s", help="override any recipe field: section.field=value (repeatable)")
RecordOpt = typer.Option(None, "--record", help="record.path: write a Rerun recording (.rrd) of this stage here")
PolicySeedOpt = typer.Option(None, "--policy-seed", help="episode.policy_seed (0 = the committed rows' draw of the "
                             "policy's samples; another value re-draws them for the same tasks)")


def default_recipe_path(name: str) -> Path | None:
    p = RECIPES_DIR / f"{name}.toml"
    return p if p.is_file() else None


def resolve(recipe: Path | None, sets: list[str] | None, default: str | None, **sections: dict):
    """Recipe file (or the command's default recipe) + named options + ``--set`` overrides."""
    path = recipe if recipe is not None else (default_recipe_path(default) if default else None)
    return load_recipe(path, overrides=sets or [], updates=sections)


def fail(msg: str, code: int = 2) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _sigterm(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt


def stage(fn):
    """Run a command with one-line errors: WorkbenchError -> exit 2; Ctrl-C/SIGTERM -> exit 130.

    Context managers inside the stage (recordings, temp files) unwind normally in both cases,
    so ``.rrd`` files get their footer and partial outputs are never left under final names."""

    resumable = "resume" in inspect.signature(fn).parameters  # the command has --resume

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        old = signal.signal(signal.SIGTERM, _sigterm)
        try:
            return fn(*args, **kwargs)
        except WorkbenchError as e:
            fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
        except KeyboardInterrupt:
            typer.echo("interrupted: the outputs written so far are complete"
                       + (" (--resume continues)" if resumable else ""), err=True)
            raise typer.Exit(130) from None
        except UnicodeEncodeError as e:  # e.g. a path given with bytes that are not UTF-8
            where = e.object[max(0, e.start - 40):e.end + 10] if isinstance(e.object, str) else ""
            fail(f"a path or text is not valid UTF-8 (near {where!r})")
        except OSError as e:  # a file system refusal the stage did not foresee: still one line
            fail(f"{e.strerror or type(e).__name__}: {e.filename}" if e.filename else f"{type(e).__name__}: {e}")
        finally:
            signal.signal(signal.SIGTERM, old)

    return wrapper


def echo_kv(title: str, d: dict) -> None:
    typer.echo(title)
    for k, v in d.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        typer.echo(f"  {k}: {v}")


def raise_missing(path) -> None:
    from workbench.errors import DataError

    raise DataError(f"not found: {path}")
