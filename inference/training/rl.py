"""Reinforcement learning of the behaviour model (II): the DRQN ensemble's TD loss on replayed whole
episodes, with Peng's Q(λ) Double-DQN targets from a Polyak-averaged target network (one target
algorithm; λ = 0 gives one-step targets), for every θ at once."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from ..models import DRQN
from .config import DRQNConfig
from .draws import MemberDraws
from .episodes import EpisodeStore


def td_loss(drqn: DRQN, target: DRQN, batch, gamma: float, lam: float, at: torch.Tensor | None = None) -> torch.Tensor:
    """Per-θ Huber loss [Θ] of Peng's Q(λ) returns on replayed whole episodes (rewards reach the start
    of an episode in one update); the bootstrap value is the target network's at the online argmax
    (Double DQN), zero past a terminal state. ``at``: the cells both networks' skips read (see
    ``DRQNConfig.skip_position``; default the readings)."""
    z, actions, rewards, length, terminated = batch
    t = actions.shape[-1]
    steps = length + 1  # z_0 .. z_length; later steps are padding (a shared network skips them)
    q, _ = drqn(z, steps=steps, at=at)  # [Θ, B, T+1, A]
    with torch.no_grad():
        q_target, _ = target(z, steps=steps, at=at)
        v = q_target.gather(-1, q.detach().argmax(-1, keepdim=True))[..., 0]  # [Θ, B, T+1]
        y = peng_targets(v, rewards, length, terminated, gamma, lam)
    q_sa = q[:, :, :t].gather(-1, actions[..., None])[..., 0]  # [Θ, B, T]
    valid = torch.arange(t) < length[..., None]
    huber = F.smooth_l1_loss(q_sa, y, reduction="none")
    return (huber * valid).sum((1, 2)) / valid.sum((1, 2)).clamp(min=1)


def peng_targets(v: torch.Tensor, rewards: torch.Tensor, length: torch.Tensor, terminated: torch.Tensor,
                 gamma: float, lam: float) -> torch.Tensor:
    """Peng's Q(λ) returns [Θ, B, T] of episodes of ``length`` actions (``rewards`` [Θ, B, T], bootstrap values
    ``v`` [Θ, B, T+1]; past ``length`` the entries are 0): the backward recursion
    g_i = r_i + γ ((1 - λ) v_i+1 + λ g_i+1), with g_L-1 = r_L-1 + γ v_L (0 if ``terminated``), unrolled into
    g_i = Σ_j≥i (γλ)^(j-i) u_j, one matmul with a [T, T] matrix instead of T steps of small ops (each u_j its
    step's reward and bootstrap share)."""
    t = rewards.shape[-1]
    idx = torch.arange(t)
    last = idx == (length[..., None] - 1)
    v_next = v[..., 1:]
    u = rewards + gamma * torch.where(last, torch.where(terminated[..., None], 0.0, v_next), (1 - lam) * v_next)
    u = torch.where(idx < length[..., None], u, 0.0)
    return u @ _discounts(t, gamma * lam)


@lru_cache(maxsize=8)
def _discounts(t: int, rate: float) -> torch.Tensor:
    """W [T, T] with W[j, i] = rate^(j - i) for j ≥ i, else 0 (0^0 = 1: λ = 0 gives one-step targets)."""
    d = torch.arange(t)[:, None] - torch.arange(t)[None]
    return torch.where(d >= 0, torch.tensor(rate, dtype=torch.float64) ** d.clamp(min=0), 0.0).float()


class QLearner:
    """One optimiser step of every θ's DRQN on a replayed batch, then a Polyak step of the target."""

    def __init__(self, drqn: DRQN, target: DRQN, config: DRQNConfig, gamma: float):
        self.drqn, self.target, self.config, self.gamma = drqn, target, config, gamma
        self.opt = torch.optim.Adam(drqn.parameters(), lr=config.lr)

    def step(self, replay: EpisodeStore, draws: MemberDraws, bonus=None, rows: np.ndarray | None = None) -> np.ndarray:
        """Returns the TD loss per θ [Θ] (of θ ``rows`` of the replay, default all: the networks then serve
        those θ). ``bonus(pos, rescued) -> [Θ, B, T]``: an exploration reward for arriving in each true
        state of the episodes (``pos``/``rescued`` [Θ, B, T+1]), added to the rewards."""
        n = self.config.replay_batch
        n_success = round(self.config.success_share * n)
        at = None
        if bonus is None and not self.config.skip_position:
            batch = replay.sample(n, draws, n_success=n_success, rows=rows)
        else:
            z, actions, rewards, length, terminated, pos, rescued = replay.sample(n, draws, True, n_success, rows)
            if bonus is not None:
                valid = torch.arange(rewards.shape[-1]) < length[..., None]
                rewards = rewards + torch.where(valid, bonus(pos, rescued), 0.0)
            batch = (z, actions, rewards, length, terminated)
            at = pos if self.config.skip_position else None
        per_theta = td_loss(self.drqn, self.target, batch, self.gamma, self.config.lam, at)
        self.opt.zero_grad(set_to_none=True)
        per_theta.sum().backward()
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()), list(self.drqn.parameters()), self.config.tau)
        return per_theta.detach().numpy()
