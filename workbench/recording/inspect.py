"""Headless inspection of a saved recording: what it holds, its metrics, its images as PNG files.

``workbench inspect REC.rrd`` is the command-line shell over this module. It reads the file with
``rerun.chunk.RrdReader`` (no viewer, no display) and reports

* every entity with its archetypes, row count, timelines and whether it is static;
* every timeline's range;
* the per-push metrics of an episode (cost before / predicted / after, fraction in target, state
  error, planning time) or, for other recordings, first / last / min / max of every scalar series;
* the recording's summary document, when it has one;

and, with ``png_dir``, writes what a person would look at for one push (``push``; default the
last): each camera's frame, the density slices (current, predicted, target) and a top-down plot of
the scene (true particles, fitted Gaussians, the chosen plan's prediction, the target regions, the
candidate, chosen and executed pushes).
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.errors import DataError

_SKIP = ("rerun.controls.RowId", "log_time")
EPISODE_METRICS = ("cost_before", "predicted_cost", "cost_after", "fraction_in_target", "state_error",
                   "state_error_fit", "plan_s")


@dataclass
class Entity:
    path: str
    archetypes: set[str] = field(default_factory=set)
    components: set[str] = field(default_factory=set)
    rows: int = 0
    timelines: set[str] = field(default_factory=set)
    static: bool = False


@dataclass
class Recording:
    """Everything read from one ``.rrd``: entities, timeline ranges and the rows themselves
    (per entity: a list of ``(times, {component: value})``, times as ``{timeline: value}``)."""

    path: Path
    size_bytes: int
    entities: dict[str, Entity] = field(default_factory=dict)
    timelines: dict[str, tuple[float, float]] = field(default_factory=dict)
    rows: dict[str, list[tuple[dict, dict]]] = field(default_factory=lambda: defaultdict(list))
    footer: bool = True  # False: the writer did not close the file (killed mid-run)

    # ------------------------------------------------------------------ queries
    def kind(self) -> str:
        """What wrote the recording, guessed from its entities."""
        names = set(self.entities)
        if any(e.startswith("/metrics/episode/") for e in names):
            return "episode"
        if any(e.startswith("/world/rollouts/") for e in names):
            return "rollout"
        if any(e.startswith("/metrics/train") for e in names):
            return "train"
        if any(e.startswith("/render/") for e in names):
            return "splat"
        if any(e.startswith("/world/cameras/") for e in names):
            return "collect"
        return "unknown"

    def recipe(self) -> str | None:
        """The resolved recipe the run logged (TOML text), or None (recordings before 2026-12-17)."""
        doc = self.at("/recipe")
        text = None if doc is None else doc.get("TextDocument:text")
        if not text:
            return None
        body = str(_first(text)).strip()
        if body.startswith("```"):  # Recorder.log_recipe wraps the TOML in a markdown code fence
            body = body.split("\n", 1)[-1].removesuffix("```")
        return body.strip() + "\n"

    def log_time_only(self) -> list[str]:
        """Entities neither static nor on any timeline but the automatic ``log_time``: the viewer
        shows them only while that timeline is selected (not on ``push``, ``frame`` ...)."""
        return sorted(p for p, e in self.entities.items()
                      if not e.static and not e.timelines and not p.startswith("/__"))

    def scalars(self, entity: str, timeline: str | None = None) -> list[tuple[int | None, float]]:
        """(time on ``timeline``, value) of every row of a Scalars entity that is on that timeline;
        with no timeline every row, its time None."""
        out = []
        for times, comps in self.rows.get(entity, []):
            v = comps.get("Scalars:scalars")
            if v is None or (timeline is not None and timeline not in times):
                continue
            out.append((times.get(timeline) if timeline else None, float(_first(v))))
        return out

    def at(self, entity: str, timeline: str | None = None, value: int | None = None, exact: bool = False,
           where: dict | None = None):
        """The components of the last row of ``entity`` at or before ``value`` on ``timeline``
        (exactly at it with ``exact``; static rows and rows off the timeline count as "before").
        ``where`` ({timeline: value}) skips rows that are on one of those timelines at another value
        (e.g. the other episodes of a collection, whose push numbers start again at 0)."""
        best = None
        for times, comps in self.rows.get(entity, []):
            if where and any(k in times and times[k] != v for k, v in where.items()):
                continue
            t = times.get(timeline) if timeline else None
            if value is not None and timeline:
                if exact and t != value:
                    continue
                if t is not None and t > value:
                    continue
            best = comps
        return best


def read(path: str | Path) -> Recording:
    from rerun.chunk import RrdReader

    p = Path(path)
    if p.is_dir():
        raise DataError(f"recording {p} is a directory, not an .rrd file")
    if not p.is_file():
        raise DataError(f"recording not found: {p}")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            chunks = list(RrdReader(str(p)).stream().to_chunks())
    except Exception as e:  # noqa: BLE001  (truncated or foreign files raise assorted errors)
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "exceeds file size" in msg:
            raise DataError(f"{p}: a Rerun recording cut short (its last message runs past the end of the file; "
                            "a copy that stopped early or a writer killed mid-write)") from None
        msg = msg.replace(f"Failed to read RRD file at {p}: ", "")
        if len(msg) > 160:
            msg = msg[:160].rsplit(" ", 1)[0] + " ..."
        raise DataError(f"{p}: not a readable Rerun recording ({type(e).__name__}: {msg})") from None
    rec = Recording(p, p.stat().st_size)
    rec.footer = not any("no footer" in str(w.message) for w in caught)
    for chunk in chunks:
        e = str(chunk.entity_path)
        rb = chunk.to_record_batch()
        tn = chunk.timeline_names
        tls = set(tn() if callable(tn) else tn) - {"log_time"}
        ent = rec.entities.setdefault(e, Entity(e))
        comps = [n for n in rb.schema.names if n not in _SKIP and n not in tls]
        ent.components |= set(comps)
        ent.archetypes |= {c.split(":")[0] for c in comps}
        ent.rows += rb.num_rows
        ent.timelines |= tls
        ent.static = ent.static or bool(chunk.is_static)
        cols = {n: rb.column(n).to_pylist() for n in comps}
        tcols = {}
        for t in tls:
            vals = _time_values(rb.column(t))
            tcols[t] = vals
            finite = [v for v in vals if v is not None]
            if finite:
                lo, hi = rec.timelines.get(t, (min(finite), max(finite)))
                rec.timelines[t] = (min(lo, min(finite)), max(hi, max(finite)))
        for i in range(rb.num_rows):
            times = {t: tcols[t][i] for t in tls if tcols[t][i] is not None}
            rec.rows[e].append((times, {n: cols[n][i] for n in comps}))
    return rec


def _first(v):
    """A component cell as rerun returns it: one value, or a one-element list holding it."""
    return v[0] if isinstance(v, (list, tuple)) and len(v) == 1 else v


def _time_values(col) -> list:
    """A timeline column as Python numbers: sequences as ints, durations and timestamps (stored in
    nanoseconds, which ``datetime`` cannot hold) as float seconds."""
    import pyarrow as pa

    if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
        scale = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[col.type.unit]
        return [None if v is None else v * scale for v in col.cast(pa.int64()).to_pylist()]
    return [None if v is None else (int(v) if isinstance(v, int) else float(v)) for v in col.to_pylist()]


# ---------------------------------------------------------------------- text report


def describe(rec: Recording, max_entities: int = 200) -> str:
    """A plain-text report of the recording (what ``workbench inspect`` prints)."""
    lines = [f"{rec.path}: {rec.size_bytes / 1e6:.2f} MB, {len(rec.entities)} entities, kind: {rec.kind()}"
             + ("" if rec.footer else ", NO FOOTER (the writer did not close it: killed mid-run?)")]
    if rec.timelines:
        lines.append("timelines: " + ", ".join(f"{t} [{_fmt(lo)} .. {_fmt(hi)}]"
                                               for t, (lo, hi) in sorted(rec.timelines.items())))
    lines.append("")
    ents = sorted(rec.entities.values(), key=lambda e: e.path)
    # the planner logs one Scalars entity per candidate: one line for all of them
    cand = [e for e in ents if e.path.startswith("/metrics/plan/candidate_")]
    ents = [e for e in ents if not e.path.startswith("/metrics/plan/candidate_")]
    w = max([len(e.path) for e in ents] + [len("/metrics/plan/candidate_*")]) + 2
    lines.append(f"{'entity':<{w}}{'archetypes':<34}{'rows':>6}  timelines")
    for e in ents[:max_entities]:
        tl = ("static" if e.static else "log_time only") if not e.timelines else ", ".join(sorted(e.timelines))
        lines.append(f"{e.path:<{w}}{', '.join(sorted(e.archetypes)):<34}{e.rows:>6}  {tl}")
    if len(ents) > max_entities:
        lines.append(f"... {len(ents) - max_entities} more")
    if cand:
        rows = sum(e.rows for e in cand)
        lines.append(f"{'/metrics/plan/candidate_*':<{w}}{'Scalars (' + str(len(cand)) + ' candidates)':<34}{rows:>6}  "
                     + ", ".join(sorted(set().union(*(e.timelines for e in cand)))))
    hidden = rec.log_time_only()
    if hidden:
        lines.append(f"warning: {len(hidden)} entit{'y' if len(hidden) == 1 else 'ies'} on log_time only, which the "
                     f"viewer shows on no other timeline: {', '.join(hidden[:6])}{' ...' if len(hidden) > 6 else ''}")
    lines.append("")
    if rec.kind() == "episode":
        lines += _episode_table(rec)
    else:
        lines += _scalar_table(rec)
    for e in sorted(x for x, ent in rec.entities.items() if "TextDocument" in ent.archetypes):
        doc = rec.at(e)
        text = None if doc is None else doc.get("TextDocument:text")
        if not text:
            continue
        text = str(_first(text))
        if e == "/summary":  # a run's JSON summary: compact
            lines += ["", "summary:", *_summary_lines(text)]
        elif e == "/recipe":  # long: one line, the TOML itself on request
            n = len((rec.recipe() or "").splitlines())
            lines += ["", f"recipe: the run's resolved recipe, {n} lines of TOML (--recipe prints it)"]
        else:
            body = text.splitlines()
            lines += ["", f"{e.strip('/')}:", *("  " + ln for ln in body[:60])]
            if len(body) > 60:
                lines.append(f"  ... {len(body) - 60} more lines")
    return "\n".join(lines)


def _summary_lines(text: str) -> list[str]:
    """The summary document, compact: a JSON summary's scalar fields, and lists as count / median."""
    body = text.strip().removeprefix("```json").removeprefix("```").removesuffix("```").strip()
    try:
        d = json.loads(body)
    except ValueError:
        return ["  " + ln for ln in text.splitlines()]
    if not isinstance(d, dict):
        return ["  " + body]
    out = []
    for k, v in d.items():
        if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
            out.append(f"  {k}: {len(v)} values, median {float(np.median(v)):.4g}, sum {float(np.sum(v)):.4g}")
        elif isinstance(v, list):
            out.append(f"  {k}: {len(v)} item(s)" + (f", first {json.dumps(v[0])[:100]}" if v else ""))
        elif isinstance(v, dict):
            out.append(f"  {k}: " + ", ".join(f"{a}={b}" for a, b in v.items() if not isinstance(b, (list, dict))))
        else:
            out.append(f"  {k}: {v}")
    return out


def verify(path: str | Path) -> tuple[bool, str]:
    """``rerun rrd verify`` on the file: (passed, its last line). (True, "skipped ...") when the
    ``rerun`` command is not installed beside this Python."""
    exe = Path(sys.executable).with_name("rerun")
    cmd = str(exe) if exe.is_file() else shutil.which("rerun")
    if not cmd:
        return True, "skipped (no `rerun` command found)"
    try:
        r = subprocess.run([cmd, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return False, "`rerun rrd verify` did not finish in 300 s"
    msg = [ln.strip() for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    return r.returncode == 0, (msg[-1] if msg else f"exit {r.returncode}")


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _episode_table(rec: Recording) -> list[str]:
    series = {k: dict(rec.scalars(f"/metrics/episode/{k}", "push")) for k in ("cost", *EPISODE_METRICS)}
    pushes = sorted(set().union(*(s.keys() for s in series.values())))
    cols = [k for k in EPISODE_METRICS if series[k]]
    width = {c: max(18, len(c)) for c in cols}
    head = "push  " + "  ".join(f"{c:>{width[c]}}" for c in cols)
    out = ["per push (the state observed at push t and the push planned from it):", head]
    for t in pushes:
        vals = []
        for c in cols:
            v, w = series[c].get(t), width[c]
            if c == "cost_before" and v is None:
                v = series["cost"].get(t)  # the last observation has a cost but no push
            if v is None:
                vals.append(" " * w)
            elif c in ("state_error", "state_error_fit"):
                vals.append(f"{v * 1000:>{w - 3}.1f} mm")
            elif c == "plan_s":
                vals.append(f"{v:>{w - 2}.2f} s")
            else:
                vals.append(f"{v:>{w}.4g}")
        out.append(f"{t:>4}  " + "  ".join(vals))
    cands = [e for e in rec.entities if e.startswith("/metrics/plan/candidate_")]
    if cands:
        n_iter = rec.timelines.get("iter", (0, -1))[1] + 1
        out.append(f"planner: {len(cands)} candidates' costs over {int(n_iter)} optimisation iterations in all")
    return out


def _scalar_table(rec: Recording) -> list[str]:
    ents = [e for e in sorted(rec.entities) if "Scalars" in rec.entities[e].archetypes]
    if not ents:
        return ["no scalar series"]
    out = [f"{'scalar series':<48}{'n':>6}{'first':>12}{'last':>12}{'min':>12}{'max':>12}"]
    for e in ents:
        vals = [v for _, v in rec.scalars(e)]
        if vals:
            out.append(f"{e:<48}{len(vals):>6}{vals[0]:>12.4g}{vals[-1]:>12.4g}{min(vals):>12.4g}{max(vals):>12.4g}")
    return out


# ---------------------------------------------------------------------- images


def decode_image(comps: dict) -> np.ndarray | None:
    """An (H, W, 3) / (H, W) array from the components of an EncodedImage, Image or DepthImage row."""
    from PIL import Image

    if comps is None:
        return None
    blob = comps.get("EncodedImage:blob")
    if blob is not None:
        return np.asarray(Image.open(io.BytesIO(bytes(_first(blob)))).convert("RGB"))
    for arch in ("Image", "DepthImage"):
        buf, fmt = comps.get(f"{arch}:buffer"), comps.get(f"{arch}:format")
        if buf is None or fmt is None:
            continue
        buf, fmt = _first(buf), _first(fmt)
        w, h = int(fmt["width"]), int(fmt["height"])
        raw = np.frombuffer(bytes(buf), dtype=np.uint16 if arch == "DepthImage" else np.uint8)
        ch = raw.size // (w * h)
        return raw.reshape(h, w, ch) if ch > 1 else raw.reshape(h, w)
    return None


def export_pngs(rec: Recording, out_dir: str | Path, push: int | None = None,
                episode: int | None = None) -> list[Path]:
    """Write the images of one push (default: the last) and a top-down plot of the scene as PNG.
    A collection's recording holds several episodes: ``episode`` picks one (default: the last)."""
    from PIL import Image

    from workbench.data.atomic import check_writable_dir

    out = Path(out_dir)
    check_writable_dir(out, "PNG directory")
    where = None
    if "episode" in rec.timelines:
        lo, hi = (int(x) for x in rec.timelines["episode"])
        ep = hi if episode is None else int(episode)
        if not lo <= ep <= hi:
            raise DataError(f"{rec.path}: episode {ep} is outside the recording (episodes {lo}..{hi})")
        where = {"episode": ep}
    elif episode is not None:
        raise DataError(f"{rec.path}: the recording has no episode timeline")
    tl = "push" if "push" in rec.timelines else ("frame" if "frame" in rec.timelines else None)
    if tl is None and push is not None:
        raise DataError(f"{rec.path}: the recording has no push or frame timeline")
    if tl:
        on_tl = [times[tl] for rows in rec.rows.values() for times, _ in rows
                 if tl in times and not (where and times.get("episode", where["episode"]) != where["episode"])]
        lo, hi = int(min(on_tl)), int(max(on_tl))
        t = hi if push is None else int(push)
        if not lo <= t <= hi:
            raise DataError(f"{rec.path}: {tl} {t} is outside the recording ({tl} {lo}..{hi})")
    else:
        t = None
    tag = (f"episode{where['episode']:03d}_" if where else "") + (f"{tl}{t:03d}_" if tl else "")
    out.mkdir(parents=True, exist_ok=True)  # once the push and episode are known to exist
    written = []
    for e, ent in sorted(rec.entities.items()):
        if not ent.archetypes & {"EncodedImage", "Image", "DepthImage"}:
            continue
        img = decode_image(rec.at(e, tl, t, where=where))
        if img is None:
            continue
        if img.dtype == np.uint16:  # depth in mm: scale the observed range to 8 bits
            valid = img[img > 0]
            top = float(valid.max()) if valid.size else 1.0
            img = np.where(img > 0, 255 - np.clip(img / top * 255, 0, 255), 0).astype(np.uint8)
        name = tag + e.strip("/").replace("/", "_") + ".png"
        Image.fromarray(img).save(out / name)
        written.append(out / name)
    if "/world/splats" in rec.entities or "/world/particles" in rec.entities:
        written.append(_top_down(rec, out / f"{tag}top_down.png", tl, t, where))
    return written


def _points(comps, key):
    v = None if comps is None else comps.get(key)
    return None if v is None or len(v) == 0 else np.asarray(v, dtype=np.float64)


def _pusher_length(rec: Recording, default: float = 0.10) -> float:
    """The pusher's length (m) from the recipe the run logged, else ``default`` (the simulator's)."""
    import tomllib

    try:
        return float(tomllib.loads(rec.recipe() or "").get("sim", {}).get("pusher_length", default))
    except (tomllib.TOMLDecodeError, TypeError, ValueError):
        return default


def _top_down(rec: Recording, path: Path, tl: str | None, t: int | None, where: dict | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=110)
    ws = rec.at("/world/workspace")
    if ws is not None and ws.get("LineStrips3D:strips"):
        for s in ws["LineStrips3D:strips"]:
            s = np.asarray(s)
            ax.plot(s[:, 0], s[:, 1], color="0.5", lw=1, label="workspace")
    reg = rec.at("/world/target/regions")
    if reg is not None and reg.get("LineStrips3D:strips"):
        for i, s in enumerate(reg["LineStrips3D:strips"]):
            s = np.asarray(s)
            ax.plot(s[:, 0], s[:, 1], color="tab:green", lw=1.5, label="target" if i == 0 else None)
    p = _points(rec.at("/world/particles", tl, t, where=where), "Boxes3D:centers")
    if p is not None:
        ax.scatter(p[:, 0], p[:, 1], s=28, marker="s", facecolors="none", edgecolors="k", lw=0.8,
                   label=f"particles ({len(p)})")
    g_comps = rec.at("/world/splats", tl, t, where=where)
    g = _points(g_comps, "Ellipsoids3D:centers")
    if g is not None:
        cols = g_comps.get("Ellipsoids3D:colors")
        c = None
        if cols is not None and len(cols) == len(g):
            c = np.array([[(int(x) >> 24 & 255) / 255, (int(x) >> 16 & 255) / 255, (int(x) >> 8 & 255) / 255]
                          for x in cols])
        ax.scatter(g[:, 0], g[:, 1], s=6, c=c if c is not None else "tab:orange", label=f"Gaussians ({len(g)})")
    # open-loop predictions of several checkpoints (workbench rollout / compare), one colour each
    for k, e in enumerate(sorted(x for x in rec.entities if x.startswith("/world/rollouts/"))):
        r = _points(rec.at(e, tl, t, where=where), "Ellipsoids3D:centers")
        if r is not None:
            ax.scatter(r[:, 0], r[:, 1], s=6, color=f"C{(k + 2) % 10}", alpha=0.5, label=e.rsplit("/", 1)[-1])
    roll = [e for e in rec.entities if e.startswith("/world/plan/rollout/")]
    if roll:
        r = _points(rec.at(sorted(roll)[-1], tl, t, exact=True, where=where), "Ellipsoids3D:centers")
        if r is not None:
            ax.scatter(r[:, 0], r[:, 1], s=6, color="tab:blue", alpha=0.35, label="predicted")
    blade = _pusher_length(rec)
    est = _points(rec.at("/world/plan/finisher/objects", tl, t, exact=True, where=where) if tl else None,
                  "Boxes3D:centers")
    if est is not None:  # plan.finish_stray: the cubes the finisher estimated from the fit
        ax.scatter(est[:, 0], est[:, 1], s=40, marker="s", facecolors="none", edgecolors="tab:green", lw=0.8,
                   label=f"estimated cubes ({len(est)})")
    for e, color, lw, label in (("/world/plan/candidates", "0.6", 0.8, "candidates"),
                                ("/world/plan/finisher/candidates", "tab:green", 0.8, "finisher's pushes"),
                                ("/world/plan/chosen", "gold", 2.0, "chosen"),
                                ("/world/push", "tab:red", 1.2, "executed")):
        a = rec.at(e, tl, t, exact=True, where=where) if tl else rec.at(e)
        o, v = _points(a, "Arrows3D:origins"), _points(a, "Arrows3D:vectors")
        if o is None or v is None:
            continue
        for i in range(len(o)):
            ax.annotate("", xy=(o[i, 0] + v[i, 0], o[i, 1] + v[i, 1]), xytext=(o[i, 0], o[i, 1]),
                        arrowprops=dict(arrowstyle="->", color=color, lw=lw))
        if e == "/world/push" and len(o):  # the arrows follow the blade's centre; draw the blade itself
            for i in range(len(o)):
                n = np.linalg.norm(v[i, :2])
                if n > 1e-9:
                    side = 0.5 * blade * np.array([-v[i, 1], v[i, 0]]) / n
                    for c, style in ((o[i, :2], "-"), (o[i, :2] + v[i, :2], ":")):
                        ax.plot([c[0] - side[0], c[0] + side[0]], [c[1] - side[1], c[1] + side[1]], style,
                                color=color, lw=1.0)
            label += f" (blade {blade * 100:.0f} cm at start and end)"
        ax.plot([], [], color=color, lw=lw, label=label)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{rec.path.name}" + (f", episode {where['episode']}" if where else "") + (f", {tl} {t}" if tl else ""))
    handles, labels = ax.get_legend_handles_labels()
    keep = {}
    for h, lab in zip(handles, labels):
        keep.setdefault(lab, h)
    ax.legend(keep.values(), keep.keys(), loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
