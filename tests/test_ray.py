"""The Ray executor on a local 2-CPU cluster: record → infer → report give what the local executor
gives, and a worker killed mid-job is retried without leaving a half-written part."""

from __future__ import annotations

import datetime as dt
import os
import signal
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

ray = pytest.importorskip("ray", reason="the Ray extra: pip install 'percept-lab[ray]' (CI installs it)")

from analysis.results import scan_results  # noqa: E402
from conftest import TINY  # noqa: E402
from cluster import RayExecutor  # noqa: E402
from cluster.jobs import infer_block, record_shard, shards_of  # noqa: E402
from percept.cli import main  # noqa: E402
from recorder import find_recordings, make_agent, record  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers get this module's functions by value
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    yield
    ray.shutdown()


def _posteriors(source) -> pl.DataFrame:
    frame = scan_results(source).collect() if Path(source).is_dir() else pl.read_parquet(source)
    return frame.sort("recording", "step")


def test_sharded_recordings_are_byte_identical_to_local(cluster, tiny, tmp_path):
    """(θ, episode) shards on Ray write the very bytes one local batch writes, given one creation time."""
    created = dt.datetime(2026, 1, 2, tzinfo=dt.timezone.utc)
    config = {"command": "test"}
    local = record(tiny, make_agent("planner", tiny), list(range(tiny.n_theta)), 3, 7, tmp_path / "local", config,
                   created=created)
    pairs = [(t, e) for t in range(tiny.n_theta) for e in range(3)]
    executor = RayExecutor()
    done = executor.map(record_shard, shards_of(pairs, 5), desc="record", scenario=tiny, agent="planner", eta=None,
                        seed=7, out=str(tmp_path / "ray"), config=config, created=created.isoformat())
    executor.close()
    sharded = [Path(p) for shard in done for p in shard]
    assert [p.name for p in sharded] == [p.name for p in local] and len(local) == 18
    for a, b in zip(local, sharded):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_record_infer_report_through_ray_match_local(cluster, tiny, tmp_path, capsys):
    """The commands with --executor ray: the same recordings, posteriors equal to 1e-9 in a merged file
    and in a partitioned folder (one part per block), and `percept report` reads the folder."""
    rec_local, rec_ray = tmp_path / "rec_local", tmp_path / "rec_ray"
    scenario = str(tmp_path / "tiny.toml")
    Path(scenario).write_text(TINY)
    common = ["record", "--scenario", scenario, "--episodes", "4", "--seed", "2"]
    assert main([*common, "--out", str(rec_local)]) == 0
    assert main([*common, "--out", str(rec_ray), "--executor", "ray"]) == 0
    assert "0 retried" in capsys.readouterr().out
    names = [p.name for p in find_recordings([rec_local])]
    assert names == [p.name for p in find_recordings([rec_ray])] and len(names) == 24

    assert main(["infer", str(rec_local), "--out", str(tmp_path / "local.parquet")]) == 0
    assert main(["infer", str(rec_ray), "--out", str(tmp_path / "ray.parquet"), "--executor", "ray",
                 "--block-size", "5"]) == 0
    assert main(["infer", str(rec_ray), "--out", str(tmp_path / "parts"), "--executor", "ray", "--block-size", "5"]) == 0
    out = capsys.readouterr().out
    assert "(5 parts)" in out and "5 blocks of up to 5, 0 retried" in out
    assert len(list((tmp_path / "parts").glob("part-*.parquet"))) == 5
    local = _posteriors(tmp_path / "local.parquet")
    for source in (tmp_path / "ray.parquet", tmp_path / "parts"):
        other = _posteriors(source)
        assert other.height == local.height
        assert other["step"].to_list() == local["step"].to_list()
        assert np.abs(np.stack(other["posterior"].to_numpy()) - np.stack(local["posterior"].to_numpy())).max() < 1e-9
    assert main(["report", str(tmp_path / "parts"), "--out", str(tmp_path / "report")]) == 0
    assert (tmp_path / "report" / "report.md").is_file()


def test_learned_through_ray_matches_local_to_float32(cluster, tiny_bank, tiny_recordings, tmp_path):
    """`learned` through Ray: the posteriors of a local replay to float32 rounding (its matmuls round by
    how a batch is made up), and a bad --bank is the worker's own one-line error, not a traceback."""
    recs = [str(p) for p in tiny_recordings]
    common = ["--method", "learned", "--bank", str(tiny_bank)]
    assert main(["infer", *recs, *common, "--out", str(tmp_path / "local.parquet")]) == 0
    assert main(["infer", *recs, *common, "--out", str(tmp_path / "ray.parquet"), "--executor", "ray",
                 "--block-size", "7"]) == 0
    local, other = _posteriors(tmp_path / "local.parquet"), _posteriors(tmp_path / "ray.parquet")
    diff = np.abs(np.stack(other["posterior"].to_numpy()) - np.stack(local["posterior"].to_numpy())).max()
    assert other.height == local.height and diff < 1e-5


def test_a_failing_block_is_one_line_and_leaves_nothing(cluster, tiny_recordings, tmp_path, capsys):
    """A worker's error reaches the user as its own one line, the other blocks stop, and neither a
    merged file nor a parts folder is left behind."""
    recs = [str(p) for p in tiny_recordings]
    for out in (tmp_path / "out" / "r.parquet", tmp_path / "parts" / "sub"):
        capsys.readouterr()
        assert main(["infer", *recs, "--method", "learned", "--bank", str(tmp_path / "nobank"), "--out", str(out),
                     "--executor", "ray", "--block-size", "3"]) == 2
        stderr = capsys.readouterr().err
        err = [line for line in stderr.splitlines() if ": error: " in line]
        assert len(err) == 1 and "nobank" in err[0] and "Traceback" not in stderr and "ray::" not in stderr, stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "parts").exists()


def flaky_infer_block(block, *, marker_dir: str, **kwargs):
    """Block 1's first attempt kills its worker mid-block (after reading, before its part is written)."""
    index, _ = block
    marker = Path(marker_dir) / f"killed-{index}"
    if index == 1 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return infer_block(block, **kwargs)


def test_a_killed_worker_is_retried_and_the_result_is_complete(cluster, tiny_recordings, tmp_path):
    """Ray retries the killed block; every part is there exactly once, no partial file is visible,
    the retry is counted, and the posteriors equal a local replay's."""
    paths = [str(p) for p in tiny_recordings]
    blocks = list(enumerate(shards_of(paths, 4)))
    common = dict(method="exact", eta=None, use_actions=False, prior=None, options={}, strict=True, config=None)
    executor = RayExecutor()
    results = executor.map(flaky_infer_block, blocks, desc="infer", attempts_dir=tmp_path / "attempts",
                           marker_dir=str(tmp_path), out_dir=str(tmp_path / "parts"), **common)
    executor.close()
    assert (tmp_path / "killed-1").exists() and executor.retries == 1
    parts = sorted(p.name for p in (tmp_path / "parts").glob("*.parquet"))
    assert parts == [f"part-{i:06d}.parquet" for i in range(len(blocks))]
    assert [r["recordings"] for r in results] == [len(b) for _, b in blocks]
    local = pl.concat([infer_block(b, out_dir=None, **common)["frame"] for b in blocks]).sort("recording", "step")
    sharded = _posteriors(tmp_path / "parts")
    assert sharded.height == local.height
    assert np.abs(np.stack(sharded["posterior"].to_numpy()) - np.stack(local["posterior"].to_numpy())).max() < 1e-9


def flaky_train_group(group, *, marker_dir: str):
    """Group 1's first attempt kills its worker right after a checkpoint of its third DRQN iteration."""
    from cluster.jobs import train_group
    from inference.training import CHECKPOINT_FILE, pipeline

    index = group[3]
    marker = Path(marker_dir) / f"killed-{index}"
    if index == 1 and not marker.exists():
        save = pipeline._Run.checkpoint

        def save_then_die(self, force=False):
            save(self, force)
            if self.done["drqn"] >= 3 and (self.out / CHECKPOINT_FILE).exists():
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)

        pipeline._Run.checkpoint = save_then_die
    return train_group(group)


def _same_members(bank_a, bank_b, scenario):
    import torch

    from inference.bank import load_bank

    one, other = load_bank(bank_a, scenario), load_bank(bank_b, scenario)
    for name in ("drqn", "predictor", "blind"):
        a, b = getattr(one, name).state_dict(), getattr(other, name).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name


def test_train_through_ray_matches_one_local_run(cluster, tiny, tiny_bank, tmp_path):
    """`percept train --executor ray --groups 2 --seed 1 2`: two banks (separate jobs, their groups all
    tasks of one map), seed 1's bit-identical to one local run's with that seed, seed 2's another."""
    import torch

    from inference.bank import load_bank

    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    assert main(["train", "--scenario", str(scenario_file), "--preset", "quick", "--seed", "1", "2", "--out",
                 str(tmp_path / "banks"), "--executor", "ray", "--groups", "2"]) == 0
    seed1, seed2 = tmp_path / "banks" / "tiny" / "seed1", tmp_path / "banks" / "tiny" / "seed2"
    _same_members(tiny_bank, seed1, tiny)
    assert sorted(p.name for p in (seed1 / "groups").iterdir()) == ["g000", "g001", "groups.json"]
    assert load_bank(seed2, tiny).meta["seed"] == 2
    assert not torch.equal(load_bank(seed1, tiny).drqn.q.weight, load_bank(seed2, tiny).drqn.q.weight)


def test_a_killed_training_worker_resumes_its_group(cluster, tiny, tmp_path):
    """A worker killed mid-group is retried, resumes from the group's checkpoint, and the merged bank
    still equals one local run's; a finished part is kept, not trained again."""
    from cluster.jobs import train_group
    from inference.training import preset, train
    from inference.training.groups import merge_parts, theta_groups

    config = preset("quick", seed=3, drqn={"model": "members", "iterations": 8, "extra_rounds": 0},
                    predictor={"model": "members", "steps": 4},
                    blind={"steps": 4}, schedule={"checkpoint_every_s": 0.0})  # a checkpoint every iteration
    one = train(tiny, tmp_path / "one", config, progress=False)
    groups = [(tiny, str(tmp_path / "killed"), config, i, g) for i, g in enumerate(theta_groups(tiny.n_theta, 2))]
    executor = RayExecutor()
    done = executor.map(flaky_train_group, groups, desc="train", attempts_dir=tmp_path / "attempts",
                        marker_dir=str(tmp_path))
    executor.close()
    assert (tmp_path / "killed-1").exists() and executor.retries == 1
    _same_members(one, merge_parts(tiny, tmp_path / "killed", [Path(d["part"]) for d in done], config, 0.0), tiny)
    again = train_group(groups[1])
    assert again["trained"] is False


def test_workers_read_recordings_from_a_url(cluster, tiny_recordings, tmp_path):
    """`infer --executor ray` on an fsspec URL (``file://`` here: what every worker can reach) gives the
    local posteriors, the URLs as recording names."""
    folder = tiny_recordings[0].parent
    assert main(["infer", str(folder), "--out", str(tmp_path / "local.parquet")]) == 0
    assert main(["infer", f"file://{folder}", "--out", str(tmp_path / "ray.parquet"), "--executor", "ray",
                 "--block-size", "5"]) == 0
    local, remote = _posteriors(tmp_path / "local.parquet"), _posteriors(tmp_path / "ray.parquet")
    assert remote["recording"][0].startswith("file://") and remote.height == local.height > 0
    assert np.abs(np.stack(remote["posterior"].to_numpy()) - np.stack(local["posterior"].to_numpy())).max() < 1e-9
