"""The Recorder writes beside its path and moves the recording on close."""

import pytest
import rerun as rr

from workbench.errors import DataError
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
