"""Baseline ``supervised`` (Supervised Policy Inference): a recurrent classifier from an observation
prefix Z_0:k to θ, trained with cross-entropy on labelled simulated trajectories; its softmax is P_k(θ).

It models neither the person's perception nor the observation noise: it learns p(θ | Z_0:k) from
examples. To plug into the engine, each step's log-likelihood increment is the change of the
classifier's log-posterior, so the engine's normalised posterior is the classifier's softmax (under the
uniform prior it was trained with; another prior reweights it by Bayes' rule). Its next-action
prediction is uniform: it has no behaviour model.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from recorder import Scenario
from recorder.storage import location

from .bank import META_FILE as BANK_META_FILE
from .bank import BankError, check_tensors, load_bank, read_model_files, shipped_bank, write_model_files
from .methods import register_method
from .models import flush_denormal, torch_threads

WEIGHTS_FILE = "supervised.safetensors"
META_FILE = "supervised.json"


class Classifier(nn.Module):
    """Embedding of the observed cell → LSTM → logits over the Θ configurations, at every step."""

    def __init__(self, n_cells: int, n_theta: int, hidden: int = 64, embed: int = 32):
        super().__init__()
        self.embed = nn.Embedding(n_cells, embed)
        self.lstm = nn.LSTM(embed, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_theta)

    def forward(self, z: torch.Tensor, state=None):
        """z [B, T] free-cell indices → (logits [B, T, Θ], (h, c))."""
        out, state = self.lstm(self.embed(z), state)
        return self.head(out), state


@dataclass(frozen=True)
class SupervisedConfig:
    hidden: int = 64
    """LSTM width"""
    embed: int = 32
    """observation embedding width"""
    epochs: int = 20
    """passes over the training trajectories"""
    batch_size: int = 128
    """trajectories per gradient step"""
    lr: float = 3e-3
    """Adam learning rate"""


def train_classifier(scenario: Scenario, z: np.ndarray, length: np.ndarray, thetas: np.ndarray,
                     config: SupervisedConfig, seed: int = 0, progress=None,
                     stop=None) -> tuple[Classifier, list[float]]:
    """Fit the classifier on trajectories ``z`` [E, T+1] (free-cell indices, -1 padding) of ``length``
    [E] actions, labelled ``thetas`` [E]. Cross-entropy at every prefix. Returns (model, epoch losses);
    when ``stop`` (an event) is set, it ends after the step under way and the losses are the epochs that finished."""
    torch.manual_seed(seed)
    gen = np.random.default_rng(seed)
    model = Classifier(scenario.world.n_free, scenario.n_theta, config.hidden, config.embed)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    zt = torch.as_tensor(np.where(z >= 0, z, 0), dtype=torch.long)
    steps = torch.arange(z.shape[1])[None, :]
    mask = (steps <= torch.as_tensor(length)[:, None]).float()  # [E, T+1] observations 0..T
    labels = torch.as_tensor(thetas, dtype=torch.long)
    losses = []
    threads = torch.get_num_threads()
    # of two threads, one: its steps are too small to share (passive OpenMP threads sleep between them);
    # saturated LSTM gates make denormals, which slow matmuls
    with torch_threads(1 if threads <= 2 else threads), flush_denormal():
        for _ in range(config.epochs):
            loss = _epoch(model, opt, gen, zt, mask, labels, length, config, scenario.n_theta, stop)
            if stop is not None and stop.is_set():
                break
            losses.append(loss)
            if progress is not None:
                progress(1)
    model.eval()
    return model, losses


def _epoch(model: Classifier, opt, gen: np.random.Generator, zt: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor,
           length: np.ndarray, config: SupervisedConfig, n_theta: int, stop=None) -> float:
    """One pass over the trajectories in a random order; the mean loss per trajectory."""
    order = gen.permutation(len(zt))
    total = 0.0
    for lo in range(0, len(order), config.batch_size):
        if stop is not None and stop.is_set():
            break
        idx = torch.as_tensor(order[lo: lo + config.batch_size])
        t_max = int(length[idx.numpy()].max()) + 1
        logits, _ = model(zt[idx, :t_max])
        ce = nn.functional.cross_entropy(logits.reshape(-1, n_theta), labels[idx, None].expand(-1, t_max).reshape(-1),
                                         reduction="none")
        m = mask[idx, :t_max].reshape(-1)
        loss = (ce * m).sum() / m.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        total += float(loss.detach()) * len(idx)
    return total / len(order)


@dataclass(frozen=True)
class SupervisedState:
    hidden: tuple[torch.Tensor, torch.Tensor]  # [1, R, H] each
    log_post: np.ndarray  # [R, Θ] the classifier's last log-posterior


class SupervisedMethod:
    """The classifier as a posterior method."""

    name = "supervised"

    def __init__(self, scenario: Scenario, model: Classifier):
        self.scenario, self.model = scenario, model

    @torch.no_grad()
    def _advance(self, z: np.ndarray, hidden=None):
        logits, hidden = self.model(torch.as_tensor(z, dtype=torch.long)[:, None], hidden)
        return torch.log_softmax(logits[:, 0].double(), dim=-1).numpy(), hidden

    def start(self, z0: np.ndarray):
        log_post, hidden = self._advance(z0)
        return SupervisedState(hidden, log_post), log_post

    def step(self, state: SupervisedState, z_next: np.ndarray, action: np.ndarray | None):
        log_post, hidden = self._advance(z_next, state.hidden)
        return SupervisedState(hidden, log_post), log_post - state.log_post

    def action_probs(self, state: SupervisedState) -> np.ndarray:
        return np.full((len(state.log_post), self.scenario.n_theta, 4), 0.25)

    def end(self, state: SupervisedState, terminated: np.ndarray) -> np.ndarray:
        return np.zeros_like(state.log_post)

    def select(self, state: SupervisedState, rows) -> SupervisedState:
        h, c = state.hidden
        return SupervisedState((h[:, rows].contiguous(), c[:, rows].contiguous()), state.log_post[rows])


def save_supervised(folder: Path, scenario: Scenario, model: Classifier, config: SupervisedConfig, *,
                    source: dict, seed: int, metrics: dict) -> Path:
    """Write the classifier beside a bank: ``supervised.safetensors`` then ``supervised.json``."""
    meta = {"scenario_name": scenario.name, "scenario_sha256": scenario.sha256, "n_theta": scenario.n_theta,
            "n_cells": scenario.world.n_free, "config": asdict(config), "source": source, "seed": int(seed),
            "metrics": metrics}
    return write_model_files(folder, WEIGHTS_FILE, META_FILE, model.state_dict(), meta)


def load_supervised(folder: Path | str | None, scenario: Scenario, with_meta: bool = False):
    """Load the classifier of the bank in ``folder`` (a path or an fsspec URL; None: the shipped one),
    checking scenario and hash; with ``with_meta``: (model, its metadata)."""
    folder = shipped_bank(scenario.name) if folder is None else location(folder)
    meta, tensors, meta_path, weights = read_model_files(
        folder, WEIGHTS_FILE, META_FILE, scenario, ("config",),
        "this bank has no supervised baseline (train it with `percept train`)")
    try:
        config = SupervisedConfig(**meta["config"])
    except TypeError as e:
        raise BankError(f"{meta_path}: field 'config' is malformed ({e})") from None
    if any(isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1 << 16 for v in (config.hidden, config.embed)):
        raise BankError(f"{meta_path}: field 'config' needs integers 'hidden' and 'embed' in [1, 65536]")
    model = Classifier(scenario.world.n_free, scenario.n_theta, config.hidden, config.embed)
    check_tensors(tensors, weights, {"": model})
    model.load_state_dict(tensors, strict=True)
    model.eval()
    model.requires_grad_(False)
    return (model, meta) if with_meta else model


def supervised_epochs(train_config: dict, n_theta: int) -> int:
    """Epochs that present as many trajectories as the predictor's gradient steps did."""
    per_theta, presented = predictor_budget(train_config, n_theta)
    return max(1, round(presented / (per_theta * n_theta)))


def predictor_budget(train_config: dict, n_theta: int) -> tuple[int, int]:
    """(trajectories per θ in a bank's predictor dataset, trajectories its gradient steps presented in all),
    from the bank's saved ``train_config`` (nested by group; banks written before the grouping have flat
    ``predictor_*`` names, and per-θ predictors). Shared predictors train on ``theta_batch`` θ per step, so
    their dataset holds fewer trajectories per θ (:func:`~inference.training.config.data_episodes`) and
    each step presents ``shared_batch`` of each of those θ."""
    from .training.config import PredictorConfig, data_episodes

    if "predictor" not in train_config:
        episodes, steps = int(train_config["predictor_episodes"]), int(train_config["predictor_steps"])
        return episodes, steps * int(train_config["predictor_batch"]) * n_theta
    p = train_config["predictor"]
    episodes, steps = int(p["episodes"]), int(p["steps"])
    if p.get("model") != "shared":
        return episodes, steps * int(p["batch"]) * n_theta
    config = PredictorConfig(model="shared", theta_batch=int(p["theta_batch"]), min_episodes=int(p["min_episodes"]),
                             data_thetas=int(p.get("data_thetas", p["theta_batch"])))  # before the field: the step's θ
    per_step = min(n_theta, config.theta_batch or n_theta)
    return data_episodes(n_theta, config, episodes), steps * int(p["shared_batch"]) * per_step


def is_trained_for(folder: Path) -> bool:
    """Whether ``folder`` holds a classifier trained on the trajectories of its current bank."""
    try:
        meta = json.loads((Path(folder) / META_FILE).read_text())
        bank = json.loads((Path(folder) / BANK_META_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return meta.get("source", {}).get("bank_weights_sha256") == bank.get("weights_sha256")


def train_supervised_bank(folder: Path, scenario: Scenario, progress=None) -> Path:
    """Train the baseline beside the bank in ``folder`` with the learned models' simulated budget: the
    very trajectories the predictor was trained on (the bank's π_θ, agent ``drqn`` with the bank's η,
    the same episodes and the bank's seed), and as many trajectory presentations as the predictor's steps
    made: the classifier ``percept train`` fits inside the run, beside the predictor's fit, on those very
    data (:class:`BankClassifier`), bit for bit. (The bank's DRQN acts in the form it was trained in: served as
    the per-θ ensemble it equals, a shared DRQN rounds apart and changes an episode in thousands.)"""
    from .learned import DrqnAgent
    from .training.episodes import PREDICTOR, EpisodeStore

    bank = load_bank(folder, scenario, as_trained=True)
    meta = bank.meta
    seed, per_theta = int(meta["seed"]), predictor_budget(meta["train_config"], scenario.n_theta)[0]
    agent = DrqnAgent(scenario, bank.eta, model=bank.drqn)
    data = EpisodeStore(scenario.n_theta, per_theta, scenario.horizon).fill(scenario, agent, PREDICTOR, seed)
    fitted = BankClassifier.fit(scenario, data, meta["train_config"], seed, agent.eta, progress=progress)
    return fitted.save(folder, meta["weights_sha256"])


@dataclass
class BankClassifier:
    """A classifier fitted on a bank's predictor dataset, to be saved beside that bank."""

    scenario: Scenario
    model: Classifier
    config: SupervisedConfig
    losses: list[float]
    seed: int
    eta: float
    per_theta: int

    @classmethod
    def fit(cls, scenario: Scenario, data, train_config: dict, seed: int, eta: float, progress=None,
            stop=None) -> BankClassifier | None:
        """Fit on ``data`` (an :class:`~inference.training.episodes.EpisodeStore` of every θ, the bank's
        predictor dataset) with the bank's budget (``train_config``, as saved); None when ``stop`` (an
        event) is set before the last step."""
        per_theta = predictor_budget(train_config, scenario.n_theta)[0]
        config = SupervisedConfig(epochs=supervised_epochs(train_config, scenario.n_theta))
        thetas = np.repeat(np.arange(scenario.n_theta), per_theta)
        z = data.z.numpy().astype(np.int64).reshape(len(thetas), -1)
        length = data.length.numpy().reshape(-1)
        model, losses = train_classifier(scenario, z, length, thetas, config, seed=seed, progress=progress, stop=stop)
        if len(losses) < config.epochs:
            return None
        return cls(scenario, model, config, losses, seed, eta, per_theta)

    def save(self, folder: Path, bank_weights_sha256: str) -> Path:
        from .training.episodes import PREDICTOR

        source = {"agent": "drqn", "eta": self.eta, "episodes_per_theta": self.per_theta, "first_episode": PREDICTOR,
                  "bank_weights_sha256": bank_weights_sha256}
        return save_supervised(folder, self.scenario, self.model, self.config, source=source, seed=self.seed,
                               metrics={"final_loss": self.losses[-1], "losses": self.losses})


def make_supervised(scenario: Scenario, eta: float | None = None, bank: Path | str | None = None, **_) -> SupervisedMethod:
    """Factory of method ``supervised`` (η plays no part)."""
    folder = shipped_bank(scenario.name) if bank is None else location(bank)
    model, meta = load_supervised(folder, scenario, with_meta=True)
    method = SupervisedMethod(scenario, model)
    method.provenance = {"bank": str(folder), "bank_sha256": meta["weights_sha256"]}  # checked against the bytes loaded
    return method


register_method("supervised", make_supervised)
