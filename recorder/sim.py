"""The rescue-maze environment as pure functions over frozen :class:`~recorder.scenario.World` tables.

Every function is vectorised over a batch of episodes ``[E]``, each with its own configuration θ.
Randomness comes in as uniforms in [0, 1) so that a batch is reproducible episode by episode whatever
else runs beside it: :func:`episode_rngs` gives every (θ, episode) its own generator. The keyboard
session and the batch simulator share these functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario import PERPENDICULAR, Scenario, World


@dataclass
class State:
    """Hidden state of a batch of episodes: position (free-cell index) and rescued bit mask."""

    theta: np.ndarray  # [E] int
    pos: np.ndarray  # [E] int
    rescued: np.ndarray  # [E] int bit mask


def episode_rngs(seed: int, thetas: np.ndarray, episodes: np.ndarray) -> list[np.random.Generator]:
    """One generator per episode, keyed by (seed, θ, episode index) alone."""
    return [np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(t), int(e))))
            for t, e in zip(thetas, episodes, strict=True)]


# columns of the per-step uniforms of an episode: [T+1, 3]
U_OBSERVE, U_POLICY, U_MOVE = 0, 1, 2


def episode_uniforms(seed: int, thetas: np.ndarray, episodes: np.ndarray, horizon: int) -> np.ndarray:
    """Every uniform an episode uses, [E, T+1, 3]: row k holds the draw of observation z_k
    (:data:`U_OBSERVE`), the policy's draw for a_k (:data:`U_POLICY`) and the move of a_k
    (:data:`U_MOVE`). The simulator, the keyboard session and the gymnasium environment all read these."""
    return np.stack([g.random((horizon + 1, 3)) for g in episode_rngs(seed, thetas, episodes)])


def reset(world: World, thetas: np.ndarray) -> State:
    """Every episode starts on the start cell with nothing rescued."""
    thetas = np.asarray(thetas, dtype=np.int64)
    n = len(thetas)
    return State(theta=thetas, pos=np.full(n, world.start, dtype=np.int64), rescued=np.zeros(n, dtype=np.int64))


def observe(world: World, state: State, u: np.ndarray) -> np.ndarray:
    """Draw observations z [E] (free-cell index): the true cell with p_correct, else a uniform
    in-bounds non-wall neighbour (the true cell when there is none). ``u`` [E] uniforms."""
    p_correct = world.obs_probs[state.theta, state.pos, state.pos]
    n = world.n_neighbours[state.theta, state.pos]
    wrong = (u >= p_correct) & (n > 0)
    frac = np.where(wrong, (u - p_correct) / np.where(p_correct < 1, 1 - p_correct, 1.0), 0.0)
    k = np.minimum((frac * np.maximum(n, 1)).astype(np.int64), np.maximum(n - 1, 0))
    return np.where(wrong, world.neighbours[state.theta, state.pos, k], state.pos)


def sample_direction(world: World, action: np.ndarray, u: np.ndarray, p_intended: float) -> np.ndarray:
    """Actual move direction [E]: the intended one with p_intended, else either perpendicular."""
    perp = PERPENDICULAR[action]
    side = np.where(u < p_intended + (1 - p_intended) / 2, perp[:, 0], perp[:, 1])
    return np.where(u < p_intended, action, side)


def step(scenario: Scenario, state: State, action: np.ndarray, u: np.ndarray) -> tuple[State, np.ndarray, np.ndarray]:
    """Apply ``action`` [E] with move uniforms ``u`` [E]. Returns (next state, reward [E], terminated [E])."""
    world = scenario.world
    direction = sample_direction(world, action, u, scenario.p_intended)
    pos = world.next_pos[state.theta, state.pos, direction]
    bit = world.site_bit[state.theta, pos]
    new_injury = (bit & ~state.rescued) != 0
    rescued = state.rescued | bit
    terminated = (pos == world.start) & (rescued == world.full_mask[state.theta])
    reward = scenario.reward_step + scenario.reward_injury * new_injury + scenario.reward_exit * terminated
    return State(theta=state.theta, pos=pos, rescued=rescued), reward, terminated


def value_iteration(scenario: Scenario, tol: float = 1e-10, max_iter: int = 100_000) -> np.ndarray:
    """Optimal Q*[Θ, M, F, A] of the fully observed MDP over (position, rescued set) for every θ.

    Q*(s, a) = Σ_s' T(s' | s, a) [R(s, a, s') + γ V*(s')], V* = 0 at terminal states, V* = max_a Q*
    elsewhere; the same formula at every s, terminal ones too.
    """
    world = scenario.world
    n_theta, n_free = world.wall.shape
    masks = np.arange(world.n_masks)
    nxt = world.next_pos[:, None, :, :]  # [Θ, 1, F, 4]
    bit = world.site_bit[np.arange(n_theta)[:, None, None], world.next_pos][:, None]  # [Θ, 1, F, 4]
    m_next = masks[None, :, None, None] | bit  # [Θ, M, F, 4]
    new_injury = (bit & ~masks[None, :, None, None]) != 0
    term_next = (nxt == world.start) & (m_next == world.full_mask[:, None, None, None])
    reward = scenario.reward_step + scenario.reward_injury * new_injury + scenario.reward_exit * term_next
    flat_next = (m_next * n_free + nxt).reshape(n_theta, -1)  # [Θ, M*F*4] into [M*F]
    terminal = world.terminal().reshape(n_theta, -1)
    v = np.zeros((n_theta, world.n_masks * n_free))
    for _ in range(max_iter):
        v_next = np.take_along_axis(v, flat_next, axis=1).reshape(m_next.shape)
        q_dir = reward + scenario.gamma * v_next  # [Θ, M, F, 4 directions]
        q = q_dir @ world.move_probs.T  # [Θ, M, F, A]
        v_new = np.where(terminal, 0.0, q.max(axis=-1).reshape(n_theta, -1))
        delta = np.abs(v_new - v).max()
        v = v_new
        if delta < tol:
            return q
    raise RuntimeError(f"value iteration did not converge in {max_iter} iterations (last change {delta:.2e})")


def boltzmann(q: np.ndarray, eta: float) -> np.ndarray:
    """softmax(η · q) over the last axis, eq. (8)."""
    logits = eta * q
    logits = logits - logits.max(axis=-1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(axis=-1, keepdims=True)


def sample_categorical(probs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draw from rows of ``probs`` [E, K] with uniforms ``u`` [E]."""
    cdf = np.cumsum(probs, axis=-1)
    return np.minimum((cdf < u[:, None] * cdf[:, -1:]).sum(axis=-1), probs.shape[-1] - 1)
