"""Analysis functions against hand-written expected frames."""

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis import metrics as M
from analysis import results as R


def results_frame() -> pl.DataFrame:
    """Two recordings of a 2-configuration scenario with one binary cell, one method.
    r1 (θ=0) has 2 steps, r2 (θ=1) has 1 step."""
    post = np.array([[0.5, 0.5], [0.8, 0.2], [0.9, 0.1],   # r1 steps 0..2
                     [0.5, 0.5], [0.4, 0.6]])              # r2 steps 0..1
    return pl.DataFrame({
        R.RECORDING: ["r1"] * 3 + ["r2"] * 2,
        R.METHOD: "m",
        R.ETA: 10.0,
        R.USE_ACTIONS: False,
        R.STEP: [0, 1, 2, 0, 1],
        R.N_STEPS: [2, 2, 2, 1, 1],
        R.THETA_TRUE: [0, 0, 0, 1, 1],
        R.P_TRUE: [0.5, 0.8, 0.9, 0.5, 0.6],
        R.THETA_MAP: [0, 0, 0, 0, 1],
        R.POSTERIOR: post,
        R.ACTION: pl.Series([1, 3, None, 2, None], dtype=pl.Int64),
        R.ACTION_PROBS: np.array([[0.1, 0.7, 0.1, 0.1], [0.25] * 4, [0.25] * 4, [0.2, 0.2, 0.5, 0.1], [0.25] * 4]),
        R.P_ACTION: [0.7, 0.25, None, 0.5, None],
        "cell1_p_true": [0.5, 0.8, 0.9, 0.5, 0.6],
    })


def test_p_true_by_step_carries_finished_episodes_forward():
    """r2 ended at step 1, so it counts with its last value at step 2."""
    got = M.mean_p_true(results_frame(), [0, 1, 2, 5])
    expected = pl.DataFrame({R.METHOD: ["m"] * 4, R.STEP: [0, 1, 2, 5], "mean_p_true": [0.5, 0.7, 0.75, 0.75],
                             "recordings": pl.Series([2, 2, 2, 2], dtype=pl.UInt32)})
    assert_frame_equal(got, expected)


def test_confidence_band_is_the_wilson_interval_of_the_mean():
    """The band at step 1 (values 0.8 and 0.6: p = 0.7, n = 2) is the 95 % Wilson score interval."""
    row = M.p_true_by_step(results_frame(), [1]).row(0, named=True)
    z, p, n = 1.959963984540054, 0.7, 2
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert np.isclose(row["mean_p_true_lo"], centre - half) and np.isclose(row["mean_p_true_hi"], centre + half)


def test_confidence_band_stays_inside_0_1_near_certainty():
    """49 values at 1 and one at 0, where mean + 1.96 sem exceeds 1, give a band inside [0, 1] around the mean."""
    values = [1.0] * 49 + [0.0]
    frame = pl.DataFrame({R.RECORDING: [f"r{i}" for i in range(50)], R.METHOD: "m", R.ETA: 1.0, R.USE_ACTIONS: False,
                          R.STEP: 0, R.N_STEPS: 0, R.P_TRUE: values})
    row = M.p_true_by_step(frame, [0]).row(0, named=True)
    assert np.mean(values) + 1.96 * np.std(values, ddof=1) / np.sqrt(50) > 1.0  # the normal band would cross 1
    assert 0.0 <= row["mean_p_true_lo"] < row["mean_p_true"] < row["mean_p_true_hi"] <= 1.0


def test_ratio_interval_is_paired():
    """Scores in a fixed ratio recording by recording give that ratio in every resample (a paired bootstrap);
    the point estimate is the ratio of the means."""
    gen = np.random.default_rng(0)
    denom = gen.uniform(0.05, 0.9, 60)
    ratio, lo, hi = M.ratio_interval(0.9 * denom, denom)
    assert np.isclose(ratio, 0.9) and np.isclose(lo, 0.9) and np.isclose(hi, 0.9)


def test_ratio_interval_resamples_within_strata():
    """Recordings alike within each stratum: a resample within strata keeps the sums, so no spread; resampled
    across strata the same recordings do spread."""
    numer, denom, strata = np.ones(6), np.array([1.0, 1, 1, 2, 2, 2]), np.array([0, 0, 0, 1, 1, 1])
    ratio, lo, hi = M.ratio_interval(numer, denom, strata)
    assert np.isclose(ratio, 6 / 9) and np.isclose(lo, 6 / 9) and np.isclose(hi, 6 / 9)
    _, lo, hi = M.ratio_interval(numer, denom)
    assert lo < 6 / 9 < hi
    _, lo_alone, hi_alone = M.ratio_interval(numer, denom, np.arange(6))  # one recording per stratum: pooled
    assert (lo_alone, hi_alone) == (lo, hi)


def test_ratio_interval_narrows_with_more_recordings():
    """Noisy paired scores: the estimate lies inside its interval, and 16× the recordings make the interval about
    4× narrower."""
    gen = np.random.default_rng(1)
    widths = []
    for n in (50, 800):
        denom = gen.uniform(0.05, 0.9, n)
        numer = np.clip(0.8 * denom + gen.normal(0, 0.1, n), 0, 1)
        ratio, lo, hi = M.ratio_interval(numer, denom, gen.integers(0, 5, n), seed=2)
        assert lo < ratio < hi
        widths.append(hi - lo)
    assert 2.5 < widths[0] / widths[1] < 6.5


def test_ratio_interval_refuses_mismatched_scores():
    with pytest.raises(ValueError, match="one length"):
        M.ratio_interval(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="strata"):
        M.ratio_interval(np.ones(3), np.ones(3), np.zeros(2))


def comparison_frame(scale: dict[str, np.ndarray]) -> pl.DataFrame:
    """Six one-step recordings (θ 0, 1, 0, 1, 0, 1) of each comparison method; each recording's P(true θ)
    is ``scale[method]`` times a base value of that recording."""
    base = np.array([0.2, 0.4, 0.6, 0.3, 0.5, 0.7])
    rows = []
    for method, k in scale.items():
        for i, b in enumerate(base):
            for step in (0, 1):
                rows.append({R.RECORDING: f"r{i}", R.METHOD: method, R.ETA: 1.0, R.USE_ACTIONS: False, R.STEP: step,
                             R.N_STEPS: 1, R.THETA_TRUE: i % 2, R.P_TRUE: float(k[i] * b if step else 0.5)})
    return pl.DataFrame(rows)


def test_comparison_gives_each_ratio_its_interval_over_recordings():
    """learned at 0.9 of exact on every recording: its interval is the point; trajectory's varying ratio to
    exact-blind gets an interval around the ratio of the means."""
    ones = np.ones(6)
    row = M.comparison(comparison_frame({"exact": ones, "learned": 0.9 * ones, "exact-blind": ones,
                                         "trajectory": np.array([0.5, 1.0, 0.7, 1.2, 0.6, 0.9])})).row(0, named=True)
    assert np.isclose(row["learned/exact"], 0.9)
    assert np.isclose(row["learned/exact_lo"], 0.9) and np.isclose(row["learned/exact_hi"], 0.9)
    assert row["trajectory/exact-blind_lo"] < row["trajectory/exact-blind"] < row["trajectory/exact-blind_hi"]
    by_eta = M.comparison(comparison_frame({"exact": ones, "learned": 0.9 * ones, "exact-blind": ones,
                                            "trajectory": ones}), by=[R.ETA])
    assert by_eta[R.ETA].to_list() == [1.0] and np.isclose(by_eta["learned/exact_hi"][0], 0.9)


def test_statistics_span_the_scenarios_horizon():
    """Results that say their horizon span steps 0..horizon (Fig. 4 and 3, the headline's steps and its
    mean): a 200-step maze's steps 101..200 count, a 60-step maze's stop at 60; results written before the
    ``horizon`` column keep the paper's 100 (or the longest recording, where longer)."""
    old = results_frame()
    assert M.span(old) == 100 and M.span(old.with_columns(pl.lit(150).alias(R.N_STEPS))) == 150
    for horizon, steps in ((200, (14, 30, 50, 100, 200)), (60, (14, 30, 50, 60)), (100, M.HEADLINE_STEPS)):
        frame = old.with_columns(pl.lit(horizon).alias(R.HORIZON))
        assert M.span(frame) == horizon and M.headline_steps(horizon) == steps
        series = min(horizon, 100)  # past the paper's 100, a series stops at the longest recording (2 steps here)
        assert M.p_true_by_step(frame)[R.STEP].to_list() == list(range(series + 1))
        assert M.cell_true_by_step(frame)[R.STEP].max() == series
        head = M.headline(frame)
        assert [c for c in head.columns if c.startswith("p_true@")] == [f"p_true@{k}" for k in steps]
        mean = (0.8 + 0.9 * (horizon - 1) + 0.6 * horizon) / (2 * horizon)  # r1, r2 carried to the horizon
        assert np.isclose(head["mean_p_true_steps"][0], mean)
        assert M.map_accuracy(frame)[R.STEP].to_list() == list(steps)
    long = old.with_columns(pl.lit(10**6).alias(R.HORIZON), pl.lit(150).alias(R.N_STEPS))
    assert M.span(long) == 10**6 and M.series_steps(long) == range(151)  # no 10^6 rows per recording


def test_mean_over_steps_equals_the_mean_of_every_carried_step():
    """The mean over steps 1..last from each trace's recorded rows (its last value times the steps after it)
    is the plain mean over :func:`at_steps` of 1..last, for traces that end before, at and after ``last``,
    one of no step at all, and one without ground truth (left out)."""
    rng = np.random.default_rng(0)
    rows = []
    for i, n in enumerate((0, 3, 7, 12)):
        for k in range(n + 1):
            rows.append({R.RECORDING: f"r{i}", R.METHOD: "m", R.ETA: 1.0, R.USE_ACTIONS: False, R.STEP: k,
                         R.N_STEPS: n, R.THETA_TRUE: i, R.P_TRUE: float(rng.random())})
    rows += [{R.RECORDING: "blind", R.METHOD: "m", R.ETA: 1.0, R.USE_ACTIONS: False, R.STEP: k, R.N_STEPS: 2,
              R.THETA_TRUE: None, R.P_TRUE: None} for k in range(3)]
    frame = pl.DataFrame(rows)
    for last in (1, 5, 7, 20):
        plain = M.at_steps(frame, range(1, last + 1)).filter(pl.col(R.P_TRUE).is_not_null()).collect()[R.P_TRUE].mean()
        assert np.isclose(M.mean_p_true_over_steps(frame, last=last)["mean_p_true_steps"][0], plain)
    assert np.isclose(M.mean_p_true_1_100(frame)["mean_p_true_1_100"][0],
                      M.mean_p_true_over_steps(frame, last=100)["mean_p_true_steps"][0])


def test_headline_table():
    """p_true at the asked steps, and the mean over steps 1..100 (carried forward)."""
    got = M.headline(results_frame(), steps=(1, 2))
    expected = pl.DataFrame({R.METHOD: ["m"], "p_true@1": [0.7], "p_true@2": [0.75],
                             "mean_p_true_steps": [(0.8 + 0.9 * 99 + 0.6 * 100) / 200]})
    assert_frame_equal(got, expected)


def test_map_accuracy_brier_and_log_loss():
    """MAP accuracy, Brier Σ(P − 1[true])² and −log P(true) at a step."""
    assert_frame_equal(M.map_accuracy(results_frame(), [1]),
                       pl.DataFrame({R.METHOD: ["m"], R.STEP: [1], "map_accuracy": [1.0]}))
    got = M.calibration(results_frame(), [1])
    brier = ((0.8 - 1) ** 2 + 0.2 ** 2 + 0.4 ** 2 + (0.6 - 1) ** 2) / 2
    log_loss = (-np.log(0.8) - np.log(0.6)) / 2
    assert_frame_equal(got, pl.DataFrame({R.METHOD: ["m"], R.STEP: [1], "brier": [brier], "log_loss": [log_loss]}))


def test_cell_true_by_step_long_format():
    """Per cell and step, the mean marginal of the true option."""
    got = M.cell_true_by_step(results_frame(), [0, 2])
    expected = pl.DataFrame({R.METHOD: ["m", "m"], "cell": ["1", "1"], R.STEP: [0, 2], "mean_p_true_option": [0.5, 0.75]})
    assert_frame_equal(got, expected)


def test_action_prediction_against_recorded_actions():
    """Log-likelihood and accuracy over the steps that have a recorded action."""
    got = M.action_prediction(results_frame())
    expected = pl.DataFrame({R.METHOD: ["m"], "action_log_lik": [np.mean(np.log([0.7, 0.25, 0.5]))],
                             "action_accuracy": [2 / 3], "steps": pl.Series([3], dtype=pl.UInt32)})
    assert_frame_equal(got, expected)


def test_scan_results_reads_folders_lazily(tmp_path):
    """Results files in a folder scan as one lazy frame."""
    df = results_frame()
    R.write_results(df.filter(pl.col(R.RECORDING) == "r1"), tmp_path / "a.parquet")
    R.write_results(df.filter(pl.col(R.RECORDING) == "r2"), tmp_path / "sub" / "b.parquet")
    lf = R.scan_results(tmp_path)
    assert isinstance(lf, pl.LazyFrame)
    assert_frame_equal(M.mean_p_true(lf, [1]), M.mean_p_true(R.with_categoricals(df), [1]))


def test_a_folder_of_old_and_new_files_spans_the_horizon_whatever_their_order(tmp_path):
    """A folder scan takes the columns of all its files, so a file written before the ``horizon`` column sorted
    first does not drop it for the others (the report then spanned 100 or 80 steps by the files' names)."""
    old = results_frame().with_columns(pl.lit("old").alias(R.RECORDING))
    new = results_frame().with_columns(pl.lit(80).alias(R.HORIZON))
    for first, second in (("a", "b"), ("b", "a")):
        folder = tmp_path / first
        folder.mkdir()
        old.write_parquet(folder / f"{first}.parquet")
        new.write_parquet(folder / f"{second}.parquet")
        scan = R.scan_results(folder)
        assert M.span(scan) == 80 and scan.select(pl.len()).collect().item() == 10
        assert M.span(R.scan_results(str(folder / "*.parquet"))) == 80
