"""Whether the learned behaviour model's miss is a draw or a bias: the learned method replayed on fresh planner
recordings with π_θ averaged over several banks of one scenario (each trained with another seed or budget),
beside the prediction model (I) of the first bank.

If each bank's π_θ were the person's plus an error of its own draw, the average would be closer to the person's
than a bank alone and score above every bank; if the banks share their error, it scores like one of them.
Two averages:

- ``geometric``: softmax(η · mean over banks of Q_θ), the Boltzmann policy of the averaged Q (the renormalised
  geometric mean of the banks' π_θ);
- ``mixture``: the mean of the banks' π_θ.

Prints mean P(true θ) over steps 1..horizon for the exact filter, each bank and each average, each ratio to
exact with its 95 % interval over recordings.

Usage: python benchmarks/behaviour_ensemble.py --scenario FILE --bank DIR DIR [DIR ...] [--episodes 5]
    [--seed 20251213]
"""

from __future__ import annotations

import numpy as np

from behaviour_swap import with_pi
from inference import run_batch
from inference.methods import make_method
from learned_quality import diagnostic_parser, p_true_scores, planner_recordings, ratio_text
from recorder import load_scenario

MODES = ("geometric", "mixture")


class Averaged:
    """The learned method of ``methods[0]`` as a :class:`inference.engine.Method` whose π_θ is the average
    (``mode``: one of MODES) of every method's π_θ on the same history. The state is every method's state,
    the first carrying the averaged log π that its eq. (13) step reads."""

    name = "averaged"

    def __init__(self, methods, mode: str):
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
        self.methods, self.mode = methods, mode
        self.scenario = methods[0].scenario
        self.max_block = min(m.max_block for m in methods)

    def _averaged(self, states):
        probs = np.stack([m.action_probs(s) for m, s in zip(self.methods, states)])  # [B, R, Θ, A]
        if self.mode == "geometric":  # log π = η Q − logsumexp: the mean of the logs is η · mean Q, renormalised
            lp = np.log(np.clip(probs, 1e-30, None)).mean(axis=0)
            lp -= lp.max(axis=-1, keepdims=True)
            p = np.exp(lp)
            p /= p.sum(axis=-1, keepdims=True)
        else:
            p = probs.mean(axis=0)
        return (with_pi(states[0], p), *states[1:])

    def start(self, z0):
        out = [m.start(z0) for m in self.methods]
        return self._averaged([s for s, _ in out]), out[0][1]

    def step(self, state, z_next, action):
        out = [m.step(s, z_next, action) for m, s in zip(self.methods, state)]  # the first's step reads its log π
        return self._averaged([s for s, _ in out]), out[0][1]

    def action_probs(self, state):
        return self.methods[0].action_probs(state[0])

    def end(self, state, terminated):
        return self.methods[0].end(state[0], terminated)

    def select(self, state, rows):
        return tuple(m.select(s, rows) for m, s in zip(self.methods, state))


def behaviour_ensemble(scenario, banks: list[str | None], episodes: int, seed: int) -> dict:
    """Per-recording scores [R] (mean P(true θ) over steps 1..horizon) of ``exact``, of each bank (keys
    ``bank0``, ``bank1``, …) and of each of MODES; ``theta``: each recording's true θ, for the intervals."""
    recordings = planner_recordings(scenario, episodes, seed)
    blind = [r.without_ground_truth() for r in recordings]  # the methods never see θ

    def scores(method):
        return p_true_scores([t.posterior for t in run_batch(method, blind)], recordings, scenario.horizon)

    learned = [make_method("learned", scenario, bank=b) for b in banks]
    out = {"theta": np.array([r.ground_truth.theta for r in recordings]), "exact": scores(make_method("exact", scenario))}
    for i, m in enumerate(learned):
        out[f"bank{i}"] = scores(m)
    for mode in MODES:
        out[mode] = scores(Averaged(learned, mode))
    return out


def main() -> None:
    args = diagnostic_parser(__doc__, banks=True).parse_args()
    r = behaviour_ensemble(load_scenario(args.scenario), args.bank, args.episodes, args.seed)
    exact, theta = r["exact"], r["theta"]
    print(f"{len(exact)} planner recordings; mean P(true θ) over steps 1..horizon, and of exact's ({exact.mean():.4f}):")
    for i, bank in enumerate(args.bank):
        print(f"  {bank:<40} {r[f'bank{i}'].mean():.4f}  {ratio_text(r[f'bank{i}'], exact, theta)}")
    for mode in MODES:
        print(f"  {mode + ' average of π_θ':<40} {r[mode].mean():.4f}  {ratio_text(r[mode], exact, theta)}")


if __name__ == "__main__":
    main()
