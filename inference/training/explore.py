"""Exploration for the DRQN from reward alone: the scenario's rewards are sparse (every injury, then
back to the start), and ε-greedy random walks from an untrained Q almost never reach the end.

- ``count``: a count-based bonus over the simulator's true state (rescued set m, cell s) per θ,
  r⁺ = β · N_θ(m, s)^(-1/2) for arriving in (m, s) (MBIE-EB / #Exploration style). Counts are over
  every collected step; the bonus is recomputed from the current counts each time a replayed episode
  is learned from, so stale bonuses never linger in the replay. β anneals to 0, after which the
  targets are the scenario's rewards alone. The state is used for training only; the DRQN still sees
  the observations alone.
- ``restarts``: Go-Explore's "return, then explore" with the simulator's state: a share of the
  collected episodes replays the first k steps of an archived episode (observations, actions, rewards
  and the true state, so the LSTM's history is one that happened) and explores on from step k. The
  archive keeps, per θ and state reached, the episode that got there soonest; the state to restart
  from is drawn with weight N_θ(m, s)^(-1/2): episodes restart at the frontier of what has been
  seen, e.g. after a rescue far from the exit.

Both are training-only: the bank's models and inference are unchanged.
"""

from __future__ import annotations

import numpy as np
import torch

from .draws import MemberDraws
from .episodes import Episodes

EXPLORATION_PARTS = ("count", "restarts")


def exploration_parts(spec: str) -> set[str]:
    """The parts of an exploration spec: ``none`` or a ``+``-joined subset of count and restarts."""
    parts = set() if spec == "none" else set(spec.split("+"))
    if not parts <= set(EXPLORATION_PARTS) or (spec != "none" and not spec):
        raise ValueError(f"exploration must be none or a +-joined subset of {', '.join(EXPLORATION_PARTS)}, got {spec!r}")
    return parts


def anneal(start: float, it: int, n_iterations: int, frac: float) -> float:
    """``start`` decayed linearly to 0 over the first ``frac`` of ``n_iterations`` iterations."""
    if frac <= 0:
        return 0.0
    return start * max(0.0, 1.0 - it / (frac * n_iterations))


class VisitCounts:
    """N_θ(m, s) of the true (rescued mask, cell) states reached in collected episodes, [Θ, M, F]."""

    def __init__(self, n_theta: int, n_masks: int, n_free: int):
        self.n_free = n_free
        self.counts = torch.zeros((n_theta, n_masks * n_free), dtype=torch.float32)

    def add(self, pos: np.ndarray, rescued: np.ndarray, length: np.ndarray, first: np.ndarray | None = None,
            rows: np.ndarray | None = None) -> None:
        """Count the states reached by steps first..length (``first`` [Θ, B], default 1; a replayed prefix
        is not counted twice): ``pos``/``rescued`` [Θ, B, T+1], ``length`` [Θ, B]; of θ ``rows`` (default all)."""
        k = np.arange(pos.shape[-1])
        lo = 1 if first is None else np.maximum(first, 1)[..., None]
        valid = (k >= lo) & (k <= length[..., None])  # [Θ, B, T+1]
        flat = torch.from_numpy((rescued * self.n_free + pos).reshape(pos.shape[0], -1).astype(np.int64))
        add = torch.from_numpy(valid.reshape(pos.shape[0], -1).astype(np.float32))
        if rows is None:
            self.counts.scatter_add_(1, flat, add)
        else:
            r = torch.as_tensor(rows, dtype=torch.long)
            self.counts[r] = self.counts[r].scatter_add_(1, flat, add)

    def bonus(self, pos: torch.Tensor, rescued: torch.Tensor, scale: float, episodic: bool = False,
              rows: np.ndarray | None = None) -> torch.Tensor:
        """β · N^(-1/2) of arriving in each state of whole episodes, ``pos``/``rescued`` [Θ, B, T+1] ->
        [Θ, B, T] (step k's bonus is for state k + 1). ``episodic``: only a state's first visit in its
        episode earns it (NGU / BeBold style: within an episode, the way on is worth more than the way back).
        ``rows``: the episodes are of these θ (default all)."""
        n, b, t1 = pos.shape
        state = rescued.long() * self.n_free + pos.long()  # [Θ, B, T+1]
        counts = self.counts if rows is None else self.counts[torch.as_tensor(rows, dtype=torch.long)]
        r = scale * counts.gather(1, state.reshape(n, -1)).clamp(min=1.0).rsqrt().reshape(n, b, t1)
        if episodic:
            k = torch.arange(t1).expand(n, b, t1)
            first = torch.full((n, b, self.counts.shape[1]), t1).scatter_reduce(2, state, k, "amin")
            r = r * (first.gather(2, state) == k)
        return r[..., 1:]

    def state_dict(self) -> dict:
        return {"counts": self.counts}

    def load_state_dict(self, d: dict) -> None:
        self.counts.copy_(d["counts"])


class Archive:
    """Go-Explore's archive: per θ and true state (m, s) reached, the stored episode that reached it
    in the fewest steps, and that step k (-1: never reached). A restart replays that episode's first k
    steps and explores on from (m, s)."""

    def __init__(self, n_theta: int, n_masks: int, n_free: int, horizon: int, power: float = 0.5):
        n_states = n_masks * n_free
        self.power = power
        self.n_free = n_free
        self.cut = torch.full((n_theta, n_states), -1, dtype=torch.int64)
        self.z = torch.zeros((n_theta, n_states, horizon + 1), dtype=torch.int16)
        self.actions = torch.zeros((n_theta, n_states, horizon), dtype=torch.int8)
        self.rewards = torch.zeros((n_theta, n_states, horizon))
        self.pos = torch.zeros((n_theta, n_states, horizon + 1), dtype=torch.int16)
        self.rescued = torch.zeros((n_theta, n_states, horizon + 1), dtype=torch.int16)

    def add(self, ep, max_cut: int, rows: np.ndarray | None = None) -> None:
        """Keep, for every state that episodes ``ep`` ([Θ, B, ...] with true states; of θ ``rows``,
        default all) reach at a step 0 < k <= ``max_cut`` before their end, the episode if it got there
        sooner than the archived one."""
        n, b, t1 = ep.pos.shape
        k = np.arange(t1)
        ok = (k > 0) & (k < ep.length[..., None]) & (k <= max_cut)  # [Θ, B, T+1] (not the end: nothing follows)
        state = torch.from_numpy((ep.rescued * self.n_free + ep.pos).reshape(n, -1))
        code = torch.from_numpy(np.where(ok, k * b + np.arange(b)[:, None], np.iinfo(np.int64).max).reshape(n, -1))
        r = torch.arange(n) if rows is None else torch.as_tensor(rows, dtype=torch.long)
        cut = self.cut[r]
        best = torch.full(cut.shape, np.iinfo(np.int64).max).scatter_reduce(1, state, code, "amin")
        new_k, new_b = best // b, best % b
        better = (best < np.iinfo(np.int64).max) & ((cut < 0) | (new_k < cut))  # [Θ, S]
        th, st = better.nonzero(as_tuple=True)
        src = new_b[th, st].numpy()
        self.cut[r[th], st] = new_k[th, st]
        for name in ("z", "actions", "rewards", "pos", "rescued"):
            kept = getattr(self, name)
            kept[r[th], st] = torch.from_numpy(getattr(ep, name)[th.numpy(), src]).to(kept.dtype)

    def draw(self, counts: VisitCounts, n_per_theta: int, draws: MemberDraws, rows: np.ndarray | None = None):
        """Restart points [Θ, n] (of θ ``rows``, default all): archived states drawn with weight
        N(m, s)^(-power) (the frontier of the visit counts), by inverse CDF of the members' own uniforms.
        Returns (z, actions, rewards, pos, rescued) rows [Θ, n, ...] and cut [Θ, n] (0 where θ has
        nothing archived)."""
        r = torch.arange(self.cut.shape[0]) if rows is None else torch.as_tensor(rows, dtype=torch.long)
        # numpy's pow is computed alike at every position (torch's vector loops round a tail differently)
        w = torch.from_numpy(np.where(self.cut[r].numpy() > 0,
                                      np.power(counts.counts[r].double().clamp(min=1.0).numpy(), -self.power), 0.0))
        cdf = w.cumsum(1)
        total = cdf[:, -1:]
        u = torch.from_numpy(draws.random(n_per_theta)) * total
        pick = torch.searchsorted(cdf, u, right=True).clamp(max=w.shape[1] - 1)
        rows = r[:, None]
        cut = torch.where(total == 0, 0, self.cut[rows, pick].clamp(min=0))
        return tuple(getattr(self, k)[rows, pick] for k in ("z", "actions", "rewards", "pos", "rescued")), cut

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("cut", "z", "actions", "rewards", "pos", "rescued")}

    def load_state_dict(self, d: dict) -> None:
        for k, v in d.items():
            getattr(self, k).copy_(v)


def relabel(world, reward_exit: float, ep, thetas: np.ndarray, targets: np.ndarray):
    """θ relabelling: the longest prefix of each episode of θ that is equally an episode of another
    configuration θ' (the simulator's true states show where the layouts could first tell them apart).

    ``ep`` [R, B, ...] (with true states) are episodes of θ ``thetas`` [R]; ``targets`` [R, B, K] the θ'
    of K copies of each. Transition k (state k, action k → state k+1, reward k, reading k+1) is drawn
    alike under θ and θ' where θ' moves alike from state k's cell in every direction, puts the same
    injury (or none) on state k+1's cell and gives its reading the same distribution as θ does (the
    reading at step 0 too). A copy keeps the transitions before the first that is not, and ends where
    θ' ends: at a θ' terminal state reached on the way (the exit reward then added) or, where θ ended
    and θ' would not, one transition before. Copies are what inference asks of every π_θ': θ'
    evaluated on histories of another configuration's behaviour, here with θ''s own returns.

    Returns (the copies [P, ...] flattened over R · B · K, some with no transition, and their θ' [P])."""
    r, b, k = targets.shape
    src = np.broadcast_to(np.asarray(thetas)[:, None, None], targets.shape).reshape(-1)
    dst = targets.reshape(-1)
    take = lambda x: np.repeat(x.reshape(r * b, *x.shape[2:]), k, axis=0)  # noqa: E731  [P, ...]
    pos, rescued, length = take(ep.pos), take(ep.rescued), take(ep.length)
    n, t1 = pos.shape
    p = np.arange(n)[:, None]
    same_obs = (world.obs_probs[src[:, None], pos] == world.obs_probs[dst[:, None], pos]).all(-1)  # [P, T+1]
    same_move = (world.next_pos[src[:, None], pos[:, :-1]] == world.next_pos[dst[:, None], pos[:, :-1]]).all(-1)
    same_site = world.site_bit[src[:, None], pos[:, 1:]] == world.site_bit[dst[:, None], pos[:, 1:]]
    ok = same_obs[:, :1] & same_move & same_site & same_obs[:, 1:]  # [P, T] transition k alike
    steps = np.arange(t1 - 1)
    ok &= steps < length[:, None]
    kept = np.where(ok.all(1), t1 - 1, np.argmin(ok, axis=1))  # leading alike transitions
    kept = np.minimum(kept, length)
    # where θ' ends: its exit (the start with all its injuries rescued) reached at step k + 1 <= kept
    ends = (pos[:, 1:] == world.start) & (rescued[:, 1:] == world.full_mask[dst][:, None]) & (steps < kept[:, None])
    ended = ends.any(1)
    kept = np.where(ended, np.argmax(ends, axis=1) + 1, kept)
    terminated = take(ep.terminated)
    orig_end = terminated & (kept == length) & ~ended  # θ ended there and θ' did not: drop that transition
    kept = np.where(orig_end, kept - 1, kept)
    rewards = take(ep.rewards).copy()
    last = np.clip(kept - 1, 0, None)
    was_end = terminated & (kept == length)
    rewards[p[:, 0], last] += np.where(ended & ~was_end, reward_exit, 0.0)
    mask = lambda x, extra: np.where(np.arange(x.shape[1]) < (kept + extra)[:, None], x, 0)  # noqa: E731
    return Episodes(z=mask(take(ep.z), 1), actions=mask(take(ep.actions), 0),
                    rewards=mask(rewards, 0).astype(np.float32), length=kept, terminated=ended,
                    pos=mask(pos, 1), rescued=mask(rescued, 1)), dst
