"""Which rows of the learned behaviour model the posterior misses: the learned method replayed on fresh
planner recordings with the π_θ of some configurations replaced by the exact filter's next-action prediction
for the same recording (the simulated person's own Boltzmann policy, seen through the exact filter's belief).

Inference marginalises the unobserved action, eq. (13): P(z_{k+1} | Z_0:k, θ) = Σ_a P(z_{k+1} | Z_0:k, a, θ)
π_θ(a | Z_0:k), so the learned predictor is kept and only π changes. Rows replaced:

- ``learned``: none (the learned method itself; checked against ``run_batch``);
- ``every``: every θ (the learned predictor with the person's true behaviour model);
- ``true``: the recording's true θ* only (θ*'s own behaviour fitted perfectly, the competitors as learned);
- ``others``: every θ but θ* (the competitors' behaviour on θ*'s histories fitted perfectly, θ*'s as learned);
- ``uniform``: none of them, π = 1/4 for all (checked against ``trajectory-pi``);
- ``tied``: the learned rows of the θ' whose exact next-action prediction is within total variation 0.1 of
  θ*'s set to the learned θ*'s row (ties the learned model should not break: what over-differentiated
  competitors cost);
- ``sharp``: the rows of the θ' whose exact prediction is 0.3 or more from θ*'s set to exact (differences the
  learned model should not blur: what under-differentiated competitors cost).

And the other half, the prediction model (I) swapped: P(z_{k+1} | Z_0:k, a, θ) computed exactly (the forward
pass of ``exact-blind``, which knows the maze, the noise and θ but not the behaviour), mixed by eq. (13) with π
from the learned method:

- ``predictor``: the exact (I) with the learned π_θ (the learned behaviour model with a perfect predictor);
- ``factorised``: the exact (I) with the exact filter's next-action prediction in every row: eq. (13) with
  both halves exact, the most a method of this form can reach (it differs from the exact filter only in
  that π enters as the person's next-action prediction given Z_0:k, not jointly with the hidden state);
- ``predictor-uniform``: the exact (I) with π = 1/4 (checked against ``exact-blind``).

Ground truth chooses the rows, so this is a diagnostic, never an inference method. Prints mean P(true θ)
over steps 1..horizon for each, and its ratio to the exact filter's.

Usage: python benchmarks/behaviour_swap.py --scenario FILE --bank DIR [--episodes 5] [--seed 20251213]
    [--without-theta-star]
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from inference import run_batch
from inference.methods import make_method
from learned_quality import diagnostic_parser, mean_p_true, planner_recordings
from recorder import load_scenario

ROWS = ("learned", "every", "true", "others", "uniform", "tied", "sharp")
TIED, SHARP = 0.1, 0.3  # total variation from θ*'s exact next-action prediction of the rows ``tied`` / ``sharp`` swap
PREDICTOR_ROWS = ("predictor", "factorised", "predictor-uniform")


def with_pi(state, p: np.ndarray):
    """The learned method's ``state`` with π_θ replaced by ``p`` [R, Θ, A] (the log π [Θ, R, A] that its next
    eq. (13) step reads)."""
    return replace(state, log_pi=np.log(np.clip(p, 1e-30, None)).transpose(1, 0, 2))


class Swapped:
    """The learned method as a :class:`inference.engine.Method` whose π_θ rows ``rows`` [Θ] (bool) are the exact
    filter's next-action prediction, or π = 1/4 everywhere for ``rows`` None. The engine replays it as it
    does any method; the state carries both methods' states and the step's mixed π, computed once."""

    name = "swapped"

    def __init__(self, learned, exact, rows: np.ndarray | None):
        self.learned, self.rows, self.scenario = learned, rows, learned.scenario
        self.exact = exact if rows is not None and rows.any() else None  # not stepped where no row needs it
        self.max_block = learned.max_block

    def _with_pi(self, ls, es):
        p = self.learned.action_probs(ls)  # [R, Θ, A]
        if self.rows is None:
            p = np.full_like(p, 0.25)
        elif self.exact is not None:
            p = np.where(self.rows[None, :, None], self.exact.action_probs(es), p)
        return with_pi(ls, p), es, p

    def start(self, z0):
        ls, ll = self.learned.start(z0)
        return self._with_pi(ls, None if self.exact is None else self.exact.start(z0)[0]), ll

    def step(self, state, z_next, action):
        ls, es, _ = state
        ls, ll = self.learned.step(ls, z_next, action)  # eq. (13) with the state's (mixed) log π
        return self._with_pi(ls, None if es is None else self.exact.step(es, z_next, None)[0]), ll

    def action_probs(self, state):
        return state[2]

    def end(self, state, terminated):
        return self.learned.end(state[0], terminated)

    def select(self, state, rows):
        ls, es, p = state
        return self.learned.select(ls, rows), None if es is None else self.exact.select(es, rows), p[rows]


class Compared(Swapped):
    """:class:`Swapped` with the rows chosen per step by how far each θ's exact next-action prediction is
    from the true θ*'s (a diagnostic that reads θ*): ``tied`` sets the learned rows within ``TIED`` of it
    to the learned θ*'s row, ``sharp`` sets the rows ``SHARP`` or more from it to exact."""

    def __init__(self, learned, exact, theta_star: int, mode: str):
        super().__init__(learned, exact, np.ones(learned.scenario.n_theta, bool))
        self.theta_star, self.mode = theta_star, mode

    def _with_pi(self, ls, es):
        pl, pe = self.learned.action_probs(ls), self.exact.action_probs(es)  # [R, Θ, A]
        tv = 0.5 * np.abs(pe - pe[:, self.theta_star, None]).sum(-1, keepdims=True)
        if self.mode == "tied":
            p = np.where(tv < TIED, pl[:, self.theta_star, None], pl)
        else:
            p = np.where(tv >= SHARP, pe, pl)
        return with_pi(ls, p), es, p


class ExactPrediction:
    """The prediction model (I) of the exact filter with the π_θ of another method (``behaviour``: any method
    with ``action_probs``), as a :class:`inference.engine.Method`. Per step, eq. (13):
    P(z_{k+1} | Z, θ) = Σ_a π_θ(a | Z) P(z_{k+1} | Z, a, θ), each term from one step of the ``exact-blind``
    forward pass with the action given (its uniform 1/4 divided out), and its belief the same mixture."""

    name = "exact-prediction"

    def __init__(self, behaviour, scenario):
        self.behaviour, self.scenario = behaviour, scenario
        self.blind = make_method("exact-blind", scenario)
        if hasattr(behaviour, "max_block"):
            self.max_block = behaviour.max_block

    def start(self, z0):
        bs, _ = self.behaviour.start(z0)
        es, ll = self.blind.start(z0)
        return (bs, es), ll

    def step(self, state, z_next, action):
        bs, es = state
        pi = self.behaviour.action_probs(bs)  # [R, Θ, A]
        z_next = np.asarray(z_next, dtype=np.int64)
        steps = [self.blind.step(es, z_next, np.full(len(z_next), a)) for a in range(pi.shape[2])]
        ll = np.stack([s[1] for s in steps])  # [A, R, Θ] log (1/4 · P(z' | Z, a, θ))
        if action is not None:  # the action observed: its own term alone
            ll = np.where(np.arange(len(steps))[:, None, None] == np.asarray(action)[None, :, None], ll, -np.inf)
        # the terms' weights π_θ(a) P(z' | Z, a, θ) in float64, scaled by their largest and normalised, so that
        # the mixed float32 belief's mass is near 1 (a clipped π of 1e-30 would leave it far below, with
        # float32's precision lost on the way)
        log_w = np.log(np.clip(pi.transpose(2, 0, 1), 1e-30, None)) + ll
        top = log_w.max(axis=0)  # [R, Θ]
        finite = np.isfinite(top)
        w = np.exp(log_w - np.where(finite, top, 0.0)[None])  # 0 on the impossible terms
        total = w.sum(axis=0)  # >= 1 where finite
        w /= np.where(finite, total, 1.0)[None]
        alpha = sum(w[a][:, None, :, None].astype(s[0].alpha.dtype) * s[0].alpha for a, s in enumerate(steps))
        es, ll_mix = self.blind._normalise(alpha, z_next)
        bs, _ = self.behaviour.step(bs, z_next, action)
        with np.errstate(divide="ignore"):
            out = top + np.log(np.where(finite, total, 1.0)) + ll_mix + np.log(4.0)
        return (bs, es), np.where(finite, out, -np.inf)

    def action_probs(self, state):
        return self.behaviour.action_probs(state[0])

    def end(self, state, terminated):
        return self.blind.end(state[1], terminated)

    def select(self, state, rows):
        return self.behaviour.select(state[0], rows), self.blind.select(state[1], rows)


def behaviour_swap(scenario, bank: str | None, episodes: int, seed: int, theta_star: bool = True) -> dict:
    """Mean P(true θ) over steps 1..horizon: ``exact``, ``trajectory-pi``, ``exact-blind``, each of ROWS
    (without ``true`` and ``others`` where not ``theta_star``: they take one replay per θ*) and of
    PREDICTOR_ROWS."""
    recordings = planner_recordings(scenario, episodes, seed)
    blind = [r.without_ground_truth() for r in recordings]  # the methods never see θ

    def score(posteriors):
        return mean_p_true(posteriors, recordings, scenario.horizon)

    learned, exact = make_method("learned", scenario, bank=bank), make_method("exact", scenario)
    out = {"recordings": len(recordings),
           "exact": score([t.posterior for t in run_batch(exact, blind)]),
           "learned_run_batch": score([t.posterior for t in run_batch(learned, blind)]),
           "trajectory-pi": score([t.posterior for t in run_batch(make_method("trajectory-pi", scenario, bank=bank),
                                                                          blind)])}
    n_theta = scenario.n_theta
    fixed = {"learned": np.zeros(n_theta, bool), "every": np.ones(n_theta, bool), "uniform": None}
    for rows in fixed:
        out[rows] = score([t.posterior for t in run_batch(Swapped(learned, exact, fixed[rows]), blind)])
    out["exact-blind"] = score([t.posterior for t in run_batch(make_method("exact-blind", scenario), blind)])
    for rows, pi in zip(PREDICTOR_ROWS, (learned, Swapped(learned, exact, fixed["every"]), Swapped(learned, exact, None))):
        out[rows] = score([t.posterior for t in run_batch(ExactPrediction(pi, scenario), blind)])
    truth = np.array([r.ground_truth.theta for r in recordings])
    for rows in ("true", "others", "tied", "sharp") if theta_star else ():  # rows by each recording's θ*: a replay per θ*
        posteriors = [None] * len(recordings)
        for th in np.unique(truth):
            mine = np.flatnonzero(truth == th)
            swap = np.arange(n_theta) == th
            method = (Compared(learned, exact, int(th), rows) if rows in ("tied", "sharp")
                      else Swapped(learned, exact, swap if rows == "true" else ~swap))
            traces = run_batch(method, [blind[i] for i in mine])
            for i, t in zip(mine, traces):
                posteriors[i] = t.posterior
        out[rows] = score(posteriors)
    return out


def main() -> None:
    parser = diagnostic_parser(__doc__)
    parser.add_argument("--without-theta-star", action="store_true",
                        help="skip the θ*-row and every-other-row swaps (one replay per θ*: slow at hundreds of θ)")
    args = parser.parse_args()
    r = behaviour_swap(load_scenario(args.scenario), args.bank, args.episodes, args.seed,
                       theta_star=not args.without_theta_star)
    print(f"{r['recordings']} recordings; mean P(true θ) over steps 1..horizon, and of exact's ({r['exact']:.4f}):")
    print(f"  learned (run_batch)          {r['learned_run_batch']:.4f}  {r['learned_run_batch'] / r['exact']:.3f}")
    print(f"  trajectory-pi (run_batch)    {r['trajectory-pi']:.4f}  {r['trajectory-pi'] / r['exact']:.3f}")
    for rows, label in zip(ROWS, ("no row swapped (learned)", "every θ's π exact", "θ*'s π exact",
                                  "every other θ's π exact", "π uniform", f"ties kept (exact TV < {TIED:g})",
                                  f"differences kept (TV >= {SHARP:g})")):
        if rows in r:
            print(f"  {label:<28} {r[rows]:.4f}  {r[rows] / r['exact']:.3f}")
    print("  the exact prediction model (I):")
    for rows, label in zip(("exact-blind",) + PREDICTOR_ROWS, ("exact-blind (run_batch)", "with the learned π",
                                                               "with every θ's π exact", "with π uniform")):
        print(f"  {label:<28} {r[rows]:.4f}  {r[rows] / r['exact']:.3f}")


if __name__ == "__main__":
    main()
