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

from .timeline import (OBSERVED_COLOR, OPTION_COLORS, STEP_TIMELINE, TRUE_COLOR, cell_centres, entity, log_maze,
                       marginal_columns, marginal_styles)



class LiveView:
    """Logs one episode of a live session: :meth:`begin` once, :meth:`log_step` after every
    observation with the engine's :class:`~inference.StepPosterior`, :meth:`end` when it ends.

    ``theta_true`` (what the experimenter set) adds the P(true θ) series; it is never used to compute
    anything shown as the posterior.
    """

    def __init__(self, rec, scenario, name: str, theta_true: int | None = None):
        import rerun as rr

        self.rec, self.scenario, self.name, self.theta_true = rec, scenario, name, theta_true
        self._rr = rr
        centers, labels = cell_centres(scenario)
        self._centers, self._labels = centers, labels
        # per cell: (label, options, first marginal column, colour of each option [n_options, 3])
        self._cells = []
        col = 0
        for label, options in scenario.cells:
            self._cells.append((label, options, col, np.stack([OPTION_COLORS[o] for o in options]).astype(np.float64)))
            col += len(options)
        self._paths = {key: entity(name, *key.split("/")) for key in
                       ("maze/observed", "maze/cells", "posterior", "next_action", "actions", "marginals", "entropy",
                        "p_true")}
        self._shown = marginal_columns(scenario)  # the marginal columns drawn as lines, in the entity's order
        self._last_prediction: np.ndarray | None = None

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

    def log_step(self, k: int, observation_rc: tuple[int, int], posterior, action: int | None = None) -> None:
        """Log step ``k``: observation z_k (row, col), the :class:`~inference.StepPosterior` after it and
        ``action`` a_{k-1}, the one that led to it (None at k = 0)."""
        rr, rec, p = self._rr, self.rec, self._paths
        rec.set_time(STEP_TIMELINE, sequence=int(k))
        r, c = observation_rc
        rec.log(p["maze/observed"], rr.Points2D.from_fields(positions=[[c + 0.5, r + 0.5]]))
        marg = posterior.marginals
        colors, labels = [], []
        for label, options, col, option_colors in self._cells:
            block = marg[col: col + len(options)]
            colors.append(block @ option_colors)
            top = int(block.argmax())
            labels.append(f"{label}: {options[top]} {block[top]:.2f}")
        rec.log(p["maze/cells"], rr.Boxes2D.from_fields(colors=np.array(colors).astype(np.uint8), labels=labels))
        rec.log(p["posterior"], rr.BarChart(posterior.posterior))
        rec.log(p["next_action"], rr.BarChart(posterior.action_probs))
        rec.log(p["marginals"], rr.Scalars(marg[self._shown]))
        rec.log(p["entropy"], rr.Scalars(posterior.entropy))
        if self.theta_true is not None:
            rec.log(p["p_true"], rr.Scalars(posterior.posterior[self.theta_true]))
        if action is not None:
            predicted = "" if self._last_prediction is None else f" (predicted {self._last_prediction[int(action)]:.2f})"
            rec.log(p["actions"], rr.TextLog(f"step {k - 1}: {ACTION_NAMES[int(action)]}{predicted}"))
        self._last_prediction = np.asarray(posterior.action_probs, dtype=np.float64)

    def end(self, k: int, reason: str, posterior=None) -> None:
        """Log how the episode ended; ``posterior`` (after conditioning on the end) replaces step ``k``'s
        bar chart and series."""
        rr, rec, p = self._rr, self.rec, self._paths
        rec.set_time(STEP_TIMELINE, sequence=int(k))
        rec.log(p["actions"], rr.TextLog(f"episode ended at step {k}: {reason}"))
        if posterior is not None:
            rec.log(p["posterior"], rr.BarChart(posterior.posterior))
            rec.log(p["entropy"], rr.Scalars(posterior.entropy))
            if self.theta_true is not None:
                rec.log(p["p_true"], rr.Scalars(posterior.posterior[self.theta_true]))
        rec.flush()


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
