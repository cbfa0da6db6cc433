"""Which rows of the learned behaviour model the posterior misses: the learned method replayed on fresh
planner recordings with the π_θ of some configurations replaced by the exact filter's next-action prediction
for the same recording (the simulated person's own Boltzmann policy, seen through the exact filter's belief).

Inference marginalises the unobserved action, eq. (13): P(z_{k+1} | Z_0:k, θ) = Σ_a P(z_{k+1} | Z_0:k, a, θ)
π_θ(a | Z_0:k), so the learned predictor is kept and only π changes. Rows replaced:

- ``learned``: none (the learned method itself; checked against ``run_batch``);
- ``every``: every θ (the learned predictor with the person's true behaviour model);
- ``true``: the recording's true θ* only (θ*'s own behaviour fitted perfectly, the competitors as learned);
- ``others``: every θ but θ* (the competitors' behaviour on θ*'s histories fitted perfectly, θ*'s as learned);
- ``uniform``: none of them, π = 1/4 for all (checked against ``trajectory-pi``).

Ground truth chooses the rows, so this is a diagnostic, never an inference method. Prints mean P(true θ)
over steps 1..horizon for each, and its ratio to the exact filter's.

Usage: python benchmarks/behaviour_swap.py --scenario FILE --bank DIR [--episodes 5] [--seed 20251213]
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from inference import run_batch
from inference.methods import make_method
from learned_quality import diagnostic_parser, mean_p_true, planner_recordings
from recorder import load_scenario

ROWS = ("learned", "every", "true", "others", "uniform")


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
        return replace(ls, log_pi=np.log(np.clip(p, 1e-30, None)).transpose(1, 0, 2)), es, p  # log_pi [Θ, R, A]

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


def behaviour_swap(scenario, bank: str | None, episodes: int, seed: int) -> dict:
    """Mean P(true θ) over steps 1..horizon: ``exact``, ``trajectory-pi`` and each of ROWS."""
    recordings = planner_recordings(scenario, episodes, seed)
    blind = [r.without_ground_truth() for r in recordings]  # the methods never see θ

    def score(posteriors):
        return mean_p_true([SimpleNamespace(posterior=p, episode=r) for p, r in zip(posteriors, recordings)],
                           scenario.horizon)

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
    truth = np.array([r.ground_truth.theta for r in recordings])
    for rows in ("true", "others"):  # the rows depend on each recording's θ*: one replay per θ*
        posteriors = [None] * len(recordings)
        for th in np.unique(truth):
            mine = np.flatnonzero(truth == th)
            swap = np.arange(n_theta) == th
            traces = run_batch(Swapped(learned, exact, swap if rows == "true" else ~swap), [blind[i] for i in mine])
            for i, t in zip(mine, traces):
                posteriors[i] = t.posterior
        out[rows] = score(posteriors)
    return out


def main() -> None:
    args = diagnostic_parser(__doc__).parse_args()
    r = behaviour_swap(load_scenario(args.scenario), args.bank, args.episodes, args.seed)
    print(f"{r['recordings']} recordings; mean P(true θ) over steps 1..horizon, and of exact's ({r['exact']:.4f}):")
    print(f"  learned (run_batch)          {r['learned_run_batch']:.4f}  {r['learned_run_batch'] / r['exact']:.3f}")
    print(f"  trajectory-pi (run_batch)    {r['trajectory-pi']:.4f}  {r['trajectory-pi'] / r['exact']:.3f}")
    for rows, label in zip(ROWS, ("no row swapped (learned)", "every θ's π exact", "θ*'s π exact",
                                  "every other θ's π exact", "π uniform")):
        print(f"  {label:<28} {r[rows]:.4f}  {r[rows] / r['exact']:.3f}")


if __name__ == "__main__":
    main()
