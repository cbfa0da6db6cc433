"""The shard functions of each command, for any executor: importable, of picklable arguments (paths
resolved by the driver), each giving the same result wherever it runs.

- :func:`record_shard`: episodes (θ, episode) of a simulated agent into MCAP files; every episode is
  seeded by (seed, θ, episode) alone, so sharding changes nothing in the files. Recordings appear
  under their final names once z_0 is flushed (as always: a killed recorder leaves a readable file);
  a retried shard writes its files again, over what a killed attempt left.
- :func:`infer_block`: a block of recordings through a method, into one results part written whole
  under a temporary name and renamed (a retried block never leaves half a part), or returned.
- :func:`train_group`: a group of θ trained into its part of a bank (:mod:`inference.training.groups`),
  checkpointed as it goes; a retried group resumes from its last checkpoint, and a part finished
  for the same config is kept.

:func:`record_sharded`, :func:`infer_sharded` and :func:`train_sharded` cut a job into those shards
and run them.
"""

from __future__ import annotations

import datetime as _dt
import shutil
import time
from pathlib import Path
from typing import Any

from recorder import Scenario
from recorder.storage import absolute, location


SHARD_EPISODES = 256  # episodes per record shard (one lockstep batch of the recorder)


def shards_of(items: list, size: int) -> list[list]:
    """``items`` in consecutive shards of at most ``size``."""
    return [items[lo: lo + size] for lo in range(0, len(items), max(1, size))]


def record_shard(pairs: list[tuple[int, int]], *, scenario: Scenario, agent: str, eta: float | None, seed: int,
                 out: str, config: dict, created: str, flush_every_steps: int = 4, foxglove: bool = True,
                 bank: str | None = None) -> list[str]:
    """Record the episodes ``pairs`` of agent ``agent`` (``bank``: the model bank of agent drqn, None the shipped
    one); returns the paths written. Files of this shard
    that a killed earlier attempt left are replaced (the driver refused existing files up front)."""
    from recorder import make_agent, record

    try:
        import inference.learned  # noqa: F401  registers the drqn agent
    except ImportError:
        pass
    a = make_agent(agent, scenario, eta, **({"bank": bank} if bank is not None else {}))
    paths = record(scenario, a, [], 0, seed, Path(out), config, flush_every_steps=flush_every_steps, overwrite=True,
                   foxglove=foxglove, pairs=[(int(t), int(e)) for t, e in pairs],
                   created=_dt.datetime.fromisoformat(created))
    return [str(p) for p in paths]


def infer_block(block: tuple[int, list[str]], *, method: str, eta: float | None, use_actions: bool,
                prior: str | None, options: dict, strict: bool, out_dir: str | None, config: dict | None) -> dict[str, Any]:
    """Replay block ``(index, recording paths)`` through ``method``. With ``out_dir`` the results go to
    ``out_dir/part-<index>.parquet`` (written whole, then renamed); without, the frame is returned.
    Returns what the driver reports: rows, recordings, skipped files (path, message), each recording's
    last P(true θ), and the part (or frame)."""
    import polars as pl

    from analysis.results import P_TRUE, RECORDING, STEP, write_results
    from inference.replay import infer_episodes, read_all

    index, paths = block
    skipped: list[tuple[str, str]] = []
    episodes = read_all([location(p) for p in paths], strict=strict, quiet=True,
                        on_skip=lambda p, message: skipped.append((str(p), message)))
    result: dict[str, Any] = {"index": index, "rows": 0, "recordings": 0, "skipped": skipped, "last_p_true": [],
                              "part": None, "frame": None}
    if not episodes:
        return result
    frame, traces = infer_episodes(episodes, method, eta, use_actions, prior, quiet=True,
                                   on_skip=None if strict else lambda p, message: skipped.append((str(p), message)),
                                   **options)
    if frame is None:  # every recording of the block skipped
        return result
    last = frame.sort(STEP).group_by(RECORDING).agg(pl.col(P_TRUE).last())[P_TRUE].drop_nulls().to_list()
    result |= {"rows": frame.height, "recordings": len(traces), "last_p_true": last}
    if out_dir is None:
        result["frame"] = frame
    else:
        result["part"] = str(write_results(frame, Path(out_dir) / f"part-{index:06d}.parquet", config=config))
    return result


def record_sharded(executor, scenario: Scenario, agent: str, eta: float | None, pairs: list[tuple[int, int]], *,
                   seed: int, out: Path, config: dict, attempts_dir: Path | None = None, **options) -> list[Path]:
    """The episodes ``pairs`` in shards of :data:`SHARD_EPISODES` on ``executor``, all sharing one
    creation time (so the files are the bytes a local run with that time writes); ``out`` goes to the
    workers resolved. ``options``: :func:`record_shard`'s ``flush_every_steps``, ``foxglove``, ``bank``."""
    shards = shards_of(pairs, SHARD_EPISODES)
    done = executor.map(record_shard, shards, desc=f"record {scenario.name}/{agent}", weights=[len(s) for s in shards],
                        attempts_dir=attempts_dir, scenario=scenario, agent=agent, eta=eta, seed=seed,
                        out=str(Path(out).resolve()), config=config,
                        created=_dt.datetime.now(_dt.timezone.utc).isoformat(), **options)
    return [Path(p) for shard in done for p in shard]


def infer_sharded(executor, paths: list, block_size: int, *, method: str, attempts_dir: Path | None = None,
                  **options) -> list[dict[str, Any]]:
    """The recordings ``paths`` in blocks of ``block_size`` through :func:`infer_block` on ``executor``
    (paths resolved for the workers); one result per block, in order. ``options``: the rest of
    :func:`infer_block`'s arguments."""
    blocks = list(enumerate(shards_of([absolute(p) for p in paths], block_size)))
    return executor.map(infer_block, blocks, desc=f"infer {method}", weights=[len(b) for _, b in blocks],
                        attempts_dir=attempts_dir, method=method, **options)


def train_group(group: tuple[Scenario, str, Any, int, list[int]]) -> dict[str, Any]:
    """Train group ``(scenario, bank folder, config, index, members)`` into ``<bank>/groups/g<index>``:
    resumed from its checkpoint where one is there (a killed attempt's, or the run's before
    ``--resume``), kept as it is where the part is already finished for this config. Returns the part's
    folder and whether it was trained now."""
    from inference.training import CHECKPOINT_FILE, train
    from inference.training.groups import part_folder, part_is_done

    scenario, out, config, index, members = group
    folder = part_folder(Path(out), index)
    if part_is_done(folder, scenario, config, members):
        return {"part": str(folder), "trained": False}
    train(scenario, folder, config, resume=(folder / CHECKPOINT_FILE).is_file(), progress=False, members=members)
    return {"part": str(folder), "trained": True}


def train_sharded(executor, jobs: list[tuple[Scenario, Path, Any]], n_groups: int | None = None, *,
                  resume: bool = False, attempts_dir: Path | None = None) -> list[Path]:
    """The banks of ``jobs`` (scenario, folder, config), each in ``n_groups`` groups of θ (None: as the
    run being resumed had them, else one per task the executor runs at once), all as tasks of one map on
    ``executor`` (:func:`train_group`), then each merged into its folder: the members of one run with
    that config. Without ``resume`` the parts of an earlier run are removed first."""
    from inference.bank import BankError
    from inference.training.groups import (GROUPS_DIR, GROUPS_FILE, check_groupable, merge_parts, record_groups,
                                           recorded_groups, theta_groups)

    t0 = time.perf_counter()
    shards, counts = [], []  # every job's groups, in job order; how many each job has
    for scenario, out, config in jobs:
        check_groupable(config)
        out = Path(out).resolve()
        if not resume:
            shutil.rmtree(out / GROUPS_DIR, ignore_errors=True)
        earlier = recorded_groups(out) if resume else None
        groups = theta_groups(scenario.n_theta, n_groups or executor.parallelism)
        if earlier is not None and (n_groups is None or earlier == groups):
            groups = earlier
        elif earlier is not None:
            raise BankError(f"{out / GROUPS_DIR / GROUPS_FILE}: the run being resumed trained {len(earlier)} groups, "
                            f"not the {len(groups)} of --groups {n_groups}: resume without --groups, or train anew")
        record_groups(out, groups)
        shards += [(scenario, str(out), config, i, g) for i, g in enumerate(groups)]
        counts.append(len(groups))
    names = sorted({s.name for s, *_ in jobs})
    done = executor.map(train_group, shards, desc=f"train {', '.join(names)} ({len(shards)} groups)",
                        weights=[len(s[-1]) for s in shards], attempts_dir=attempts_dir)
    wall = time.perf_counter() - t0
    banks, first = [], 0
    for (scenario, out, config), n in zip(jobs, counts, strict=True):
        parts = [Path(d["part"]) for d in done[first: first + n]]
        banks.append(merge_parts(scenario, Path(out).resolve(), parts, config, wall))
        first += n
    return banks
