"""The exact Bayes filter against brute-force enumeration and hand computation."""

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from inference import ExactMethod, OnlineFilter, run_batch
from recorder import read
from recorder.agents import planner_q
from recorder.agents import boltzmann

SAMPLES = Path(__file__).resolve().parents[1] / "recordings" / "rescue-planner"


def brute_force_likelihood(scenario, z, terminated_end=None, actions=None):
    """P(z_0..z_T | θ) for every θ by enumerating every hidden path (actions and move directions)."""
    w = scenario.world
    pi = boltzmann(planner_q(scenario), scenario.eta)  # [Θ, M, F, A]
    out = np.zeros(scenario.n_theta)
    t_len = len(z) - 1
    for th in range(scenario.n_theta):
        total = 0.0
        for seq in itertools.product(range(4), repeat=2 * t_len):
            pos, mask = w.start, 0
            p = w.obs_probs[th, pos, z[0]]
            for k in range(t_len):
                if p == 0:
                    break
                if pos == w.start and mask == w.full_mask[th]:
                    p = 0.0  # the episode would have ended before z_{k+1}
                    break
                a, d = seq[2 * k], seq[2 * k + 1]
                if actions is not None and a != actions[k]:
                    p = 0.0
                    break
                p *= pi[th, mask, z[k], a] * w.move_probs[a, d]
                pos = w.next_pos[th, pos, d]
                mask |= w.site_bit[th, pos]
                p *= w.obs_probs[th, pos, z[k + 1]]
            if p and terminated_end is not None:
                term = pos == w.start and mask == w.full_mask[th]
                p *= term if terminated_end else not term
            total += p
        out[th] = total
    return out


@pytest.mark.parametrize("length", [1, 2, 3])
def test_matches_brute_force(tiny, tiny_recordings, length):
    """Posterior and evidence agree with enumeration over all hidden paths to 1e-9 on a 3×3 maze (the
    filter in float64; the float32 default is checked against it below)."""
    method = ExactMethod(tiny, dtype=np.float64)
    for path in tiny_recordings[:6]:
        ep = read(path)
        z = tiny.world.index_of[ep.observations[: length + 1, 0], ep.observations[: length + 1, 1]]
        lik = brute_force_likelihood(tiny, z)
        f = OnlineFilter(method)
        for k in range(length + 1):
            post = f.update(tuple(ep.observations[k]))
        assert np.allclose(post.posterior, lik / lik.sum(), atol=1e-9, rtol=0)
        log_evidence = f._belief.cum[0] - np.log(1 / tiny.n_theta)  # the filter's sum holds the uniform prior
        assert np.allclose(log_evidence[lik > 0], np.log(lik[lik > 0]), atol=1e-9, rtol=0)


def test_end_and_actions_match_brute_force(tiny, tiny_recordings):
    """Conditioning on how the episode ended and on recorded actions matches enumeration too."""
    method = ExactMethod(tiny, dtype=np.float64)
    checked = 0
    for path in tiny_recordings[:6]:
        full = read(path)
        ep = replace(full, observations=full.observations[:4], actions=full.actions[:3])
        z = tiny.world.index_of[ep.observations[:, 0], ep.observations[:, 1]]
        for reason in ("terminated", "truncated"):
            lik = brute_force_likelihood(tiny, z, terminated_end=reason == "terminated", actions=ep.actions)
            if lik.sum() == 0:
                continue
            trace = run_batch(method, [replace(ep, end_reason=reason)], use_actions=True)[0]
            assert np.allclose(trace.posterior[-1], lik / lik.sum(), atol=1e-9, rtol=0)
            checked += 1
    assert checked >= 6


class DenseExact:
    """The exact filter as a dense reading of the forward recursion: α [Θ, R, M, F] over every cell, the
    move a [F, 4F] matrix per θ (the implementation before the sparse window; the reference here)."""

    def __init__(self, scenario, behaviour="boltzmann"):
        from inference.exact import ExactMethod

        fast = ExactMethod(scenario, behaviour=behaviour)
        self.scenario, self.name, w = scenario, fast.name, scenario.world
        n_theta, n_free = w.wall.shape
        self._pi = fast._pi  # [Z, Θ, M, A]
        g = np.zeros((n_theta, n_free, 4, n_free))
        t, p, d = np.meshgrid(np.arange(n_theta), np.arange(n_free), np.arange(4), indexing="ij")
        g[t, p, d, w.next_pos] = 1.0
        self._trans = np.einsum("ad,tpdq->tpaq", w.move_probs, g)  # [Θ, F, A, F]
        self._obs = w.obs_probs.transpose(0, 2, 1)  # [Θ, z, p]
        self._term = w.terminal()[:, None]  # [Θ, 1, M, F]

    def start(self, z0):
        w = self.scenario.world
        alpha = np.zeros((self.scenario.n_theta, len(z0), w.n_masks, w.n_free))
        alpha[:, :, 0, w.start] = self._obs[:, z0, w.start]
        return self._normalise(alpha, z0)

    def _normalise(self, alpha, z):
        c = alpha.sum(axis=(2, 3))
        with np.errstate(divide="ignore"):
            return (alpha / np.where(c > 0, c, np.inf)[:, :, None, None], z), np.log(c).T

    def step(self, state, z_next, action):
        alpha, z = state
        w = self.scenario.world
        live = np.where(self._term, 0.0, alpha)
        pi = self._pi[z].transpose(1, 0, 2, 3)  # [Θ, R, M, A]
        if action is not None:
            pi = pi * (np.arange(4) == action[None, :, None, None])
        moved = np.einsum("trmp,tpaq,trma->trmq", live, self._trans, pi)
        out = moved.copy()
        masks = np.arange(w.n_masks)
        for j in range(len(w.sites_rc)):  # entering site j with an injury: mask m' gathers m' ^ b_j
            b = 1 << j
            for th in range(self.scenario.n_theta):
                for f in np.flatnonzero(w.site_bit[th] == b):
                    col = moved[th, :, :, f]
                    out[th, :, :, f] = np.where((masks & b) != 0, col + col[:, masks ^ b], 0.0)
        return self._normalise(out * self._obs[:, z_next][:, :, None, :], z_next)

    def action_probs(self, state):
        w = np.where(self._term, 0.0, state[0]).sum(axis=3)
        tot = w.sum(axis=2, keepdims=True)
        w = np.where(tot > 0, w / np.where(tot > 0, tot, 1.0), 1.0 / w.shape[2])
        return np.einsum("trm,rtma->rta", w, self._pi[state[1]])

    def end(self, state, terminated):
        p_term = np.where(self._term, state[0], 0.0).sum(axis=(2, 3)).T
        with np.errstate(divide="ignore"):
            return np.log(np.where(terminated[:, None], p_term, 1.0 - p_term).clip(0.0, 1.0))

    def select(self, state, rows):
        return state[0][:, rows], state[1][rows]


@pytest.mark.parametrize("behaviour", ["boltzmann", "uniform"])
@pytest.mark.parametrize("use_actions", [False, True])
def test_sparse_window_equals_dense_reference(rescue, rescue_recordings, behaviour, use_actions):
    """The windowed filter gives the dense recursion's posteriors, evidence and action predictions to 1e-9
    (in float64)."""
    eps = [read(p) for p in rescue_recordings[:12]]
    fast = run_batch(ExactMethod(rescue, behaviour=behaviour, dtype=np.float64), eps, use_actions=use_actions,
                     block_size=5)
    slow = run_batch(DenseExact(rescue, behaviour), eps, use_actions=use_actions)
    for a, b in zip(fast, slow):
        assert np.allclose(a.posterior, b.posterior, atol=1e-9, rtol=0)
        assert np.allclose(a.log_evidence, b.log_evidence, atol=1e-9, rtol=0)
        assert np.allclose(a.theta_action_probs, b.theta_action_probs, atol=1e-9, rtol=0)


@pytest.mark.parametrize("behaviour", ["boltzmann", "uniform"])
@pytest.mark.parametrize("use_actions", [False, True])
def test_float32_equals_float64(rescue, rescue_recordings, behaviour, use_actions):
    """The default float32 messages give the float64 filter's posteriors and action predictions to 1e-5 and
    its log evidence to 1e-4 (measured: 3e-7, 1.4e-7 and 3.5e-6 over ~50 steps; messages are normalised every
    step, so float32 rounding adds ~1e-7 relative per step and only the float64 sums of the logs grow). Action
    predictions are compared where an action follows (steps < T): after a terminal end the prediction is
    conditioned on the episode not having ended, which can have probability below float32's range (~1e-40)."""
    eps = [read(p) for p in rescue_recordings] + [read(p) for p in sorted(SAMPLES.glob("*.mcap"))]
    f32 = run_batch(ExactMethod(rescue, behaviour=behaviour), eps, use_actions=use_actions)
    f64 = run_batch(ExactMethod(rescue, behaviour=behaviour, dtype=np.float64), eps, use_actions=use_actions)
    for a, b in zip(f32, f64):
        assert np.allclose(a.posterior, b.posterior, atol=1e-5, rtol=0)
        assert np.allclose(a.theta_action_probs[:-1], b.theta_action_probs[:-1], atol=1e-5, rtol=0)
        assert np.allclose(a.log_evidence, b.log_evidence, atol=1e-4, rtol=0)


def test_an_all_but_ruled_out_action_keeps_the_posterior_finite(rescue, tmp_path):
    """A random agent's actions observed under a near-greedy person (η 60): some steps' likelihood under
    a θ is a float32 denormal, whose inverse overflows. The filter normalises those apart and still gives
    the float64 filter's posteriors (measured 4.5e-7; before, 30 of the 64 posteriors held NaN)."""
    from recorder import make_agent, record

    paths = record(rescue, make_agent("random", rescue), list(range(rescue.n_theta)), 2, 5, tmp_path, {"test": True})
    eps = [read(p) for p in paths]
    with np.errstate(over="raise", invalid="raise"):
        f32 = run_batch(ExactMethod(rescue, eta=60.0), eps, use_actions=True)
    f64 = run_batch(ExactMethod(rescue, eta=60.0, dtype=np.float64), eps, use_actions=True)
    for a, b in zip(f32, f64, strict=True):
        assert np.isfinite(a.posterior).all()
        assert np.allclose(a.posterior.sum(axis=1), 1.0, atol=1e-5)
        assert np.allclose(a.posterior, b.posterior, atol=1e-5, rtol=0)
    state, ll = ExactMethod(rescue).start(np.array([], dtype=np.int64))  # no recordings: empty, as before the check
    assert ll.shape == (0, rescue.n_theta) and state.alpha.shape[0] == 0


# A drqn recording of `rescue` (θ 24, the shipped bank's agent at seed 20251213, episode 1; free-cell indices):
# at step 57 it is back at the start with the exit's paths holding all but ~1e-33 of the mass under every θ
# still possible (the episode would have ended had both injuries been rescued), and it goes on.
_UNDERFLOW_Z = [0, 2, 7, 1, 2, 3, 4, 4, 5, 11, 11, 16, 23, 22, 21, 20, 21, 20, 21, 20, 20, 20, 15, 14, 13, 18, 18, 24, 28,
                29, 24, 18, 13, 14, 15, 20, 21, 22, 23, 16, 11, 9, 9, 5, 4, 8, 3, 2, 1, 0, 1, 1, 6, 8, 7, 2, 1, 0, 0, 0,
                1, 2, 7, 7, 2, 7, 2, 7, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 6, 7, 2, 7, 6, 1,
                1, 6, 6, 6, 7, 2]
_UNDERFLOW_A = [3, 3, 0, 3, 3, 3, 0, 3, 1, 1, 1, 1, 2, 2, 2, 0, 2, 0, 2, 0, 0, 0, 2, 2, 1, 1, 1, 1, 1, 0, 0, 0, 3, 3, 1, 3,
                3, 3, 0, 0, 0, 0, 0, 2, 2, 2, 2, 2, 2, 3, 0, 1, 3, 1, 0, 1, 2, 1, 0, 0, 3, 1, 1, 0, 1, 0, 1, 2, 0, 2, 2,
                1, 1, 0, 2, 1, 0, 1, 1, 0, 2, 1, 3, 0, 1, 0, 3, 0, 1, 0, 0, 1, 2, 0, 0, 1, 1, 1, 3, 0]


def test_a_path_float32_loses_is_replayed_in_float64(rescue):
    """A valid recording whose only surviving paths fall below float32's range within one step: the
    float32 filter alone finds no θ that explains it, so a batched replay redoes that recording in
    float64 (the method's ``precise``), beside a recording float32 handles, which stays as it was; a
    recording that is impossible in float64 too is still an error naming it."""
    from recorder import topics
    from recorder.recording import Episode, RecordingError

    world = rescue.world
    obs = world.cells_rc[np.array(_UNDERFLOW_Z)]
    ep = Episode("underflow.mcap", rescue, obs, np.array(_UNDERFLOW_A), topics.TRUNCATED, {}, None, False)
    fast = ExactMethod(rescue)
    state, cum = fast.start(np.array(_UNDERFLOW_Z[:1]))
    for k, a in enumerate(_UNDERFLOW_A[:59], start=1):
        state, ll = fast.step(state, np.array(_UNDERFLOW_Z[k: k + 1]), np.array([a]))
        cum = cum + ll
    assert not np.isfinite(cum).any()  # float32 alone: every θ gone by step 59
    precise = fast.precise()
    assert precise.dtype == np.float64 and precise.precise() is None and fast.precise() is precise
    other = read(sorted(Path(__file__).parent.parent.joinpath("recordings").rglob("*.mcap"))[0])
    alone = run_batch(fast, [other], use_actions=True)[0]
    trace, beside = run_batch(fast, [ep, other], use_actions=True)
    direct = run_batch(precise, [ep], use_actions=True)[0]
    assert np.isfinite(trace.log_evidence).all() and np.allclose(trace.posterior.sum(axis=1), 1)
    assert np.array_equal(trace.posterior, direct.posterior)
    assert trace.posterior[-1, 24] > 0.99  # the configuration that made it
    assert np.array_equal(beside.posterior, alone.posterior)
    live = OnlineFilter(fast)  # a live session does the same: replays its steps in float64 once
    for k, cell in enumerate(obs):
        step = live.update(cell, None if k == 0 else _UNDERFLOW_A[k - 1])
    assert live.method is precise and np.allclose(step.posterior, direct.posterior[-1], atol=1e-12)
    far = world.cells_rc[[0, 0, 29]]  # the start, then the far corner one step later
    wrong = Episode("wrong.mcap", rescue, far, np.array([0, 0]), topics.TRUNCATED, {}, None, False)
    with pytest.raises(RecordingError, match="wrong.mcap: step 2"):
        run_batch(fast, [wrong], use_actions=True)
