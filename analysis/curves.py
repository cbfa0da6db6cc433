"""Training curves of a model bank (``curves.parquet``) to rerun: one series per (metric, θ), on one
``train_step`` timeline (a DRQN iteration, a distillation step or a predictor step, by phase:
``predictor`` on π_θ's trajectories, ``blind`` on the θ-blind explorer's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

TIMELINE = "train_step"
METRICS = {"drqn": ("episode_return", "td_loss", "epsilon"),
           "distill": ("distill_loss",),
           "predictor": ("predictor_ce", "predictor_mse", "predictor_end_bce"),
           "blind": ("predictor_ce", "predictor_mse", "predictor_end_bce")}


def log_curves(rec, curves: pl.DataFrame) -> list[str]:
    """Log every (phase, metric, θ) series of ``curves`` with ``send_columns``; returns the entity paths."""
    import rerun as rr

    paths = []
    for phase, metrics in METRICS.items():
        d = curves.filter(pl.col("phase") == phase).sort("theta", "step")
        for metric in metrics:
            if metric not in d.columns:
                continue
            for (theta,), g in d.filter(pl.col(metric).is_not_null()).group_by(["theta"], maintain_order=True):
                path = f"training/{phase}/{metric}/theta{theta:02d}"
                rec.log(path, rr.SeriesLines(names=f"θ {theta}"), static=True)
                rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, sequence=g["step"].to_numpy())],
                                 columns=rr.Scalars.columns(scalars=g[metric].to_numpy().astype(np.float64)))
                paths.append(path)
    return paths


def curves_blueprint():
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(name=f"{phase}: {metric}", origin=f"training/{phase}/{metric}",
                                plot_legend=rrb.PlotLegend(visible=False))
             for phase, metrics in METRICS.items() for metric in metrics]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


def write_curves_rrd(bank: Path, rrd: Path) -> Path:
    """The training curves of the bank folder ``bank`` as an ``.rrd`` file."""
    from inference.training import CURVES_FILE  # torch is loaded already: this runs after training

    from .timeline import close_stream, open_stream

    rec = open_stream("percept_train", rrd, default_blueprint=curves_blueprint(), name=f"train · {Path(bank)}",
                      properties={"bank": bank}, atomic=True)
    log_curves(rec, pl.read_parquet(Path(bank) / CURVES_FILE))
    close_stream(rec, rrd)
    return Path(rrd)
