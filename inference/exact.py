"""Method ``exact``: the forward algorithm over the hidden (position, rescued set) under every θ.

With the scenario's true dynamics, observation model and the planner's Boltzmann policy, the
likelihood factor of eq. (5) is computed exactly:

    α_{k+1}(s') = O(z_{k+1} | s') Σ_s α_k(s) [s not terminal] Σ_a π_θ(a | z_k, m(s)) T(s' | s, a)

with α_0(s) = δ(s = start) O(z_0 | start). Messages are normalised per (θ, recording) at every step
and the normalisers accumulate into the log evidence. A path that already reached a terminal state
gets no weight once a later observation arrives; :meth:`ExactMethod.end` conditions the last step on
how the episode ended.

The sum is sparse and is computed as such. After O(z_k | p) only the cells a reading z_k can come
from carry mass: the *window* C(z) = {p : O(z | p) > 0 under some θ}, at most 5 cells (z and its
4-neighbours). So ``alpha`` is [R, Θ, M, K] over the K window slots of each recording's z_k. From a
window cell c_i the person moves in one of 4 directions or stays blocked (5 *exits*, their weights
``Σ_a π(a) P(d | a)`` folded into one table per (z, a)); the exits land on geometric cells, and the
cells of the next window C(z') each gather from at most 5 (cell, exit) pairs. Rescuing (mass from
mask m ^ b_j to m on entering an injury site) and O(z' | p') act per window cell. A step costs
O(Θ M K·5) per recording instead of the dense O(Θ M F·4F).

``behaviour="uniform"`` replaces the behaviour model (II) by uniform actions: the exact likelihood of
the observations under θ's dynamics and sensing alone, the ideal behaviour-blind filter (method
``exact-blind``), which the ``trajectory`` baseline approximates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from recorder import Scenario
from recorder.agents import planner_q
from recorder.agents import boltzmann
from recorder.scenario import MOVES


@dataclass(frozen=True)
class ExactState:
    alpha: np.ndarray  # [R, K, Θ, M] normalised forward messages over the window C(z) of z
    z: np.ndarray  # [R] current observation
    mass: np.ndarray  # [R, Θ, M] Σ_k alpha: each rescued set's share


BEHAVIOURS = ("boltzmann", "uniform")
_N_EXITS = 6  # 4 directions, blocked (stay), and one always-zero exit that padded routes point at
_ZERO = 5  # that exit (of window slot 0)
_N_SLOTS = 5  # action slots of the exit table: the recorded action 0..3, or 4 for every action under π
_N_ROUTES = 5  # a cell is reached from its 4 neighbours and by staying
_CHUNK = 16  # recordings per pass of a step (the arrays of a pass stay in L2)


class ExactMethod:
    """The exact Bayes filter under the planner model with Boltzmann parameter ``eta``
    (``behaviour="boltzmann"``), or with the person's actions uniform (``"uniform"``: η plays no part)."""

    def __init__(self, scenario: Scenario, eta: float | None = None, behaviour: str = "boltzmann",
                 dtype: type = np.float32):
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"--behaviour {behaviour!r}: choose one of {', '.join(BEHAVIOURS)}")
        if not isinstance(scenario, Scenario):
            raise TypeError(f"ExactMethod needs a Scenario (recorder.load_scenario), got {type(scenario).__name__}")
        self.scenario = scenario
        self.behaviour = behaviour
        self.name = "exact" if behaviour == "boltzmann" else "exact-blind"
        self.eta = scenario.eta if eta is None else float(eta)
        if not (math.isfinite(self.eta) and self.eta >= 0):
            raise ValueError(f"eta must be a finite, non-negative number, got {eta!r}")
        self.dtype = dt = np.dtype(dtype)
        self._precise: ExactMethod | None = None
        world = scenario.world
        n_theta, n_free = world.wall.shape
        n_masks = world.n_masks
        self._n = (n_theta, n_masks, n_free)
        # (II) behaviour model, per observed cell: π[z, θ, m, a]
        if behaviour == "uniform":
            self._pi = np.full((n_free, n_theta, n_masks, 4), 0.25)
        else:
            self._pi = np.ascontiguousarray(boltzmann(planner_q(scenario), self.eta).transpose(2, 0, 1, 3))
        obs = world.obs_probs  # [Θ, p, z]

        # the window of each reading: window[z, i] a free cell, or n_free for an empty padding slot
        sets = [np.flatnonzero((obs[:, :, z] > 0).any(axis=0)) for z in range(n_free)]
        k = max(len(c) for c in sets)
        window = np.full((n_free, k), n_free, dtype=np.int64)
        for z, c in enumerate(sets):
            window[z, : len(c)] = c
        valid = window < n_free  # [Z, K]
        cell = np.where(valid, window, 0)
        self._k = k
        self.window = window  # [Z, K]: the cell in each window slot of reading z (n_free: padding)

        def per_cell(table: np.ndarray) -> np.ndarray:
            """[Θ, F, M] -> [Z, K, Θ, M] on the window cells (zero on padding slots)."""
            return np.ascontiguousarray(table[:, cell].transpose(1, 2, 0, 3) * valid[:, :, None, None])

        term = world.terminal().transpose(0, 2, 1).astype(np.float64)  # [Θ, F, M]
        self._theta, self._full = np.arange(n_theta), world.full_mask
        self._start_slot = np.where(window == world.start, np.arange(k), -1).max(axis=1)  # [Z], -1: not in window
        self._live = per_cell(1.0 - term)

        # exits of window cell i: exit d < 4 lands on the geometric neighbour in direction d where the move
        # is open under θ; blocked moves of every direction stay. Per (z, action slot), slot a < 4 the
        # recorded action a, slot 4 every action under π:
        #   exits[z, a, i, e, θ, m] = [c_i live] Σ_a π(a | z, θ, m) P(d | a) [d open] (e = d, or e = stay)
        h, w = scenario.shape
        rc = world.cells_rc[cell][:, :, None, :] + MOVES[None, None]  # [Z, K, 4, 2]
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        target = np.where(inside, world.index_of[rc[..., 0].clip(0, h - 1), rc[..., 1].clip(0, w - 1)], -1)
        target = np.where(valid[..., None], target, -1)  # [Z, K, D] landing cell, -1 none
        opened = (world.next_pos[:, cell] != cell[None, :, :, None]).astype(np.float64)  # [Θ, Z, K, D]
        opened = opened.transpose(1, 2, 3, 0)[:, None, :, :, :, None]  # [Z, 1, K, D, Θ, 1]
        per_action = self._pi[..., :, None] * world.move_probs[None, None, None]  # [Z, Θ, M, A, D]
        move = np.concatenate([per_action.transpose(0, 3, 4, 1, 2), per_action.sum(axis=3).transpose(0, 3, 1, 2)[:, None]],
                              axis=1)[:, :, None]  # [Z, 5, 1, D, Θ, M]
        go = move * opened  # [Z, 5, K, D, Θ, M]
        stay = (move * (1.0 - opened)).sum(axis=3, keepdims=True)
        exits = np.concatenate([go, stay, np.zeros_like(stay)], axis=3)  # [Z, 5, K, E, Θ, M]
        exits *= self._live[:, None, :, None]
        self._exit_rows = np.ascontiguousarray(exits.reshape(n_free * _N_SLOTS * k * _N_EXITS, n_theta, n_masks), dtype=dt)

        # routes: window slot j of z' gathers the exits (i, e) of z's window that land on window[z', j];
        # padding points at the zero exit of slot 0
        land = np.concatenate([target, np.where(valid, window, -1)[..., None]], axis=-1)  # [Z, K, 5]
        route = np.full((n_free, n_free, k, _N_ROUTES), _ZERO, dtype=np.int64)
        for z2 in range(n_free):
            for j in np.flatnonzero(valid[z2]):
                zz, i, e = np.nonzero(land == window[z2, j])
                for z in range(n_free):
                    here = zz == z
                    route[z, z2, j, : here.sum()] = i[here] * _N_EXITS + e[here]
        self._route = route.reshape(n_free * n_free, k * _N_ROUTES)
        # the same routes as a dense [K, K] per (z, z'): pair[z, z', j, i] the exit i·E + e of window cell i of z
        # that lands on window cell j of z' (a cell is reached from another by one exit at most: a move lands on
        # a neighbour, staying on the cell itself), or the zero exit i·E + 5 of cell i; the flow then multiplies
        # alpha[i] broadcast over j instead of gathering it per route
        pair = np.tile(np.arange(k) * _N_EXITS + _ZERO, (n_free, n_free, k, 1))
        for z2 in range(n_free):
            for j in np.flatnonzero(valid[z2]):
                zz, i, e = np.nonzero(land == window[z2, j])
                assert len(set(zip(zz.tolist(), i.tolist()))) == len(zz)  # one exit per (z, i) at most
                pair[zz, z2, j, i] = i * _N_EXITS + e
        self._pair = pair.reshape(n_free * n_free, k * k)

        # entering window[z', j]: (I) O(z' | p'), and rescue: where the cell is site b holding an injury
        # under θ, mask m' gathers m' and m' ^ b, and masks without the bit get nothing:
        #   α'(j, m') = gain[z', j, θ, m'] pre(j, m') + Σ_b rescue_b[z', j, θ, m'] pre(j, m' ^ b)
        masks = np.arange(n_masks)
        o = obs[:, cell, np.arange(n_free)[:, None]].transpose(1, 2, 0)[..., None] * valid[:, :, None, None]  # [Z, K, Θ, 1]
        bits = world.site_bit[:, cell].transpose(1, 2, 0)[..., None]  # [Z, K, Θ, 1]
        keep = (masks & bits) != 0  # [Z, K, Θ, M]
        self._gain = (np.where(bits != 0, keep, True) * o).astype(dt)
        self._rescue = []  # per site b: (the masks m' ^ b [M], readings z' whose window holds site b [Z], rescue_b)
        for b in (1 << np.arange(len(world.sites_rc))):
            rescue = np.where(bits == b, keep, False) * o
            self._rescue.append((masks ^ b, rescue.any(axis=(1, 2, 3)), rescue.astype(dt)))
        self._near_site = np.zeros(n_free, dtype=bool)  # [Z] readings whose window holds some injury site
        for _, near, _ in self._rescue:
            self._near_site |= near
        start_obs = obs[:, world.start, :].T[:, None, :] * (window == world.start)[:, :, None]  # [Z, K, Θ]
        self._start_obs = np.ascontiguousarray(start_obs, dtype=dt)
        # the behaviour model in the messages' precision for action_probs, [Z, A, M, Θ]: with Θ innermost
        # einsum's sum over M runs 32 wide (~1.8x faster than over a contiguous M in [Z, Θ, A, M])
        self._pi_dt = np.ascontiguousarray(self._pi.transpose(0, 3, 2, 1), dtype=dt)
        self._ones = np.ones(n_masks, dtype=dt)
        self._live_dt = self._live.astype(dt)

    def precise(self) -> ExactMethod | None:
        """This filter in float64, or None where it is that already. A batched replay redoes in it the
        recordings that no θ explains in float32: the paths left can fall below float32's range within
        one step (measured on a drqn recording with its actions: back at the start, the paths that had
        rescued every injury, so ended there, took all but 5e-33 of the mass; the recording went on),
        and a path that underflows is gone for good."""
        if self.dtype == np.float64:
            return None
        if self._precise is None:
            self._precise = ExactMethod(self.scenario, self.eta, self.behaviour, dtype=np.float64)
        return self._precise

    def start(self, z0: np.ndarray) -> tuple[ExactState, np.ndarray]:
        n_theta, n_masks, _ = self._n
        z0 = np.asarray(z0, dtype=np.int64)
        alpha = np.zeros((len(z0), self._k, n_theta, n_masks), dtype=self.dtype)
        alpha[..., 0] = self._start_obs[z0]
        return self._normalise(alpha, z0)

    def _normalise(self, alpha: np.ndarray, z: np.ndarray) -> tuple[ExactState, np.ndarray]:
        """Normalise in place per (recording, θ); the normalisers' logs [R, Θ] come back in float64."""
        r, k, n_theta, n_masks = alpha.shape
        mass = alpha.sum(axis=1)  # [R, Θ, M]
        c = mass @ self._ones  # [R, Θ]
        with np.errstate(divide="ignore", over="ignore"):
            inv = 1.0 / np.where(c > 0, c, np.inf)  # [R, Θ]
            ll = np.log(c, dtype=np.float64)  # [R, Θ]
        # a mass so small that its inverse overflows (a float32 denormal: an observed action the model all but
        # rules out) is normalised apart, in float64, after the products; the check is one reduction
        tiny = None
        if inv.size and inv.max() == np.inf:  # (no recordings: nothing to check)
            ri, ti = np.nonzero(np.isinf(inv))
            tiny = alpha[ri, :, ti].astype(np.float64)  # [n, K, M]
            inv[ri, ti] = 0.0
        # 1 / c repeated over M, so that the products run over contiguous Θ·M rows, not 4 at a time
        inv = np.repeat(inv, n_masks, axis=1)  # [R, Θ·M]
        flat = alpha.reshape(r, k, n_theta * n_masks)
        flat *= inv[:, None]
        flat = mass.reshape(r, n_theta * n_masks)
        flat *= inv
        if tiny is not None:
            tiny /= tiny.sum(axis=(1, 2), keepdims=True)
            alpha[ri, :, ti] = tiny
            mass[ri, ti] = tiny.sum(axis=1)
        return ExactState(alpha, z, mass), ll

    def _terminal(self, state: ExactState) -> np.ndarray:
        """The mass [R, Θ] on the terminal state (start cell, every injury of θ rescued)."""
        slot = self._start_slot[state.z]  # [R], -1 where the start is outside the window
        rows = np.flatnonzero(slot >= 0)
        out = np.zeros(state.mass.shape[:2], dtype=state.mass.dtype)
        out[rows] = state.alpha[rows[:, None], slot[rows, None], self._theta[None], self._full[None]]
        return out

    def step(self, state: ExactState, z_next: np.ndarray, action: np.ndarray | None) -> tuple[ExactState, np.ndarray]:
        r, k, n_theta, n_masks = state.alpha.shape
        z, z_next = state.z, np.asarray(z_next, dtype=np.int64)
        slot = z * _N_SLOTS + (_N_SLOTS - 1 if action is None else np.asarray(action, dtype=np.int64))
        # rows of the exit table: [R, K·K], window cell j of z' from window cell i of z
        exits = (slot * (k * _N_EXITS))[:, None] + self._pair[z * self._n[2] + z_next]
        alpha = np.empty_like(state.alpha)
        tm = n_theta * n_masks
        # the chunks holding a recording whose next window has an injury site: the others skip the rescue
        rescuing = set((np.flatnonzero(self._near_site[z_next]) // _CHUNK).tolist())
        for lo in range(0, r, _CHUNK):  # chunks of recordings whose arrays stay in cache
            rows = slice(lo, lo + _CHUNK)
            ex = exits[rows]
            n = len(ex)
            # (II) and the move: the mass each (j, i) pair carries, [n, K, K, Θ·M], summed over i
            flow = self._exit_rows[ex.ravel()].reshape(n, k, k, tm)
            pre = np.einsum("njix,nix->njx", flow, state.alpha[rows].reshape(n, k, tm)).reshape(n, k, n_theta, n_masks)
            # (I) O(z_{k+1} | p') and rescue
            zn = z_next[rows]
            out = np.multiply(pre, self._gain[zn], out=alpha[rows])
            if lo // _CHUNK not in rescuing:
                continue
            for flip, near, rescue in self._rescue:
                i = np.flatnonzero(near[zn])
                if len(i):
                    out[i] += pre[i][..., flip] * rescue[zn[i]]
        return self._normalise(alpha, z_next)

    def _live_mass(self, state: ExactState) -> np.ndarray:
        """[R, Θ, M] the mass on states that have not ended, summed over the window directly: ``mass`` minus
        the terminal mass cancels to rounding noise once nearly every path has ended (in float32 at ~1e-7)."""
        return np.einsum("rktm,rktm->rtm", state.alpha, self._live_dt[state.z])

    def action_probs(self, state: ExactState) -> np.ndarray:
        w = self._live_mass(state)  # [R, Θ, M] the paths that have not ended
        tot = w @ self._ones  # [R, Θ]
        gone = tot <= 0
        if gone.any():  # no path left under θ: the rescued sets count alike
            w[gone] = 1.0 / w.shape[2]
            tot[gone] = 1.0
        # Σ_m w π over [R, A, M, Θ]: einsum's inner loops then run over Θ, not over the 4 masks
        act = np.einsum("ramt,rmt->rat", self._pi_dt[state.z], np.ascontiguousarray(w.transpose(0, 2, 1)))
        act /= tot[:, None, :]
        return act.transpose(0, 2, 1)  # [R, Θ, A]

    def end(self, state: ExactState, terminated: np.ndarray) -> np.ndarray:
        p_term = self._terminal(state).astype(np.float64)  # [R, Θ]
        p_live = self._live_mass(state).sum(axis=2, dtype=np.float64)  # 1 - p_term without the cancellation
        with np.errstate(divide="ignore"):
            return np.log(np.where(terminated[:, None], p_term, p_live).clip(0.0, 1.0))

    def select(self, state: ExactState, rows) -> ExactState:
        return ExactState(state.alpha[rows], state.z[rows], state.mass[rows])
