"""The `percept` command end to end, and the shipped sample recordings."""

from pathlib import Path

import polars as pl

from analysis.metrics import headline

from percept.cli import main
from recorder import find_recordings, load_scenario, read

SAMPLES = Path(__file__).resolve().parents[1] / "recordings" / "rescue-planner"


def test_sample_recordings_are_of_the_shipped_scenario():
    """recordings/ holds one planner episode per configuration of the current rescue maze."""
    files = find_recordings([SAMPLES])
    rescue = load_scenario("rescue")
    eps = [read(f) for f in files]
    assert sorted(e.ground_truth.theta for e in eps) == list(range(rescue.n_theta))
    assert all(e.scenario.sha256 == rescue.sha256 and e.agent == "planner" for e in eps)
    assert sum(f.stat().st_size for f in files) < 5e6


def test_demo_records_infers_and_reports(tmp_path, capsys):
    """`percept demo` writes 32 recordings, the parquet results, an .rrd, and prints a summary."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--seed", "4"]) == 0
    assert len(list((out / "recordings").glob("*.mcap"))) == 32
    df = pl.read_parquet(out / "results.parquet")
    assert df["recording"].n_unique() == 32 and set(df["method"]) == {"exact"}
    assert (out / "demo.rrd").stat().st_size > 10_000
    text = capsys.readouterr().out
    head = headline(df).row(0, named=True)  # the summary is the library's headline, not a statistic of its own
    assert f"mean over steps 1-100 {head['mean_p_true_steps']:.3f}" in text
    assert f"@50 {head['p_true@50']:.3f}" in text and "MAP = true θ" in text
    assert (out / "report" / "report.md").exists() and (out / "report" / "fig4_p_true.png").exists()


def test_infer_rejects_a_file_that_is_not_a_recording(tmp_path, capsys):
    """A non-recording input is a one-line error naming the file, exit status 2."""
    bad = tmp_path / "notes.mcap"
    bad.write_text("not mcap")
    assert main(["infer", str(bad), "--out", str(tmp_path / "r.parquet")]) == 2
    assert f"{bad}: not an MCAP file" in capsys.readouterr().err


def test_an_interrupted_train_says_how_to_go_on(tmp_path, capsys, monkeypatch):
    """Ctrl-C (or SIGTERM) during `percept train` exits 130 and says that --resume continues from the
    checkpoint; a command that keeps nothing says only "interrupted"."""
    import percept.commands.report as report_cmd
    import percept.commands.train as train_cmd

    def stop(config):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_cmd, "run", stop)
    monkeypatch.setattr(report_cmd, "run", stop)
    assert main(["train", "--scenario", "rescue", "--out", str(tmp_path / "bank")]) == 130
    assert "percept train: interrupted; the same command with --resume continues" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "r.parquet"), "--out", str(tmp_path / "rep")]) == 130
    assert capsys.readouterr().err.strip() == "percept report: interrupted"
