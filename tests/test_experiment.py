"""The paper experiment end to end (quick) and `percept report` on its results."""

import polars as pl
import pytest

from analysis import results as R
from percept.cli import main

PNG = b"\x89PNG\r\n\x1a\n"


def png_size(path):
    """(width, height) of a PNG from its IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.fixture(scope="module")
def quick_experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    assert main(["experiment", "paper", "--quick", "--out", str(out), "--seed", "3"]) == 0
    return out


def test_quick_paper_experiment_writes_results_figures_and_report(quick_experiment):
    """--quick writes the parquet results, every figure as a real PNG and a report with their numbers."""
    out = quick_experiment
    main_results = pl.read_parquet(out / "results.parquet")
    assert main_results[R.RECORDING].n_unique() == 32
    fig1 = pl.read_parquet(out / "results_fig1.parquet")
    assert fig1[R.STEP].max() == 14 and fig1[R.THETA_TRUE].unique().to_list() == [26]
    eta = pl.read_parquet(out / "results_eta.parquet")
    assert sorted(eta[R.ETA].unique().to_list()) == [0.001, 0.01, 0.1, 1.0, 10.0, 100.0]
    grid = pl.read_parquet(out / "results_eta_grid.parquet")
    assert grid.select("human_eta", R.ETA).unique().height == 36
    assert set(main_results[R.METHOD]) == {"exact", "exact-blind", "learned", "trajectory", "trajectory-pi",
                                           "supervised"}
    for name in ("fig1_trajectory_exact", "fig1_trajectory_learned", "fig3_cells", "fig4_p_true", "fig5_eta_exact",
                 "fig5_eta_learned", "fig5_eta_grid_exact"):
        w, h = png_size(out / f"{name}.png")
        assert w > 300 and h > 200
    assert png_size(out / "fig3_cells.png")[0] > 3 * png_size(out / "fig3_cells.png")[1]  # five panels side by side
    report = (out / "report.md").read_text()
    for fig in ("fig1_trajectory_learned.png", "fig3_cells.png", "fig4_p_true.png", "fig5_eta_learned.png"):
        assert f"]({fig})" in report
    assert "Runtime:" in report and "seeds" in report
    for method in ("exact", "exact-blind", "learned", "trajectory", "trajectory-pi", "supervised"):
        assert f"| {method} |" in report
    assert "The paper's comparison" in report and "gap_methods" in report and "gap_limits" in report
    assert (out / "fig1.rrd").stat().st_size > 1000


def test_quick_experiment_comparison_puts_each_method_beside_its_limit(quick_experiment):
    """The comparison's numbers are the methods' own means, and behaviour matters to the exact filter."""
    from analysis import metrics as M

    main_results = pl.read_parquet(quick_experiment / "results.parquet")
    row = M.comparison(main_results).row(0, named=True)
    means = dict(M.mean_p_true_over_steps(main_results).iter_rows())
    assert abs(row["learned"] - means["learned"]) < 1e-12 and abs(row["exact-blind"] - means["exact-blind"]) < 1e-12
    assert abs(row["trajectory/exact-blind"] - means["trajectory"] / means["exact-blind"]) < 1e-12
    assert row["gap_limits"] > 0.2  # the planner's behaviour carries information the observations alone do not
    for pair in ("learned/exact", "trajectory/exact-blind"):  # each ratio within its interval over the recordings
        assert row[f"{pair}_lo"] < row[pair] < row[f"{pair}_hi"]


def test_sharper_model_eta_identifies_theta_better(quick_experiment):
    """On planner trajectories (η = 10) the exact filter at η = 10 beats η = 0.001 by far; the learned
    method gains too (less: at η → 0 it is `trajectory-pi`, whose predictor learnt from π_θ)."""
    from analysis import metrics as M

    eta = pl.read_parquet(quick_experiment / "results_eta.parquet")
    table = M.headline(eta, by=(R.METHOD, R.ETA))
    for method, margin in (("exact", 0.2), ("learned", 0.0)):
        t = table.filter(pl.col(R.METHOD) == method)
        by_eta = dict(zip(t[R.ETA], t["mean_p_true_steps"]))
        assert by_eta[10.0] > by_eta[0.001] + margin, method


def test_report_command_rebuilds_figures_from_results(quick_experiment, tmp_path):
    """`percept report` turns any results parquet into figures and tables."""
    out = tmp_path / "report"
    assert main(["report", str(quick_experiment / "results.parquet"), "--out", str(out)]) == 0
    assert png_size(out / "fig4_p_true.png")[0] > 300
    text = (out / "report.md").read_text()
    assert "Mean P(true θ)" in text and "MAP accuracy" in text and "brier" in text and "log_loss" in text
    assert main(["report", str(tmp_path / "missing"), "--out", str(out)]) == 2
    # the whole experiment folder (figures, report.md, recordings and .rrd beside the parquet files)
    assert main(["report", str(quick_experiment), "--out", str(tmp_path / "folder")]) == 0


@pytest.mark.parametrize("methods, why", [("exact,exact", "'exact' twice"), (",", "name at least one"),
                                          ("exact,bogus", "unknown method 'bogus'")])
def test_experiment_refuses_bad_methods_before_recording(tmp_path, capsys, methods, why):
    """A bad --methods list is refused before Fig. 1 records anything (it failed after the figures had run)."""
    out = tmp_path / "exp"
    assert main(["experiment", "paper", "--quick", "--methods", methods, "--out", str(out)]) == 2
    assert why in capsys.readouterr().err and not out.exists()
