"""Aggregate statistics of results tables: polars in, polars out.

Every function takes a results frame (eager or lazy, see :mod:`analysis.results`) and returns a
small eager frame, grouped by ``by`` (default: the method). A finished episode's posterior stays what
it was at its last step: step-indexed statistics carry each recording's last row forward
(:func:`at_steps`), so every recording counts at every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import polars as pl

from . import results as R

TRACE_KEY = R.TRACE_COLUMNS  # what identifies one posterior trace (one home: analysis.results)
Z_95 = 1.959963984540054
HEADLINE_STEPS = (14, 30, 50, 100)
"""the paper's steps (its maze's horizon is 100); a scenario's own horizon cuts them (:func:`headline_steps`)"""
PAPER_SPAN = 100
"""the steps a statistic spans where the results do not say their scenario's horizon (files written before the
``horizon`` column): the paper's 100, or the longest recording where that is longer"""


def _lazy(frame: pl.DataFrame | pl.LazyFrame) -> pl.LazyFrame:
    return frame.lazy()


def at_steps(frame: pl.DataFrame | pl.LazyFrame, steps: Sequence[int]) -> pl.LazyFrame:
    """One row per (trace, target step): the trace's row at ``min(step, n_steps)``, the target in
    column ``step`` and the row's own step in ``source_step``."""
    lf = _lazy(frame)
    key = [c for c in TRACE_KEY if c in lf.collect_schema().names()]
    targets = pl.LazyFrame({"_target": list(steps)}, schema={"_target": pl.Int64})
    wanted = (lf.select(*key, R.N_STEPS).unique().join(targets, how="cross")
              .with_columns(pl.min_horizontal("_target", R.N_STEPS).alias(R.STEP)))
    return (wanted.join(lf.drop(R.N_STEPS), on=[*key, R.STEP], nulls_equal=True)
            .rename({R.STEP: "source_step"}).rename({"_target": R.STEP}))


def span(frame: pl.DataFrame | pl.LazyFrame) -> int:
    """The last step the statistics of ``frame`` span: its scenario's horizon (column ``horizon``; the longest
    where several are pooled), or where the results predate that column, :data:`PAPER_SPAN` or the longest
    recording's steps, whichever is more. A recording that ended sooner counts with its last posterior."""
    return _span(*_extent(frame))


def _span(horizon: int | None, longest: int) -> int:
    return horizon if horizon is not None else max(PAPER_SPAN, longest)


def _extent(frame) -> tuple[int | None, int]:
    """(the largest ``horizon`` of ``frame``, None where no row has one; the longest recording's steps)."""
    lf = _lazy(frame)
    has = R.HORIZON in lf.collect_schema().names()
    row = lf.select(pl.col(R.HORIZON).max() if has else pl.lit(None, dtype=pl.Int64).alias(R.HORIZON),
                    pl.col(R.N_STEPS).max()).pipe(R.collect).row(0)
    return (None if row[0] is None else int(row[0])), int(row[1] or 0)


def series_steps(frame) -> range:
    """The steps of a per-step series (Fig. 4, Fig. 3): 0.. :func:`span`, but no further than the longest
    recording where that is past the paper's 100 (every curve is flat after it: a horizon of 10^6 would
    otherwise build recordings × 10^6 rows for a flat line)."""
    horizon, longest = _extent(frame)
    return range(min(_span(horizon, longest), max(longest, PAPER_SPAN)) + 1)


def headline_steps(last: int) -> tuple[int, ...]:
    """The paper's steps (:data:`HEADLINE_STEPS`) before ``last``, then ``last`` (a horizon of 100 gives
    the paper's own; of 60: 14, 30, 50, 60; of 200: 14, 30, 50, 100, 200)."""
    return (*[k for k in HEADLINE_STEPS if k < last], last)


def _mean_band(col: str, name: str) -> list[pl.Expr]:
    """The mean of ``col`` (values in [0, 1]) with a 95 % Wilson score interval: a mean p of n values
    in [0, 1] has variance at most p(1 - p) / n, so the interval of a proportion bounds it, and it
    stays inside [0, 1] where the normal approximation (mean ± 1.96 s/√n) crosses 1 near certainty."""
    p, n = pl.col(col).mean(), pl.col(col).count()
    z2n = Z_95 ** 2 / n
    centre = (p + z2n / 2) / (1 + z2n)
    half = Z_95 / (1 + z2n) * (p * (1 - p) / n + z2n / (4 * n)).sqrt()
    return [p.alias(name), (centre - half).alias(f"{name}_lo"), (centre + half).alias(f"{name}_hi"),
            n.alias("recordings")]


def p_true_by_step(frame, steps: Sequence[int] | None = None, by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """Mean P(true θ) at each step (default :func:`series_steps`) with a 95 % Wilson score band (see
    :func:`_mean_band`): Fig. 4."""
    steps = series_steps(frame) if steps is None else steps
    return (at_steps(frame, steps).filter(pl.col(R.P_TRUE).is_not_null())
            .group_by(*by, R.STEP).agg(*_mean_band(R.P_TRUE, "mean_p_true")).sort(*by, R.STEP).pipe(R.collect))


def mean_p_true(frame, steps: Sequence[int], by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """Mean P(true θ) per group at each of ``steps``, with the count of recordings."""
    return p_true_by_step(frame, steps, by).select(*by, R.STEP, "mean_p_true", "recordings")


def headline(frame, steps: Sequence[int] | None = None, by: Sequence[str] = (R.METHOD,),
             last: int | None = None) -> pl.DataFrame:
    """One row per group, one column ``p_true@k`` per step (default :func:`headline_steps` of ``last``), and
    the mean over steps 1..``last`` (``mean_p_true_steps``; default ``last``: :func:`span`)."""
    last = span(frame) if last is None else last
    steps = headline_steps(last) if steps is None else steps
    wide = (mean_p_true(frame, steps, by)
            .with_columns(pl.format("p_true@{}", pl.col(R.STEP)).alias("_col"))
            .pivot(on="_col", index=list(by), values="mean_p_true"))
    return wide.join(mean_p_true_over_steps(frame, by, last), on=list(by)).sort(*by)


def mean_p_true_over_steps(frame, by: Sequence[str] = (R.METHOD,), last: int | None = None) -> pl.DataFrame:
    """Mean P(true θ) over steps 1..``last`` (default :func:`span`: the horizon) per group (column
    ``mean_p_true_steps``): the headline's summary figure."""
    return (_trace_means(frame, by, span(frame) if last is None else last)
            .group_by(*by).agg(pl.col("_score").mean().alias("mean_p_true_steps")).sort(*by).pipe(R.collect))


def mean_p_true_1_100(frame, by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """The paper's own figure whatever the horizon: mean P(true θ) over steps 1..100 per group (column
    ``mean_p_true_1_100``, as before the statistics spanned the horizon)."""
    return mean_p_true_over_steps(frame, by, last=PAPER_SPAN).rename({"mean_p_true_steps": "mean_p_true_1_100"})


def _trace_means(frame, by: Sequence[str], last: int) -> pl.LazyFrame:
    """Each trace's mean P(true θ) over steps 1..``last`` (column ``_score``, with ``by``, the recording and its
    true θ), its last recorded value carried to ``last``, from its recorded rows alone (no row per step to
    ``last``); traces without ground truth left out. The same as the mean over :func:`at_steps` of 1..last."""
    lf = _lazy(frame)
    key = [c for c in dict.fromkeys((*TRACE_KEY, *by)) if c in lf.collect_schema().names()]
    end = pl.min_horizontal(pl.col(R.N_STEPS), pl.lit(last))
    counted = (pl.col(R.STEP) >= 1) & (pl.col(R.STEP) <= last)
    inside = lf.filter(counted | (pl.col(R.STEP) == end))  # the end row too: a recording of no step counts its step 0
    return (inside.group_by(key).agg(pl.col(R.P_TRUE).filter(counted).sum().alias("_sum"),
                                     pl.col(R.P_TRUE).filter(pl.col(R.STEP) == end).first().alias("_end"),
                                     pl.col(R.P_TRUE).is_not_null().all().alias("_truth"),
                                     end.first().alias("_n"),
                                     *([] if R.THETA_TRUE in key else [pl.col(R.THETA_TRUE).first()]))
            .filter(pl.col("_truth"))
            .with_columns(((pl.col("_sum") + (last - pl.col("_n")) * pl.col("_end")) / last).alias("_score")))


# the paper's comparison: each method beside the exact filter that has the same information
COMPARISON_PAIRS = (("learned", "exact"), ("trajectory", "exact-blind"))


def comparison(frame, by: Sequence[str] = (), last: int | None = None) -> pl.DataFrame:
    """The paper's headline, each method beside its exact limit: mean P(true θ) over steps 1..``last`` (default
    :func:`span`) of
    ``learned`` and ``exact`` (behaviour modelled), ``trajectory`` and ``exact-blind`` (behaviour
    ignored), the ratio of each method to its limit, and the two gaps: ``gap_methods`` = learned −
    trajectory (what modelling behaviour buys the learned method) and ``gap_limits`` = exact −
    exact-blind (what it can buy at most, given the data), and each ratio's 95 % interval over the recordings
    (``learned/exact_lo`` / ``_hi``, :func:`ratio_interval`). One row per group of ``by``."""
    last = span(frame) if last is None else last
    means = mean_p_true_over_steps(frame, by=(*by, R.METHOD), last=last)
    names = [m for pair in COMPARISON_PAIRS for m in pair]
    missing = set(names) - set(means[R.METHOD].to_list())
    if missing:
        raise ValueError(f"the comparison needs results of methods {', '.join(sorted(missing))}")
    wide = means.filter(pl.col(R.METHOD).is_in(names)).pivot(on=R.METHOD, index=list(by) or None,
                                                             values="mean_p_true_steps")
    if not by:
        wide = wide.select(names)
    out = wide.select(
        *by, *names,
        *[(pl.col(m) / pl.col(limit)).alias(f"{m}/{limit}") for m, limit in COMPARISON_PAIRS],
        (pl.col("learned") - pl.col("trajectory")).alias("gap_methods"),
        (pl.col("exact") - pl.col("exact-blind")).alias("gap_limits"),
    )
    bands = _ratio_bands(frame, by, last)
    return out.join(bands, on=list(by)) if by else pl.concat([out, bands], how="horizontal")


def _ratio_bands(frame, by: Sequence[str], last: int) -> pl.DataFrame:
    """``{m}/{limit}_lo`` and ``_hi`` of every comparison pair: the 95 % interval of :func:`ratio_interval` over the
    recordings both methods replayed (each recording's mean P(true θ) over steps 1..``last``, strata its true θ)."""
    per = (_trace_means(frame, (*by, R.METHOD), last).rename({R.THETA_TRUE: "_theta"})
           .select(*by, R.METHOD, R.RECORDING, "_score", "_theta").pipe(R.collect))
    rows = []
    for key, group in (per.group_by(list(by), maintain_order=True) if by else [((), per)]):
        row = dict(zip(by, key))
        for m, limit in COMPARISON_PAIRS:
            pair = (group.filter(pl.col(R.METHOD) == m)
                    .join(group.filter(pl.col(R.METHOD) == limit), on=R.RECORDING, suffix="_limit"))
            _, lo, hi = ratio_interval(pair["_score"].to_numpy(), pair["_score_limit"].to_numpy(),
                                       pair["_theta"].fill_null(-1).to_numpy())
            row |= {f"{m}/{limit}_lo": lo, f"{m}/{limit}_hi": hi}
        rows.append(row)
    return pl.DataFrame(rows)


def ratio_interval(numer: np.ndarray, denom: np.ndarray, strata: np.ndarray | None = None, level: float = 0.95,
                   n_boot: int = 4000, seed: int = 0) -> tuple[float, float, float]:
    """A ratio of two methods' means over the same recordings (``numer`` [R] and ``denom`` [R], each
    recording's score under each method, e.g. its mean P(true θ) over steps 1..horizon) with a ``level``
    percentile interval of a paired bootstrap: the recordings are resampled with replacement, within each
    stratum (``strata`` [R], e.g. the true θ, so every resample keeps the design's recordings per θ;
    recordings alone in their stratum are pooled into one), and both means taken on the same resample. It
    measures how much the ratio owes to which recordings were drawn, not how much to the models' training
    draw. Returns (ratio, lo, hi)."""
    numer, denom = np.asarray(numer, dtype=np.float64), np.asarray(denom, dtype=np.float64)
    if numer.shape != denom.shape or numer.ndim != 1 or len(numer) == 0:
        raise ValueError(f"ratio_interval needs two score arrays of one length [R]; got {numer.shape} and {denom.shape}")
    strata = np.zeros(len(numer), dtype=np.int64) if strata is None else np.asarray(strata)
    if strata.shape != numer.shape:
        raise ValueError(f"ratio_interval: strata {strata.shape} does not match the scores {numer.shape}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"ratio_interval: level must be in (0, 1), got {level}")
    _, inverse, counts = np.unique(strata, return_inverse=True, return_counts=True)
    alone = counts[inverse] == 1  # a stratum of one recording would never vary: those are pooled into one
    groups = [np.flatnonzero((inverse == s) & ~alone) for s in range(len(counts))] + [np.flatnonzero(alone)]
    groups = [members for members in groups if len(members)]
    gen = np.random.default_rng(seed)
    ratios = []
    for start in range(0, n_boot, 500):  # 500 resamples at a time: memory 500 · R indices, whatever R
        k = min(500, n_boot - start)
        idx = np.concatenate([members[gen.integers(0, len(members), size=(k, len(members)))] for members in groups],
                             axis=1)
        ratios.append(numer[idx].sum(1) / denom[idx].sum(1))  # equal counts, so sums stand for means
    ratios = np.concatenate(ratios)
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2])
    return float(numer.sum() / denom.sum()), float(lo), float(hi)


def cell_true_by_step(frame, steps: Sequence[int] | None = None, by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """Per uncertain cell, the mean marginal probability of its true option at each step (default
    :func:`series_steps`): Fig. 3. Long format: ``cell``, ``mean_p_true_option``."""
    steps = series_steps(frame) if steps is None else steps
    lf = at_steps(frame, steps)
    cells = [c for c in lf.collect_schema().names() if c.startswith("cell") and c.endswith("_p_true")]
    return (lf.select(*by, R.STEP, *cells)
            .unpivot(on=cells, index=[*by, R.STEP], variable_name="cell", value_name="_p")
            .filter(pl.col("_p").is_not_null())
            .with_columns(pl.col("cell").str.extract(r"^cell(\d+)_p_true$"))
            .group_by(*by, "cell", R.STEP).agg(pl.col("_p").mean().alias("mean_p_true_option"))
            .sort(*by, "cell", R.STEP).pipe(R.collect))


def map_accuracy(frame, steps: Sequence[int] | None = None, by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """Fraction of recordings whose MAP θ is the true θ at each of ``steps`` (default :func:`headline_steps`)."""
    steps = headline_steps(span(frame)) if steps is None else steps
    return (at_steps(frame, steps).filter(pl.col(R.THETA_TRUE).is_not_null())
            .group_by(*by, R.STEP).agg((pl.col(R.THETA_MAP) == pl.col(R.THETA_TRUE)).mean().alias("map_accuracy"))
            .sort(*by, R.STEP).pipe(R.collect))


def calibration(frame, steps: Sequence[int] | None = None, by: Sequence[str] = (R.METHOD,),
                eps: float = 1e-12) -> pl.DataFrame:
    """Brier score Σθ (P(θ) − [θ = true])² and log loss −log P(true θ) (floored at ``eps``), means, at each of
    ``steps`` (default :func:`headline_steps`)."""
    steps = headline_steps(span(frame)) if steps is None else steps
    brier = (pl.col(R.POSTERIOR) * pl.col(R.POSTERIOR)).arr.sum() - 2 * pl.col(R.P_TRUE) + 1
    return (at_steps(frame, steps).filter(pl.col(R.P_TRUE).is_not_null())
            .group_by(*by, R.STEP)
            .agg(brier.mean().alias("brier"), (-pl.col(R.P_TRUE).clip(lower_bound=eps).log()).mean().alias("log_loss"))
            .sort(*by, R.STEP).pipe(R.collect))


def action_prediction(frame, by: Sequence[str] = (R.METHOD,)) -> pl.DataFrame:
    """Next-action prediction P(a_k | Z_0:k) against the recorded actions, over every step that has
    one: mean log-likelihood (nats), accuracy of the most probable action, and the count of steps."""
    return (_lazy(frame).filter(pl.col(R.ACTION).is_not_null())
            .group_by(*by)
            .agg(pl.col(R.P_ACTION).clip(lower_bound=1e-12).log().mean().alias("action_log_lik"),
                 (pl.col(R.ACTION_PROBS).arr.arg_max().cast(pl.Int64) == pl.col(R.ACTION)).mean().alias("action_accuracy"),
                 pl.len().alias("steps"))
            .sort(*by).pipe(R.collect))
