"""Train a model bank: the DRQN behaviour models and LSTM observation predictors of every
configuration θ of a scenario, as one batched ensemble (the paper's section IV), then the
``supervised`` baseline's classifier on trajectories of the bank's own behaviour models. Several
scenarios or seeds are separate jobs, one bank each; any job's configurations can be trained in
groups on an executor and merged (the same bank)."""

from __future__ import annotations

import warnings

from dataclasses import dataclass, field
from pathlib import Path

from typing import TYPE_CHECKING

from .._io import ExecutorOptions

if TYPE_CHECKING:
    from inference.training import TrainConfig
    from recorder import Scenario

HELP = "train the learned method's model bank (the DRQN and LSTM predictors of every configuration)"
INTERRUPTED = "the same command with --resume continues from the last checkpoint in --out"
"""what :mod:`percept.cli` adds to "interrupted" (Ctrl-C, SIGTERM, a closed terminal)"""


@dataclass(frozen=True)
class Config(ExecutorOptions):
    scenario: list[str] = field(default_factory=lambda: ["rescue"])
    """shipped scenario name or path to a scenario TOML file; several: one bank each (separate jobs)"""
    out: Path = Path("models/rescue")
    """bank folder to write (weights.safetensors, bank.json, curves.parquet, checkpoint.pt); with several scenarios
    or seeds, the banks go to OUT/<scenario>/seed<k>"""
    seed: list[int] = field(default_factory=lambda: [0])
    """seed of initialisation, exploration and the predictor's training data; several: one bank each"""
    preset: str = field(default="full", metadata={"choices": ("quick", "full")})
    """training budget: quick (tests) or full; the DRQN's iterations are derived from the scenario in both"""
    demos: int | None = None
    """planner episodes per θ added to the DRQN's replay each iteration (and 16 times as many seeding it), an
    optional aid (default: the preset's, 0: the DRQN learns from reward alone; recorded in bank.json either way)"""
    networks: str = field(default="auto", metadata={"choices": ("auto", "members", "shared", "shared-drqn")})
    """auto: the DRQN shared by every θ (conditioned on θ's cell options; a subset of θ per iteration, so its cost
    does not grow with the number of θ), the predictors per θ up to 64 configurations and shared beyond (with
    --groups, --executor ray or several banks: members); members: one DRQN and predictor pair per θ (θ groups
    can be trained apart); shared: one of each for every θ; shared-drqn: the DRQN shared, the predictors per θ"""
    set: list[str] = field(default_factory=list)
    """config overrides on top of the preset, GROUP.FIELD=VALUE or FIELD=VALUE for a top-level field (JSON values
    or bare strings), e.g. drqn.cross_restarts=1 drqn.lam=0.5 predictor.steps=2400 head_hidden=128; the fields are
    those of bank.json's train_config, which records them"""
    resume: bool = False
    """continue an interrupted run from the checkpoint in --out"""
    overwrite: bool = False
    """replace a model bank or an interrupted run's checkpoint already in --out (otherwise refused)"""
    rrd: Path | None = None
    """also write the training curves (return, TD loss, predictor losses per θ) to this rerun .rrd file"""
    groups: int = 0
    """train each bank's configurations in this many groups apart (one task each with --executor ray; one after
    another locally, which bounds memory) and merge them into one bank: its members are those of one run with the
    same seed. 0: one group locally, one per CPU of the Ray cluster"""

    def __post_init__(self):
        if not self.scenario or not self.seed:
            raise ValueError("--scenario and --seed need at least one value")
        for seed in self.seed:
            if seed < 0:
                raise ValueError(f"--seed must be a non-negative integer, got {seed}")
        if len(set(self.seed)) != len(self.seed):
            raise ValueError(f"--seed lists a seed twice: {self.seed}")
        if self.demos is not None and self.demos < 0:
            raise ValueError(f"--demos must be a non-negative integer, got {self.demos}")
        if self.groups < 0:
            raise ValueError(f"--groups must be a non-negative integer, got {self.groups}")


@dataclass(frozen=True)
class Job:
    """One bank to train: its scenario, folder and config."""

    scenario: Scenario
    out: Path
    config: TrainConfig


def run(config: Config) -> int:
    import json

    from tqdm import tqdm

    from inference.bank import BankError, META_FILE
    from inference.supervised import is_trained_for, supervised_epochs, train_supervised_bank
    from inference.training import demonstrations, networks, preset
    from inference.training.config import describe_budget, parse_overrides
    from recorder import load_scenario
    from recorder.scenario import check_has_cells

    from ..cli import CommandError

    from .._io import check_output_file, check_output_folder

    scenarios = [load_scenario(s) for s in config.scenario]
    for s in scenarios:
        check_has_cells(s)
    if len({s.name for s in scenarios}) != len(scenarios):
        names = [s.name for s in scenarios]
        twice = next(n for n in names if names.count(n) > 1)
        files = [str(spec) for spec, s in zip(config.scenario, scenarios) if s.name == twice]
        same = len({s.sha256 for s in scenarios if s.name == twice}) == 1
        raise CommandError(f"--scenario {' '.join(files)}: " + (f"names scenario {twice!r} twice" if same else
                           f"two scenarios share the name {twice!r}, under which each bank is written (--out/NAME/seedS): "
                           f"give one of them another name"))
    check_output_folder(config.out, "--out")
    if config.rrd is not None:
        check_output_file(config.rrd, "--rrd")
        if len(scenarios) * len(config.seed) > 1:
            raise CommandError("--rrd writes one bank's curves: train one scenario and seed with it")
    several = len(scenarios) * len(config.seed) > 1
    grouped = several or config.groups > 1 or config.executor != "local"
    kind = "members" if grouped and config.networks == "auto" else config.networks  # groups need per-θ members
    if grouped and config.networks == "auto":
        warnings.warn("--groups, --executor ray and several banks train per-θ members (a shared DRQN trains in one "
                      "process); from reward alone per-θ members reach the planner's return in fewer θ "
                      "(docs/learned.md), --demos 2 is the aid")
    if kind != "members" and grouped:
        raise CommandError(f"--networks {kind} trains one network for every θ in this process: train one "
                           "scenario and seed, without --groups or --executor")
    overrides = networks(kind)
    if config.demos is not None:
        overrides["drqn"] |= demonstrations(config.demos)
    try:
        parsed = parse_overrides(config.set)
        if any("model" in parsed.get(group, {}) for group in ("drqn", "predictor")):
            raise ValueError("--set drqn.model / predictor.model: choose the networks with --networks")
    except ValueError as e:
        raise CommandError(str(e)) from None
    for name, value in parsed.items():  # a group's fields, or a top-level field's value
        if isinstance(value, dict):
            overrides.setdefault(name, {}).update(value)
        else:
            overrides[name] = value
    try:  # a value out of its range (--set drqn.lam=2) is refused by the config itself
        jobs = [Job(s, config.out / s.name / f"seed{seed}" if several else config.out,
                    preset(config.preset, seed=seed, **overrides)) for s in scenarios for seed in config.seed]
    except ValueError as e:
        raise CommandError(f"--set: {e}") from None
    if config.resume and config.overwrite:
        raise CommandError("--resume continues the run in --out and --overwrite replaces it: choose one")
    for job in jobs:
        _refuse_existing(job.out, config.resume or config.overwrite, CommandError)
    for job in jobs:
        print(f"training {describe_budget(job.scenario, job.config)}", flush=True)
    try:
        banks = _train(config, jobs)
    except BankError as e:
        raise CommandError(str(e)) from None
    for job, out in zip(jobs, banks, strict=True):
        # the supervised baseline, on trajectories of the bank's own π_θ (the same simulated budget): fitted
        # during a local run, beside the predictor; after the merge of a run in θ groups
        if not is_trained_for(out):
            epochs = supervised_epochs(json.loads((out / META_FILE).read_text())["train_config"], job.scenario.n_theta)
            with tqdm(total=epochs, desc=f"supervised {job.scenario.name}", unit="epoch") as bar:
                train_supervised_bank(out, job.scenario, progress=bar.update)
        if config.rrd is not None:
            from analysis.curves import write_curves_rrd

            print(f"wrote training curves to {write_curves_rrd(out, config.rrd)} (open with: rerun {config.rrd})")
        _summary(job, out, config.preset)
    return 0


def _refuse_existing(out: Path, allowed: bool, error) -> None:
    """Refuse to train into a folder that holds a bank or a run's checkpoint unless ``allowed`` (--resume or
    --overwrite): a full bank is 15 minutes or more of training, lost to a repeated command."""
    from inference.bank import META_FILE
    from inference.training.groups import GROUPS_DIR
    from inference.training.pipeline import CHECKPOINT_FILE

    if allowed:
        return
    if (out / META_FILE).is_file():
        raise error(f"--out {out}: holds a model bank ({META_FILE}); pass --overwrite to replace it, or another --out")
    for name, what in ((CHECKPOINT_FILE, "the checkpoint"), (GROUPS_DIR, "the θ groups")):
        if (out / name).exists():
            raise error(f"--out {out}: holds {what} of an unfinished run ({name}); --resume continues it, "
                        f"--overwrite starts anew")


SHOWN = 20
"""configurations a summary line names before it points to bank.json for the rest"""


def _summary(job: Job, out: Path, preset: str) -> None:
    import json

    from inference.bank import META_FILE
    from inference.shared import model_kinds

    scenario, train_config = job.scenario, job.config
    meta = json.loads((out / META_FILE).read_text())
    metrics, drqn_kind, predictor_kind = meta["metrics"], *model_kinds(meta["architecture"])
    n_demos = train_config.drqn.demo_episodes
    demos = f"{n_demos} planner demonstrations per θ per iteration" if n_demos else "no demonstrations"
    print(f"wrote model bank of {scenario.name!r} ({scenario.n_theta} configurations, preset {preset}, seed "
          f"{train_config.seed}, {drqn_kind} DRQN, {predictor_kind} predictors, "
          f"{demos}) to {out}/ "
          f"in {metrics['train_time_s']:.0f} s; greedy DRQN / planner return per θ: min "
          f"{metrics['greedy_return_ratio_min']:.2f}, mean {metrics['greedy_return_ratio_mean']:.2f}")
    stuck = [t for t, done in enumerate(metrics.get("planner_terminated_per_theta", [])) if done == 0]
    if stuck:
        print(f"{len(stuck)} configuration(s) in which the planner itself never finished (every injury rescued and "
              f"back at S) in the evaluation episodes: an injury out of reach, a horizon too short for the way "
              f"there and back, or a person too random at η {meta['eta']:g} to make it; so their ratio compares two "
              f"policies that do not finish: " + ", ".join(f"θ {t}" for t in stuck[:SHOWN])
              + (f" … (all in {out / META_FILE}: metrics.planner_terminated_per_theta)" if len(stuck) > SHOWN else ""))
    short = metrics["short_thetas"]
    if short:
        labels = [", ".join(f"{k}={v}" for k, v in scenario.theta_cells(t).items()) for t in short[:SHOWN]]
        print(f"{len(short)} configuration(s) whose greedy DRQN stays below {train_config.drqn.min_return_ratio:g} of "
              f"the planner's return after the extra training: "
              + "; ".join(f"θ {t} ({lab})" for t, lab in zip(short, labels))
              + (f"; … (all in {out / META_FILE}: metrics.short_thetas)" if len(short) > SHOWN else ""))


def _train(config: Config, jobs: list[Job]) -> list[Path]:
    """Every job's bank: one job of one group locally in this process, else every job's θ groups as
    tasks of the executor (merged per job; the same members), with the memory check for the largest
    group; the executor's retries printed."""
    from inference.training import train
    from inference.training.groups import theta_groups

    from ..cli import CommandError

    if len(jobs) == 1 and config.groups <= 1 and config.executor == "local":
        job = jobs[0]
        _check_memory(job.scenario, job.config, job.scenario.n_theta, CommandError)
        return [train(job.scenario, job.out, job.config, resume=config.resume, supervised=True)]
    import tempfile

    from cluster.jobs import train_sharded

    from inference.training.groups import GROUPS_DIR, check_groupable

    for job in jobs:
        try:
            check_groupable(job.config)
        except ValueError as e:
            raise CommandError(str(e)) from None
    executor = config.make_executor()
    try:
        for job in jobs:
            largest = max(map(len, theta_groups(job.scenario.n_theta, config.groups or executor.parallelism)))
            _check_memory(job.scenario, job.config, largest, CommandError)
        config.out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".percept-attempts-", dir=config.out) as marks:
            banks = train_sharded(executor, [(j.scenario, j.out, j.config) for j in jobs], config.groups or None,
                                  resume=config.resume, attempts_dir=Path(marks))
    finally:
        executor.close()
    counts = [len([p for p in (bank / GROUPS_DIR).iterdir() if p.is_dir()]) for bank in banks]
    print(f"{config.executor}: {len(jobs)} bank(s) in {', '.join(map(str, counts))} groups of configurations, "
          f"{executor.retries} retried")
    return banks


def _check_memory(scenario, train_config, n_members: int, error) -> None:
    """Refuse, before anything is allocated, a training run whose replay ([Θ, capacity, T+1] int16
    observations and true states, int8 actions, float32 rewards; the restarts' archive likewise) and
    predictor data ([Θ · episodes, T+1] int64 observations and actions, float32 rewards, for the larger
    of the two predictors) for ``n_members`` configurations at once would not fit the scenario memory limit."""
    from recorder.scenario import MODEL_BYTES_LIMIT

    steps = scenario.horizon + 1
    replay = n_members * train_config.drqn.replay_episodes * steps * (2 + 1 + 4 + 4)  # + true state (int16 ×2)
    if "restarts" in train_config.drqn.exploration:  # the archive: an episode per (θ, rescued set, cell)
        replay += n_members * scenario.world.n_masks * scenario.world.n_free * steps * (2 + 1 + 4 + 4)
    from inference.training.config import data_episodes, resolve

    pcfg = resolve(scenario, train_config).predictor  # shared predictors hold fewer episodes per θ
    episodes = max(data_episodes(scenario.n_theta, pcfg, pcfg.episodes),
                   data_episodes(scenario.n_theta, pcfg, train_config.blind.episodes),
                   train_config.schedule.eval_episodes)
    predictor = n_members * episodes * steps * (8 + 8 + 4)
    needed = replay + predictor
    if needed > MODEL_BYTES_LIMIT:
        raise error(f"--preset {train_config.preset}: training {n_members} configurations of {scenario.name!r} at "
                    f"once with horizon {scenario.horizon} needs about {needed / 2**30:.1f} GiB for its replay and "
                    f"trajectories, over the limit of {MODEL_BYTES_LIMIT / 2**30:.0f} GiB: train in more --groups or "
                    f"shorten episode.horizon")
