"""Analysis functions against hand-written expected frames."""

import numpy as np
import polars as pl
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


def test_confidence_band_is_mean_plus_minus_1_96_sem():
    """The band at step 1: values 0.8 and 0.6, sem = std/√2."""
    row = M.p_true_by_step(results_frame(), [1]).row(0, named=True)
    sem = np.std([0.8, 0.6], ddof=1) / np.sqrt(2)
    assert np.isclose(row["mean_p_true_lo"], 0.7 - 1.959963984540054 * sem)
    assert np.isclose(row["mean_p_true_hi"], 0.7 + 1.959963984540054 * sem)


def test_headline_table():
    """p_true at the asked steps, and the mean over steps 1..100 (carried forward)."""
    got = M.headline(results_frame(), steps=(1, 2))
    expected = pl.DataFrame({R.METHOD: ["m"], "p_true@1": [0.7], "p_true@2": [0.75],
                             "mean_p_true_1_100": [(0.8 + 0.9 * 99 + 0.6 * 100) / 200]})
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
