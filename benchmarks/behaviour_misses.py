"""Where a bank's learned π_θ misses the simulated person: the actions of fresh planner recordings to which
the learned behaviour model under the true θ* gives less than e^-3, broken down by what the person knew.

The planner acts by softmax(η Q*_θ(z, m, ·)) at its reading z and rescued set m; the DRQN sees only the
readings. Two explanations of a miss that would not be the DRQN's fault, each checked with the exact filter
under θ* (the ideal observer of the same recording, run step by step):

- the rescued set m is hidden from the DRQN but known to the person: where the filter is unsure of m, the
  DRQN's Q(h) may be a compromise between "go back" and "go on" (rows by the filter's max_m P(m | Z, θ*));
- the person trusts the reading, the DRQN its history: where the reading is wrong, the two may disagree
  (rows by whether the reading is the true cell and whether the filter puts ≥ 0.9 on it).

Then, at the misses where the reading is right and the filter sure of it: how often the DRQN's greedy
action under θ* is the planner's likely action (probability > 0.5) under some other configuration θ'
(against a random other action as the control), and how often the learned π under some θ' gives the
planner's action more than 0.2: the DRQN has learned the behaviour but attached it to other θ. Last, how
far the learned next-action prediction is from the exact one (total variation) under θ* and under the
other configurations, whose DRQNs are read on histories of θ*, not of their own θ; and the behaviour
evidence for θ*, log π_θ*(a) - log mean_θ π_θ(a) per step, learned and exact (what the actions alone say
for the true configuration against all of them).

Usage: python benchmarks/behaviour_misses.py --scenario FILE --bank DIR [--episodes 5] [--seed 20251213]
"""

from __future__ import annotations

import numpy as np

from inference import run_batch
from inference.engine import observation_indices
from inference.methods import make_method
from learned_quality import diagnostic_parser, planner_recordings
from recorder import load_scenario

MISS = -3.0  # log π below which an action counts as missed


def exact_beliefs(method, episode, z: np.ndarray):
    """Per acted step k of one recording (readings ``z``, free-cell indices), under the true θ: the exact
    filter's max_m P(m | Z_0:k, a_0:k-1) and its P(the person stands on the reading z_k), both [K]."""
    a, th = np.asarray(episode.actions), episode.ground_truth.theta
    m_sure, on_reading = np.empty(len(a)), np.empty(len(a))
    state, _ = method.start(z[:1])
    for k in range(len(a)):
        mass = state.mass[0, th]
        m_sure[k] = mass.max() / max(mass.sum(), 1e-30)
        cells = state.alpha[0, :, th].sum(-1)  # [window slots of z_k]
        on_reading[k] = cells[np.flatnonzero(method.window[z[k]] == z[k])[0]] / max(cells.sum(), 1e-30)
        state, _ = method.step(state, z[k + 1:k + 2], a[k:k + 1])
    return m_sure, on_reading


def misses(scenario, bank: str | None, episodes: int, seed: int) -> dict:
    """The figures the script prints, as a dict of arrays with one value per acted step of every recording."""
    recordings = planner_recordings(scenario, episodes, seed)
    blind = [r.without_ground_truth() for r in recordings]  # inference never sees θ
    exact = make_method("exact", scenario)
    learned_traces = run_batch(make_method("learned", scenario, bank=bank), blind)
    exact_traces = run_batch(exact, blind)
    rng, index = np.random.default_rng(seed), scenario.world.index_of
    cols = {k: [] for k in ("log_pi", "log_pi_exact", "m_sure", "on_reading", "right", "greedy_elsewhere",
                            "random_elsewhere", "learned_elsewhere", "tv_true", "tv_other",
                            "evidence", "evidence_exact")}
    for rec, lt, et in zip(recordings, learned_traces, exact_traces, strict=True):
        a, th = np.asarray(rec.actions), rec.ground_truth.theta
        k = np.arange(len(a))
        pl, pe = lt.theta_action_probs[: len(a)], et.theta_action_probs[: len(a)]  # [K, Θ, A]
        z = observation_indices(rec, scenario)
        m_sure, on_reading = exact_beliefs(exact, rec, z)
        true = index[rec.ground_truth.positions[: len(a), 0], rec.ground_truth.positions[: len(a), 1]]
        greedy = pl[:, th].argmax(-1)
        other = (a + rng.integers(1, 4, len(a))) % 4
        cols["log_pi"].append(np.log(pl[k, th, a] + 1e-12))
        cols["log_pi_exact"].append(np.log(pe[k, th, a] + 1e-12))
        cols["m_sure"].append(m_sure)
        cols["on_reading"].append(on_reading)
        cols["right"].append(true == z[: len(a)])
        cols["greedy_elsewhere"].append(pe[k, :, greedy].max(-1) > 0.5)
        cols["random_elsewhere"].append(pe[k, :, other].max(-1) > 0.5)
        cols["learned_elsewhere"].append(pl[k, :, a].max(-1) > 0.2)
        tv = 0.5 * np.abs(pl - pe).sum(-1)  # [K, Θ] total variation of learned and exact next-action predictions
        cols["tv_true"].append(tv[:, th])
        cols["tv_other"].append(np.delete(tv, th, axis=1).mean(1))
        for name, p in (("evidence", pl), ("evidence_exact", pe)):  # log π_θ*(a) - log mean_θ π_θ(a)
            cols[name].append(np.log(p[k, th, a] + 1e-12) - np.log(p[k, :, a].mean(-1) + 1e-12))
    return {name: np.concatenate(v) for name, v in cols.items()}


def main() -> None:
    args = diagnostic_parser(__doc__).parse_args()
    scenario = load_scenario(args.scenario)
    r = misses(scenario, args.bank, args.episodes, args.seed)
    lp, le = r["log_pi"], r["log_pi_exact"]
    missed = lp < MISS
    print(f"{scenario.name}: {scenario.n_theta} configurations, {len(lp)} acted steps of {args.episodes} planner "
          f"recordings per θ (seed {args.seed}); a miss: learned π_θ*(a) < e^{MISS:g} (exact's own in brackets)")

    def row(label: str, s: np.ndarray) -> None:
        if not s.any():
            print(f"  {label:46s} {0.0:6.3f} of steps")
            return
        print(f"  {label:46s} {s.mean():6.3f} of steps  misses {np.mean(missed[s]):.3f} ({np.mean(le[s] < MISS):.3f}),"
              f" < e^-8 {np.mean(lp[s] < -8):.3f}  holds {missed[s].sum() / max(missed.sum(), 1):.3f} of all misses")

    row("all steps", np.ones_like(missed))
    sure = r["m_sure"]
    for lo, hi in ((0.0, 0.9), (0.9, 0.99), (0.99, 1.01)):
        row(f"max_m P(m | Z, θ*) in [{lo:g}, {min(hi, 1):g}{')' if hi < 1 else ']'}", (sure >= lo) & (sure < hi))
    right, on = r["right"], r["on_reading"] >= 0.9
    for label, s in (("reading right, filter on it >= 0.9", right & on), ("reading right, filter on it < 0.9", right & ~on),
                     ("reading wrong, filter on it >= 0.9", ~right & on), ("reading wrong, filter on it < 0.9", ~right & ~on)):
        row(label, s)
    tie = le > np.log(0.3)  # the person's own model gives the action at least 0.3
    print(f"  of the {tie.sum()} steps where the exact π_θ* gives the person's action >= 0.3, the learned gives it "
          f"< e^-3 at {np.mean(missed[tie]):.3f} and < e^-8 at {np.mean(lp[tie] < -8):.3f} (a tie or a sure choice "
          f"the learned model takes as ruled out)")
    known = missed & right & on
    print(f"  at the {known.sum()} misses where the reading is right and the filter sure of it:")
    print(f"    DRQN's greedy action under θ* is the planner's likely action (> 0.5) under some θ': "
          f"{np.mean(r['greedy_elsewhere'][known]):.3f} (a random other action: {np.mean(r['random_elsewhere'][known]):.3f})")
    print(f"    the learned π under some θ' gives the planner's action > 0.2: {np.mean(r['learned_elsewhere'][known]):.3f}")
    print(f"  total variation between the learned and the exact next-action prediction, mean over steps: under θ* "
          f"{r['tv_true'].mean():.3f}, under the other θ' (on θ*'s recordings) {r['tv_other'].mean():.3f}")
    print(f"  behaviour evidence for θ*, mean over steps of log π_θ*(a) - log mean_θ π_θ(a): learned "
          f"{r['evidence'].mean():+.3f} nats, exact {r['evidence_exact'].mean():+.3f}")


if __name__ == "__main__":
    main()
