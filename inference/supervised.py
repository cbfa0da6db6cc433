"""Baseline ``supervised`` (Supervised Policy Inference): a recurrent classifier from an observation
prefix Z_0:k to θ, trained with cross-entropy on labelled simulated trajectories; its softmax is P_k(θ).

It models neither the person's perception nor the observation noise: it learns p(θ | Z_0:k) from
examples. To plug into the engine, each step's log-likelihood increment is the change of the
classifier's log-posterior, so the engine's normalised posterior is the classifier's softmax (under the
uniform prior it was trained with; another prior reweights it by Bayes' rule). Its next-action
prediction is uniform: it has no behaviour model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from recorder import Scenario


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
                     config: SupervisedConfig, seed: int = 0, progress=None) -> tuple[Classifier, list[float]]:
    """Fit the classifier on trajectories ``z`` [E, T+1] (free-cell indices, -1 padding) of ``length``
    [E] actions, labelled ``thetas`` [E]. Cross-entropy at every prefix. Returns (model, epoch losses)."""
    torch.manual_seed(seed)
    gen = np.random.default_rng(seed)
    model = Classifier(scenario.world.n_free, scenario.n_theta, config.hidden, config.embed)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    zt = torch.as_tensor(np.where(z >= 0, z, 0), dtype=torch.long)
    steps = torch.arange(z.shape[1])[None, :]
    mask = (steps <= torch.as_tensor(length)[:, None]).float()  # [E, T+1] observations 0..T
    labels = torch.as_tensor(thetas, dtype=torch.long)
    losses = []
    for _ in range(config.epochs):
        order = gen.permutation(len(z))
        total = 0.0
        for lo in range(0, len(order), config.batch_size):
            idx = torch.as_tensor(order[lo: lo + config.batch_size])
            t_max = int(length[idx.numpy()].max()) + 1
            logits, _ = model(zt[idx, :t_max])
            ce = nn.functional.cross_entropy(logits.reshape(-1, scenario.n_theta),
                                             labels[idx, None].expand(-1, t_max).reshape(-1), reduction="none")
            m = mask[idx, :t_max].reshape(-1)
            loss = (ce * m).sum() / m.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(order))
        if progress is not None:
            progress(1)
    model.eval()
    return model, losses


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
