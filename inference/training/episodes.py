"""Training data: whole episodes of every θ in member-major layout, made by the one simulator
(:func:`recorder.rollout.simulate`) from an :class:`~recorder.agents.Agent`, and a ring buffer of them.

Every episode is seeded by (seed, θ, episode index) alone, as in recording; each kind of training data
has its own range of episode indices (:data:`PRETRAIN` ...), so no two phases share an episode and a
resumed run makes the same episodes again.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from recorder import Scenario
from recorder.agents import Agent
from recorder.rollout import Prefix, simulate

from .draws import MemberDraws

# first episode index of each kind of training data
PRETRAIN, COLLECT, DEMO, PREDICTOR, BLIND, EVAL, CHECK, CROSS, DISTILL = (k << 40 for k in range(1, 10))
ALIGN = 64
"""elements per member of a sampled batch's per-step tensors are a multiple of this (see :meth:`EpisodeStore.sample`)"""
CHUNK_EPISODES = 64
"""episodes per θ simulated at once for the predictors' data (the rollout holds ~64 bytes a step)"""


@dataclass
class Episodes:
    """Whole episodes in member-major layout: ``z`` [Θ, B, T+1], ``actions``/``rewards`` [Θ, B, T],
    ``length`` [Θ, B] (actions taken), ``terminated`` [Θ, B]; the true state ``pos``/``rescued``
    [Θ, B, T+1] (training only, for exploration). Entries past ``length`` are padding (0)."""

    z: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    length: np.ndarray
    terminated: np.ndarray
    pos: np.ndarray
    rescued: np.ndarray

    def returns(self) -> np.ndarray:
        """Undiscounted return of every episode [Θ, B]."""
        t = np.arange(self.rewards.shape[-1])
        return np.where(t < self.length[..., None], self.rewards, 0.0).sum(-1)


def run_episodes(scenario: Scenario, agent: Agent, n_per_theta: int, first: int, seed: int,
                 restart: tuple[Episodes, np.ndarray] | None = None, members: np.ndarray | None = None) -> Episodes:
    """Episodes ``first`` .. ``first + n_per_theta - 1`` of every θ in ``members`` (default: all) by
    ``agent``, rolled out together. ``restart`` (episodes [Θ, n_per_theta, ...], cut [Θ, n_per_theta]):
    each episode begins with the first ``cut`` steps of its stored episode (:class:`recorder.rollout.Prefix`)."""
    members = np.arange(scenario.n_theta) if members is None else np.asarray(members)
    n_theta = len(members)
    thetas = np.repeat(members, n_per_theta)
    prefix = None
    if restart is not None:
        ep, cut = restart
        flat = lambda x: x.reshape(n_theta * n_per_theta, -1)  # noqa: E731
        reward = np.concatenate([np.zeros_like(flat(ep.rewards)[:, :1]), flat(ep.rewards)], axis=1)
        prefix = Prefix(z=flat(ep.z), actions=flat(ep.actions), pos=flat(ep.pos), rescued=flat(ep.rescued),
                        reward=reward, cut=cut.reshape(-1))
    r = simulate(scenario, agent, thetas, first + np.tile(np.arange(n_per_theta), n_theta), seed=seed, prefix=prefix)
    shape = (n_theta, n_per_theta)
    return Episodes(z=np.maximum(r.z, 0).reshape(*shape, -1), actions=np.maximum(r.actions, 0).reshape(*shape, -1),
                    rewards=r.reward[:, 1:].astype(np.float32).reshape(*shape, -1), length=r.length.reshape(shape),
                    terminated=r.terminated.reshape(shape), pos=np.maximum(r.pos, 0).reshape(*shape, -1),
                    rescued=np.maximum(r.rescued, 0).reshape(*shape, -1))


class EpisodeStore:
    """Ring buffer of whole episodes, per θ: the DRQN's replay (with ``states``: the true (pos,
    rescued) too, for exploration), and the predictors' datasets. Each θ's row fills on its own
    (``rows`` of :meth:`add` and :meth:`sample`: training on a subset of θ per step)."""

    def __init__(self, n_theta: int, capacity: int, horizon: int, states: bool = False):
        self.capacity = capacity
        self.size = np.zeros(n_theta, dtype=np.int64)  # stored episodes per θ
        self.ptr = np.zeros(n_theta, dtype=np.int64)  # next slot per θ
        self.z = torch.zeros((n_theta, capacity, horizon + 1), dtype=torch.int16)
        self.actions = torch.zeros((n_theta, capacity, horizon), dtype=torch.int8)
        self.rewards = torch.zeros((n_theta, capacity, horizon))
        self.length = torch.zeros((n_theta, capacity), dtype=torch.int64)
        self.terminated = torch.zeros((n_theta, capacity), dtype=torch.bool)
        self.states = states
        if states:
            self.pos = torch.zeros((n_theta, capacity, horizon + 1), dtype=torch.int16)
            self.rescued = torch.zeros((n_theta, capacity, horizon + 1), dtype=torch.int16)

    def _rows(self, rows: np.ndarray | None) -> np.ndarray:
        return np.arange(len(self.size)) if rows is None else np.asarray(rows, dtype=np.int64)

    def add(self, ep: Episodes, rows: np.ndarray | None = None) -> None:
        """Store ``ep`` [Θ, n, ...] (or [len(rows), n, ...] into θ ``rows``) over the oldest episodes;
        of more than ``capacity`` the last ones."""
        if ep.z.shape[1] > self.capacity:
            ep = Episodes(*(getattr(ep, f.name)[:, -self.capacity:] for f in dataclasses.fields(Episodes)))
        rows = self._rows(rows)
        n = ep.z.shape[1]
        r = torch.from_numpy(rows)[:, None]
        idx = torch.from_numpy((self.ptr[rows, None] + np.arange(n)) % self.capacity)  # [rows, n]
        self.z[r, idx] = torch.from_numpy(ep.z.astype(np.int16))
        self.actions[r, idx] = torch.from_numpy(ep.actions.astype(np.int8))
        self.rewards[r, idx] = torch.from_numpy(ep.rewards)
        self.length[r, idx] = torch.from_numpy(ep.length)
        self.terminated[r, idx] = torch.from_numpy(ep.terminated)
        if self.states:
            self.pos[r, idx] = torch.from_numpy(ep.pos.astype(np.int16))
            self.rescued[r, idx] = torch.from_numpy(ep.rescued.astype(np.int16))
        self.ptr[rows] = (self.ptr[rows] + n) % self.capacity
        self.size[rows] = np.minimum(self.size[rows] + n, self.capacity)

    def fill(self, scenario: Scenario, agent: Agent, first: int, seed: int,
             members: np.ndarray | None = None) -> EpisodeStore:
        """Fill the store with episodes ``first`` .. ``first + capacity - 1`` of every θ of ``members``
        (default: all), in chunks."""
        for lo in range(0, self.capacity, CHUNK_EPISODES):
            self.add(run_episodes(scenario, agent, min(CHUNK_EPISODES, self.capacity - lo), first + lo, seed,
                                  members=members))
        return self

    def sample(self, n: int, draws: MemberDraws, states: bool = False,
               n_success: int = 0, rows: np.ndarray | None = None) -> tuple[torch.Tensor, ...]:
        """n episodes per θ (of θ ``rows``, default all; ``draws`` are theirs): (z, actions, rewards,
        length, terminated), and with ``states`` their true (pos, rescued) [Θ, n, T'+1] after them,
        padded past the horizon to T'+1 steps with n (T'+1) a multiple of :data:`ALIGN`. The first
        ``n_success`` of each θ are drawn among its terminated episodes, where it has any (success replay).

        The fixed length makes a member's batch the same whichever members are sampled beside it, and
        the alignment puts each member's block at the same offset within CPU vector loops (torch
        computes a tensor's tail past its last full vector by other code, whose exp and tanh round
        differently): a member's losses and gradients are then bit-identical in any group of θ."""
        rows = self._rows(rows)
        size = self.size[rows]
        if (size < 1).any():
            raise ValueError("sampling θ with no stored episode")
        idx = draws.integers(size, n)
        if n_success > 0:
            top = int(size.max())
            done = self.terminated[torch.from_numpy(rows), :top].numpy() & (np.arange(top) < size[:, None])
            u = draws.random(top)
            pick = np.argsort(-(u + done), axis=1)[:, :n_success]  # random terminated ones first
            idx[:, :n_success] = np.where(np.take_along_axis(done, pick, 1), pick, idx[:, :n_success])
        idx = torch.from_numpy(idx)
        r = torch.from_numpy(rows)[:, None]
        t1 = self.z.shape[-1]
        pad = -t1 % (ALIGN // math.gcd(n, ALIGN))
        steps = lambda x: F.pad(x[r, idx].long(), (0, pad))  # noqa: E731
        out = (steps(self.z), steps(self.actions), F.pad(self.rewards[r, idx], (0, pad)), self.length[r, idx],
               self.terminated[r, idx])
        if states:
            out += (steps(self.pos), steps(self.rescued))
        return out

    def take(self, idx: np.ndarray, rows: np.ndarray | None = None) -> Episodes:
        """Stored episodes ``idx`` [Θ, n] (per θ; or of θ rows ``rows``, the shape of ``idx``), with their true
        states (a store with ``states``)."""
        rows = torch.arange(self.z.shape[0])[:, None] if rows is None else torch.from_numpy(np.asarray(rows))
        i = torch.from_numpy(idx)
        ints = lambda x: x[rows, i].long().numpy()  # noqa: E731
        return Episodes(z=ints(self.z), actions=ints(self.actions), rewards=self.rewards[rows, i].numpy(),
                        length=ints(self.length), terminated=self.terminated[rows, i].numpy(), pos=ints(self.pos),
                        rescued=ints(self.rescued))

    def _keys(self) -> tuple[str, ...]:
        return ("z", "actions", "rewards", "length", "terminated") + (("pos", "rescued") if self.states else ())

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in self._keys()}, "size": torch.from_numpy(self.size.copy()),
                "ptr": torch.from_numpy(self.ptr.copy())}

    def load_state_dict(self, d: dict) -> None:
        for k in self._keys():
            getattr(self, k).copy_(d[k])
        self.size = np.asarray(d["size"], dtype=np.int64).copy()
        self.ptr = np.asarray(d["ptr"], dtype=np.int64).copy()
