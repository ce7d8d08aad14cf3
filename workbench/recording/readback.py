"""Read a saved ``.rrd`` back (``rerun.chunk.RrdReader``): entity paths, components, timelines, rows.

Used by the tests and by ``workbench inspect`` to check what a recording holds without a viewer.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from workbench.errors import DataError

_CONTROL = ("rerun.controls.RowId", "log_time")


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
    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.is_file():
        raise DataError(f"recording not found: {p}")
    out = RrdSummary()
    for chunk in RrdReader(str(p)).stream().to_chunks():
        e = str(chunk.entity_path)
        rb = chunk.to_record_batch()
        tn = chunk.timeline_names
        tls = set(tn() if callable(tn) else tn)
        for name in rb.schema.names:
            if name in _CONTROL or name in tls:
                continue
            out.components[e].add(name)
        out.timelines[e] |= tls - {"log_time"}
        out.rows[e] += rb.num_rows
        if chunk.is_static:
            out.static.add(e)
    return out


def read_column(path: str | Path, entity: str, component: str) -> list:
    """All values of one component column of one entity, in file order (Python objects)."""
    from rerun.chunk import RrdReader

    e = entity if entity.startswith("/") else "/" + entity
    vals = []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path) != e:
            continue
        rb = chunk.to_record_batch()
        if component in rb.schema.names:
            vals.extend(rb.column(component).to_pylist())
    return vals
