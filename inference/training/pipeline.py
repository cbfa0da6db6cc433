"""Training of a model bank, every configuration θ at once, phase by phase, resumable:

1. Behaviour model (II): the DRQN ensemble learns Q_θ(h, a) by ε-greedy Q-learning in the simulator
   under each θ from the scenario's rewards (:mod:`.rl`), with exploration by a count bonus and
   restarts from the frontier (:mod:`.explore`), optionally aided by planner episodes; then the per-θ
   check gives θ whose greedy return falls short of the planner's more training. Optionally (1b) the DRQN
   is then distilled to the value of its own replay's empirical MDP (:mod:`.distill`).
2. Prediction model (I): trajectories of π_θ(a | h) = softmax(η Q_θ(h, ·)) (eq. 8) train the
   predictor ensemble (:mod:`.prediction`).
3. Behaviour-blind prediction model: the same losses on trajectories of a θ-blind agent (the
   ``explorer``: its actions never depend on θ), for the ``trajectory`` baseline.
4. Evaluation: the greedy DRQN's mean return per θ against the planner's, on the same episodes.
5. Bank assembly: weights and ``bank.json`` (:func:`inference.bank.save_bank`).

Episodes come from :func:`recorder.rollout.simulate` with an agent (``drqn`` in its three modes,
``planner``, the blind agent). Randomness: each episode by (seed, θ, episode index), each optimiser
step's draws by (seed, phase, step, θ) (:mod:`.draws`), the initial weights by (seed, θ), and no loss
couples members, so ``resume`` continues a run exactly and a group of θ trained apart
(``members``, :mod:`.groups`) gives the very members of the whole run. Training curves are named rows
per (phase, step, θ) in ``curves.parquet``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch

from recorder import Scenario, make_agent
from recorder.agents import PlannerAgent

from ..bank import (META_FILE, WEIGHTS_FILE, BankError, build_models, ensembles, read_torch_checkpoint, save_bank,
                    write_model_files)
from ..learned import DrqnAgent
from ..models import DRQN, flush_denormal, take_members, torch_threads
from ..shared import build_bank_models, is_shared, serving
from . import episodes as E
from .config import ADDED_DRQN_FIELDS, TrainConfig, architecture, data_episodes, resolve, resolved_config, theta_rows
from .draws import MemberDraws
from .episodes import Episodes, EpisodeStore, run_episodes
from .explore import Archive, VisitCounts, anneal, exploration_parts, relabel
from .distill import DistillPool, TableAgent, empirical_q, policy_loss
from .prediction import PredictorFit, predictor_losses
from .rl import QLearner

CURVES_FILE = "curves.parquet"
CHECKPOINT_FILE = "checkpoint.pt"
PART_FILE = "part.json"  # a part's metadata, beside its weights (see :func:`save_part`)
CHECKPOINT_FORMAT = 3  # 2: per-θ draws and initial values (:mod:`.draws`); 3: per-θ replay fill, θ shares of shared
# networks, the defaults of issue 10; a run of an earlier format cannot continue exactly
PHASES = ("drqn", "distill", "predictor", "blind")


def train(scenario: Scenario, out: Path, config: TrainConfig, resume: bool = False, progress: bool = True,
          members: Sequence[int] | None = None, drqn_from: Path | None = None, supervised: bool = False) -> Path:
    """Train a bank for ``scenario`` into folder ``out`` (weights, bank.json, curves.parquet,
    checkpoint.pt). ``resume`` continues from ``out``'s checkpoint. ``members``: train only these θ
    (increasing θ indices) into a *part* of the bank (weights and ``part.json``) for
    :func:`~inference.training.groups.merge_parts`; each member comes out as in the whole bank.
    ``drqn_from``: the folder of another run of ``config``'s DRQN (its ``drqn`` group resolved alike) that has
    finished phase 1; its checkpoint's DRQN is taken as trained, so only the predictors are fitted (an
    ablation of the prediction model on one behaviour model; with ``config`` unchanged the bank is that
    run's, bit for bit). ``supervised``: a whole bank also gets the ``supervised`` baseline's classifier, fitted
    on the predictor's dataset (on a thread beside the predictor's fit, with two torch threads), as
    :func:`~inference.supervised.train_supervised_bank` fits it afterwards. Returns ``out``."""
    if drqn_from is not None and resume:
        raise ValueError("drqn_from starts a run; it cannot resume one")
    with flush_denormal():
        run = _Run(scenario, Path(out), config, progress, members)
        run.supervised = supervised and run.whole
        if drqn_from is not None:
            run.adopt_drqn(Path(drqn_from))
        return run.run(resume)


class _Run:
    """The models, optimisers, data and counters of one training run, and its checkpoint."""

    def __init__(self, scenario: Scenario, out: Path, config: TrainConfig, progress: bool,
                 members: Sequence[int] | None = None):
        config = resolve(scenario, config)
        self.scenario, self.out, self.config, self.progress = scenario, out, config, progress
        self.members = check_members(scenario, members)
        # the world the DRQN explores (see DRQNConfig.trusted_readings); every other phase reads the scenario's
        self.explored = explored_scenario(scenario, config.drqn.trusted_readings)
        self.whole = members is None  # else a part, for merge_parts
        n = len(self.members)
        self.resolved = resolved_config(scenario, config)
        self.eta = self.resolved["eta"]
        self.arch = architecture(scenario, config)
        if "drqn_model" in self.arch:  # a network shared by every θ (inference.shared)
            if not self.whole:
                raise ValueError("a shared network serves every θ: it cannot be trained in θ groups (members)")
            self.drqn, self.predictor, self.blind = build_bank_models(self.arch, scenario, seed=config.seed)
        else:
            self.drqn, self.predictor, self.blind = build_models(self.arch, seed=config.seed, members=self.members)
        self.target = copy.deepcopy(self.drqn).requires_grad_(False)
        self.learner = QLearner(self.drqn, self.target, config.drqn, scenario.gamma, self.explored, self.members)
        cells_rc = torch.from_numpy(scenario.world.cells_rc).float()
        self.fits = {"predictor": PredictorFit(self.predictor, config.predictor, config.predictor.steps, cells_rc),
                     "blind": PredictorFit(self.blind, config.predictor, config.blind.steps, cells_rc)}
        self.exploration = exploration_parts(config.drqn.exploration)
        self.replay = EpisodeStore(n, config.drqn.replay_episodes, scenario.horizon,
                                   states=bool(self.exploration) or config.drqn.skip_position or config.drqn.branch_actions
                                   or config.drqn.distill_steps > 0)
        self.counts = VisitCounts(n, scenario.world.n_masks, scenario.world.n_free)
        self.max_cut = int(0.75 * scenario.horizon)  # a restart leaves at least a quarter of the horizon to explore
        self.archive = Archive(n, scenario.world.n_masks, scenario.world.n_free,
                               scenario.horizon if "restarts" in self.exploration else 0, config.drqn.restart_power)
        self.curves: dict[str, dict[str, list]] = {phase: {} for phase in PHASES}
        self.done = {phase: 0 for phase in PHASES}  # iterations / steps finished per phase
        self.elapsed0 = 0.0
        self.best: dict | None = None  # during the per-θ check: the best version of every member so far
        self.undistilled: dict | None = None  # phase 1's DRQN while the distillation changes it
        self.checked = False  # phase 1 has ended (its per-θ check too): its DRQN is final, whatever a check says now
        self.t_start = self.last_ckpt = time.perf_counter()
        self.lock, self.stop = threading.Lock(), threading.Event()  # for a fit beside the others (see run)
        self.beside = None  # that fit's future while it runs
        self.pool: ThreadPoolExecutor | None = None  # with two torch threads: the threads beside the main one
        self.split: _Split | None = None  # a fit split in θ halves while it runs (see fit)
        self.drqn_source: dict | None = None  # where the DRQN came from when only the predictors are fitted
        self.teacher_replay: dict | None = None  # the replay the distillation reads, where not the last one
        self.distilled: np.ndarray | None = None  # per θ: the share of (state, action) pairs the distillation's
        # empirical MDP had tried (phase 1b), once it has run
        self.supervised = False  # fit the supervised baseline's classifier too (see train)

    def _members(self, rows: np.ndarray | None) -> np.ndarray:
        """The θ of this run at positions ``rows`` (None: all of them)."""
        return self.members if rows is None else self.members[rows]

    def draws(self, *key: int, rows: np.ndarray | None = None) -> MemberDraws:
        """The random numbers of one step (``key``: phase, step), per member (see :mod:`.draws`; of the
        members at ``rows``, default all)."""
        return MemberDraws(self.config.seed, key, self._members(rows))

    def episodes(self, agent, n_per_theta: int, first: int, restart=None, rows: np.ndarray | None = None) -> Episodes:
        return run_episodes(self.explored, agent, n_per_theta, first, self.config.seed, restart, self._members(rows))

    def drqn_agent(self, rows: np.ndarray | None = None, **options) -> DrqnAgent:
        """The DRQN being trained as an agent (of the members at ``rows``, within their ``serving``)."""
        return DrqnAgent(self.scenario, model=self.drqn, members=self._members(rows), **options)

    def rows(self, model, theta_batch: int, key: tuple[int, ...], step: int) -> np.ndarray | None:
        """The θ a shared ``model`` trains on at this step (see :func:`.config.theta_rows`); None: every θ
        (always for per-θ members)."""
        if not is_shared(model):
            return None
        return theta_rows(len(self.members), theta_batch, self.config.seed, key, step)

    # ------------------------------------------------------------------------------- checkpoint

    def _checkpoint(self, path: Path, purpose: str, why_format: str) -> dict:
        """The checkpoint at ``path``, checked to exist, to be of this percept's format and to belong to this
        run's scenario (a :class:`BankError` naming the file and the field; ``purpose`` and ``why_format`` say
        what it was read for and why another format will not do)."""
        if not path.is_file():
            raise BankError(f"{path}: no checkpoint {purpose}")
        ck = read_torch_checkpoint(path)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise BankError(f"{path}: field 'format' is {ck.get('format')!r}, this percept reads {CHECKPOINT_FORMAT}: "
                            f"{why_format}")
        if ck.get("scenario_sha256") != self.scenario.sha256:
            raise BankError(f"{path}: field 'scenario_sha256' belongs to another scenario than {self.scenario.name!r}")
        return ck

    def _load(self) -> None:
        path = self.out / CHECKPOINT_FILE
        ck = self._checkpoint(path, "to resume from", "the checkpoint was written by an earlier percept whose "
                              "training differs, so the run cannot continue exactly; train anew without --resume")
        if ck.get("config") != self.resolved:
            raise BankError(f"{path}: field 'config' differs from this run's config; resume with the same "
                            f"--preset and --seed")
        if ck["members"].tolist() != self.members.tolist():  # every checkpoint of this format records them
            raise BankError(f"{path}: field 'members' differs from this run's configurations; resume with the same "
                            f"--groups")
        for name, module in self._modules().items():
            module.load_state_dict(ck[name])
        self.replay.load_state_dict(ck["replay"])
        self.curves = {phase: {k: list(v.numpy()) for k, v in cols.items()} for phase, cols in ck["curves"].items()}
        self.done = {phase: int(ck["done"].get(phase, 0)) for phase in PHASES}  # distill: 0 before it existed
        self.best = ck.get("best")
        self.teacher_replay = ck.get("teacher_replay")  # between the per-θ check and the distillation's end
        # written before the flag: phase 1 had ended where a later phase had begun
        self.checked = bool(ck["checked"]) if "checked" in ck else bool(self.done["distill"] or self.done["predictor"])
        self.distilled = ck["distilled"].numpy() if "distilled" in ck else None
        self.elapsed0 = float(ck["elapsed_s"])

    def adopt_drqn(self, folder: Path) -> None:
        """Take the trained DRQN (and its target network) of the run in ``folder`` (see :func:`train`)."""
        path = folder / CHECKPOINT_FILE
        ck = self._checkpoint(path, "to take the DRQN from", "its DRQN may differ from what this percept trains")
        for name in ("drqn", "head_hidden"):  # what the DRQN's weights depend on
            theirs = ck["config"].get(name)
            if name == "drqn" and isinstance(theirs, dict):  # written before a field was added: what its absence meant
                theirs = ADDED_DRQN_FIELDS | theirs
            if theirs != self.resolved[name]:
                raise BankError(f"{path}: field 'config.{name}' differs from this run's; only the predictors' "
                                f"config may differ")
        if ck["members"].tolist() != self.members.tolist():
            raise BankError(f"{path}: field 'members' differs from this run's configurations")
        if int(ck["done"]["predictor"]) == 0:  # the predictor's fit starts when phase 1 has ended
            raise BankError(f"{path}: field 'done' shows phase 1 (the DRQN) unfinished; let that run reach its "
                            f"predictors first")
        self.drqn.load_state_dict(ck["drqn"])
        self.target.load_state_dict(ck["target"])
        self.done["drqn"] = int(ck["done"]["drqn"])
        self.done["distill"] = int(ck["done"].get("distill", 0))
        self.checked = True  # its phase 1 ended (checked above): the check is not run again on this DRQN
        self.distilled = ck["distilled"].numpy() if "distilled" in ck else None
        self.drqn_source = {"checkpoint": str(path), "seed": ck["config"].get("seed")}

    def _modules(self) -> dict:
        return {"drqn": self.drqn, "target": self.target, "predictor": self.predictor, "blind": self.blind,
                "opt": self.learner.opt, "popt": self.fits["predictor"].opt, "bopt": self.fits["blind"].opt,
                "counts": self.counts, "archive": self.archive}

    def elapsed(self) -> float:
        return self.elapsed0 + time.perf_counter() - self.t_start

    def checkpoint(self, force: bool = False) -> None:
        """Save everything (atomically) and the curves, at most every ``checkpoint_every_s`` unless ``force``."""
        if self.beside is not None and self.beside.done() and self.beside.exception() is not None:
            raise self.beside.exception()  # the fit beside failed: stop now, not after the other phases
        if not force and time.perf_counter() - self.last_ckpt <= self.config.schedule.checkpoint_every_s:
            return
        with self.lock:  # a fit beside (see :meth:`run`) does not step while its state is saved
            self._save_checkpoint()

    def _save_checkpoint(self) -> None:
        if self.split is not None:
            self.split.join()
        tmp = self.out / (CHECKPOINT_FILE + ".tmp")
        torch.save({"format": CHECKPOINT_FORMAT, "scenario_sha256": self.scenario.sha256, "config": self.resolved,
                    "done": dict(self.done), "checked": self.checked,
                    "members": torch.as_tensor(self.members),
                    "elapsed_s": self.elapsed(), "replay": self.replay.state_dict(),
                    "curves": {phase: {k: torch.as_tensor(np.stack(v)) for k, v in cols.items()}
                               for phase, cols in self.curves.items()},
                    **({"best": self.best} if self.best is not None else {}),
                    **({"teacher_replay": self.teacher_replay} if self.teacher_replay is not None else {}),
                    **({"distilled": torch.as_tensor(self.distilled)} if self.distilled is not None else {}),
                    **{name: module.state_dict() for name, module in self._modules().items()},
                    # inside the distillation (a fit beside checkpoints then): phase 1's DRQN, which a resumed run
                    # distils again
                    **({"drqn": self.undistilled} if self.undistilled is not None else {})}, tmp)
        tmp.replace(self.out / CHECKPOINT_FILE)
        write_curves(self.out / CURVES_FILE, self.curves, self.members)
        self.last_ckpt = time.perf_counter()

    def log(self, phase: str, **row) -> None:
        """One row of a phase's curves: scalars or per-θ arrays [Θ], by name."""
        for k, v in row.items():
            self.curves[phase].setdefault(k, []).append(np.asarray(v, dtype=np.float64))

    # ------------------------------------------------------------------------------- phases

    def run(self, resume: bool) -> Path:
        """Every phase. The blind predictor's data and fit do not depend on the DRQN, so with two torch
        threads (a 2-core machine's) it is fitted on a thread of its own beside phases 1-2 (each on one thread; torch
        releases the GIL inside its ops), and per-θ predictors are fitted in two θ halves, one per thread (see
        :meth:`fit`): the bank is the same as one thread's, bit for bit."""
        self.out.mkdir(parents=True, exist_ok=True)
        if resume:
            self._load()
        n, pcfg, blind_cfg = len(self.members), self.config.predictor, self.config.blind
        options = {"epsilon": blind_cfg.explorer_epsilon} if blind_cfg.agent == "explorer" else {}
        blind_data = EpisodeStore(n, data_episodes(n, pcfg, blind_cfg.episodes), self.scenario.horizon)
        blind_data.fill(self.scenario, make_agent(blind_cfg.agent, self.scenario, self.eta, **options), E.BLIND,
                        self.config.seed, self.members)
        threads = torch.get_num_threads()
        # more threads: each phase uses them all; two: the blind fit beside, the classifier beside, a fit's θ half
        self.pool = pool = ThreadPoolExecutor(3) if threads == 2 else None
        classifier = fitting = None  # the supervised classifier; its fit's future when it runs beside
        with torch_threads(threads if pool is None else 1):  # restored after the pool has shut down
            try:
                if pool is not None:
                    self.beside = beside = pool.submit(self.fit, "blind", blind_data, 6, position=1)
                self.train_drqn()
                self.distill_drqn()
                data = EpisodeStore(n, data_episodes(n, pcfg, pcfg.episodes), self.scenario.horizon)
                data.fill(self.scenario, self.drqn_agent(eta=self.eta), E.PREDICTOR, self.config.seed, self.members)
                if self.supervised and pool is not None:
                    fitting = pool.submit(self._classifier, data, position=2)
                self.fit("predictor", data, 3)
                if pool is None:
                    self.fit("blind", blind_data, 6)
                    classifier = self._classifier(data) if self.supervised else None
                else:
                    while not wait([beside], timeout=max(1.0, self.config.schedule.checkpoint_every_s)).done:
                        self.checkpoint()
                    beside.result()  # its error, if any
                    self.beside = None
                    classifier = None if fitting is None else fitting.result()
            finally:
                if pool is not None:
                    self.stop.set()  # an interrupted run: the fit beside ends after its step
                    pool.shutdown()
                    self.pool = None
        per_theta = evaluate(self.scenario, self.drqn, self.eta, self.config.schedule.eval_episodes, self.config.seed,
                             members=self.members, per_theta_only=True)
        for name, d in (("predictor", data), ("blind", blind_data)):
            per_theta |= {f"{name}_{k}": v for k, v in self._held_losses(self.fits[name], d).items()}
        if self.distilled is not None:
            per_theta["distill_tried_share"] = self.distilled
        self.checkpoint(force=True)
        if not self.whole:
            save_part(self.out, self.scenario, self.members, (self.drqn, self.predictor, self.blind),
                      train_config=self.resolved, per_theta=per_theta, train_time_s=self.elapsed())
            return self.out
        metrics = summarise(per_theta, self.members, self.config.drqn.min_return_ratio) | {"train_time_s": self.elapsed()}
        if self.drqn_source is not None:
            metrics["drqn_from"] = self.drqn_source
        save_bank(self.out, self.scenario, self.drqn, self.predictor, self.blind, eta=self.eta, xi=self.config.xi,
                  likelihood=self.config.likelihood, architecture=self.arch, train_config=self.resolved,
                  seed=self.config.seed, metrics=metrics)
        if classifier is not None:
            classifier.save(self.out, json.loads((self.out / META_FILE).read_text())["weights_sha256"])
        return self.out

    def _classifier(self, data: EpisodeStore, position: int = 0):
        """The supervised baseline's classifier fitted on the predictor's dataset ``data`` (None when the run
        is stopped first)."""
        from ..supervised import BankClassifier, supervised_epochs

        epochs = supervised_epochs(self.resolved, self.scenario.n_theta)
        with self._bar(epochs, 0, "supervised", "epoch", position) as bar:
            return BankClassifier.fit(self.scenario, data, self.resolved, self.config.seed, self.eta,
                                      progress=bar.update, stop=self.stop)

    def _held_losses(self, fit: PredictorFit, data: EpisodeStore) -> dict[str, np.ndarray]:
        """A fitted predictor's losses per θ [Θ] (ce, mse, end_bce) on 64 of its episodes per θ; a shared
        predictor by blocks of ``theta_batch`` θ, so memory stays that of a training step."""
        n = len(self.members)
        block = self.config.predictor.theta_batch if is_shared(fit.model) and self.config.predictor.theta_batch else n
        out = {k: np.zeros(n) for k in ("ce", "mse", "end_bce")}
        with torch.no_grad():
            for lo in range(0, n, block):
                rows = np.arange(lo, min(n, lo + block))
                with serving((fit.model,), None if len(rows) == n else rows):
                    losses = predictor_losses(fit.model, data.sample(64, self.draws(5, rows=rows), rows=rows),
                                              fit.cells_rc)
                for k, v in zip(out, losses):
                    out[k][rows] = v.double().numpy()
        return out

    def _bar(self, total: int, initial: int, label: str, unit: str, position: int = 0):
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=f"{label} {self.scenario.name}", unit=unit,
                    disable=not self.progress, position=position)

    def train_drqn(self) -> None:
        """Phase 1: seed the replay with planner episodes and learn from them (if configured), then
        collect ε-greedy episodes of every θ and learn, iteration by iteration."""
        cfg, scenario = self.config.drqn, self.scenario
        if self.checked:  # resumed or adopted after phase 1: its DRQN may be distilled since, and stays as it is
            self.drqn.eval().requires_grad_(False)
            return
        self.drqn.train()
        planner = PlannerAgent(scenario, self.eta)
        if self.done["drqn"] == 0 and cfg.pretrain_steps > 0 and cfg.pretrain_episodes > 0:
            self.replay.add(self.episodes(planner, cfg.pretrain_episodes, E.PRETRAIN))
            draws = self.draws(0)
            with self._bar(cfg.pretrain_steps, 0, "drqn seed", "step") as bar:
                for step in range(cfg.pretrain_steps):
                    rows = self.rows(self.drqn, cfg.theta_batch, (0,), step)  # None: every θ, one stream
                    with serving((self.drqn, self.target), rows):
                        self.learner.step(self.replay, draws if rows is None else self.draws(0, step, rows=rows),
                                          rows=rows)
                    bar.update(1)
        self._iterate(0, cfg.iterations)
        self._fill_shortfall()
        self.drqn.eval().requires_grad_(False)

    def distill_drqn(self) -> None:
        """Phase 1b (``drqn.distill_steps``, :mod:`.distill`): fit the DRQN by cross-entropy to softmax(η Q_emp),
        Q_emp solved from the empirical MDP of its replay's true states (no planner), on episodes of the scenario
        (its readings) by an agent acting by Q_emp. Its per-θ check (``distill_extra_rounds``): while some θ's
        greedy return is below ``min_return_ratio`` of the planner's, one more DAgger round (``distill_extra_targeted``:
        the student's own episodes for those θ only, fresh teacher episodes for the others), every θ keeping its
        best version (:func:`_keep_best`). Runs whole or not at all: a run stopped inside it does it again from
        the DRQN of phase 1."""
        cfg = self.config.drqn
        if cfg.distill_steps == 0 or self.done["distill"] >= cfg.distill_steps:
            return
        q_emp = empirical_q(self.explored, self.replay if self.teacher_replay is None else self.teacher_replay)
        n = len(self.members)
        pool = DistillPool(torch.from_numpy(q_emp).float())

        def episodes(agent, round_: int, n_episodes: int = cfg.distill_episodes, stream: int = 0) -> Episodes:
            return run_episodes(self.scenario, agent, n_episodes, E.DISTILL + (stream << 32) + round_ * n_episodes,
                                self.config.seed, members=self.members)

        table = TableAgent(q_emp, self.eta, self.members)

        def add_round(round_: int, short: torch.Tensor | None = None) -> None:
            """Round 0: the teacher's episodes; later rounds (DAgger): the student's own, the teacher's labels.
            With ``distill_table_episodes``, fresh teacher episodes in every round (their own indices). A round of
            the check (``short``: the θ [Θ] below the bar) gives the student's own episodes to those θ only and
            fresh teacher episodes to the others, whose data so stays the teacher's."""
            own = episodes(table if round_ == 0 else self.drqn_agent(mode=cfg.distill_rollout, eta=self.eta), round_)
            pool.add(own, None if short is None else episodes(table, round_, stream=2), short)
            if cfg.distill_table_episodes:
                pool.add(episodes(table, round_, cfg.distill_table_episodes, stream=1))

        add_round(0)
        data = pool.joined()  # z, teacher's Q, length of the episodes fitted on
        self.undistilled = _state(self.drqn)
        drqn = self.drqn.train().requires_grad_(True)
        opt = torch.optim.Adam(drqn.parameters(), lr=cfg.distill_lr)
        per_round = -(-cfg.distill_steps // cfg.distill_rounds)

        def fit(first: int, last: int, label: str, short: torch.Tensor | None = None) -> None:
            """Steps ``first`` .. ``last - 1``; each that begins a round (but the first) adds its DAgger episodes
            (to the θ ``short`` only, where given: see ``add_round``)."""
            nonlocal data
            with self._bar(last - first, 0, label, "step") as bar:
                for step in range(first, last):
                    if step and step % per_round == 0:
                        drqn.eval().requires_grad_(False)
                        add_round(step // per_round, short)
                        drqn.train().requires_grad_(True)
                        data = pool.joined()
                    z, teacher, length = data
                    rows = self.rows(drqn, cfg.theta_batch, (10,), step)
                    r = torch.arange(n) if rows is None else torch.from_numpy(rows)
                    idx = torch.from_numpy(self.draws(10, step, rows=rows).integers(z.shape[1], cfg.distill_batch))
                    zb, tb, lb = z[r[:, None], idx], teacher[r[:, None], idx], length[r[:, None], idx]
                    with serving((drqn,), rows):
                        q, _ = drqn(zb, steps=lb + 1)
                    loss = policy_loss(q, tb, lb, self.eta)
                    opt.zero_grad(set_to_none=True)
                    loss.sum().backward()  # summed over θ: a member's step is the same trained in any group
                    opt.step()
                    self.log("distill", step=step, distill_loss=self._per_theta(loss.detach().double().numpy(), rows))
                    bar.update(1)
                    if step % 50 == 0:
                        bar.set_postfix(ce=f"{loss.mean().item():.3f}")
            drqn.eval().requires_grad_(False)

        fit(0, cfg.distill_steps, "drqn distill")
        if cfg.distill_extra_rounds:  # its per-θ check: more DAgger rounds while a θ's greedy return falls short
            best = {"ratio": self._greedy_ratio(), "drqn": _state(self.drqn)}
            first = -(-cfg.distill_steps // per_round) * per_round  # where the next round would begin
            for k in range(cfg.distill_extra_rounds):
                if (best["ratio"] >= cfg.min_return_ratio).all():
                    break
                fit(first + k * per_round, first + (k + 1) * per_round, "drqn distill extra",
                    best["ratio"] < cfg.min_return_ratio if cfg.distill_extra_targeted else None)
                best = _keep_best(best, self._greedy_ratio(), {"drqn": _state(self.drqn)}, cfg.min_return_ratio,
                                  is_shared(self.drqn))
            self.drqn.load_state_dict(best["drqn"])
        with self.lock:  # a checkpoint beside sees both or neither
            self.done["distill"], self.undistilled = cfg.distill_steps, None
        self.distilled = np.isfinite(q_emp).reshape(n, -1).mean(1)
        self.teacher_replay = None  # read once: the copy of the main iterations' replay is no longer needed

    def _iterate(self, origin: int, length: int) -> None:
        """Iterations ``origin`` .. ``origin + length - 1`` (resuming after the ones done), with the
        exploration schedules (ε, β, restart share) running from their start over these ``length``."""
        cfg = self.config.drqn
        planner = PlannerAgent(self.scenario, self.eta)
        label = "drqn" if origin == 0 else "drqn extra"
        with self._bar(length, max(0, self.done["drqn"] - origin), label, "it") as bar:
            for it in range(max(origin, self.done["drqn"]), origin + length):
                rows = self.rows(self.drqn, cfg.theta_batch, (1,), it)  # None: every θ
                with serving((self.drqn, self.target), rows):
                    ret, losses, eps = self._iteration(it, at=it - origin, length=length, rows=rows, planner=planner)
                self.log("drqn", step=it, episode_return=self._per_theta(ret, rows),
                         td_loss=self._per_theta(losses, rows), epsilon=eps)
                self.done["drqn"] = it + 1
                bar.update(1)
                bar.set_postfix(ret=f"{ret.mean():.1f}", td=f"{losses.mean():.3f}", eps=f"{eps:.2f}")
                self.checkpoint()

    def _iteration(self, it: int, at: int, length: int, rows: np.ndarray | None, planner) -> tuple:
        """One iteration (at position ``at`` of its schedules of ``length``) on the θ ``rows`` (None: all):
        collect episodes by ``collect_policy`` with a share ε of uniform actions (some restarted), count and
        archive them, add demonstrations if configured, take the gradient steps. Returns (mean return
        [rows], TD loss [rows], ε)."""
        cfg = self.config.drqn
        draws = self.draws(1, it, rows=rows)
        eps = cfg.epsilon(at, length)
        mode = "epsilon-boltzmann" if cfg.collect_policy == "boltzmann" else "epsilon"  # else: the argmax
        agent = self.drqn_agent(rows, mode=mode, epsilon=eps, eta=self.eta)
        restart = self._restarts(at, length, draws, rows)
        episodes = self.episodes(agent, cfg.collect_episodes, E.COLLECT + it * cfg.collect_episodes, restart, rows)
        self.replay.add(episodes, rows)
        self.counts.add(episodes.pos, episodes.rescued, episodes.length,
                        None if restart is None else restart[1] + 1, rows)  # the replayed prefix is counted once
        if "restarts" in self.exploration:
            self.archive.add(episodes, self.max_cut, rows)
        cross = self._cross_restarts(agent, it, rows) if cfg.cross_restarts and len(self.members) > 1 else None
        if cross is not None:
            self.replay.add(cross[0], rows)
            self.counts.add(cross[0].pos, cross[0].rescued, cross[0].length, cross[1] + 1, rows)
        if cfg.demo_episodes:
            self.replay.add(self.episodes(planner, cfg.demo_episodes, E.DEMO + it * cfg.demo_episodes, rows=rows), rows)
        beta = anneal(cfg.bonus_scale, at, length, cfg.bonus_anneal_frac) if "count" in self.exploration else 0
        bonus = partial(self.counts.bonus, scale=beta, episodic=cfg.bonus_episodic, rows=rows) if beta > 0 else None
        losses = np.mean([self.learner.step(self.replay, draws, bonus, rows) for _ in range(cfg.grad_steps)], axis=0)
        return episodes.returns().mean(1), losses, eps

    def _cross_restarts(self, agent, it: int, rows: np.ndarray | None) -> tuple[Episodes, np.ndarray] | None:
        """``cross_restarts`` episodes per θ of ``rows`` begun from a stored episode of another θ_src, replayed
        up to where the two layouts could first tell them apart (:func:`.explore.relabel`; one step less
        where θ's exit came first) and explored on from there by ``agent`` in θ's own maze: θ then learns
        what its layout makes of the other configurations' behaviour, the histories on which inference
        reads π_θ. Returns (the episodes [R, k, ...], their cuts [R, k]); None where no other θ has stored an
        episode yet."""
        k, n = self.config.drqn.cross_restarts, len(self.members)
        r = np.arange(n) if rows is None else np.asarray(rows)
        stored = np.flatnonzero(self.replay.size > 0)
        if len(stored) < 2:
            return None
        draws = self.draws(9, it, rows=rows)
        src = stored[draws.integers(len(stored), k)]  # [R, k], positions among the members
        src = np.where(src == r[:, None], stored[(np.searchsorted(stored, src) + 1) % len(stored)], src)
        ep = self.replay.take((draws.random(k) * self.replay.size[src]).astype(np.int64), rows=src)
        flat = lambda x: x.reshape(len(r) * k, 1, *x.shape[2:])  # noqa: E731  one source episode per row of relabel
        prefix, _ = relabel(self.explored.world, self.scenario.reward_exit,
                            Episodes(*(flat(getattr(ep, f.name)) for f in dataclasses.fields(Episodes))),
                            self.members[src].reshape(-1), np.repeat(self.members[r], k)[:, None, None])
        cut = np.minimum(prefix.length - prefix.terminated, self.max_cut).clip(min=0).reshape(len(r), k)
        shaped = Episodes(*(getattr(prefix, f.name).reshape(len(r), k, *getattr(prefix, f.name).shape[1:])
                            for f in dataclasses.fields(Episodes)))
        return self.episodes(agent, k, E.CROSS + it * k, (shaped, cut), rows), cut

    def _per_theta(self, values: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """Per-θ values of a step [Θ] from those of its ``rows`` (NaN for the θ it did not train)."""
        if rows is None:
            return values
        out = np.full(len(self.members), np.nan)
        out[rows] = values
        return out

    def _fill_shortfall(self) -> None:
        """The per-θ check: θ whose greedy DRQN earns less than ``min_return_ratio`` of the planner's
        return get more training, in up to ``extra_rounds`` rounds of ``extra_frac · iterations``
        iterations (the exploration schedules start over in each); every θ keeps the best of its
        versions by that ratio, and a θ that has met it keeps the version that did (so a θ's result does
        not depend on which other θ train beside it). The planner serves only as the yardstick."""
        cfg = self.config.drqn
        n_extra = cfg.extra_round_iterations
        ratio = self._greedy_ratio()
        best = self.best if self.best is not None else {"ratio": ratio, **self._snapshot()}
        for r in range(cfg.extra_rounds):
            if (best["ratio"] >= cfg.min_return_ratio).all():
                break
            if cfg.distill_steps and not is_shared(self.drqn) and "replay" not in best:
                # per-θ members: the distillation's teacher reads the replay of the main iterations, which a
                # group whose θ all pass (and so skips these rounds) has too: the bank of any grouping
                best["replay"] = {k: v.clone() for k, v in self.replay.state_dict().items()}
            self.best = best  # checkpointed with the round, so a resumed round compares against it
            self._iterate(cfg.iterations + r * n_extra, n_extra)
            best = _keep_best(best, self._greedy_ratio(), self._snapshot(), cfg.min_return_ratio, is_shared(self.drqn))
        self.drqn.load_state_dict(best["drqn"])
        self.target.load_state_dict(best["target"])
        self.teacher_replay = best.get("replay")
        self.best = None
        self.checked = True

    def _snapshot(self) -> dict:
        return {"drqn": _state(self.drqn), "target": _state(self.target)}

    def _greedy_ratio(self) -> torch.Tensor:
        """Greedy DRQN / planner return per θ [Θ] on the check's own episodes."""
        m = evaluate(self.scenario, self.drqn, self.eta, self.config.schedule.eval_episodes, self.config.seed,
                     first=E.CHECK, members=self.members, per_theta_only=True)
        return torch.from_numpy(m["greedy_return_ratio"])

    def _restarts(self, at: int, length: int, draws: MemberDraws, rows: np.ndarray | None = None):
        """Restart points of this iteration's episodes (``restarts``): with the annealed share, an episode
        begins with an archived episode's first k steps, the state drawn by N^(-restart_power) (the
        frontier of the visit counts); else None."""
        cfg = self.config.drqn
        share = anneal(cfg.restart_share, at, length, cfg.restart_anneal_frac) if "restarts" in self.exploration else 0
        if share <= 0:
            return None
        kept, cut = self.archive.draw(self.counts, cfg.collect_episodes, draws, rows)
        z, actions, rewards, pos, rescued = (x.numpy().astype(np.float32 if x.is_floating_point() else np.int64)
                                             for x in kept)
        cut = np.where(draws.random(cfg.collect_episodes) < share, cut.numpy(), 0)
        return Episodes(z=z, actions=actions, rewards=rewards, length=cut, terminated=np.zeros(cut.shape, bool),
                        pos=pos, rescued=rescued), cut

    def fit(self, phase: str, data: EpisodeStore, key: int, position: int = 0) -> None:
        """Phases 2 and 3: fit the predictor ``phase`` on ``data`` (draw key ``key``). Each step holds the
        run's lock, which a checkpoint takes too, so a fit may run on a thread beside the others; only the
        main thread (``position`` 0) writes checkpoints. With two torch threads the main thread's fit of
        per-θ members steps its two θ halves at once, one on a thread beside (:class:`_Split`): members
        are independent and the draws per θ, so the members are those of one stream, bit for bit."""
        fit = self.fits[phase]
        split = self._split(fit) if position == 0 and self.done[phase] < fit.steps else None
        if position == 0:
            self.split = split  # joined into the whole fit by every checkpoint
        try:
            with flush_denormal(), self._bar(fit.steps, self.done[phase], phase, "step", position) as bar:
                for step in range(self.done[phase], fit.steps):
                    if self.stop.is_set():
                        return
                    rows = self.rows(fit.model, self.config.predictor.theta_batch, (key,), step)
                    with self.lock:
                        if split is not None:
                            losses = split.step(self.pool, data, step, lambda part: self.draws(key, step, rows=part))
                        else:
                            with serving((fit.model,), rows):
                                losses = fit.step(data, step, self.draws(key, step, rows=rows), rows)
                        self.log(phase, step=step, **{k: self._per_theta(v, rows) for k, v in losses.items()})
                        self.done[phase] = step + 1
                    bar.update(1)
                    bar.set_postfix(ce=f"{losses['predictor_ce'].mean():.3f}",
                                    mse=f"{losses['predictor_mse'].mean():.3f}",
                                    end=f"{losses['predictor_end_bce'].mean():.3f}")
                    if position == 0:
                        self.checkpoint()
            if split is not None:
                with self.lock:
                    split.join()
        finally:
            if position == 0:
                self.split = None
        fit.model.eval().requires_grad_(False)

    def _split(self, fit: PredictorFit) -> _Split | None:
        """The fit in two θ halves when a thread beside is free for one and its members would come out
        bit for bit (see :func:`.groups.check_groupable`); else None."""
        from .groups import LSTM_ALIGN, theta_groups

        if self.pool is None or is_shared(fit.model) or fit.model.lstm.hidden % LSTM_ALIGN or len(self.members) < 4:
            return None
        return _Split(fit, [np.asarray(g) for g in theta_groups(len(self.members), 2)])


class _Split:
    """A fit of per-θ members in θ parts (positions ``parts``, consecutive), each a fit of its own
    members (:func:`~inference.models.take_members`) with its share of the optimiser's state, stepped on
    its own thread; :meth:`join` writes the parts' weights and optimiser state back into the whole fit."""

    def __init__(self, fit: PredictorFit, parts: list[np.ndarray]):
        self.fit, self.parts, self.fits = fit, parts, []
        for part in parts:
            index = torch.as_tensor(part)
            sub = PredictorFit(take_members(fit.model, index).requires_grad_(True), fit.config, fit.steps, fit.cells_rc)
            for whole, p in zip(fit.model.parameters(), sub.model.parameters(), strict=True):
                if whole in fit.opt.state:  # a resumed fit: the part's share of Adam's moments
                    sub.opt.state[p] = {k: v.clone() if k == "step" else v[index].clone()
                                        for k, v in fit.opt.state[whole].items()}
            self.fits.append(sub)

    def step(self, pool: ThreadPoolExecutor, data: EpisodeStore, step: int, draws) -> dict[str, np.ndarray]:
        """One step of every part (the first on this thread); the losses per θ by name."""
        def run(j: int) -> dict[str, np.ndarray]:
            with flush_denormal():  # the flag is per thread
                return self.fits[j].step(data, step, draws(self.parts[j]), self.parts[j])

        beside = [pool.submit(run, j) for j in range(1, len(self.parts))]
        try:
            first = run(0)
        finally:  # an error or an interruption here: the parts beside end their step before anything goes on
            wait(beside)
        losses = [first] + [f.result() for f in beside]
        return {k: np.concatenate([part[k] for part in losses]) for k in losses[0]}

    def join(self) -> None:
        for whole, part in zip(self.fit.opt.param_groups, self.fits[0].opt.param_groups, strict=True):
            whole["lr"] = part["lr"]  # the schedule's rate of the last step, as the whole fit would hold it
        with torch.no_grad():
            for part, sub in zip(self.parts, self.fits, strict=True):
                index = torch.as_tensor(part)
                for whole, p in zip(self.fit.model.parameters(), sub.model.parameters(), strict=True):
                    whole[index] = p
                    if p in sub.opt.state:
                        state = self.fit.opt.state[whole]
                        for k, v in sub.opt.state[p].items():
                            if k == "step":
                                state[k] = v.clone()
                            else:
                                state.setdefault(k, torch.zeros_like(whole))[index] = v


def explored_scenario(scenario: Scenario, trusted_readings: bool) -> Scenario:
    """The world the DRQN explores, whose replay the distillation's Q_emp is solved on: ``scenario``, or with
    ``drqn.trusted_readings`` the same maze with every reading correct."""
    return dataclasses.replace(scenario, p_correct=1.0) if trusted_readings else scenario


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A copy of ``module``'s weights, unchanged by its later training."""
    return {n: v.detach().clone() for n, v in module.state_dict().items()}


def _keep_best(best: dict, ratio: torch.Tensor, now: dict, bar: float, shared: bool) -> dict:
    """The per-θ checks' choice between the ``best`` version so far ({"ratio": greedy / planner [Θ], and the
    state dicts of ``now``'s keys, other keys kept}) and the version ``now`` of greedy ratio ``ratio``: a shared
    network's better over all θ (:func:`_shared_score`); per-θ members' better θ by θ, where a θ that has met
    ``bar`` keeps the version that did (so a θ's result does not depend on which θ train beside it)."""
    if shared:
        return {"ratio": ratio, **now} if _shared_score(ratio, bar) > _shared_score(best["ratio"], bar) else best
    better = (best["ratio"] < bar) & (ratio > best["ratio"])
    return best | {"ratio": torch.where(better, ratio, best["ratio"]),
                   **{k: {n: torch.where(better.view(-1, *[1] * (v.dim() - 1)), now[k][n], v)
                          for n, v in best[k].items()} for k in now}}


def _shared_score(ratio: torch.Tensor, bar: float) -> tuple[int, float]:
    """How good a shared DRQN's version is over all θ: the number of θ at or above ``bar`` of the
    planner's return, then the mean ratio (capped at 1)."""
    return int((ratio >= bar).sum()), float(ratio.clamp(max=1.0).mean())


def return_ratio(greedy: np.ndarray, planner: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    """Greedy / planner return, 1 - (planner - greedy) / |planner|: g / p where the planner's return p is
    above ``floor``, and elsewhere (a costly task, an exit walled off) still below 1 by the share of
    max(|p|, ``floor``) the greedy policy loses (g / p alone would call a greedy return of -7 against -2 a
    ratio of 3.5). :func:`evaluate`'s floor is 1 % of the scenario's largest reward, so a planner that earns
    about nothing does not turn a greedy return a hair above it into a ratio of a million."""
    scale = np.maximum(np.abs(planner), floor)
    lost = 1.0 - (planner - greedy) / scale
    return np.where(planner > floor, greedy / np.where(planner > floor, planner, 1.0), lost)


def return_floor(scenario: Scenario) -> float:
    """The smallest planner return :func:`return_ratio` divides by: 1 % of the scenario's largest reward."""
    return max(0.01 * max(abs(scenario.reward_injury), abs(scenario.reward_exit), abs(scenario.reward_step)), 1e-9)


def evaluate(scenario: Scenario, drqn: DRQN, eta: float, n_per_theta: int, seed: int, first: int = E.EVAL,
             members: Sequence[int] | None = None, per_theta_only: bool = False) -> dict:
    """Mean return per θ of the greedy DRQN (members ``members``, default all θ) and of the planner
    (Boltzmann η) over the same ``n_per_theta`` episodes (seeds, from index ``first``) each; their
    ratio; as arrays [Θ] (``per_theta_only``) or summarised (:func:`summarise`). The planner serves
    only as the yardstick."""
    members = check_members(scenario, members)
    greedy = run_episodes(scenario, DrqnAgent(scenario, model=drqn, mode="greedy", members=members), n_per_theta,
                          first, seed, members=members)
    planner = run_episodes(scenario, PlannerAgent(scenario, eta), n_per_theta, first, seed, members=members)
    g, p = greedy.returns().mean(1, dtype=np.float64), planner.returns().mean(1, dtype=np.float64)
    ratio = return_ratio(g, p, return_floor(scenario)).round(4)
    per_theta = {"greedy_return": g, "planner_return": p, "greedy_return_ratio": ratio,
                 "greedy_terminated": greedy.terminated.mean(1), "planner_terminated": planner.terminated.mean(1)}
    return per_theta if per_theta_only else summarise(per_theta, members)


def summarise(per_theta: dict[str, np.ndarray], members: np.ndarray, min_return_ratio: float | None = None) -> dict:
    """A bank's metrics from per-θ figures (of :func:`evaluate` and the predictors' losses), θ in
    ``members`` order: the per-θ lists, their summaries, and the θ still short of ``min_return_ratio``."""
    ratio = np.asarray(per_theta["greedy_return_ratio"])
    out = {"greedy_return": np.round(per_theta["greedy_return"], 3).tolist(),
           "planner_return": np.round(per_theta["planner_return"], 3).tolist(),
           "greedy_return_ratio": ratio.tolist(), "greedy_return_ratio_min": float(ratio.min()),
           "greedy_return_ratio_mean": float(ratio.mean()),
           "greedy_terminated": float(np.mean(per_theta["greedy_terminated"])),
           "greedy_terminated_per_theta": np.round(per_theta["greedy_terminated"], 4).tolist()}
    if "planner_terminated" in per_theta:  # parts written before it lack it
        out["planner_terminated_per_theta"] = np.round(per_theta["planner_terminated"], 4).tolist()
    if min_return_ratio is not None:
        out["short_thetas"] = [int(members[i]) for i in np.flatnonzero(ratio < min_return_ratio)]
    if "distill_tried_share" in per_theta:  # phase 1b ran: how much of the true states its teacher had tried
        out["distill_tried_share"] = float(np.mean(per_theta["distill_tried_share"]))
    for name, v in per_theta.items():
        if name.startswith(("predictor_", "blind_")):
            out[name] = float(np.mean(v))
    return out


def save_part(folder: Path, scenario: Scenario, members: np.ndarray, models: tuple, *, train_config: dict,
              per_theta: dict[str, np.ndarray], train_time_s: float) -> Path:
    """A part of a bank: the members ``members`` of the three ensembles (``weights.safetensors``, as in
    a bank) and ``part.json`` (scenario, members, resolved config, per-θ metrics, time), written by the
    one writer of model files; :func:`inference.training.groups.merge_parts` joins parts into a bank."""
    tensors = {f"{prefix}{k}": v for prefix, module in ensembles(*models) for k, v in module.state_dict().items()}
    meta = {"format": 1, "scenario_name": scenario.name, "scenario_sha256": scenario.sha256,
            "members": [int(t) for t in members], "train_config": train_config, "train_time_s": float(train_time_s),
            "per_theta": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in per_theta.items()}}
    return write_model_files(folder, WEIGHTS_FILE, PART_FILE, tensors, meta)


def check_members(scenario: Scenario, members: Sequence[int] | None) -> np.ndarray:
    """``members`` (default: every θ) as a sorted array of distinct θ indices of ``scenario``."""
    if members is None:
        return np.arange(scenario.n_theta)
    m = np.asarray(members, dtype=np.int64)
    if m.ndim != 1 or not len(m) or (np.diff(m) <= 0).any() or m[0] < 0 or m[-1] >= scenario.n_theta:
        raise ValueError(f"members must be increasing θ indices in 0..{scenario.n_theta - 1}, got {list(members)[:8]}")
    return m


def write_curves(path: Path, curves: dict[str, dict[str, list]], members: np.ndarray | None = None) -> None:
    """Training curves as parquet: one row per (phase, step, θ), a column per logged name (a scalar
    logged per step, such as ε, repeats over θ; null for a θ the step did not train, with a shared
    network's θ shares); ``members``: the θ of the per-θ columns (default 0..)."""
    import polars as pl

    frames = []
    for phase, cols in curves.items():
        if not cols or not cols.get("step"):
            continue
        arrays = {k: np.stack(v) for k, v in cols.items()}
        n_theta = max(a.shape[1] for a in arrays.values() if a.ndim == 2)
        n = len(arrays["step"])
        thetas = np.arange(n_theta) if members is None else np.asarray(members, dtype=np.int64)
        data = {"phase": phase, "step": np.repeat(arrays.pop("step").astype(np.int64), n_theta),
                "theta": np.tile(thetas, n)}
        for k, a in arrays.items():
            data[k] = (a if a.ndim == 2 else np.repeat(a[:, None], n_theta, axis=1)).reshape(-1)
        frames.append(pl.DataFrame(data).with_columns(pl.col(pl.Float64).fill_nan(None)))  # θ not trained: null
    if frames:
        pl.concat(frames, how="diagonal_relaxed").write_parquet(path)
