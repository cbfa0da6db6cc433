"""Training in groups of θ: the configurations split into groups, each trained apart (on its own
worker, :func:`cluster.jobs.train_sharded`) into a part of the bank, then the parts merged into one
bank. Every draw and every initial value of member θ depends on (seed, θ) alone
(:mod:`.draws`, :class:`inference.models.MemberInit`) and no loss couples members, so the merged bank
holds the very members of a bank trained in one process with the same seed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from recorder import Scenario

from ..bank import WEIGHTS_FILE, BankError, build_models, check_tensors, ensembles, read_model_files, save_bank
from .config import TrainConfig, architecture, resolve, resolved_config
from .pipeline import CURVES_FILE, PART_FILE, PHASES, check_members, summarise

GROUPS_DIR = "groups"  # the parts, under the bank folder: groups/g000, groups/g001, ...
GROUPS_FILE = "groups.json"  # the grouping of the run, beside the parts


LSTM_ALIGN = 32
"""LSTM widths a multiple of this keep every member's gate tensors aligned (see :func:`check_groupable`)"""


def theta_groups(n_theta: int, n_groups: int) -> list[list[int]]:
    """0..n_theta-1 in at most ``n_groups`` consecutive groups of sizes differing by at most one, each of
    at least two θ where there are two: torch multiplies a batch of one matrix by a column with another
    kernel (a matrix-vector product, summed in another order), so a member alone would round apart."""
    if n_groups < 1:
        raise ValueError(f"groups must be at least 1, got {n_groups}")
    return [g.tolist() for g in np.array_split(np.arange(n_theta), max(1, min(n_groups, n_theta // 2)))]


def check_groupable(config: TrainConfig) -> None:
    """Refuse (ValueError) a config whose groups would not reproduce the whole run's members bit for bit:
    LSTM widths that leave a member's gate block [B, 4H] and state [B, H] off the CPU vector loops'
    alignment (torch rounds a tensor's tail with other exp/tanh code; replay batches are padded in time
    for the other per-step tensors, :meth:`EpisodeStore.sample`), or a network shared by every θ."""
    for group in ("drqn", "predictor"):
        if getattr(config, group).model != "members":
            raise ValueError(f"training in groups needs per-θ members: {group}.model is "
                             f"{getattr(config, group).model!r} (percept train --networks members)")
    for name, hidden in (("drqn.hidden", config.drqn.hidden), ("predictor.hidden", config.predictor.hidden)):
        if hidden % LSTM_ALIGN:
            raise ValueError(f"training in groups needs {name} to be a multiple of {LSTM_ALIGN} (got {hidden}): "
                             f"other widths round a member differently by where it sits in its group")


def part_folder(out: Path, index: int) -> Path:
    return Path(out) / GROUPS_DIR / f"g{index:03d}"


def recorded_groups(out: Path) -> list[list[int]] | None:
    """The grouping an earlier run of ``out`` used (``groups/groups.json``), or None."""
    path = Path(out) / GROUPS_DIR / GROUPS_FILE
    if not path.is_file():
        return None
    try:
        groups = json.loads(path.read_text())["groups"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise BankError(f"{path}: field 'groups' is unreadable ({e}); remove the folder to train anew") from None
    return [[int(t) for t in g] for g in groups]


def record_groups(out: Path, groups: list[list[int]]) -> None:
    """Write the grouping of a run of ``out`` (atomically), for ``--resume``."""
    folder = Path(out) / GROUPS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / (GROUPS_FILE + ".tmp")
    tmp.write_text(json.dumps({"groups": groups}))
    tmp.replace(folder / GROUPS_FILE)


def part_is_done(folder: Path, scenario: Scenario, config: TrainConfig, members: list[int]) -> bool:
    """Whether ``folder`` holds an intact part of exactly these members and config."""
    try:
        meta, *_ = _read_part(folder, scenario)
    except BankError:
        return False
    return meta["members"] == list(members) and meta["train_config"] == resolved_config(scenario, config)


def _read_part(folder: Path, scenario: Scenario):
    return read_model_files(folder, WEIGHTS_FILE, PART_FILE, scenario, ("members", "train_config", "per_theta",
                                                                       "train_time_s"),
                            f"{folder} is not a finished part of a bank")


def merge_parts(scenario: Scenario, out: Path, parts: list[Path], config: TrainConfig, wall_s: float) -> Path:
    """Join the parts ``parts`` (together every θ once, all of ``config``) into the bank ``out``: the
    members in θ order, the metrics of the whole bank from the parts' per-θ figures, the curves of
    every part in one file. ``wall_s``: the whole job's time, as ``train_time_s``."""
    import polars as pl

    config = resolve(scenario, config)
    expected, arch = resolved_config(scenario, config), architecture(scenario, config)
    metas, tensors = [], []
    keys = None
    for folder in parts:
        meta, t, meta_path, weights = _read_part(folder, scenario)
        if meta["train_config"] != expected:
            raise BankError(f"{meta_path}: field 'train_config' differs from this run's config")
        members = meta["members"]
        if not isinstance(members, list) or not all(isinstance(m, int) for m in members):
            raise BankError(f"{meta_path}: field 'members' is not a list of θ indices")
        try:
            check_members(scenario, members)
        except ValueError as e:
            raise BankError(f"{meta_path}: field 'members': {e}") from None
        check_tensors(t, weights, dict(ensembles(*build_models(arch, members=members))))
        per = meta["per_theta"]
        if keys is None and isinstance(per, dict):
            keys = sorted(per)  # the first part's figures: every part must have the same
        if isinstance(per, dict) and sorted(per) != keys:
            missing, extra = sorted(set(keys) - set(per)), sorted(set(per) - set(keys))
            older = folder if missing else parts[0]  # a newer percept writes more figures
            raise BankError(f"{meta_path}: field 'per_theta' has other figures than {parts[0]}'s"
                            + (f" (lacks {', '.join(missing)})" if missing else "")
                            + (f" (adds {', '.join(extra)})" if extra else "")
                            + f": parts written by different percept versions; remove {older} and run "
                              f"again with --resume to train that group anew")
        if not isinstance(per, dict) or any(not isinstance(v, list) or len(v) != len(members) for v in per.values()):
            raise BankError(f"{meta_path}: field 'per_theta' needs the same figures as the other parts, one per member")
        metas.append(meta)
        tensors.append(t)
    members = np.concatenate([np.asarray(m["members"], dtype=np.int64) for m in metas])
    if not np.array_equal(np.sort(members), np.arange(scenario.n_theta)):
        raise BankError(f"{out}: the parts {', '.join(str(p) for p in parts)} do not hold every θ of "
                        f"{scenario.name!r} exactly once")
    order = torch.from_numpy(np.argsort(members, kind="stable"))
    models = build_models(arch)
    for prefix, module in ensembles(*models):
        module.load_state_dict({k: torch.cat([t[prefix + k] for t in tensors])[order]
                                for k in module.state_dict()}, strict=True)
    per_theta = {k: np.concatenate([np.asarray(m["per_theta"][k]) for m in metas])[order.numpy()]
                 for k in metas[0]["per_theta"]}
    metrics = summarise(per_theta, np.arange(scenario.n_theta), config.drqn.min_return_ratio)
    metrics |= {"train_time_s": float(wall_s), "groups": len(parts),
                "group_train_time_s": [round(float(m["train_time_s"]), 1) for m in metas]}
    curves = [pl.read_parquet(p / CURVES_FILE) for p in parts if (p / CURVES_FILE).is_file()]
    if curves:
        phases = {name: i for i, name in enumerate(PHASES)}
        (pl.concat(curves, how="diagonal_relaxed")
         .sort(pl.col("phase").replace_strict(phases, return_dtype=pl.Int8), "step", "theta")
         .write_parquet(Path(out) / CURVES_FILE))
    return save_bank(out, scenario, *models, eta=expected["eta"], xi=config.xi, likelihood=config.likelihood,
                     architecture=arch, train_config=expected, seed=config.seed, metrics=metrics)
