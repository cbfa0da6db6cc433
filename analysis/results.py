"""Posterior traces as a polars table: one row per (recording, method, step).

The column names are this module's constants; every consumer (figures, reports, tests) uses them.
Ground truth enters here, for scoring only: ``theta_true``, ``p_true`` and the per-cell
``cellN_p_true`` columns are null for recordings without it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl

RECORDING = "recording"
SCENARIO = "scenario"
SCENARIO_SHA = "scenario_sha256"
AGENT = "agent"
METHOD = "method"
ETA = "eta"
STEP = "step"
N_STEPS = "n_steps"
END_REASON = "end_reason"
THETA_TRUE = "theta_true"
P_TRUE = "p_true"
THETA_MAP = "theta_map"
P_MAP = "p_map"
ENTROPY = "entropy"
LOG_EVIDENCE = "log_evidence"
POSTERIOR = "posterior"
ACTION = "action"
ACTION_PROBS = "action_probs"
P_ACTION = "p_action"
USE_ACTIONS = "use_actions"


def cell_p_true_column(label: str) -> str:
    """Column of the posterior marginal of cell ``label``'s true option."""
    return f"cell{label}_p_true"


def traces_to_frame(traces: Sequence, eta: float | None = None, use_actions: bool = False) -> pl.DataFrame:
    """Flatten :class:`~inference.Trace` objects (one scenario) into the results table."""
    if not traces:
        return pl.DataFrame()
    scenario = traces[0].episode.scenario
    cells = traces[0].cells
    n_theta = scenario.n_theta
    lengths = np.array([len(t.posterior) for t in traces])
    rows = int(lengths.sum())
    post = np.concatenate([t.posterior for t in traces])  # [N, Θ]
    step = np.concatenate([np.arange(n) for n in lengths])
    rep = np.repeat(np.arange(len(traces)), lengths)

    theta_true = np.array([t.episode.ground_truth.theta if t.episode.ground_truth else -1 for t in traces])[rep]
    has_truth = theta_true >= 0
    p_true = np.where(has_truth, post[np.arange(rows), np.where(has_truth, theta_true, 0)], np.nan)

    actions = np.full(rows, -1, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    for i, t in enumerate(traces):
        if t.episode.actions is not None:
            actions[offsets[i]: offsets[i] + len(t.episode.actions)] = t.episode.actions
    act_probs = np.concatenate([t.action_probs for t in traces])  # [N, A]
    p_action = np.where(actions >= 0, act_probs[np.arange(rows), actions.clip(0)], np.nan)

    marg = post @ cells.onehot  # [N, K]
    data = {
        RECORDING: [str(t.episode.path) for t in traces],
        SCENARIO: scenario.name,
        SCENARIO_SHA: scenario.sha256,
        AGENT: [t.episode.agent for t in traces],
        METHOD: [t.method for t in traces],
        END_REASON: [t.episode.end_reason for t in traces],
        N_STEPS: lengths - 1,
    }
    per_rec = pl.DataFrame(data).with_row_index("_i")
    frame = pl.DataFrame({
        "_i": rep.astype(np.uint32),
        STEP: step.astype(np.int64),
        THETA_TRUE: pl.Series(theta_true).replace(-1, None),
        P_TRUE: pl.Series(p_true).fill_nan(None),
        THETA_MAP: post.argmax(axis=1),
        P_MAP: post.max(axis=1),
        ENTROPY: np.concatenate([t.entropy for t in traces]),
        LOG_EVIDENCE: np.concatenate([t.log_evidence for t in traces]),
        POSTERIOR: post,
        ACTION: pl.Series(actions).replace(-1, None),
        ACTION_PROBS: act_probs,
        P_ACTION: pl.Series(p_action).fill_nan(None),
        **{name: marg[:, j] for j, name in enumerate(cells.columns)},
    })
    true_digits = scenario.digits_table[np.where(has_truth, theta_true, 0)]  # [N, n_cells]
    col = 0
    for j, (label, options) in enumerate(scenario.cells):
        p = marg[np.arange(rows), col + true_digits[:, j]]
        frame = frame.with_columns(pl.Series(cell_p_true_column(label), np.where(has_truth, p, np.nan)).fill_nan(None))
        col += len(options)
    frame = frame.with_columns(pl.lit(eta, dtype=pl.Float64).alias(ETA), pl.lit(use_actions).alias(USE_ACTIONS))
    assert frame[POSTERIOR].dtype == pl.Array(pl.Float64, n_theta)
    return per_rec.join(frame, on="_i").drop("_i")


def write_results(frame: pl.DataFrame, path: str | Path) -> Path:
    """Write the results table to parquet (zstd), under a temporary name renamed when complete, so a
    failure never leaves a half-written file."""
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(f".{path.name}.part")
    try:
        frame.write_parquet(part, compression="zstd")
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)
    return path


def collect(query: pl.LazyFrame) -> pl.DataFrame:
    """Run a query over results on polars' streaming engine, so scanned files need not fit in memory."""
    return query.collect(engine="streaming")


def scan_results(source: str | Path | Sequence[str | Path]) -> pl.LazyFrame:
    """Lazily scan results: a parquet file, a folder of them, a glob, or a list of any of these."""
    sources = [source] if isinstance(source, (str, Path)) else list(source)
    files: list[str] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            files.extend(str(f) for f in sorted(p.rglob("*.parquet")))
        else:
            files.append(str(p))
    if not files:
        raise FileNotFoundError(f"no parquet results in {', '.join(map(str, sources))}")
    return pl.scan_parquet(files, missing_columns="insert", extra_columns="ignore")
