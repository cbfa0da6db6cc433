"""The inference engine: recordings (or a live stream) in, the posterior P_k(θ) over configurations out.

A *method* supplies, per configuration θ, the log-likelihood of each new observation given the past
(the factor of eq. (5) for step k) and its predicted next-action distribution π_θ(a | Z_0:k). The
engine adds the prior, normalises in log space and derives what a user reviews: the posterior, the
per-cell marginals, the MAP θ, the entropy and P(a_k | Z_0:k) = Σ_θ P_k(θ) π_θ(a | ·).

Methods work on batches of recordings ``[R]`` and keep their own state; observations reach them as
free-cell indices (see :class:`~recorder.scenario.World`). Nothing here reads ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from recorder import Episode, ImpossibleRecording, RecordingError, Scenario
from recorder.scenario import check_has_cells
from recorder import topics


class Method(Protocol):
    """What a posterior method provides, batched over recordings [R] and configurations [Θ]."""

    name: str
    scenario: Scenario

    def start(self, z0: np.ndarray) -> tuple[Any, np.ndarray]:
        """Begin R recordings at observation z_0 [R]; returns (state, log P(z_0 | θ) [R, Θ])."""

    def step(self, state: Any, z_next: np.ndarray, action: np.ndarray | None) -> tuple[Any, np.ndarray]:
        """Advance by one observation z_{k+1} [R]; ``action`` [R] is a_k when conditioning on recorded
        actions, else None (marginalised). Returns (state, log P(z_{k+1} (, a_k) | Z_0:k, θ) [R, Θ])."""

    def action_probs(self, state: Any) -> np.ndarray:
        """π_θ(a_k | Z_0:k) [R, Θ, A]: each configuration's prediction of the next action."""

    def end(self, state: Any, terminated: np.ndarray) -> np.ndarray:
        """Log-likelihood [R, Θ] of how each episode ended: ``terminated`` [R] True for a terminal
        end, False for the horizon; methods without a model of the end return zeros."""

    def select(self, state: Any, rows: np.ndarray | slice) -> Any:
        """The state of a subset of the R recordings."""


@dataclass(frozen=True)
class Cells:
    """How configurations map onto uncertain cells: ``onehot`` [Θ, K] over the K (cell, option) pairs."""

    labels: tuple[str, ...]
    columns: tuple[str, ...]  # "cell1_empty", ... one per (cell, option), in cell then option order
    onehot: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario) -> Cells:
        check_has_cells(scenario)
        columns, blocks = [], []
        digits = scenario.digits_table
        for j, (label, options) in enumerate(scenario.cells):
            for o, option in enumerate(options):
                columns.append(f"cell{label}_{option}")
                blocks.append(digits[:, j] == o)
        return cls(scenario.cell_labels, tuple(columns), np.stack(blocks, axis=1).astype(np.float64))


def log_normalise(logp: np.ndarray) -> np.ndarray:
    """Normalise log-probabilities over the last axis (rows of all -inf stay -inf)."""
    m = logp.max(axis=-1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return logp - (m + np.log(np.exp(logp - m).sum(axis=-1, keepdims=True)))


def entropy(p: np.ndarray) -> np.ndarray:
    """Shannon entropy in nats over the last axis (never negative: a certain posterior has 0.0, not -0.0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.where(p > 0, p * np.log(p), 0.0).sum(axis=-1) + 0.0  # + 0.0: -0.0 becomes 0.0


def observation_indices(episode: Episode, scenario: Scenario | None = None) -> np.ndarray:
    """Free-cell indices [T+1] of an episode's observations; an observation off the grid or on a
    fixed wall is a :class:`RecordingError` naming the file and the step."""
    scenario = scenario or episode.scenario
    world = scenario.world
    h, w = scenario.shape
    rc = episode.observations
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise RecordingError(f"{episode.path}: {topics.OBSERVATION} at step {k}: ({rc[k, 0]}, {rc[k, 1]}) is off the "
                             f"{h}x{w} grid of scenario {scenario.name!r}")
    idx = world.index_of[rc[:, 0], rc[:, 1]]
    if (idx < 0).any():
        k = int(np.flatnonzero(idx < 0)[0])
        raise RecordingError(f"{episode.path}: {topics.OBSERVATION} at step {k}: ({rc[k, 0]}, {rc[k, 1]}) is inside a "
                             f"wall, which every configuration rules out")
    return idx


def check_observations(episode: Episode, scenario: Scenario | None = None) -> np.ndarray:
    """:func:`observation_indices`, and a :class:`RecordingError` naming the file and the step for an
    observation more than 3 cells (Manhattan) from the one before: a reading is at most one cell off
    the true cell and a move at most one cell, so no configuration explains such a jump. What
    ``percept inspect`` checks, and ``percept infer`` before it replays anything."""
    idx = observation_indices(episode, scenario)
    rc = episode.observations
    jump = np.abs(np.diff(rc, axis=0)).sum(axis=1)  # [T]
    if (jump > 3).any():
        k = int(np.flatnonzero(jump > 3)[0]) + 1
        raise RecordingError(f"{episode.path}: {topics.OBSERVATION} at step {k}: ({rc[k, 0]}, {rc[k, 1]}) is "
                             f"{jump[k - 1]} cells from the one before ({rc[k - 1, 0]}, {rc[k - 1, 1]}); a reading "
                             f"and a move can shift it by at most 3")
    return idx


@dataclass(frozen=True)
class Trace:
    """The posterior of one recording at every step 0..T.

    ``posterior`` [T+1, Θ]; ``log_evidence`` [T+1] (log P(Z_0:k) under the prior); ``action_probs``
    [T+1, A] is P(a_k | Z_0:k), the prediction of the action that follows observation k; marginals
    [T+1, K] follow :class:`Cells`.
    """

    episode: Episode
    method: str
    posterior: np.ndarray
    log_evidence: np.ndarray
    action_probs: np.ndarray
    theta_action_probs: np.ndarray  # [T+1, Θ, A]
    cells: Cells

    @property
    def marginals(self) -> np.ndarray:
        return self.posterior @ self.cells.onehot

    @property
    def theta_map(self) -> np.ndarray:
        return self.posterior.argmax(axis=-1)

    @property
    def entropy(self) -> np.ndarray:
        return entropy(self.posterior)


@dataclass(frozen=True)
class Belief:
    """Eq. (5) for a batch of recordings [R]: the method's state after Z_0:k and the unnormalised log
    posterior ``cum`` = log P(θ) + Σ_r log P(z_r | Z_0:r-1, θ) [R, Θ]. The one accumulation, used by
    :func:`run_batch` and :class:`OnlineFilter`; each operation returns a new belief."""

    method: Method
    state: Any
    cum: np.ndarray

    @classmethod
    def start(cls, method: Method, log_prior: np.ndarray, z0: np.ndarray) -> Belief:
        state, ll = method.start(z0)
        return cls(method, state, log_prior + ll)

    def step(self, z_next: np.ndarray, action: np.ndarray | None = None) -> Belief:
        state, ll = self.method.step(self.state, z_next, action)
        return Belief(self.method, state, self.cum + ll)

    def end(self, terminated: np.ndarray, known: np.ndarray | None = None) -> Belief:
        """Condition on how each episode ended (``terminated`` [R]: terminal state, else the horizon);
        rows outside ``known`` [R] (when given) are left as they are."""
        if known is None:
            return Belief(self.method, self.state, self.cum + self.method.end(self.state, terminated))
        rows = np.flatnonzero(known)  # only these: in a batch a few recordings end at each step
        cum = self.cum.copy()
        cum[rows] += self.method.end(self.method.select(self.state, rows), terminated[rows])
        return Belief(self.method, self.state, cum)

    def select(self, rows: np.ndarray | slice) -> Belief:
        return Belief(self.method, self.method.select(self.state, rows), self.cum[rows])

    def possible(self) -> np.ndarray:
        """[R] whether some configuration still explains each recording."""
        return np.isfinite(self.cum).any(axis=1)

    def log_posterior(self) -> np.ndarray:
        return log_normalise(self.cum)

    def log_evidence(self) -> np.ndarray:
        """log P(Z_0:k) under the prior [R]."""
        with np.errstate(invalid="ignore"):
            m = self.cum.max(axis=1)
            return m + np.log(np.exp(self.cum - m[:, None]).sum(axis=1))

    def action_probs(self) -> np.ndarray:
        return self.method.action_probs(self.state)


def valid_weights(prior: np.ndarray) -> bool:
    """Whether ``prior`` (float64) is a 1-D array of finite, non-negative weights with a positive, finite sum."""
    if prior.ndim != 1 or (prior < 0).any() or not np.isfinite(prior).all():
        return False
    with np.errstate(over="ignore"):
        return bool(0 < prior.sum() < np.inf)


def _prior(prior: np.ndarray | None, n_theta: int) -> np.ndarray:
    if prior is None:
        return np.full(n_theta, -np.log(n_theta))
    prior = np.asarray(prior, dtype=np.float64)
    if prior.shape != (n_theta,) or not valid_weights(prior):
        got = f"shape {prior.shape}" if prior.shape != (n_theta,) else "weights that are not"  # say what failed
        raise ValueError(f"prior must be {n_theta} non-negative numbers with a positive, finite sum, got {got}")
    with np.errstate(divide="ignore"):
        return np.log(prior / prior.sum())


def run_batch(
    method: Method,
    episodes: Sequence[Episode],
    prior: np.ndarray | None = None,
    use_actions: bool = False,
    block_size: int = 32,
    progress=None,
) -> list[Trace]:
    """Replay ``episodes`` through ``method`` together, vectorised over recordings, configurations and
    actions. Recordings are ordered by length and replayed in blocks of ``block_size`` (a block's
    arrays stay in cache), or of the method's ``max_block`` where it has one and that is smaller; within
    a block the recordings still running form a prefix. ``use_actions``
    conditions on recorded actions where a recording has them. ``progress(k)``, where given, is called
    after each block with its k recordings (a bar that moves during a long batch, e.g. 512 θ). Returns one
    :class:`Trace` per episode, in input order."""
    scenario = method.scenario
    for ep in episodes:
        if ep.scenario.sha256 != scenario.sha256:
            raise RecordingError(f"{ep.path}: recording is of scenario {ep.scenario.name!r} "
                                 f"({ep.scenario.sha256[:12]}…), the method models {scenario.name!r} "
                                 f"({scenario.sha256[:12]}…)")
    if use_actions:
        missing = [ep for ep in episodes if ep.actions is None]
        if missing and len(missing) < len(episodes):
            raise RecordingError(f"{missing[0].path}: --use-actions, but this recording has no {topics.ACTION} "
                                 f"messages (others in the batch do)")
        use_actions = not missing
    log_prior = _prior(prior, scenario.n_theta)
    order = np.argsort([-ep.n_steps for ep in episodes], kind="stable")
    cells = Cells.of(scenario)
    traces: list[Trace | None] = [None] * len(episodes)
    block_size = max(1, min(block_size, getattr(method, "max_block", block_size)))
    for lo in range(0, len(order), block_size):
        rows = order[lo: lo + block_size]
        for i, trace in zip(rows, _run_sorted(method, [episodes[i] for i in rows], log_prior, use_actions, cells)):
            traces[i] = trace
        if progress is not None:
            progress(len(rows))
    return traces  # type: ignore[return-value]


def _run_sorted(method: Method, eps: list[Episode], log_prior: np.ndarray, use_actions: bool, cells: Cells) -> list[Trace]:
    """Replay episodes sorted by decreasing length, all at once."""
    scenario = method.scenario
    n_theta = scenario.n_theta
    n = len(eps)
    lengths = np.array([ep.n_steps for ep in eps])
    t_max = int(lengths.max())
    z = np.zeros((n, t_max + 1), dtype=np.int64)
    acts = np.full((n, max(t_max, 1)), -1, dtype=np.int64)
    for i, ep in enumerate(eps):
        z[i, : ep.n_steps + 1] = observation_indices(ep, scenario)
        if use_actions:
            acts[i, : ep.n_steps] = ep.actions
    ended = np.array([ep.end_reason for ep in eps], dtype=object)
    known = np.isin(ended, (topics.TERMINATED, topics.TRUNCATED))  # [n] recordings whose end is informative
    terminated = ended == topics.TERMINATED

    # step-major, so each step writes one contiguous block of its live prefix; rows past a recording's end
    # are zero (cum) or never read (act_theta). The log posterior, the log evidence and the check that some θ
    # explains each step are computed once for the block from ``cum``, not step by step.
    cum = np.zeros((t_max + 1, n, n_theta))  # log P(θ) + log P(Z_0:k | θ)

    belief = _apply_end(Belief.start(method, log_prior, z[:, 0]), lengths == 0, known, terminated)
    cum[0] = belief.cum
    act = belief.action_probs()
    act_theta = np.empty((t_max + 1, n, n_theta, 4), dtype=act.dtype)  # the method's precision (exact: float32)
    act_theta[0] = act
    for k in range(1, t_max + 1):
        live = int((lengths >= k).sum())
        if live < belief.cum.shape[0]:
            belief = belief.select(slice(0, live))
        belief = belief.step(z[:live, k], acts[:live, k - 1] if use_actions else None)
        belief = _apply_end(belief, lengths[:live] == k, known[:live], terminated[:live])
        cum[k, :live] = belief.cum
        act_theta[k, :live] = belief.action_probs()

    lost = _impossible_steps(cum, lengths).any(axis=0)  # [n] recordings no θ explains at some step
    redone = {}
    if lost.any():  # in float64 where the method has it (exact: a path float32 underflowed), else an error
        precise = _precise(method)
        if precise is None:
            _check_possible(cum, lengths, eps, method, log_prior)
        again = np.flatnonzero(lost)
        redone = dict(zip(again.tolist(), _run_sorted(precise, [eps[i] for i in again], log_prior, use_actions, cells)))
    with np.errstate(invalid="ignore"):  # the rows redone above are all -inf here
        log_evidence, logpost = _log_evidence_and_posterior(cum)
    posterior = np.exp(logpost)  # [T+1, n, Θ]
    traces = []
    for i, ep in enumerate(eps):
        if i in redone:
            traces.append(redone[i])
            continue
        t = ep.n_steps + 1
        post = np.ascontiguousarray(posterior[:t, i])
        act = np.array(act_theta[:t, i], dtype=np.float64)  # [T+1, Θ, A]
        traces.append(Trace(ep, method.name, post, log_evidence[:t, i].copy(), np.einsum("kt,kta->ka", post, act), act,
                            cells))
    return traces


def _apply_end(belief: Belief, ends_now: np.ndarray, known: np.ndarray, terminated: np.ndarray) -> Belief:
    """Condition the recordings that end at this step on how they ended (``terminated`` or the
    horizon); a cut-off or interrupted recording (not ``known``) says nothing about its end."""
    known = ends_now & known
    if not known.any():
        return belief
    return belief.end(terminated, known)


def _impossible_steps(cum: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """[T+1, n]: the steps of each recording at which no configuration explains it (``cum`` [T+1, n, Θ] all -inf)."""
    return ~np.isfinite(cum).any(axis=2) & (np.arange(cum.shape[0])[:, None] <= lengths[None, :])


def _precise(method: Method) -> Method | None:
    """The method in float64 where it computes in float32 and has that variant (``precise()``: the exact
    filter), else None: what a replay falls back on where no θ explains a recording in its precision."""
    precise = getattr(method, "precise", None)
    return None if precise is None else precise()


def _check_possible(cum: np.ndarray, lengths: np.ndarray, eps, method: Method | None = None,
                    log_prior: np.ndarray | None = None) -> None:
    """A :class:`RecordingError` naming the first step (and, at it, the first recording) at which no
    configuration explains a recording: ``cum`` [T+1, n, Θ] all -inf there. The message names what else may
    rule the step out: the behaviour model of ``method`` (a sharp Boltzmann person never makes some moves) and a
    prior that gives some θ no weight."""
    impossible = _impossible_steps(cum, lengths)  # [T+1, n]
    if impossible.any():
        k, i = np.unravel_index(int(np.argmax(impossible)), impossible.shape)
        ep = eps[i]
        r, c = ep.observations[k]
        why = ""
        eta = getattr(method, "eta", None)
        if eta is not None and getattr(method, "behaviour", "boltzmann") == "boltzmann":
            why += (f"; or the behaviour model, as sharp as η = {eta:g}, gives the move that led here no probability "
                    f"(exact-blind, whose person acts uniformly, or a smaller --eta reads it)")
        if log_prior is not None and np.isneginf(log_prior).any():
            why += f"; the prior gives {int(np.isneginf(log_prior).sum())} of the {len(log_prior)} configurations no weight"
        raise ImpossibleRecording(f"{ep.path}: step {k}: observation ({r}, {c}) is impossible under every "
                                  f"configuration of {ep.scenario.name!r} given the steps before it{why}")


def _log_evidence_and_posterior(cum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """log P(Z_0:k) = logsumexp_θ ``cum`` [...] and the log posterior ``cum`` - log P(Z_0:k) [..., Θ], one
    logsumexp for both (the operations of :meth:`Belief.log_evidence` and :func:`log_normalise`, so the same
    bits, where some θ is possible)."""
    m = cum.max(axis=-1, keepdims=True)
    lse = m + np.log(np.exp(cum - m).sum(axis=-1, keepdims=True))
    return lse[..., 0], cum - lse


class OnlineFilter:
    """Step-by-step posterior for a live session: :meth:`update` with each new observation.

    Each update costs the same at step 100 as at step 1 (the method's state is a fixed-size summary
    of the past), except the one that finds no θ possible in float32 with a method that has a float64
    ``precise()``: it replays the session's steps in float64 (kept, a few bytes a step) and goes on in
    it. ``observation`` is (row, col).
    """

    def __init__(self, method: Method, prior: np.ndarray | None = None):
        self.method = method
        self.scenario = method.scenario
        self.cells = Cells.of(self.scenario)
        self._log_prior = _prior(prior, self.scenario.n_theta)
        self._belief: Belief | None = None
        self._history: list[tuple[np.ndarray, np.ndarray | None]] = []  # (z_k, a_k-1) of every update
        self.k = -1

    def _index(self, observation: tuple[int, int]) -> int:
        r, c = map(int, observation)
        h, w = self.scenario.shape
        if not (0 <= r < h and 0 <= c < w) or self.scenario.world.index_of[r, c] < 0:
            raise ValueError(f"observation at step {self.k + 1}: ({r}, {c}) is off the grid or inside a wall")
        return int(self.scenario.world.index_of[r, c])

    def update(self, observation: tuple[int, int], action: int | None = None) -> StepPosterior:
        """Add observation z_k; ``action`` is a_{k-1} (the action that led to it) when known and
        wanted. Returns the posterior after z_0..z_k; an impossible observation is a ValueError that
        leaves the posterior as it was."""
        z = np.array([self._index(observation)])
        if action is not None and (isinstance(action, bool) or not isinstance(action, int | np.integer)
                                   or not 0 <= action < 4):
            raise ValueError(f"action at step {self.k + 1}: {action!r} is not one of 0..3 (up, down, left, right)")
        a = None if action is None else np.array([int(action)])
        belief = self._advance(self.method, self._belief, z, a)
        if not belief.possible()[0]:  # in float64 from the start where the method has it (see run_batch)
            precise = _precise(self.method)
            if precise is not None:
                belief = None
                for zk, ak in [*self._history, (z, a)]:
                    belief = self._advance(precise, belief, zk, ak)
            if not belief.possible()[0]:
                raise ValueError(f"observation at step {self.k + 1}: {tuple(observation)} is impossible under every "
                                 f"configuration")
            self.method = precise
        self._belief = belief
        self._history.append((z, a))
        self.k += 1
        return self.posterior()

    def _advance(self, method: Method, belief: Belief | None, z: np.ndarray, action: np.ndarray | None) -> Belief:
        return Belief.start(method, self._log_prior, z) if belief is None else belief.step(z, action)

    def finish(self, terminated: bool) -> StepPosterior:
        """Condition on how the episode ended (terminal state or horizon)."""
        self._started("finish")
        self._belief = self._belief.end(np.array([terminated]))
        return self.posterior()

    def _started(self, what: str) -> None:
        if self._belief is None:
            raise ValueError(f"OnlineFilter.{what}() before the first update(): there is no observation yet")

    def posterior(self) -> StepPosterior:
        self._started("posterior")
        post = np.exp(_log_normalise_row(self._belief.cum[0]))
        theta_act = self._belief.action_probs()[0]
        return StepPosterior(self.k, post, post @ self.cells.onehot, int(post.argmax()), _entropy_row(post),
                             post @ theta_act, self.cells)


def _log_normalise_row(logp: np.ndarray) -> np.ndarray:
    """:func:`log_normalise` of one row [Θ], the same operations in the same order (the same bits)
    without the per-call error-state context unless every entry is -inf (≈ 3 µs of a live update)."""
    m = logp.max()
    m = m if np.isfinite(m) else 0.0
    total = np.exp(logp - m).sum()
    if total > 0:
        return logp - (m + np.log(total))
    with np.errstate(divide="ignore", invalid="ignore"):
        return logp - (m + np.log(total))


def _entropy_row(p: np.ndarray) -> float:
    """:func:`entropy` of one row [Θ] (the same bits): p·log p summed, 0 where p = 0 (and where p is
    NaN, as there)."""
    logp = np.zeros_like(p)
    np.log(p, out=logp, where=p > 0)
    return float(-np.where(p > 0, p * logp, 0.0).sum()) + 0.0  # + 0.0: -0.0 becomes 0.0


@dataclass(frozen=True)
class StepPosterior:
    """The posterior after observation ``k``: P_k(θ) [Θ], cell marginals [K], MAP θ, entropy (nats) and
    the next-action prediction P(a_k | Z_0:k) [A]."""

    k: int
    posterior: np.ndarray
    marginals: np.ndarray
    theta_map: int
    entropy: float
    action_probs: np.ndarray
    cells: Cells
