"""Compose an evaluation row from rows that ran each kind of target (with or without a hole) as its
recipe does (:func:`workbench.evaluation.compose.compose_by_target`).

    python scripts/compose_by_target.py --no-hole results/main/mpc-finish-near-redistribute \\
        --hole results/partial/mpc-finish-samples3-ring-p0 --out results/main/mpc-redistribute-schema7

The recipe is ``--recipe`` (default: the no-hole row's ``config.toml``, read at today's schema) with
the ``--set section.field=value`` overrides; its seeds are the row's. Bad input: one line, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.errors import WorkbenchError
from workbench.evaluation.compose import compose_by_target
from workbench.recipe import load_recipe


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--no-hole", required=True, type=Path, help="finished row whose trials on targets without a hole are taken")
    ap.add_argument("--hole", required=True, type=Path, help="finished row whose trials on targets with a hole are taken")
    ap.add_argument("--out", required=True, type=Path, help="directory of the composed row")
    ap.add_argument("--recipe", type=Path, help="the composed row's recipe (default: NO_HOLE/config.toml)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="section.field=value (repeatable)")
    a = ap.parse_args(argv)
    try:
        recipe = load_recipe(a.recipe or a.no_hole / "config.toml", a.sets)
        s = compose_by_target(recipe, a.no_hole, a.hole, a.out)
    except WorkbenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    c = s["composed_from"]
    print(f"{a.out}: {s['successes']}/{s['n']} solved ({c['no_hole_trials']} trials from {c['no_hole']}, "
          f"{c['hole_trials']} from {c['hole']}), state error {s['state_error_mean'] * 1000:.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
