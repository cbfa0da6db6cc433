"""``percept view``: recordings to rerun without inference."""

from __future__ import annotations

import functools

import pyarrow as pa
import pytest

import analysis.timeline as timeline
from percept.cli import main
from recorder import RecordingWriter, make_agent, read, record


@pytest.fixture
def strict_stream(monkeypatch):
    """Every stream the command opens runs in rerun's strict mode (bad data raises instead of vanishing)."""
    import rerun as rr

    monkeypatch.setattr(timeline, "open_stream", functools.partial(timeline.open_stream, strict=True))
    yield
    rr.set_strict_mode(False)


def _rows(rrd) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        out.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return out


def test_view_writes_maze_positions_actions_and_rewards(tmp_path, rescue, strict_stream, capsys):
    """view --rrd logs each recording's maze, observed and true positions, actions and rewards on one step timeline."""
    paths = record(rescue, make_agent("planner", rescue), [0, 9], 1, 4, tmp_path / "rec", {"test": True})
    rrd = tmp_path / "view.rrd"
    assert main(["view", str(tmp_path / "rec"), "--rrd", str(rrd)]) == 0
    assert "logged 2 recording(s)" in capsys.readouterr().out
    rows = _rows(rrd)
    for path in paths:
        ep = read(path)
        base = f"/recordings/{path.stem}"
        for part in ("maze/grid", "maze/observed", "maze/true", "maze/trail", "reward", "actions"):
            assert f"{base}/{part}" in rows, part
        batches = [b for b in rows[f"{base}/maze/observed"] if "Points2D:positions" in b.schema.names]
        assert all("step" in b.schema.names for b in batches)
        observed = pa.Table.from_batches(batches)
        steps = observed.column("step").to_pylist()
        positions = observed.column("Points2D:positions").to_pylist()
        assert sorted(steps) == list(range(ep.n_steps + 1))
        last = positions[steps.index(ep.n_steps)][0]
        assert last == [ep.observations[-1][1] + 0.5, ep.observations[-1][0] + 0.5]


def test_view_without_ground_truth_logs_observations_only(tmp_path, rescue, strict_stream):
    """A recording with no ground truth (as a method sees it) shows the maze and observations, no true position."""
    path = tmp_path / "bare.mcap"
    meta = {"agent": "human", "eta": rescue.eta, "seed": 0, "horizon": rescue.horizon, "created_at": "now"}
    with RecordingWriter(path, rescue, meta) as w:
        w.write_step(0, (1, 1))
        w.write_step(1, (1, 2), prev_action=3)
        w.close("interrupted")
    rrd = tmp_path / "bare.rrd"
    assert main(["view", str(path), "--rrd", str(rrd)]) == 0
    rows = _rows(rrd)
    assert "/recordings/bare/maze/observed" in rows and "/recordings/bare/actions" in rows
    assert "/recordings/bare/maze/true" not in rows


def test_view_spawns_a_viewer_only_without_rrd(tmp_path, rescue, monkeypatch):
    """Without --rrd or --connect the command asks for a spawned viewer (its explicit purpose)."""
    asked = {}

    class Sink:
        def __getattr__(self, name):
            return lambda *a, **k: None

    def fake_open_stream(app_id, rrd=None, spawn=False, connect=None, **kwargs):
        asked.update(rrd=rrd, spawn=spawn, connect=connect)
        return Sink()

    monkeypatch.setattr(timeline, "open_stream", fake_open_stream)
    [path] = record(rescue, make_agent("random", rescue), [1], 1, 0, tmp_path, {})
    assert main(["view", str(path)]) == 0
    assert asked == {"rrd": None, "spawn": True, "connect": None}


def test_view_missing_path_is_a_one_line_error(tmp_path, capsys):
    """A path that does not exist exits with status 2 and a one-line message."""
    assert main(["view", str(tmp_path / "nope.mcap"), "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_two_decimals_matches_python_formatting():
    """The cell labels' table formatting equals f"{x:.2f}" for random values, exact hundredths,
    rounding ties, signed zeros, values outside [0, 1] and NaN."""
    import numpy as np

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.random(20_000), np.arange(101) / 100, (np.arange(100) + 0.5) / 100,
                        [0.0, -0.0, -1e-17, 1.0, 1 + 1e-16, 0.125, 0.135, 0.145, 1.5, -0.3, np.nan,
                         np.nextafter(0.005, 1.0), np.nextafter(0.005, 0.0)]])
    assert list(timeline.two_decimals(x)) == [f"{v:.2f}" for v in x.tolist()]
