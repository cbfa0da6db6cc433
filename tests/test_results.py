"""The results parquet as other tools see it: provenance metadata, categoricals, the table filled to the
horizon, hive-partitioned scans."""

import json

import polars as pl
import pyarrow.parquet as pq
import pytest
from polars.testing import assert_frame_equal

from analysis import metrics as M
from analysis import results as R
from inference.bank import META_FILE, shipped_bank
from percept.cli import main
from recorder import __version__


def test_infer_writes_provenance_metadata_and_columns(tmp_path, rescue_recordings, capsys):
    """A `learned` results file names percept's version, the command's config and the bank's weights
    sha256 in its key-value metadata and per row; method and agent are categorical."""
    out = tmp_path / "res.parquet"
    argv = ["infer", *map(str, rescue_recordings[:2]), "--method", "learned", "--likelihood", "paper",
            "--eta", "5", "--out", str(out)]
    assert main(argv) == 0
    bank_sha = json.loads((shipped_bank("rescue") / META_FILE).read_text())["weights_sha256"]
    prov = R.read_provenance(out)
    assert prov["version"] == __version__ and prov["command"] and prov["created_at"]
    assert prov["config"]["method"] == "learned" and prov["config"]["eta"] == 5 and prov["config"]["likelihood"] == "paper"
    (run,) = prov["runs"]
    assert run[R.METHOD] == "learned" and run[R.ETA] == 5.0 and run[R.LIKELIHOOD] == "paper"
    assert run[R.BANK_SHA] == bank_sha and run[R.BANK] == str(shipped_bank("rescue")) and run["recordings"] == 2

    df = pl.read_parquet(out)
    assert df.schema[R.METHOD] == pl.Categorical and df.schema[R.AGENT] == pl.Categorical
    assert df[R.BANK_SHA].unique().to_list() == [bank_sha] and df[R.LIKELIHOOD].unique().to_list() == ["paper"]
    # what pyarrow and duckdb see
    assert pq.read_metadata(out).metadata[R.META_VERSION.encode()] == __version__.encode()
    assert str(pq.read_schema(out).field(R.METHOD).type).startswith("dictionary")

    capsys.readouterr()
    assert main(["report", str(out), "--out", str(tmp_path / "report")]) == 0
    printed = capsys.readouterr().out
    assert bank_sha[:12] in printed and "learned" in printed and __version__ in printed
    assert bank_sha[:12] in (tmp_path / "report" / "report.md").read_text()


def test_exact_rows_have_null_bank_and_metadata_survives_concat(tmp_path, rescue_recordings):
    """The exact filter has no bank: its provenance columns are null, and its run is listed."""
    out = tmp_path / "exact.parquet"
    assert main(["infer", *map(str, rescue_recordings[:3]), "--out", str(out)]) == 0
    df = pl.read_parquet(out)
    assert df[R.BANK_SHA].null_count() == df.height
    (run,) = R.read_provenance(out)["runs"]
    assert run[R.METHOD] == "exact" and run[R.BANK_SHA] is None and run["recordings"] == 3


def test_fill_to_horizon_gives_the_papers_statistic_with_a_plain_group_by(tmp_path, rescue_recordings):
    """`--fill-to-horizon` writes the carried-forward table: a plain group_by mean equals
    analysis.metrics.p_true_by_step, and ``ended`` marks exactly the copied rows."""
    out = tmp_path / "filled.parquet"
    files = list(map(str, rescue_recordings[:8]))
    plain = tmp_path / "plain.parquet"
    assert main(["infer", *files, "--out", str(plain)]) == 0
    assert main(["infer", *files, "--out", str(out), "--fill-to-horizon"]) == 0
    filled, raw = pl.read_parquet(out), pl.read_parquet(plain)
    assert filled.height == 8 * 101
    assert filled.filter(~pl.col(R.ENDED)).drop(R.ENDED).equals(raw)
    assert (filled[R.ENDED] == (filled[R.STEP] > filled[R.N_STEPS])).all()
    got = filled.group_by(R.METHOD, R.STEP).agg(pl.col(R.P_TRUE).mean().alias("mean_p_true")).sort(R.METHOD, R.STEP)
    expected = M.p_true_by_step(raw).select(R.METHOD, R.STEP, "mean_p_true")
    assert_frame_equal(got, expected)
    # the statistics are unchanged on the filled table
    assert_frame_equal(M.p_true_by_step(filled.drop(R.ENDED)), M.p_true_by_step(raw))
    # filling a filled table again changes nothing (it duplicated every copy); a horizon that is not a step count
    assert_frame_equal(R.fill_to_horizon(filled, 100), filled, check_dtypes=False)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="horizon must be a non-negative integer"):
            R.fill_to_horizon(raw, bad)


def test_scan_results_reads_hive_partitions(tmp_path):
    """A folder laid out as key=value/ scans with those keys as columns, as polars and duckdb do."""
    frame = pl.DataFrame({R.RECORDING: ["a", "a", "b"], R.METHOD: "exact", R.STEP: [0, 1, 0], R.N_STEPS: [1, 1, 0],
                          R.P_TRUE: [0.5, 0.7, 0.2]})
    R.write_results(frame.filter(pl.col(R.RECORDING) == "a"), tmp_path / "human_eta=0.1" / "part.parquet")
    R.write_results(frame.filter(pl.col(R.RECORDING) == "b"), tmp_path / "human_eta=10" / "x" / "part.parquet")
    (tmp_path / "report.md").write_text("# a report beside the results")  # other files in the folder are skipped
    (tmp_path / "human_eta=10" / "fig4.png").write_bytes(b"\x89PNG")
    got = R.scan_results(tmp_path).group_by("human_eta").agg(pl.len()).sort("human_eta").collect()
    assert_frame_equal(got, pl.DataFrame({"human_eta": [0.1, 10.0], "len": pl.Series([2, 1], dtype=pl.UInt32)}))
    globbed = R.scan_results(str(tmp_path / "**" / "*.parquet")).collect()
    assert sorted(globbed["human_eta"].to_list()) == [0.1, 0.1, 10.0]
    both = R.scan_results([tmp_path / "human_eta=0.1", tmp_path / "human_eta=10"]).collect()
    assert both.height == 3
