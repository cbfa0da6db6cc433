"""The live view logs, step by step, what rerun's archetypes would log: same entities, components and values."""

from __future__ import annotations

import numpy as np
import pytest

from recorder import ACTION_NAMES, make_agent, simulate, topics


class ArchetypeView:
    """The live view as it was written with rerun's archetypes (``rr.log`` of ``Points2D``, ``Boxes2D``,
    ``BarChart``, ``Scalars``, ``TextLog``): the reference :class:`analysis.live.LiveView` must match."""

    def __init__(self, rec, scenario, name: str, theta_true: int | None = None):
        import rerun as rr

        from analysis.live import LiveView
        from analysis.timeline import OPTION_COLORS

        self.rr, self.rec, self.theta_true = rr, rec, theta_true
        self.static = LiveView(rec, scenario, name, theta_true)  # begin() is unchanged: the same static parts
        self.paths = self.static._paths
        self.shown = self.static._shown
        self.cells, col = [], 0
        for label, options in scenario.cells:
            self.cells.append((label, options, col, np.stack([OPTION_COLORS[o] for o in options]).astype(np.float64)))
            col += len(options)
        self.last = None

    def begin(self):
        self.static.begin()

    def log_step(self, k, observation_rc, posterior, action=None):
        rr, rec, p = self.rr, self.rec, self.paths
        rec.set_time("step", sequence=int(k))
        r, c = observation_rc
        rec.log(p["maze/observed"], rr.Points2D.from_fields(positions=[[c + 0.5, r + 0.5]]))
        marg = posterior.marginals
        colors, labels = [], []
        for label, options, col, option_colors in self.cells:
            block = marg[col: col + len(options)]
            colors.append(block @ option_colors)
            top = int(block.argmax())
            labels.append(f"{label}: {options[top]} {block[top]:.2f}")
        rec.log(p["maze/cells"], rr.Boxes2D.from_fields(colors=np.array(colors).astype(np.uint8), labels=labels))
        rec.log(p["posterior"], rr.BarChart(posterior.posterior))
        rec.log(p["next_action"], rr.BarChart(posterior.action_probs))
        rec.log(p["marginals"], rr.Scalars(marg[self.shown]))
        rec.log(p["entropy"], rr.Scalars(posterior.entropy))
        if self.theta_true is not None:
            rec.log(p["p_true"], rr.Scalars(posterior.posterior[self.theta_true]))
        if action is not None:
            predicted = "" if self.last is None else f" (predicted {self.last[int(action)]:.2f})"
            rec.log(p["actions"], rr.TextLog(f"step {k - 1}: {ACTION_NAMES[int(action)]}{predicted}"))
        self.last = np.asarray(posterior.action_probs, dtype=np.float64)

    def end(self, k, reason, posterior=None):
        rr, rec, p = self.rr, self.rec, self.paths
        rec.set_time("step", sequence=int(k))
        rec.log(p["actions"], rr.TextLog(f"episode ended at step {k}: {reason}"))
        if posterior is not None:
            rec.log(p["posterior"], rr.BarChart(posterior.posterior))
            rec.log(p["entropy"], rr.Scalars(posterior.entropy))
            if self.theta_true is not None:
                rec.log(p["p_true"], rr.Scalars(posterior.posterior[self.theta_true]))
        rec.flush()


def _play(path, view_class, scenario, method, roll, theta_true):
    """Two episodes of ``roll`` through the online filter into ``view_class`` views, saved at ``path``."""
    import rerun as rr

    from inference import OnlineFilter

    rec = rr.RecordingStream("test_live", recording_id="same")
    rec.set_log_time_enabled(False)
    rec.save(str(path))
    cells_rc = scenario.world.cells_rc
    for i in range(2):
        view = view_class(rec, scenario, f"ep{i}", theta_true=None if theta_true is None else int(roll.thetas[i]))
        view.begin()
        filt = OnlineFilter(method)
        n = int(roll.length[i])
        for k in range(n + 1):
            rc = tuple(int(v) for v in cells_rc[roll.z[i, k]])
            view.log_step(k, rc, filt.update(rc), None if k == 0 else int(roll.actions[i, k - 1]))
        terminated = bool(roll.terminated[i])
        view.end(n, topics.TERMINATED if terminated else topics.TRUNCATED, filt.finish(terminated) if i == 0 else None)
    rec.disconnect()


def _contents(path) -> dict:
    """entity -> component -> sorted [(step or None for static, value)] of an .rrd."""
    from rerun.chunk import RrdReader

    out: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        entity = str(chunk.entity_path)
        if entity.startswith("/__"):
            continue
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [None] * batch.num_rows
        for name in batch.schema.names:
            if name in ("step", "rerun.controls.RowId"):
                continue
            out.setdefault(entity, {}).setdefault(name, []).extend(zip(steps, batch.column(name).to_pylist()))
    for components in out.values():
        for rows in components.values():
            rows.sort(key=lambda row: (row[0] is not None, row[0] or 0, repr(row[1])))
    return out


@pytest.mark.parametrize("case", ["rescue-exact", "tiny-exact", "rescue-learned", "rescue-no-theta"])
def test_live_view_logs_what_the_archetypes_logged(case, rescue, tiny, tmp_path):
    """Every entity, component and value of two live episodes (one ended with the end's posterior) equals
    what the archetype-built view logged; tiny has a three-option and a two-option cell."""
    import rerun as rr

    from analysis.live import LiveView
    from inference.methods import make_method

    name, method_name = case.split("-", 1)
    scenario = tiny if name == "tiny" else rescue
    method = make_method("exact" if method_name == "no-theta" else method_name, scenario, eta=scenario.eta)
    roll = simulate(scenario, make_agent("planner", scenario), np.array([1, 4]) % scenario.n_theta, seed=3)
    theta_true = None if method_name == "no-theta" else True
    rr.set_strict_mode(True)
    try:
        _play(tmp_path / "new.rrd", LiveView, scenario, method, roll, theta_true)
        _play(tmp_path / "reference.rrd", ArchetypeView, scenario, method, roll, theta_true)
    finally:
        rr.set_strict_mode(False)
    new, reference = _contents(tmp_path / "new.rrd"), _contents(tmp_path / "reference.rrd")
    assert sorted(new) == sorted(reference)
    for entity in reference:
        assert sorted(new[entity]) == sorted(reference[entity]), entity
        for component, rows in reference[entity].items():
            assert new[entity][component] == rows, (entity, component)
    steps = int(roll.length[0]) + 1
    assert len(reference["/recordings/ep0/posterior"]["BarChart:values"]) == steps + 1  # every step and the end
    assert len(reference["/recordings/ep0/maze/cells"]["Boxes2D:labels"]) == steps
    assert ("/recordings/ep0/p_true" in reference) == (theta_true is not None)


def test_live_benchmark_runs(tmp_path):
    """benchmarks/live.py replays a planner episode through engine and logging and prints the medians."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(repo / "benchmarks" / "live.py"), "--methods", "exact", "--episodes", "1",
                          "--pause", "0.001"], capture_output=True, text=True, timeout=300, cwd=repo, check=True).stdout
    assert "exact: update+log median" in out and "engine alone: median" in out and "logging alone: median" in out
