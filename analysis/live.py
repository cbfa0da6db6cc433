"""A live session to rerun, one step at a time, for the experimenter's view.

Each episode gets the subtree ``recordings/<name>/`` of :mod:`analysis.timeline` on the same ``step``
timeline and with the same entity names: the maze with the observed position and the uncertain cells
coloured by their current marginal, the posterior over θ as a bar chart, the cells' marginals and the
entropy (and P(true θ) when the experimenter knows θ) as series, plus what only a live view has: the
next-action prediction P(a_k | Z_0:k) as a bar chart and the actions taken as a text log. Nothing
here opens a viewer; the caller passes a stream from :func:`analysis.timeline.open_stream`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from recorder import ACTION_NAMES

from .timeline import (OBSERVED_COLOR, OPTION_COLORS, STEP_TIMELINE, TRUE_COLOR, _points, bar_chart_tensors, cell_centres,
                       entity, log_maze, marginal_columns, marginal_styles)


_POINTS: dict[tuple[int, int], object] = {}  # (row, col) -> its Position2D array at the cell centre, built once


class LiveView:
    """Logs one episode of a live session: :meth:`begin` once, :meth:`log_step` after every
    observation with the engine's :class:`~inference.StepPosterior`, :meth:`end` when it ends.

    ``theta_true`` (what the experimenter set) adds the P(true θ) series; it is never used to compute
    anything shown as the posterior.

    A step logs the same entities and components as ``rr.log`` of the archetypes would (the point, the
    boxes' colours and labels, two ``BarChart`` s, three ``Scalars``, a ``TextLog``), but as arrow
    arrays built here and handed to rerun's logging call directly: rerun's archetype constructors cost
    more than the data (a ``BarChart`` of 32 values ≈ 0.13 ms to build, the whole step ≈ 1.5 ms before).
    """

    def __init__(self, rec, scenario, name: str, theta_true: int | None = None):
        import pyarrow as pa
        import rerun as rr

        self.rec, self.scenario, self.name, self.theta_true = rec, scenario, name, theta_true
        self._rr, self._pa, self._native = rr, pa, rec.to_native()
        centers, labels = cell_centres(scenario)
        self._centers, self._labels = centers, labels
        self._paths = {key: entity(name, *key.split("/")) for key in
                       ("maze/observed", "maze/cells", "posterior", "next_action", "actions", "marginals", "entropy",
                        "p_true")}
        self._shown = np.asarray(marginal_columns(scenario), dtype=np.intp)  # the marginal columns drawn as lines
        self._last_prediction: np.ndarray | None = None
        self._cells = _CellLayout.of(scenario)
        self._desc = {"positions": rr.Points2D.descriptor_positions(), "colors": rr.Boxes2D.descriptor_colors(),
                      "labels": rr.Boxes2D.descriptor_labels(), "bars": rr.BarChart.descriptor_values(),
                      "scalars": rr.Scalars.descriptor_scalars(), "text": rr.TextLog.descriptor_text()}

    def begin(self) -> None:
        """The static parts: maze, styles of the points, boxes and series."""
        rr, rec, p = self._rr, self.rec, self._paths
        log_maze(rec, self.name, self.scenario)
        rec.log(p["maze/observed"], rr.Points2D.from_fields(colors=[OBSERVED_COLOR], radii=[0.3], draw_order=10.0), static=True)
        rec.log(p["maze/cells"], rr.Boxes2D.from_fields(centers=self._centers, half_sizes=np.full_like(self._centers, 0.42),
                                                       show_labels=True, draw_order=3.0), static=True)
        rec.log(p["marginals"], marginal_styles(self.scenario), static=True)
        rec.log(p["entropy"], rr.SeriesLines(names="entropy (nats)"), static=True)
        if self.theta_true is not None:
            rec.log(p["p_true"], rr.SeriesLines(names="P(true θ)", colors=[TRUE_COLOR]), static=True)

    def _log(self, part: str, components: dict) -> None:
        """One entity's components at the current time: what ``rr.log`` does after building its arrays."""
        _log_arrow(self._paths[part], components, self._native)

    def _scalar(self, value):
        """One float64 scalar as an arrow array."""
        return self._pa.array([float(value)], self._pa.float64())

    def _text(self, text: str):
        return self._pa.array([text], self._pa.string())

    def log_step(self, k: int, observation_rc: tuple[int, int], posterior, action: int | None = None) -> None:
        """Log step ``k``: observation z_k (row, col), the :class:`~inference.StepPosterior` after it and
        ``action`` a_{k-1}, the one that led to it (None at k = 0)."""
        pa, d, log = self._pa, self._desc, self._log
        _set_step(int(k), self._native)
        r, c = observation_rc
        point = _POINTS.get((r, c))
        if point is None:
            point = _POINTS.setdefault((r, c), _points(np.array([[r, c]])))
        log("maze/observed", {d["positions"]: point})
        colors, labels = self._cells.boxes(posterior.marginals)
        log("maze/cells", {d["colors"]: pa.array(colors), d["labels"]: pa.array(labels, pa.string())})
        log("posterior", {d["bars"]: bar_chart_tensors(posterior.posterior[None])})
        log("next_action", {d["bars"]: bar_chart_tensors(posterior.action_probs[None])})
        log("marginals", {d["scalars"]: pa.array(posterior.marginals[self._shown])})
        log("entropy", {d["scalars"]: self._scalar(posterior.entropy)})
        if self.theta_true is not None:
            log("p_true", {d["scalars"]: self._scalar(posterior.posterior[self.theta_true])})
        if action is not None:
            predicted = "" if self._last_prediction is None else f" (predicted {self._last_prediction[int(action)]:.2f})"
            log("actions", {d["text"]: self._text(f"step {k - 1}: {ACTION_NAMES[int(action)]}{predicted}")})
        self._last_prediction = np.asarray(posterior.action_probs, dtype=np.float64)

    def end(self, k: int, reason: str, posterior=None) -> None:
        """Log how the episode ended; ``posterior`` (after conditioning on the end) replaces step ``k``'s
        bar chart and series."""
        d, log = self._desc, self._log
        _set_step(int(k), self._native)
        log("actions", {d["text"]: self._text(f"episode ended at step {k}: {reason}")})
        if posterior is not None:
            log("posterior", {d["bars"]: bar_chart_tensors(posterior.posterior[None])})
            log("entropy", {d["scalars"]: self._scalar(posterior.entropy)})
            if self.theta_true is not None:
                log("p_true", {d["scalars"]: self._scalar(posterior.posterior[self.theta_true])})
        self.rec.flush()


def _set_step(k: int, native) -> None:
    """``rec.set_time(STEP_TIMELINE, sequence=k)`` on the native recording (the binding it ends in)."""
    import rerun_bindings

    rerun_bindings.set_time_sequence(STEP_TIMELINE, k, recording=native)


def _log_arrow(path: str, components: dict, native) -> None:  # rerun's internal binding: a new rerun (the pin
    # is <0.42) needs tests/test_live.py, which compares this view's .rrd with the archetypes' step by step
    """``rec.log`` of ready arrow arrays (descriptor -> array of one step's instances) to the native
    recording ``native``, without its per-call Python layers: the binding ``rr.log`` ends in. Unlike
    ``rec.log`` (outside strict mode), an error raises."""
    import rerun_bindings

    rerun_bindings.log_arrow_msg(path, components=components, static_=False, recording=native)


class _CellLayout:
    """The uncertain cells' boxes from the marginals [K] in one pass over all cells: each cell's colour
    Σ_option P(option) · colour(option) (truncated to uint8, as rerun's RGBA uint32 with alpha 255) and
    its label "<cell>: <top option> <P(top):.2f>", as ``rr.Boxes2D(colors=, labels=)`` would log them."""

    def __init__(self, index: np.ndarray, valid: np.ndarray, option_colors: np.ndarray, heads: np.ndarray):
        self.index, self.valid, self.option_colors, self.heads = index, valid, option_colors, heads
        self.padded = not valid.all()  # cells with fewer options than the widest
        self.rows = np.arange(len(index))

    @classmethod
    def of(cls, scenario) -> _CellLayout:
        width = max(len(options) for _, options in scenario.cells)
        n = len(scenario.cells)
        index = np.zeros((n, width), dtype=np.intp)  # marginal column of cell j's option o (0 where none)
        valid = np.zeros((n, width), dtype=bool)
        colors = np.zeros((n, width, 3))  # colour of cell j's option o (0 where none)
        heads = np.empty((n, width), dtype=object)
        col = 0
        for j, (label, options) in enumerate(scenario.cells):
            m = len(options)
            index[j, :m] = np.arange(col, col + m)
            valid[j, :m] = True
            colors[j, :m] = np.stack([OPTION_COLORS[o] for o in options])
            heads[j, :m] = [f"{label}: {option} " for option in options]
            col += m
        return cls(index, valid, colors, heads)

    def boxes(self, marginals: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """(RGBA uint32 [cells], labels [cells])."""
        block = marginals[self.index]  # [cells, options]; a padded option weighs the colour 0
        mixed = block[:, 0, None] * self.option_colors[:, 0]
        for o in range(1, block.shape[1]):  # options in order, as each cell's block @ colours sums them
            mixed = mixed + block[:, o, None] * self.option_colors[:, o]
        rgba = np.empty((len(block), 4), dtype=np.uint8)  # little-endian bytes of 0xRRGGBBAA
        rgba[:, 0] = 255
        rgba[:, 3:0:-1] = mixed  # truncated like astype(np.uint8)
        top = (np.where(self.valid, block, -1.0) if self.padded else block).argmax(axis=1)
        p = block[self.rows, top].tolist()
        return rgba.view("<u4")[:, 0], [f"{head}{q:.2f}" for head, q in zip(self.heads[self.rows, top].tolist(), p)]


def live_blueprint(names: Sequence[str], max_tabs: int = 64):
    """The live layout, in the style of :func:`analysis.timeline.blueprint`: per episode a tab with the
    maze beside the posterior and the next-action prediction, the marginals and the entropy; the
    newest episode last and active."""
    import rerun.blueprint as rrb

    tabs = []
    for name in list(names)[-max_tabs:]:
        tabs.append(rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(name="maze", origin=entity(name, "maze")),
                         rrb.TextLogView(name="actions", origin=entity(name, "actions")), row_shares=[3, 1]),
            rrb.Vertical(
                rrb.BarChartView(name="P(θ | Z)", origin=entity(name, "posterior")),
                rrb.BarChartView(name="P(next action): up, down, left, right", origin=entity(name, "next_action")),
                rrb.TimeSeriesView(name="cell marginals", origin=entity(name, "marginals")),
                rrb.TimeSeriesView(name="P(true θ), entropy", contents=[entity(name, "p_true"), entity(name, "entropy")]),
            ),
            column_shares=[2, 3], name=name,
        ))
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=len(tabs) - 1 if tabs else None), rrb.TimePanel(state="expanded"),
                         collapse_panels=False)
