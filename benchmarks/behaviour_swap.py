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
import torch

from inference import run_batch
from inference.engine import observation_indices
from inference.methods import make_method
from learned_quality import diagnostic_parser, mean_p_true, planner_recordings
from recorder import load_scenario, topics

ROWS = ("learned", "every", "true", "others", "uniform")


def swapped_posteriors(learned, exact, recordings, rows: str) -> list[np.ndarray]:
    """The posterior [T+1, Θ] of each recording under the learned method with the π rows ``rows`` (one of
    ROWS) taken from ``exact``; all recordings in one batch, sorted by length as the engine does."""
    n_theta = learned.scenario.n_theta
    order = np.argsort([-r.n_steps for r in recordings], kind="stable")
    recs = [recordings[i] for i in order]
    lengths = np.array([r.n_steps for r in recs])
    z = np.zeros((len(recs), lengths.max() + 1), dtype=np.int64)
    for i, r in enumerate(recs):
        z[i, : r.n_steps + 1] = observation_indices(r, learned.scenario)
    swap = {"learned": np.zeros((len(recs), n_theta), bool), "every": np.ones((len(recs), n_theta), bool),
            "uniform": None}.get(rows)
    if rows in ("true", "others"):
        swap = np.zeros((len(recs), n_theta), bool)
        swap[np.arange(len(recs)), [r.ground_truth.theta for r in recs]] = True
        swap = swap if rows == "true" else ~swap
    known = np.isin([r.end_reason for r in recs], (topics.TERMINATED, topics.TRUNCATED))
    terminated = np.array([r.end_reason == topics.TERMINATED for r in recs])

    ls, ll = learned.start(z[:, 0])
    es, _ = exact.start(z[:, 0])
    cum = np.zeros((z.shape[1], len(recs), n_theta))
    cum[0] = ll
    with torch.inference_mode():
        for k in range(1, z.shape[1]):
            live = int((lengths >= k).sum())
            if live < ls.base.shape[2]:
                ls, es = learned.select(ls, slice(0, live)), exact.select(es, slice(0, live))
            p = learned.action_probs(ls)  # [R, Θ, A]
            if swap is None:
                p = np.full_like(p, 0.25)
            elif swap.any():
                p = np.where(swap[:live, :, None], exact.action_probs(es), p)
            ls = replace(ls, log_pi=np.log(np.clip(p, 1e-30, None)).transpose(1, 0, 2))  # [Θ, R, A]
            es, _ = exact.step(es, z[:live, k], None)
            ls, ll = learned.step(ls, z[:live, k], None)
            ends = np.flatnonzero((lengths[:live] == k) & known[:live])
            if len(ends):
                ll[ends] += learned.end(learned.select(ls, ends), terminated[ends])
            cum[k, :live] = cum[k - 1, :live] + ll
    out = [None] * len(recs)
    for i, j in enumerate(order):
        c = cum[: lengths[i] + 1, i]
        p = np.exp(c - c.max(axis=1, keepdims=True))
        out[j] = p / p.sum(axis=1, keepdims=True)
    return out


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
    for rows in ROWS:
        out[rows] = score(swapped_posteriors(learned, exact, recordings, rows))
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
