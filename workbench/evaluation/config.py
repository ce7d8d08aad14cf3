"""Recipe section ``[eval]``: evaluation trials (``workbench eval``) and how they are summarised.

Trial ``i`` runs the task with seed ``seed_offset + i``, or with ``seeds[i]`` where ``seeds`` names
the task seeds explicitly (then ``trials`` and ``seed_offset`` are not used: e.g. only the ring
instances of a *redistribute* row, ``--set 'eval.seeds=[1000002, 1000006]'``). ``label`` names the
method in the report's tables (default: the policy and checkpoint id); ``sweep_name`` / ``sweep_value`` mark a result as
one point of an ablation sweep (``views``, ``particles``, ``mp_steps``, ... plotted against the
value; ``shape`` gives the generalisation table).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from workbench.config import SEED_MAX, spec

OUT_FIELDS = ("task", "policy", "label", "sweep_name")
MAX_TRIALS = 1_000_000


@dataclass
class EvalConfig:
    out: str = spec("results/{task}-{policy}",
                    help="result directory; {task}, {policy}, {label}, {sweep_name} are filled in")
    trials: int = spec(20, ge=1, le=MAX_TRIALS)
    workers: int = spec(1, ge=1, le=64, help="trials run in parallel (spawned processes, 1 torch thread each)")
    resume: bool = spec(False, help="continue out/trials.jsonl: skip the seeds already done")
    seed_offset: int = spec(1_000_000, ge=0, le=SEED_MAX, help="trial i uses seed seed_offset + i (disjoint from training)")
    seeds: tuple[int, ...] = spec((), help="explicit task seeds, one trial each (() = seed_offset + i for "
                                  "i < trials; when given, trials and seed_offset are not used)")
    record_dir: str = spec("", help="write one .rrd per trial here ('' = no recordings)")
    label: str = spec("", help="method name in the report ('' = policy + checkpoint id)")
    sweep_name: str = spec("", help="ablation this result belongs to: views, particles, mp_steps, shape, ...")
    sweep_value: float = spec(0.0, help="the swept value of this result (x axis of the ablation plot)")
    bootstrap_samples: int = spec(10_000, ge=100, help="resamples of the state-error bootstrap interval")
    bootstrap_seed: int = spec(0, ge=0, le=SEED_MAX, help="seed of the bootstrap (intervals are reproducible)")
    confidence: float = spec(0.95, gt=0.0, lt=1.0, help="level of the Wilson and bootstrap intervals")

    def check(self) -> str | None:
        if any(x < 0 or x > SEED_MAX for x in self.seeds):
            return f"seeds must be in 0..{SEED_MAX} (2^63 - 1), got {list(self.seeds)}"
        if not self.seeds and self.seed_offset + self.trials - 1 > SEED_MAX:
            return f"seed_offset + trials - 1 must be at most {SEED_MAX} (2^63 - 1), got {self.seed_offset + self.trials - 1}"
        if len(set(self.seeds)) != len(self.seeds):
            dup = sorted({x for x in self.seeds if list(self.seeds).count(x) > 1})
            return f"seeds lists {dup} more than once"
        if self.sweep_name and not re.fullmatch(r"[A-Za-z0-9_-]+", self.sweep_name):
            return f"sweep_name {self.sweep_name!r} may only hold letters, digits, '_' and '-'"
        for name in re.findall(r"\{([^{}]*)\}", self.out):
            if name not in OUT_FIELDS:
                return f"out {self.out!r}: unknown placeholder {{{name}}} (known: {', '.join(OUT_FIELDS)})"
        return None
