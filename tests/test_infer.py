"""The inference engine with the exact filter: invariants, ground-truth blindness, errors, outputs."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from analysis import results as R
from inference import Cells, ExactMethod, OnlineFilter, run_batch
from percept.cli import main
from recorder import RecordingError, parse_scenario, read, topics


def strip_ground_truth(src: Path, dst: Path) -> None:
    """Copy an MCAP file without its /ground_truth/* channels."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start()
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        ids = {}
        for cid, ch in summary.channels.items():
            if ch.topic.startswith(topics.GT_PREFIX):
                continue
            sc = summary.schemas[ch.schema_id]
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding, w.register_schema(sc.name, sc.encoding, sc.data))
        for _, ch, msg in reader.iter_messages():
            if ch.id in ids:
                w.add_message(ids[ch.id], msg.log_time, msg.data, msg.publish_time)
        w.finish()


def test_posterior_never_reads_ground_truth(tmp_path, rescue_recordings):
    """Stripping /ground_truth/* from a recording gives the identical posterior."""
    src = rescue_recordings[13]
    dst = tmp_path / "stripped.mcap"
    strip_ground_truth(src, dst)
    stripped = read(dst)
    assert stripped.ground_truth is None
    full = read(src)
    method = ExactMethod(full.scenario)
    a, b = run_batch(method, [full, stripped])
    assert np.array_equal(a.posterior, b.posterior)
    assert np.array_equal(a.action_probs, b.action_probs)


def test_hand_computed_posterior():
    """S next to an uncertain cell: z_0 = S gives P(θ) ∝ (p_correct, 1); z_0 on the cell rules out the wall."""
    s = parse_scenario('name = "h"\ngrid = "S1H"\n[cells.1]\noptions = ["empty", "wall"]\n[observation]\np_correct = 0.9\n')
    post = OnlineFilter(ExactMethod(s)).update((0, 0)).posterior
    assert np.allclose(post, [0.9 / 1.9, 1 / 1.9])
    step = OnlineFilter(ExactMethod(s)).update((0, 1))
    assert np.allclose(step.posterior, [1.0, 0.0])
    assert step.entropy == 0.0 and not np.signbit(step.entropy)  # certain: 0.0, not -0.0 in the results


def test_invariants_and_batch_equals_loop(rescue, rescue_recordings):
    """Posteriors sum to 1, marginals are sums of the posterior, batch = per-recording loop = online."""
    eps = [read(p) for p in rescue_recordings[:8]]
    method = ExactMethod(rescue)
    batch = run_batch(method, eps)
    cells = Cells.of(rescue)
    for ep, tr in zip(eps, batch):
        assert np.allclose(tr.posterior.sum(axis=1), 1.0)
        assert np.allclose(tr.action_probs.sum(axis=1), 1.0)
        m = tr.marginals
        col = 0
        for j, (label, options) in enumerate(rescue.cells):
            assert np.allclose(m[:, col: col + len(options)].sum(axis=1), 1.0)
            for o in range(len(options)):
                assert np.allclose(m[:, col + o], tr.posterior[:, rescue.digits_table[:, j] == o].sum(axis=1))
            col += len(options)
        single = run_batch(method, [ep])[0]
        assert np.allclose(single.posterior, tr.posterior, atol=1e-12)
        online = OnlineFilter(method)
        for k, z in enumerate(ep.observations):
            step = online.update(tuple(z))
            if k < ep.n_steps:
                assert np.allclose(step.posterior, tr.posterior[k], atol=1e-12)
                assert np.allclose(step.action_probs, tr.action_probs[k], atol=1e-12)
        assert cells.columns[0] == "cell1_empty"


def test_true_theta_probability_rises_on_planner_episodes(rescue, rescue_recordings):
    """On average over configurations the true θ gains probability as the episode goes on."""
    traces = run_batch(ExactMethod(rescue), [read(p) for p in rescue_recordings])
    p_true = np.array([[t.posterior[min(k, len(t.posterior) - 1), t.episode.ground_truth.theta] for k in (0, 10, 100)]
                       for t in traces])
    means = p_true.mean(axis=0)
    assert means[0] < means[1] < means[2]
    assert means[2] > 0.5


def test_bad_observations_are_clear_errors(rescue, rescue_recordings, tmp_path):
    """Off the grid, inside a wall, impossible under every θ, another scenario: errors naming file and step."""
    ep = read(rescue_recordings[0])
    method = ExactMethod(rescue)
    obs = ep.observations.copy()
    obs[3] = (-1, 2)
    with pytest.raises(RecordingError, match=r"at step 3: \(-1, 2\) is off the 10x10 grid"):
        run_batch(method, [replace(ep, observations=obs)])
    wall = tuple(np.argwhere(rescue.world.index_of < 0)[0])
    obs = ep.observations.copy()
    obs[4] = wall
    with pytest.raises(RecordingError, match=r"at step 4: .* is inside a wall"):
        run_batch(method, [replace(ep, observations=obs)])
    obs = ep.observations.copy()
    far = rescue.world.cells_rc[np.abs(rescue.world.cells_rc - obs[5]).sum(axis=1).argmax()]
    obs[6] = far  # a jump no dynamics allow
    with pytest.raises(RecordingError, match=r"step 6: observation .* is impossible under every configuration"):
        run_batch(method, [replace(ep, observations=obs)])
    other = parse_scenario(rescue.source.replace('name = "rescue"', 'name = "other"'))
    with pytest.raises(RecordingError, match="recording is of scenario 'rescue'"):
        run_batch(ExactMethod(other), [ep])


def test_infer_command_writes_parquet_and_rrd(tmp_path, rescue, rescue_recordings, capsys):
    """`percept infer` writes one row per (recording, step) with the documented columns, and a
    rerun timeline whose entities hold what was logged."""
    import rerun as rr

    rr.set_strict_mode(True)
    files = rescue_recordings[:4]
    out, rrd = tmp_path / "res.parquet", tmp_path / "replay.rrd"
    assert main(["infer", *map(str, files), "--method", "exact", "--out", str(out), "--rrd", str(rrd)]) == 0
    df = pl.read_parquet(out)
    eps = [read(f) for f in files]
    assert df.height == sum(e.n_steps + 1 for e in eps)
    for col in (R.RECORDING, R.SCENARIO, R.AGENT, R.METHOD, R.STEP, R.THETA_TRUE, R.P_TRUE, R.THETA_MAP,
                R.ENTROPY, R.POSTERIOR, R.ACTION_PROBS, "cell1_empty", "cell5_injury", R.cell_p_true_column("3")):
        assert col in df.columns, col
    assert df.schema[R.POSTERIOR] == pl.Array(pl.Float64, 32)
    first = df.filter(pl.col(R.RECORDING) == str(files[1])).sort(R.STEP)
    trace = run_batch(ExactMethod(rescue), [eps[1]])[0]
    assert np.allclose(np.stack(first[R.POSTERIOR].to_numpy()), trace.posterior)
    assert (first[R.THETA_TRUE] == eps[1].ground_truth.theta).all()
    assert np.allclose(first[R.P_TRUE].to_numpy(), trace.posterior[:, eps[1].ground_truth.theta])

    chunks = rr.chunk.RrdReader(rrd).stream().to_chunks()
    name = files[1].stem
    by_path = {}
    for c in chunks:
        by_path.setdefault(c.entity_path, []).append(c)
    root = f"/recordings/{name}"
    for sub in ("maze/grid", "maze/observed", "maze/true", "maze/cells", "posterior", "p_true", "entropy", "marginals"):
        assert f"{root}/{sub}" in by_path, sub
    # the marginals: one entity, one named line per cell and option but the first
    styles = [c.to_record_batch() for c in by_path[f"{root}/marginals"] if c.is_static]
    assert styles[0].column("SeriesLines:names").to_pylist()[0][:2] == ["cell 1 wall", "cell 2 wall"]
    lines = [c.to_record_batch() for c in by_path[f"{root}/marginals"] if not c.is_static]
    marg = {s: v for b in lines for s, v in zip(b.column("step").to_pylist(), b.column("Scalars:scalars").to_pylist())}
    shown = [trace.cells.columns.index(c) for c in ("cell1_wall", "cell2_wall")]
    assert np.allclose(marg[6][:2], trace.marginals[6, shown]) and len(marg[6]) == len(styles[0].column(
        "SeriesLines:names").to_pylist()[0])
    bars = [c.to_record_batch() for c in by_path[f"{root}/posterior"] if not c.is_static]
    steps = sorted(s for b in bars for s in b.column("step").to_pylist())
    assert steps == list(range(eps[1].n_steps + 1))
    values = {s: v for b in bars for s, v in zip(b.column("step").to_pylist(), b.column("BarChart:values").to_pylist())}
    assert values[5][0]["shape"] == [32]
    assert np.allclose(values[5][0]["buffer"], trace.posterior[5])
    series = [c.to_record_batch() for c in by_path[f"{root}/p_true"] if not c.is_static]
    logged = np.concatenate([np.array(b.column("Scalars:scalars").to_pylist()).ravel() for b in series])
    assert np.allclose(logged, trace.posterior[:, eps[1].ground_truth.theta])
    # the per-step columns: the belief image (the maze, uncertain cells blended) and the true trail so far
    images = [c.to_record_batch() for c in by_path[f"{root}/maze/belief"] if not c.is_static]
    buffers = {s: v for b in images for s, v in zip(b.column("step").to_pylist(), b.column("Image:buffer").to_pylist())}
    assert sorted(buffers) == list(range(eps[1].n_steps + 1)) and len(buffers[3][0]) == 10 * 10 * 3
    trails = [c.to_record_batch() for c in by_path[f"{root}/maze/trail"] if not c.is_static]
    strips = {s: v for b in trails for s, v in zip(b.column("step").to_pylist(), b.column("LineStrips2D:strips").to_pylist())}
    truth = eps[1].ground_truth.positions
    assert len(strips[4][0]) == 5 and np.allclose(strips[4][0][-1], [truth[4, 1] + 0.5, truth[4, 0] + 0.5])
    seen = [c.to_record_batch() for c in by_path[f"{root}/maze/observed"] if not c.is_static]
    points = {s: v for b in seen for s, v in zip(b.column("step").to_pylist(), b.column("Points2D:positions").to_pylist())}
    obs = eps[1].observations
    assert sorted(points) == list(range(eps[1].n_steps + 1)) and np.allclose(points[7][0], [obs[7, 1] + 0.5, obs[7, 0] + 0.5])


def test_rrd_is_named_and_carries_version_and_command(tmp_path, rescue_recordings):
    """The .rrd of `percept infer` is named by method, scenario and what was replayed, and its
    `percept` property holds the version and command."""
    import rerun as rr

    from recorder import __version__

    rrd = tmp_path / "named.rrd"
    assert main(["infer", str(rescue_recordings[0]), "--out", str(tmp_path / "r.parquet"), "--rrd", str(rrd)]) == 0
    props = {}
    for c in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if c.entity_path.startswith("/__properties"):
            batch = c.to_record_batch()
            props.update({n: batch.column(n).to_pylist()[0] for n in batch.schema.names if not n.startswith("rerun.")})
    assert props["RecordingInfo:name"] == [f"infer exact · rescue · {rescue_recordings[0]} (1 recording)"]
    assert props["version"] == [__version__] and props["method"] == ["exact"] and props["command"][0]
    assert "eta" not in props


@pytest.mark.parametrize("method", ["exact", "learned"])
def test_streamed_infer_equals_one_batch(tmp_path, rescue_recordings, method):
    """`percept infer` replaying and writing 3 recordings at a time gives the rows of one batch of all
    of them (a recording's rows do not depend on its neighbours; learned's to float32 rounding), with
    --fill-to-horizon too."""
    from polars.testing import assert_frame_equal

    files = [str(p) for p in rescue_recordings[:10]]
    frames = {}
    for batch in (3, 1000):
        out = tmp_path / f"b{batch}.parquet"
        assert main(["infer", *files, "--method", method, "--batch-size", str(batch), "--fill-to-horizon",
                     "--out", str(out)]) == 0
        frames[batch] = pl.read_parquet(out).sort(R.RECORDING, R.STEP)
        assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no parts left behind
    assert frames[3].height == frames[1000].height > 0
    # exact: bit for bit; learned: float32 matmuls over other batch compositions round differently, by
    # up to 2.7e-6 in the entropy and 2.3e-6 in a marginal after 100 steps on an AMD EPYC (MKL picks
    # other kernels per CPU), so 1e-5; a wrong recording's rows differ by far more
    assert_frame_equal(frames[3], frames[1000], check_exact=method == "exact", abs_tol=1e-5)
    assert R.read_provenance(tmp_path / "b3.parquet")["runs"][0]["recordings"] == 10


def test_recordings_and_banks_read_from_fsspec_urls(tiny_recordings, tiny_bank, tmp_path, capsys):
    """Recordings and a model bank in an fsspec filesystem (``memory://`` here) replay as they do from
    local paths (the same posteriors, the URLs as recording names); `inspect` reads a URL; a missing
    URL is a one-line error naming it."""
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    try:
        for p in tiny_recordings:
            fs.pipe(f"/percept-test/runs/{p.name}", p.read_bytes())
        for f in tiny_bank.iterdir():
            if f.is_file():
                fs.pipe(f"/percept-test/bank/{f.name}", f.read_bytes())
        for method in ("exact", "learned"):
            local, remote = tmp_path / f"local-{method}.parquet", tmp_path / f"url-{method}.parquet"
            banks = (["--bank", str(tiny_bank)], ["--bank", "memory://percept-test/bank"]) if method == "learned" else ([], [])
            assert main(["infer", *map(str, tiny_recordings), "--method", method, *banks[0], "--out", str(local)]) == 0
            assert main(["infer", "memory://percept-test/runs", "--method", method, *banks[1], "--out", str(remote)]) == 0
            a, b = (pl.read_parquet(f).with_columns(pl.col(R.RECORDING).str.split("/").list.last())
                    .sort(R.RECORDING, R.STEP) for f in (local, remote))
            assert a.height == b.height > 0 and a[R.RECORDING].equals(b[R.RECORDING])
            assert np.array_equal(np.stack(a["posterior"].to_numpy()), np.stack(b["posterior"].to_numpy())), method
            assert pl.read_parquet(remote)[R.RECORDING][0].startswith("memory://")
        capsys.readouterr()
        assert main(["inspect", f"memory://percept-test/runs/{tiny_recordings[0].name}"]) == 0
        assert tiny_recordings[0].name in capsys.readouterr().out
        assert main(["infer", "memory://percept-test/nothing", "--out", str(tmp_path / "x.parquet")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "memory://percept-test/nothing: no such file or folder" in err[0], err
        # a filesystem that cannot be asked is said so, not taken for a missing file
        assert main(["infer", "nosuchfs://bucket/runs", "--out", str(tmp_path / "x.parquet")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "nosuchfs://bucket/runs: cannot read (no filesystem for this URL" in err[0], err
        assert main(["infer", "memory://percept-test/runs", "--method", "learned", "--bank", "nosuchfs://b",
                     "--out", str(tmp_path / "x.parquet")]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
        assert len(err) == 1 and "nosuchfs://b/bank.json: cannot read (no filesystem" in err[0], err
    finally:
        fs.rm("/percept-test", recursive=True)


SHARP = """
name = "sharp"
grid = '''
######
#S..1#
#.##.#
#...H#
######
'''
[cells.1]
options = ["empty", "wall"]
[dynamics]
p_intended = 1.0
[observation]
p_correct = 1.0
[human]
eta = 1000.0
"""


def test_a_recording_of_a_maze_without_uncertain_cells_is_skipped_and_named(tmp_path, capsys):
    """A maze with no uncertain cell records (one configuration), but has no posterior to infer: `percept infer`
    names that file and replays the others beside it (``--strict`` stops there), instead of refusing them all."""
    one = tmp_path / "one.toml"
    one.write_text('name = "one"\ngrid = """\n#####\n#S.H#\n#####\n"""\n')
    path = tmp_path / "sharp.toml"
    path.write_text(SHARP)
    for scenario, folder in ((one, "one"), (path, "two")):
        assert main(["record", "--scenario", str(scenario), "--agent", "planner", "--episodes", "1", "--seed", "3",
                     "--out", str(tmp_path / folder)]) == 0
    capsys.readouterr()
    out = tmp_path / "r.parquet"
    assert main(["infer", str(tmp_path / "two"), str(tmp_path / "one"), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "(1 skipped)" in captured.out and "has no uncertain cell" in captured.err
    assert str(next((tmp_path / "one").glob("*.mcap"))) in captured.err
    assert pl.read_parquet(out)[R.SCENARIO].unique().to_list() == ["sharp"]
    assert main(["infer", str(tmp_path / "two"), str(tmp_path / "one"), "--strict", "--out", str(out)]) == 2
    assert "has no uncertain cell" in capsys.readouterr().err


def test_a_recording_no_theta_explains_is_skipped_and_named(tmp_path, capsys):
    """With deterministic moves and readings and a person at η = 1000, a random walker's moves are ones the
    behaviour model never makes: `percept infer` leaves that recording out with a warning that names the file
    and η (not only the observation), and still writes the planner recordings' posteriors beside it."""
    path = tmp_path / "sharp.toml"
    path.write_text(SHARP)
    for agent in ("planner", "random"):
        assert main(["record", "--scenario", str(path), "--agent", agent, "--episodes", "1", "--theta", "0",
                     "--seed", "3", "--out", str(tmp_path / agent)]) == 0
    capsys.readouterr()
    out = tmp_path / "r.parquet"
    assert main(["infer", str(tmp_path / "planner"), str(tmp_path / "random"), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "for 1 recordings" in captured.out and "(1 skipped)" in captured.out
    assert "random" in captured.err and "η = 1000" in captured.err and "exact-blind" in captured.err
    frame = pl.read_parquet(out)
    assert frame[R.RECORDING].unique().to_list() == [str(p) for p in (tmp_path / "planner").glob("*.mcap")]
    assert main(["infer", str(tmp_path / "random"), "--method", "exact-blind", "--out", str(tmp_path / "b.parquet")]) == 0
    out_u = str(tmp_path / "u.parquet")  # flags exact reads, and --eta where the behaviour model is uniform
    assert main(["infer", str(tmp_path / "planner"), "--behaviour", "uniform", "--use-actions", "--out", out_u]) == 0
    assert main(["infer", str(tmp_path / "planner"), "--behaviour", "uniform", "--eta", "2", "--out", out_u]) == 2
    assert "--eta plays no part in method 'exact'" in capsys.readouterr().err
    for flag in (["--eta", "3"], ["--behaviour", "uniform"], ["--bank", "x"]):  # flags exact-blind does not read
        assert main(["infer", str(tmp_path / "random"), "--method", "exact-blind", *flag, "--out",
                     str(tmp_path / "f.parquet")]) == 2
        assert f"{flag[0]} plays no part in method 'exact-blind'" in capsys.readouterr().err
    capsys.readouterr()  # --strict keeps the old behaviour: the first such recording is an error
    assert main(["infer", str(tmp_path / "random"), "--strict", "--out", str(tmp_path / "s.parquet")]) == 2
    assert "is impossible under every configuration" in capsys.readouterr().err


def test_use_actions_on_a_batch_partly_without_actions_stays_an_error(rescue_recordings):
    """The skip of recordings no θ explains does not swallow other recording errors: --use-actions on a batch
    in which one recording has no actions is still refused, with or without a place to report skips."""
    from inference.replay import infer_episodes

    eps = [read(p) for p in rescue_recordings[:3]]
    eps[1] = replace(eps[1], actions=None)
    for on_skip in (None, lambda path, message: None):
        with pytest.raises(RecordingError, match="--use-actions, but this recording has no"):
            infer_episodes(eps, "exact", use_actions=True, quiet=True, on_skip=on_skip)


def test_prior_that_overflows_or_gives_no_weight_is_named(rescue, rescue_recordings):
    """--prior weights whose sum overflows, or a file that is not there, are refused as such; where a step is
    impossible under every θ, the error says how many θ the prior left out."""
    from inference.replay import parse_prior

    with pytest.raises(ValueError, match="finite sum"):
        parse_prior("1e308,1e308", 2)
    with pytest.raises(ValueError, match="no such file"):
        parse_prior("missing_prior.json", 2)
    ep = read(rescue_recordings[0]).without_ground_truth()
    obs = ep.observations.copy()
    obs[6] = rescue.world.cells_rc[np.abs(rescue.world.cells_rc - obs[5]).sum(axis=1).argmax()]  # a jump
    prior = np.ones(rescue.n_theta)
    prior[:3] = 0
    with pytest.raises(RecordingError, match=f"the prior gives 3 of the {rescue.n_theta} configurations no weight"):
        run_batch(ExactMethod(rescue), [replace(ep, observations=obs)], prior=prior)


def test_report_of_results_of_several_scenarios_picks_one(tmp_path, tiny_recordings, rescue_recordings, capsys):
    """Results of two scenarios (one `percept infer` over both, whose posterior column then has no fixed width)
    are refused by `percept report` before anything is written, naming both; ``--scenario`` picks one, and
    its tables are those of the results of that scenario alone."""
    mixed, alone = tmp_path / "mixed.parquet", tmp_path / "tiny.parquet"
    tiny_dir = tiny_recordings[0].parent
    assert main(["infer", str(tiny_dir), str(rescue_recordings[0].parent), "--out", str(mixed)]) == 0
    assert main(["infer", str(tiny_dir), "--out", str(alone)]) == 0
    capsys.readouterr()
    assert main(["report", str(mixed), "--out", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err
    assert "2 scenarios" in err and "rescue" in err and "tiny" in err and "--scenario" in err
    assert not (tmp_path / "refused").exists()
    assert main(["report", str(mixed), "--scenario", "nope", "--out", str(tmp_path / "nope")]) == 2
    assert main(["report", str(mixed), "--scenario", "tiny", "--out", str(tmp_path / "picked")]) == 0
    assert main(["report", str(alone), "--out", str(tmp_path / "one")]) == 0
    tables = lambda folder: (folder / "report.md").read_text().split("\n## ")[3:]  # noqa: E731  past inputs, provenance
    assert len(tables(tmp_path / "one")) >= 4 and tables(tmp_path / "picked") == tables(tmp_path / "one")
    # a folder partitioned by scenario, whose files do not hold the column, reads as before
    part = tmp_path / "parted" / "scenario=tiny" / "part-0.parquet"
    R.write_results(pl.read_parquet(alone).drop(R.SCENARIO), part)
    assert main(["report", str(tmp_path / "parted"), "--out", str(tmp_path / "hive")]) == 0
    assert tables(tmp_path / "hive") == tables(tmp_path / "one")


def test_record_drqn_agent_of_a_trained_bank(tmp_path, tiny, tiny_bank, capsys):
    """`percept record --agent drqn --bank DIR` records a scenario that ships no bank with the DRQN of a bank
    trained for it; --bank beside another agent is refused."""
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(tiny.source)
    out = tmp_path / "drqn"
    assert main(["record", "--scenario", str(scenario), "--agent", "drqn", "--bank", str(tiny_bank), "--theta", "0,5",
                 "--episodes", "2", "--out", str(out)]) == 0
    eps = [read(p) for p in sorted(out.glob("*.mcap"))]
    assert len(eps) == 4 and {ep.ground_truth.theta for ep in eps} == {0, 5}
    assert all(ep.agent == "drqn" for ep in eps)
    capsys.readouterr()
    assert main(["record", "--scenario", str(scenario), "--agent", "planner", "--bank", str(tiny_bank),
                 "--out", str(tmp_path / "p")]) == 2
    assert "--bank serves --agent drqn only" in capsys.readouterr().err


def test_online_filter_and_exact_method_refuse_bad_arguments(rescue):
    """Bad arguments to the Python API are errors that say what is wrong, not a wrong posterior: an action
    outside 0..3 (it would have read another cell's table), finish() or posterior() before any observation,
    a scenario name where a Scenario is needed, a non-finite or negative η."""
    f = OnlineFilter(ExactMethod(rescue))
    for call in (lambda: f.finish(True), f.posterior):
        with pytest.raises(ValueError, match="before the first update"):
            call()
    start = tuple(int(v) for v in rescue.world.cells_rc[rescue.world.start])
    f.update(start)
    before = f.posterior().posterior
    for bad in (4, -1, 1.5, True, 9):
        with pytest.raises(ValueError, match="not one of 0..3"):
            f.update(start, action=bad)
    assert np.array_equal(f.posterior().posterior, before)  # refused updates leave it as it was
    with pytest.raises(TypeError, match="needs a Scenario"):
        ExactMethod("rescue")
    for eta in (float("nan"), float("inf"), -10.0):
        with pytest.raises(ValueError, match="finite, non-negative"):
            ExactMethod(rescue, eta=eta)


def test_a_recording_named_twice_counts_once(tmp_path, rescue_recordings):
    """A file given twice, or inside a folder also given, is inferred once (it counted twice in every mean)."""
    from recorder import find_recordings

    folder = rescue_recordings[0].parent
    found = find_recordings([folder, rescue_recordings[0], f"{folder}/./"])
    assert len(found) == len(set(map(str, found))) == len(list(folder.glob("*.mcap")))


def test_a_cut_off_recording_is_replayed_and_said(tmp_path, rescue_recordings, capsys):
    """A file cut off before its end message (a killed recorder) is read up to the cut, by design; infer replays
    it and says so by name, with --strict too (it used to pass without a word)."""
    data = rescue_recordings[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    ep = read(cut)
    assert ep.end_reason is None and 0 < ep.n_steps < read(rescue_recordings[0]).n_steps
    for strict in ([], ["--strict"]):
        assert main(["infer", str(cut), "--out", str(tmp_path / "r.parquet"), *strict]) == 0
        err = capsys.readouterr().err
        assert f"{cut}: cut off after step {ep.n_steps} with no end message" in err


def test_infer_leaves_no_half_timeline_on_interrupt_or_bad_viewer(tmp_path, rescue_recordings, capsys, monkeypatch):
    """Ctrl-C during `percept infer --rrd` leaves neither the .rrd nor its temporary file; a --connect address
    that is not one is an error naming the flag, not a traceback."""
    import analysis.timeline as timeline

    rrd = tmp_path / "t.rrd"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(timeline, "log_traces", interrupted)
    assert main(["infer", str(rescue_recordings[0]), "--out", str(tmp_path / "r.parquet"), "--rrd", str(rrd)]) == 130
    assert not rrd.exists() and not timeline._part(rrd).exists()
    monkeypatch.undo()
    capsys.readouterr()
    assert main(["infer", str(rescue_recordings[0]), "--out", str(tmp_path / "c.parquet"), "--connect", "notaurl"]) == 2
    assert "--connect notaurl: invalid endpoint" in capsys.readouterr().err


def test_infer_connect_to_no_viewer_is_refused_before_the_replay(tmp_path, rescue_recordings, capsys):
    """`--connect` to an address where no viewer listens ends at once with an error naming the address
    (rerun's gRPC sink would wait for a viewer without end), before any results are written."""
    import socket
    import time

    with socket.socket() as s:  # a port nothing listens on once this closes
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    out, rrd = tmp_path / "r.parquet", tmp_path / "t.rrd"
    start = time.monotonic()
    assert main(["infer", str(rescue_recordings[0]), "--out", str(out), "--rrd", str(rrd), "--connect", url]) == 2
    assert time.monotonic() - start < 30
    err = capsys.readouterr().err
    assert f"--connect {url}: no rerun viewer is listening at 127.0.0.1:{port}" in err
    assert not out.exists() and not rrd.exists()


def test_the_bar_moves_with_each_block_of_recordings(rescue, rescue_recordings, monkeypatch):
    """`percept infer`'s bar counts files as run_batch finishes each block of recordings, not only once per
    block of 512 files (at 512 θ a block of files runs for minutes): 32 recordings in blocks of 10 move it
    10, 10, 10, 2, and the total is the number of files."""
    import tqdm

    from inference.replay import iter_replay

    steps = []

    class Bar(tqdm.tqdm):
        def update(self, n=1):
            steps.append(n)
            return super().update(n)

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    monkeypatch.setattr(ExactMethod, "max_block", 10, raising=False)
    frames = list(iter_replay(rescue_recordings, "exact", quiet=True))
    assert sum(len(t) for _, t in frames) == 32
    assert [n for n in steps if n] == [10, 10, 10, 2]


def test_a_group_replayed_one_by_one_is_counted_once():
    """Where a group holds an impossible recording, its first pass has told the bar of some recordings before
    it failed; the pass one recording at a time holds those back, so the bar counts each replayed recording
    once (it reached 100 % with 20 recordings still to run)."""
    from inference.replay import _replay_or_skip
    from recorder import ImpossibleRecording

    class Replayer:
        def replay(self, key, eps, block_size, progress=None):
            if len(eps) > 1:
                progress(2)  # a first block done, then the impossible recording's block fails
                raise ImpossibleRecording("bad: no θ explains it")
            if eps[0].path == "bad":
                raise ImpossibleRecording("bad: no θ explains it")
            progress(1)
            return [eps[0].path], [eps[0]]

    from types import SimpleNamespace

    counts, skipped = [], []
    eps = [SimpleNamespace(path=p) for p in ("a", "b", "bad", "c")]
    frames, _ = _replay_or_skip(Replayer(), None, eps, 10, False, lambda path, message: skipped.append(path),
                                counts.append)
    assert frames == ["a", "b", "c"] and skipped == ["bad"]
    assert sum(counts) == 3  # a, b, c: once each (before: 2 + 3)
