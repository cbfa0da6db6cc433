"""Posterior traces as a polars table: one row per (recording, method, step).

The column names are this module's constants; every consumer (figures, reports, tests) uses them.
Ground truth enters here, for scoring only: ``theta_true``, ``p_true`` and the per-cell
``cellN_p_true`` columns are null for recordings without it.

A results file carries its provenance: the columns ``bank``, ``bank_sha256`` and ``likelihood`` say
which model produced each row, and the parquet key-value metadata (:data:`PROVENANCE_KEYS`) holds
percept's version, the command line, the resolved command config and one entry per inference run.
"""

from __future__ import annotations

import datetime as _dt
import json
import shlex
import sys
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
HORIZON = "horizon"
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
BANK = "bank"
BANK_SHA = "bank_sha256"
LIKELIHOOD = "likelihood"
ENDED = "ended"

# string columns stored as categoricals: open-ended (an Enum's fixed categories would differ from file
# to file, and polars refuses to scan such files together)
CATEGORICAL_COLUMNS = (METHOD, AGENT)
# what identifies one posterior trace (the same recording can be replayed by several methods and η)
TRACE_COLUMNS = (RECORDING, METHOD, ETA, USE_ACTIONS)
# what identifies one inference run in the provenance metadata
RUN_KEY = (SCENARIO, SCENARIO_SHA, METHOD, ETA, USE_ACTIONS, LIKELIHOOD, BANK, BANK_SHA)

# parquet key-value metadata of a results file
META_VERSION = "percept.version"
META_COMMAND = "percept.command"
META_CREATED = "percept.created_at"
META_CONFIG = "percept.config"
META_RUNS = "percept.runs"
PROVENANCE_KEYS = (META_VERSION, META_COMMAND, META_CREATED, META_CONFIG, META_RUNS)


def cell_p_true_column(label: str) -> str:
    """Column of the posterior marginal of cell ``label``'s true option."""
    return f"cell{label}_p_true"


def traces_to_frame(traces: Sequence, eta: float | None = None, use_actions: bool = False,
                    provenance: dict | None = None) -> pl.DataFrame:
    """Flatten :class:`~inference.Trace` objects (one scenario) into the results table.
    ``provenance`` (see :func:`inference.methods.method_provenance`) fills the ``bank``,
    ``bank_sha256`` and ``likelihood`` columns; they are null without it."""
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
        HORIZON: scenario.horizon,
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
    provenance = provenance or {}
    frame = frame.with_columns(pl.lit(eta, dtype=pl.Float64).alias(ETA), pl.lit(use_actions).alias(USE_ACTIONS),
                               *(pl.lit(provenance.get(c), dtype=pl.String).alias(c) for c in (BANK, BANK_SHA, LIKELIHOOD)))
    assert frame[POSTERIOR].dtype == pl.Array(pl.Float64, n_theta)
    return with_categoricals(per_rec.join(frame, on="_i").drop("_i"))


def with_categoricals(frame: pl.DataFrame | pl.LazyFrame):
    """``method`` and ``agent`` as categorical columns (any other columns unchanged)."""
    names = frame.collect_schema().names()
    return frame.with_columns(pl.col(c).cast(pl.String).cast(pl.Categorical) for c in CATEGORICAL_COLUMNS if c in names)


def provenance_metadata(frame: pl.DataFrame | pl.LazyFrame, config: dict | None = None) -> dict[str, str]:
    """The parquet key-value metadata of ``frame``: percept's version, the command line, the time,
    the resolved command ``config`` (JSON) and the inference runs in the frame (JSON list: one per
    distinct scenario, method, η, use_actions, likelihood, bank and bank sha256, with its counts of
    recordings and rows)."""
    from recorder._version import __version__

    names = frame.collect_schema().names()
    key = [c for c in RUN_KEY if c in names]
    runs = []
    if key and RECORDING in names:
        runs = (frame.lazy().group_by(key).agg(pl.col(RECORDING).n_unique().alias("recordings"), pl.len().alias("rows"))
                .with_columns(pl.col(c).cast(pl.String) for c in CATEGORICAL_COLUMNS if c in key)
                .sort(key, nulls_last=True).pipe(collect).to_dicts())
    return {
        META_VERSION: __version__,
        META_COMMAND: shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else "",
        META_CREATED: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        META_CONFIG: json.dumps(config or {}, sort_keys=True, default=str),
        META_RUNS: json.dumps(runs, default=str),
    }


def fill_to_horizon(frame: pl.DataFrame | pl.LazyFrame, horizon: int) -> pl.DataFrame:
    """The results with every trace carried forward to step ``horizon``: a finished episode's last
    row repeated at each later step, with the boolean column ``ended`` True on those copies (step >
    ``n_steps``) and False on recorded steps. A recording cut off before its end (``end_reason`` null) is
    carried forward as well, as :func:`analysis.metrics.at_steps` carries it; filter on ``end_reason`` to
    leave it out. A plain ``group_by("method", "step")`` mean of
    ``p_true`` over this frame is the paper's statistic, :func:`analysis.metrics.p_true_by_step`. A frame
    filled already is filled anew from its recorded rows (the same rows for the same ``horizon``)."""
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 0:
        raise ValueError(f"horizon must be a non-negative integer, got {horizon!r}")
    lf = frame.lazy()
    names = lf.collect_schema().names()
    if ENDED in names:  # the copies of an earlier fill go; the recorded rows are filled again (null: a file unfilled)
        lf = lf.filter(~pl.col(ENDED).fill_null(False)).drop(ENDED)
    key = [c for c in TRACE_COLUMNS if c in names]
    steps = pl.LazyFrame({"_s": list(range(int(horizon) + 1))}, schema={"_s": pl.Int64})
    tail = (lf.filter(pl.col(STEP) == pl.col(N_STEPS)).join(steps, how="cross")
            .filter(pl.col("_s") > pl.col(STEP)).with_columns(pl.col("_s").alias(STEP)).drop("_s"))
    filled = pl.concat([lf.with_columns(pl.lit(False).alias(ENDED)), tail.with_columns(pl.lit(True).alias(ENDED))])
    return filled.sort(*key, STEP, nulls_last=True).pipe(collect)


def write_results(frame: pl.DataFrame, path: str | Path, config: dict | None = None) -> Path:
    """Write the results table to parquet (zstd), ``method`` and ``agent`` as categoricals, with its
    provenance (:func:`provenance_metadata`, ``config`` the resolved command config) as key-value
    metadata; under a temporary name renamed when complete, so a failure never leaves a half-written file."""
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(f".{path.name}.part")
    try:
        with_categoricals(frame).write_parquet(part, compression="zstd", metadata=provenance_metadata(frame, config))
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)
    return path


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, deepest first: what creating it would make."""
    folder = Path(folder)
    return [d for d in (folder, *folder.parents) if not d.exists()]


def remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first, as :func:`missing_folders` lists them) while they are empty."""
    for d in folders:
        try:
            d.rmdir()
        except OSError:
            break


class ResultsWriter:
    """Write a results file block by block, so memory holds one block whatever the number of rows.

    Each :meth:`write` stores its frame as a parquet part in a hidden folder beside ``path``;
    :meth:`finish` copies the parts, in order, into ``path`` as row groups (one file, the same columns
    and provenance as :func:`write_results`; frames of different scenarios are concatenated diagonally)
    under a temporary name renamed when complete. Leaving the ``with`` block by an exception removes
    the parts and writes nothing."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.parts_dir = self.path.with_name(f".{self.path.name}.parts")  # other writers (an executor's workers)
        # may put part-*.parquet files here too
        self._n = 0
        self.rows = 0

    def __enter__(self) -> ResultsWriter:
        import shutil

        shutil.rmtree(self.parts_dir, ignore_errors=True)
        self._made = missing_folders(self.path.parent)
        self.parts_dir.mkdir(parents=True)
        return self

    def write(self, frame: pl.DataFrame) -> None:
        """Add the rows of ``frame`` (one block of the results)."""
        if frame.height == 0:
            return
        with_categoricals(frame).write_parquet(self.parts_dir / f"part-{self._n:06d}.parquet", compression="zstd")
        self._n += 1
        self.rows += frame.height

    def finish(self, config: dict | None = None) -> Path:
        """Stream the parts into ``path`` with their provenance (``config``: the resolved command config)."""
        import os

        import pyarrow.parquet as pq

        parts = sorted(self.parts_dir.glob("part-*.parquet"))
        if not parts:
            return write_results(pl.DataFrame(), self.path, config)
        lf = pl.concat([pl.scan_parquet(p) for p in parts], how="diagonal_relaxed")
        metadata = provenance_metadata(lf, config)
        schemas = [pq.read_schema(p) for p in parts]
        part = self.path.with_name(f".{self.path.name}.part")
        try:
            if all(s.equals(schemas[0]) for s in schemas):  # one scenario: copy the parts as row groups
                schema = schemas[0].with_metadata({**(schemas[0].metadata or {}), **metadata})
                with pq.ParquetWriter(part, schema, compression="zstd") as out:
                    for p in parts:
                        out.write_table(pq.read_table(p).replace_schema_metadata(schema.metadata))
            else:  # columns differ (several scenarios): polars aligns them
                lf.sink_parquet(part, compression="zstd", metadata=metadata, engine="streaming")
            os.replace(part, self.path)
        finally:
            part.unlink(missing_ok=True)
        return self.path

    def __exit__(self, exc_type, exc, tb) -> None:
        import shutil

        shutil.rmtree(self.parts_dir, ignore_errors=True)
        if exc_type is not None:  # a failed command leaves no folder it made behind
            remove_empty(self._made)


def read_provenance(path: str | Path) -> dict:
    """The provenance of one results file: ``version``, ``command``, ``created_at`` (strings, "" when
    absent), ``config`` (dict) and ``runs`` (list of dicts); empty values for a file written without."""
    meta = pl.read_parquet_metadata(path)
    return {
        "version": meta.get(META_VERSION, ""),
        "command": meta.get(META_COMMAND, ""),
        "created_at": meta.get(META_CREATED, ""),
        "config": json.loads(meta.get(META_CONFIG) or "{}"),
        "runs": json.loads(meta.get(META_RUNS) or "[]"),
    }


def collect(query: pl.LazyFrame) -> pl.DataFrame:
    """Run a query over results on polars' streaming engine, so scanned files need not fit in memory."""
    return query.collect(engine="streaming")


def scan_results(source: str | Path | Sequence[str | Path]) -> pl.LazyFrame:
    """Lazily scan results: a parquet file, a folder of them (searched recursively), a glob, or a list
    of any of these. Folders and globs are scanned with hive partitioning on, as polars and duckdb do:
    a file under ``method=exact/agent=planner/`` gets those columns. Within one source the columns are
    those of all its files (a column a file lacks is null there: a file written before ``horizon`` beside
    one written after), typed as the first file that has them; several sources are concatenated
    diagonally (each keeps its columns)."""
    sources = [source] if isinstance(source, (str, Path)) else list(source)
    scans: list[pl.LazyFrame] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            if next(p.rglob("*.parquet"), None) is None:
                continue
            # the parquet files only: a results folder often holds figures, reports and .rrd files beside them
            scans.append(pl.scan_parquet(str(p / "**" / "*.parquet"), hive_partitioning=True, missing_columns="insert",
                                         extra_columns="ignore", schema=_union_schema(results_files(p))))
        elif p.is_file():
            scans.append(pl.scan_parquet(p, missing_columns="insert", extra_columns="ignore"))
        elif any(ch in str(s) for ch in "*?["):
            if not _glob_matches(str(s)):
                continue
            scans.append(pl.scan_parquet(str(s), hive_partitioning=True, missing_columns="insert", extra_columns="ignore",
                                         schema=_union_schema(results_files(str(s)))))
        else:
            raise FileNotFoundError(f"{s}: no such results file or folder")
    if not scans:
        raise FileNotFoundError(f"no parquet results in {', '.join(map(str, sources))}")
    return scans[0] if len(scans) == 1 else pl.concat(scans, how="diagonal_relaxed")


def _union_schema(files: Sequence[Path]) -> pl.Schema:
    """The columns of every file in ``files`` (each typed as the first file that has it; hive partition columns
    come from the paths, not from here), read from the parquet footers alone."""
    columns: dict = {}
    for f in (f for f in files if f.is_file()):  # a glob may also match folders
        for name, dtype in pl.read_parquet_schema(f).items():
            columns.setdefault(name, dtype)
    return pl.Schema(columns)


def results_files(source: str | Path | Sequence[str | Path]) -> list[Path]:
    """The parquet files :func:`scan_results` reads from ``source``, sorted within each source."""
    import glob

    files: list[Path] = []
    for s in [source] if isinstance(source, (str, Path)) else list(source):
        p = Path(s)
        if p.is_dir():
            files.extend(sorted(p.rglob("*.parquet")))
        elif p.is_file():
            files.append(p)
        else:
            files.extend(sorted(Path(f) for f in glob.glob(str(s), recursive=True)))
    return files


def provenance_table(source: str | Path | Sequence[str | Path]) -> pl.DataFrame:
    """One row per (results file, inference run) of ``source``: the file, percept's version, the
    command line, and the run's method, η, likelihood, bank sha256 (first 12 hex digits) and
    recordings; a file without provenance metadata gets one row of nulls beside its name."""
    rows = []
    for f in results_files(source):
        prov = read_provenance(f)
        base = {"file": str(f), "version": prov["version"] or None, "command": prov["command"] or None}
        for run in prov["runs"] or [{}]:
            sha = run.get(BANK_SHA)
            rows.append({**base, METHOD: run.get(METHOD), ETA: run.get(ETA), LIKELIHOOD: run.get(LIKELIHOOD),
                         BANK_SHA: sha[:12] if sha else None, "recordings": run.get("recordings")})
    schema = {"file": pl.String, "version": pl.String, "command": pl.String, METHOD: pl.String, ETA: pl.Float64,
              LIKELIHOOD: pl.String, BANK_SHA: pl.String, "recordings": pl.Int64}
    return pl.DataFrame(rows, schema=schema)


def _glob_matches(pattern: str) -> bool:
    import glob

    return next(glob.iglob(pattern, recursive=True), None) is not None
