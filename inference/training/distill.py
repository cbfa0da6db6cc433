"""Distillation of the DRQN to the Q of its own replay's empirical MDP (``drqn.distill_steps``).

Q-learning from reward finds a controller, but its π_θ = softmax(η Q_θ) is a worse model of the person
than the person's own policy would be (docs/learned.md, "how near this DRQN can come to the person"): the
DRQN fits the planner's π by supervision far better than reward-driven Q-learning brings it there. The
simulator's true states are known in training, so the replay the DRQN explored also holds a tabular
model: transition frequencies and mean rewards per (θ, rescued set, true cell, action). Its value
iteration gives Q_emp[θ, m, p, a], the planner's Q* wherever the replay has tried enough (no planner is
read; pairs never tried are -inf). The DRQN is then fitted by cross-entropy to softmax(η Q_emp(θ, m_k,
z_k)) on episodes of an agent that acts by it at its readings z_k (:class:`TableAgent`), the histories
inference reads: a privileged teacher over the true state, a student over observations only.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from recorder import Scenario
from recorder.env import sample_categorical

from ..models import N_ACTIONS


def empirical_q(scenario: Scenario, replay, tol: float = 1e-6, max_iter: int = 2000) -> np.ndarray:
    """Q [R, M, F, A] of the empirical MDP of ``replay`` (an :class:`~.episodes.EpisodeStore` with states, or its
    ``state_dict``: the true states, actions and rewards of its R rows' stored episodes): transition frequencies
    and mean rewards per (row, rescued set, true cell, action), solved by value iteration with ``scenario``'s γ.
    Never-tried (state, action) pairs are -inf; an episode's last step ends it where it terminated. Each row
    iterates until its own values change by less than ``tol``, so a row's Q is the same in any set of rows."""
    get = (lambda k: replay[k]) if isinstance(replay, dict) else (lambda k: getattr(replay, k))  # noqa: E731
    w, a_n = scenario.world, N_ACTIONS
    m_n, f_n = w.n_masks, w.n_free
    actions = np.asarray(get("actions")).astype(np.int64)
    n, t = actions.shape[0], actions.shape[-1]
    length, size = np.asarray(get("length")), np.asarray(get("size"))
    k = np.arange(t)
    stored = np.arange(length.shape[1])[None, :, None] < size[:, None, None]
    valid = (k[None, None] < length[..., None]) & stored
    row = np.broadcast_to(np.arange(n)[:, None, None], valid.shape)
    pos, m = np.asarray(get("pos")).astype(np.int64), np.asarray(get("rescued")).astype(np.int64)
    last = (k[None, None] == length[..., None] - 1) & np.asarray(get("terminated"))[..., None]
    n_s = n * m_n * f_n
    s = (row * m_n + m[..., :t]) * f_n + pos[..., :t]
    s1 = np.where(last, n_s, (row * m_n + m[..., 1:]) * f_n + pos[..., 1:])  # n_s: past the end
    sa = (s * a_n + actions)[valid]
    s1, rewards = s1[valid], np.asarray(get("rewards"))[valid].astype(np.float64)
    count = np.bincount(sa, minlength=n_s * a_n).astype(np.float64)
    known = count > 0
    mean_r = np.where(known, np.bincount(sa, weights=rewards, minlength=n_s * a_n) / np.maximum(count, 1), 0.0)
    key, times = np.unique(sa * (n_s + 1) + s1, return_counts=True)
    key_sa, key_s1 = key // (n_s + 1), key % (n_s + 1)
    prob = times / count[key_sa]

    def backup(v: np.ndarray) -> np.ndarray:  # Q [n_s, A] of the values v [n_s + 1]; -inf where untried
        q = mean_r + scenario.gamma * np.bincount(key_sa, weights=prob * v[key_s1], minlength=n_s * a_n)
        return np.where(known, q, -np.inf).reshape(n_s, a_n)

    v = np.zeros(n_s + 1)
    active = np.ones(n, dtype=bool)  # rows still iterating: each stops on its own change, whatever the others do
    for _ in range(max_iter):
        best = backup(v).max(1)
        v_new = np.where(np.repeat(active, m_n * f_n), np.where(np.isfinite(best), best, 0.0), v[:-1])
        change = np.abs(v_new - v[:-1]).reshape(n, -1).max(1)
        v = np.append(v_new, 0.0)
        active &= change >= tol
        if not active.any():
            break
    q = backup(v)
    return q.reshape(n, m_n, f_n, a_n)


def teacher_pi(q: np.ndarray | torch.Tensor, eta: float):
    """softmax(η q) over the tried actions (the -inf ones get 0); uniform where none was tried."""
    q = torch.as_tensor(q)
    none = ~torch.isfinite(q).any(-1, keepdim=True)
    return F.softmax(eta * torch.where(none, 0.0, q), -1)


class TableAgent:
    """Acts by softmax(η ``q``[θ, rescued set, reading]) for a Q table ``q`` [R, M, F, A] of the θ ``members``
    (:func:`teacher_pi`: its untried actions never, uniformly where it tried none)."""

    name = "table"

    def __init__(self, q: np.ndarray, eta: float, members: np.ndarray):
        self.eta, self.members = float(eta), np.asarray(members, dtype=np.int64)
        self.pi = teacher_pi(torch.from_numpy(q), self.eta).double().numpy()

    def begin(self, thetas: np.ndarray):
        rows = np.searchsorted(self.members, np.asarray(thetas, dtype=np.int64))

        def act(z: np.ndarray, rescued: np.ndarray, u: np.ndarray) -> np.ndarray:
            return sample_categorical(self.pi[rows, rescued, z], u)

        return act


def policy_loss(q: torch.Tensor, teacher_q: torch.Tensor, length: torch.Tensor, eta: float) -> torch.Tensor:
    """Per-row cross-entropy [R] of π = softmax(η ``q``) [R, B, T+1, A] to the teacher's softmax(η
    ``teacher_q``) (same shape, -inf where untried) over the acted steps (before ``length`` [R, B]) at which the
    teacher tried some action."""
    known = torch.isfinite(teacher_q).any(-1)
    acted = ((torch.arange(q.shape[-2]) < length[..., None]) & known).float()
    per = -(teacher_pi(teacher_q, eta) * F.log_softmax(eta * q, -1)).sum(-1)
    return (per * acted).sum((1, 2)) / acted.sum((1, 2)).clamp(min=1)


class DistillPool:
    """The distillation's data, round by round: episodes per θ (readings z [R, B, T+1], lengths [R, B]) and the
    teacher's Q at each step, ``q_table`` [R, M, F, A] at (θ, rescued set, reading)."""

    def __init__(self, q_table: torch.Tensor):
        self.q_table, self.parts = q_table, {"z": [], "teacher": [], "length": []}

    def add(self, episodes, instead=None, rows: torch.Tensor | None = None) -> None:
        """Add ``episodes`` (an :class:`~.episodes.Episodes` of every θ); with ``instead`` (as many episodes
        per θ) and ``rows`` [R] (bool), the θ ``rows`` get ``episodes`` and the others ``instead``."""
        z, rescued, length = (torch.from_numpy(x).long() for x in (episodes.z, episodes.rescued, episodes.length))
        if instead is not None:
            z, rescued, length = (torch.where(rows.view(-1, *[1] * (x.dim() - 1)), x, torch.from_numpy(y).long())
                                  for x, y in zip((z, rescued, length), (instead.z, instead.rescued, instead.length)))
        theta = torch.arange(len(z))[:, None, None]
        self.parts["z"].append(z)
        self.parts["teacher"].append(self.q_table[theta, rescued, z])
        self.parts["length"].append(length)

    def joined(self) -> tuple[torch.Tensor, ...]:
        """(z, the teacher's Q, length) of every episode added, per θ."""
        return tuple(torch.cat(self.parts[k], 1) for k in ("z", "teacher", "length"))
