"""Aggregate statistics of results tables (polars in, polars out).

A finished episode's posterior stays what it was at its last step: step-indexed statistics carry
each recording's last row forward (``carry_forward``), so every recording counts at every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import polars as pl

from . import results as R


def at_steps(frame: pl.DataFrame | pl.LazyFrame, steps: Sequence[int]) -> pl.LazyFrame:
    """One row per (recording, method, target step): the row at ``min(step, n_steps)``, with the
    target in column ``step`` and the row's own step in ``source_step``."""
    lf = frame.lazy()
    targets = pl.LazyFrame({"_target": list(steps)}, schema={"_target": pl.Int64})
    keys = lf.select(R.RECORDING, R.METHOD, R.N_STEPS).unique()
    wanted = keys.join(targets, how="cross").with_columns(
        pl.min_horizontal(pl.col("_target"), pl.col(R.N_STEPS)).alias(R.STEP))
    return (wanted.join(lf.drop(R.N_STEPS), on=[R.RECORDING, R.METHOD, R.STEP])
            .rename({R.STEP: "source_step"}).rename({"_target": R.STEP}))


def mean_p_true(frame: pl.DataFrame | pl.LazyFrame, steps: Sequence[int]) -> pl.DataFrame:
    """Mean P(true θ) per method at each of ``steps`` (carried forward), with the count of recordings."""
    return (at_steps(frame, steps).filter(pl.col(R.P_TRUE).is_not_null())
            .group_by(R.METHOD, R.STEP).agg(pl.col(R.P_TRUE).mean().alias("mean_p_true"), pl.len().alias("recordings"))
            .sort(R.METHOD, R.STEP).collect())
