"""Reinforcement learning of the behaviour model (II): the DRQN ensemble's TD loss on replayed whole
episodes, with Peng's Q(λ) Double-DQN targets from a Polyak-averaged target network (one target
algorithm; λ = 0 gives one-step targets), for every θ at once."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from recorder import Scenario
from recorder.env import State, observe
from recorder.env import step as env_step

from ..models import DRQN, N_ACTIONS
from .config import DRQNConfig
from .draws import MemberDraws
from .episodes import EpisodeStore


@dataclass
class Branches:
    """Every action's one-step outcome from the true state at replayed steps ``steps`` of each episode
    (``drqn.branch_actions``): what the simulator, reset to that state, gives for each action a."""

    steps: torch.Tensor  # [Θ, B, K] the replayed steps k branched from (long)
    z: torch.Tensor  # [Θ, B, K, A] the reading z'_k,a after a (long)
    rewards: torch.Tensor  # [Θ, B, K, A] r_k,a (float; with the exploration bonus of arriving, when there is one)
    terminated: torch.Tensor  # [Θ, B, K, A] the episode ends with a (bool)
    at: torch.Tensor  # [Θ, B, K, A] the true cell after a (long), what the skip reads with ``skip_position``
    rescued: torch.Tensor  # [Θ, B, K, A] the rescued set after a (long bit mask)


def branch_steps(length: torch.Tensor, k: int, u: np.ndarray) -> torch.Tensor:
    """``k`` steps [Θ, B, k] drawn uniformly among each episode's ``length`` [Θ, B] acted steps, from
    uniforms ``u`` [Θ, B·k]."""
    u = torch.from_numpy(u).reshape(*length.shape, k)
    return (u * length[..., None].clamp(min=1)).long().clamp(max=length.clamp(min=1)[..., None] - 1)


def simulate_branches(scenario: Scenario, thetas: np.ndarray, steps: torch.Tensor, pos: torch.Tensor,
                      rescued: torch.Tensor, u: np.ndarray) -> Branches:
    """Every action from the true states ``pos``/``rescued`` [Θ, B, T+1] at ``steps`` [Θ, B, K] of
    configurations ``thetas`` [Θ]: one draw of the move and of the reading each, from uniforms ``u``
    [Θ, B·K·A·2] (the simulator's own step and observation, :mod:`recorder.env`, vectorised over all)."""
    shape = (*steps.shape, N_ACTIONS)
    at_step = lambda x: np.broadcast_to(x.gather(2, steps).numpy()[..., None], shape).ravel()  # noqa: E731
    state = State(theta=np.broadcast_to(np.asarray(thetas)[:, None, None, None], shape).ravel(),
                  pos=at_step(pos), rescued=at_step(rescued))
    action = np.broadcast_to(np.arange(N_ACTIONS), shape).ravel()
    u = u.reshape(-1, 2)
    nxt, reward, terminated = env_step(scenario, state, action, u[:, 0])
    z = observe(scenario.world, nxt, u[:, 1])
    view = lambda x, dtype: torch.from_numpy(np.ascontiguousarray(x).reshape(shape)).to(dtype)  # noqa: E731
    return Branches(steps=steps, z=view(z, torch.long), rewards=view(reward, torch.float32),
                    terminated=view(terminated, torch.bool), at=view(nxt.pos, torch.long),
                    rescued=view(nxt.rescued, torch.long))


def _at_steps(x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """x [Θ, B, T, D] at ``steps`` [Θ, B, K]: [Θ, B, K, D]."""
    return x.gather(2, steps[..., None].expand(*steps.shape, x.shape[-1]))


def branch_values(nets: tuple[DRQN, DRQN], states: tuple, branches: Branches, skip_position: bool) -> torch.Tensor:
    """The Double-DQN bootstrap value [Θ, B, K, A] of each branch: the target network's Q one step on from
    the history z_0..z_k with the branch's reading z'_k,a, at the online network's argmax there. ``nets``
    (online, target) go on from their LSTM's ``states`` after z_k (:meth:`~inference.models.DRQN.states`),
    one step for all A actions at once."""
    n, b, k, a = branches.z.shape
    z_next = branches.z.reshape(n, b * k * a, 1)
    at = branches.at.reshape(n, b * k * a, 1) if skip_position else None
    with torch.no_grad():
        q = []
        for net, state in zip(nets, states, strict=True):
            h, c = (_at_steps(x, branches.steps).unsqueeze(3).expand(n, b, k, a, x.shape[-1]).reshape(n, b * k * a, -1)
                    for x in state)
            q.append(net(z_next, state=(h, c), at=at)[0][:, :, 0])  # [Θ, B·K·A, A']
        v = q[1].gather(-1, q[0].argmax(-1, keepdim=True))[..., 0]
    return v.reshape(n, b, k, a)


def td_loss(drqn: DRQN, target: DRQN, batch, gamma: float, lam: float, at: torch.Tensor | None = None,
            branches: Branches | None = None, branch_weight: float = 1.0) -> torch.Tensor:
    """Per-θ Huber loss [Θ] of Peng's Q(λ) returns on replayed whole episodes (rewards reach the start
    of an episode in one update); the bootstrap value is the target network's at the online argmax
    (Double DQN), zero past a terminal state. ``at``: the cells both networks' skips read (see
    ``DRQNConfig.skip_position``; default the readings). ``branches``: every action's one-step outcome
    at some steps of each episode (:func:`simulate_branches`); the actions not taken there are fitted to
    their one-step Double-DQN targets r + γ v(h_k, z'), weighted ``branch_weight`` against the taken
    actions' loss, so the Q of an action the collecting policy seldom takes has a target of its own, not
    only what the network carries over from the actions it takes."""
    z, actions, rewards, length, terminated = batch
    t = actions.shape[-1]
    steps = length + 1  # z_0 .. z_length; later steps are padding (a shared network skips them)
    if branches is None:
        q, _ = drqn(z, steps=steps, at=at)  # [Θ, B, T+1, A]
    else:  # each network's every state serves both its Q here and its branches' (one recurrence each)
        online = drqn.states(z, steps)
        q = drqn.head(online[0], z if at is None else at)
    with torch.no_grad():
        if branches is None:
            q_target, _ = target(z, steps=steps, at=at)
        else:
            states = ((online[0].detach(), online[1]), target.states(z, steps))
            q_target = target.head(states[1][0], z if at is None else at)
        v = q_target.gather(-1, q.detach().argmax(-1, keepdim=True))[..., 0]  # [Θ, B, T+1]
        y = peng_targets(v, rewards, length, terminated, gamma, lam)
    q_sa = q[:, :, :t].gather(-1, actions[..., None])[..., 0]  # [Θ, B, T]
    valid = torch.arange(t) < length[..., None]
    huber = F.smooth_l1_loss(q_sa, y, reduction="none")
    loss = (huber * valid).sum((1, 2)) / valid.sum((1, 2)).clamp(min=1)
    if branches is None:
        return loss
    v_branch = branch_values((drqn, target), states, branches, at is not None)
    y_branch = branches.rewards + gamma * torch.where(branches.terminated, 0.0, v_branch)
    taken = actions.gather(2, branches.steps)  # [Θ, B, K]
    untaken = (length > 0)[..., None, None] & (torch.arange(N_ACTIONS) != taken[..., None])  # [Θ, B, K, A]
    huber = F.smooth_l1_loss(_at_steps(q, branches.steps), y_branch, reduction="none")
    return loss + branch_weight * (huber * untaken).sum((1, 2, 3)) / untaken.sum((1, 2, 3)).clamp(min=1)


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

    def __init__(self, drqn: DRQN, target: DRQN, config: DRQNConfig, gamma: float,
                 scenario: Scenario | None = None, members: np.ndarray | None = None):
        """``scenario`` (the maze the episodes were collected in) and ``members`` (the θ of the networks'
        rows) are needed with ``config.branch_actions``: the branches are simulated there."""
        self.drqn, self.target, self.config, self.gamma = drqn, target, config, gamma
        self.opt = torch.optim.Adam(drqn.parameters(), lr=config.lr)
        if config.branch_actions and (scenario is None or members is None):
            raise ValueError("drqn.branch_actions simulates every action: the learner needs the scenario and its θ")
        self.scenario, self.members = scenario, members

    def step(self, replay: EpisodeStore, draws: MemberDraws, bonus=None, rows: np.ndarray | None = None) -> np.ndarray:
        """Returns the TD loss per θ [Θ] (of θ ``rows`` of the replay, default all: the networks then serve
        those θ). ``bonus(pos, rescued) -> [Θ, B, T]``: an exploration reward for arriving in each true
        state of the episodes (``pos``/``rescued`` [Θ, B, T+1]), added to the rewards."""
        n = self.config.replay_batch
        n_success = round(self.config.success_share * n)
        at, branches = None, None
        if bonus is None and not self.config.skip_position and not self.config.branch_actions:
            batch = replay.sample(n, draws, n_success=n_success, rows=rows)
        else:
            z, actions, rewards, length, terminated, pos, rescued = replay.sample(n, draws, True, n_success, rows)
            if bonus is not None:
                valid = torch.arange(rewards.shape[-1]) < length[..., None]
                rewards = rewards + torch.where(valid, bonus(pos, rescued), 0.0)
            batch = (z, actions, rewards, length, terminated)
            at = pos if self.config.skip_position else None
            if self.config.branch_actions:
                k = self.config.branch_steps
                thetas = self.members if rows is None else self.members[rows]
                where = branch_steps(length, k, draws.random(n * k))
                branches = simulate_branches(self.scenario, thetas, where, pos, rescued, draws.random(n * k * N_ACTIONS * 2))
                if bonus is not None:  # the bonus of arriving where each branch arrives, as the taken steps have it
                    arrive = lambda x: torch.stack([x, x], -1).flatten(1, -2)  # noqa: E731  (bonus reads step 1 on)
                    extra = bonus(arrive(branches.at), arrive(branches.rescued))
                    branches.rewards = branches.rewards + extra.reshape(branches.rewards.shape)
        per_theta = td_loss(self.drqn, self.target, batch, self.gamma, self.config.lam, at, branches,
                            self.config.branch_weight)
        self.opt.zero_grad(set_to_none=True)
        per_theta.sum().backward()
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()), list(self.drqn.parameters()), self.config.tau)
        return per_theta.detach().numpy()
