"""Summaries of a saved ``.rrd`` for the tests: which entities, components and timelines it holds,
and one component's values. Both are views of :func:`workbench.recording.inspect.read`, which
``workbench inspect`` prints.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class RrdSummary:
    components: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    timelines: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    rows: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    static: set[str] = field(default_factory=set)

    def has(self, entity: str, component: str | None = None) -> bool:
        e = entity if entity.startswith("/") else "/" + entity
        if e not in self.components:
            return False
        return component is None or any(c.startswith(component) for c in self.components[e])

    def entities(self, prefix: str = "/") -> list[str]:
        p = prefix if prefix.startswith("/") else "/" + prefix
        return sorted(e for e in self.components if e.startswith(p))


def read_rrd(path: str | Path) -> RrdSummary:
    """Which entities, components and timelines a recording holds (read by
    :func:`workbench.recording.inspect.read`)."""
    from workbench.recording.inspect import read

    out = RrdSummary()
    for e, ent in read(path).entities.items():
        out.components[e] |= ent.components
        out.timelines[e] |= ent.timelines
        out.rows[e] += ent.rows
        if ent.static:
            out.static.add(e)
    return out


def read_column(path: str | Path, entity: str, component: str) -> list:
    """All values of one component column of one entity, in file order (Python objects)."""
    from workbench.recording.inspect import read

    e = entity if entity.startswith("/") else "/" + entity
    return [comps[component] for _, comps in read(path).rows.get(e, []) if component in comps]
