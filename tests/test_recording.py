"""The Recorder writes beside its path and moves the recording on close."""

from pathlib import Path

import pytest
import rerun as rr

from workbench.errors import DataError
from workbench.recording.inspect import read
from workbench.recording.layout import Recorder
from workbench.recording.readback import read_rrd


def test_recorder_replaces_an_old_recording_only_once_the_run_has_begun(tmp_path):
    path = tmp_path / "ep.rrd"
    with Recorder(path, "episode") as rec:  # a complete run
        rec.set_time(push=0)
        rec.log("metrics/x", rr.Scalars(1.0))
    assert read_rrd(path).has("metrics/x") and sorted(p.name for p in tmp_path.iterdir()) == ["ep.rrd"]
    first = path.read_bytes()

    with pytest.raises(DataError):  # fails before anything was logged on a timeline: the old file stays
        with Recorder(path, "episode"):
            raise DataError("checkpoint not found")
    assert path.read_bytes() == first and sorted(p.name for p in tmp_path.iterdir()) == ["ep.rrd"]

    with pytest.raises(KeyboardInterrupt):  # interrupted mid-run: the partial recording, closed, replaces it
        with Recorder(path, "episode") as rec:
            rec.set_time(push=0)
            rec.log("metrics/y", rr.Scalars(2.0))
            raise KeyboardInterrupt
    s = read_rrd(path)
    assert s.has("metrics/y") and not s.has("metrics/x") and sorted(p.name for p in tmp_path.iterdir()) == ["ep.rrd"]
    assert read(path).footer  # closed on the interrupt, not cut off


def test_a_recording_carries_its_recipe_and_flags_log_time_only_entities(tmp_path):
    """The recipe a Recorder is given is logged once, static, and reads back as TOML that parses to
    the same recipe; an entity logged before any timeline was set is reported as log_time only."""
    from workbench.recipe import load_recipe, recipe_from_toml_text, recipe_to_toml
    from workbench.recording.inspect import describe

    recipe = load_recipe(overrides=["task.name=collect", "plan.num_samples=5"])
    path = tmp_path / "ep.rrd"
    with Recorder(path, "episode", recipe=recipe) as rec:
        rec.log("density/forgotten", rr.Scalars(0.0))  # no set_time yet: on log_time only
        rec.set_time(push=0)
        rec.log("metrics/episode/cost", rr.Scalars(1.0))
    r = read(path)
    assert r.recipe() == recipe_to_toml(recipe)
    assert recipe_from_toml_text(r.recipe()) == recipe
    assert r.entities["/recipe"].static and r.entities["/recipe"].rows == 1
    assert r.log_time_only() == ["/density/forgotten"]
    text = describe(r)
    assert "warning: 1 entity on log_time only" in text and "/density/forgotten" in text
    assert "--recipe prints it" in text and "num_samples" not in text  # the TOML itself only on request
    with Recorder(tmp_path / "bare.rrd", "episode") as rec:
        rec.set_time(push=0)
        rec.log("metrics/episode/cost", rr.Scalars(1.0))
    assert read(tmp_path / "bare.rrd").recipe() is None


def test_a_recording_that_cannot_be_written_is_refused_before_the_run(tmp_path):
    """A directory, a path under a file or a folder no file can be made in: a one-line DataError
    when the Recorder is made, before any stage work, and nothing is left behind."""
    import os

    (tmp_path / "afile").write_text("keep")
    cases = [(tmp_path, "is a directory"), (tmp_path / "afile" / "x.rrd", "is a file, not a directory"),
             (tmp_path / "caf\udce9.rrd", "not valid UTF-8")]  # a name given as non-UTF-8 bytes
    if os.path.isdir("/proc/self"):  # Linux: no file can be made in /proc, not even by root
        cases.append((Path("/proc/workbench-test.rrd"), "cannot write in /proc"))
    for path, needle in cases:
        with pytest.raises(DataError, match=needle) as e:
            Recorder(path, "episode")
        assert "\n" not in str(e.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"] and (tmp_path / "afile").read_text() == "keep"
