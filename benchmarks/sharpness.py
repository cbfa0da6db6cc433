"""Whether a learned / exact ratio near or above 1 is sharpness: mean P(true θ), the ratio's score, is not a proper
score, so a posterior sharper than exact's can score above it. On fresh planner recordings (seed 20251213, never
used in training) this prints, for ``exact`` and ``learned``: mean P(true θ) over steps 1..horizon (the tables'
score), its ratio to exact's, the mean largest posterior probability and the mean entropy over the recordings'
steps, and the mean log P(true θ) over those steps (a proper score, which sharpness cannot game); then the exact
posterior raised to powers τ and renormalised, scored as the tables score it.

    python benchmarks/sharpness.py --scenario FILE [--bank DIR] [--episodes 10] [--powers 1.5 2]

(without ``--bank``: the shipped bank, as the other behaviour diagnostics)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from inference import run_batch
from inference.methods import make_method
from learned_quality import diagnostic_parser, p_true_scores, planner_recordings
from recorder import load_scenario


def sharpened(posterior: np.ndarray, power: float) -> np.ndarray:
    """``posterior`` [T+1, Θ] raised to ``power`` and renormalised per step (in logs: no underflow)."""
    log = power * np.log(np.clip(posterior, 1e-300, 1.0))
    log -= log.max(1, keepdims=True)
    e = np.exp(log)
    return e / e.sum(1, keepdims=True)


def sharpness(scenario, bank: Path | str | None, episodes: int = 10, seed: int = 20251213,
              powers: tuple[float, ...] = (1.5, 2.0)) -> dict[str, dict[str, float]]:
    """Per row (``exact``, ``learned``, ``exact^τ``): ``mean_p_true`` (the tables' score), ``of_exact``, and for the
    two methods ``max_p``, ``entropy`` and ``log_p_true`` over the recordings' steps 1.. (each recording's own)."""
    recordings = planner_recordings(scenario, episodes, seed)
    blind = [r.without_ground_truth() for r in recordings]  # inference never sees θ*
    truth = [r.ground_truth.theta for r in recordings]  # scoring only
    posts = {name: [t.posterior for t in run_batch(make_method(name, scenario, bank=bank), blind)]
             for name in ("exact", "learned")}
    posts |= {f"exact^{p:g}": [sharpened(x, p) for x in posts["exact"]] for p in powers}
    score = {name: float(p_true_scores(x, recordings, scenario.horizon).mean()) for name, x in posts.items()}
    rows = {name: {"mean_p_true": s, "of_exact": s / score["exact"]} for name, s in score.items()}
    for name in ("exact", "learned"):
        steps = np.concatenate([x[1:] for x in posts[name]])
        rows[name]["max_p"] = float(steps.max(1).mean())
        rows[name]["entropy"] = float(-(steps * np.log(np.clip(steps, 1e-300, 1.0))).sum(1).mean())
        rows[name]["log_p_true"] = float(np.concatenate(
            [np.log(np.clip(x[1:, t], 1e-300, 1.0)) for x, t in zip(posts[name], truth, strict=True)]).mean())
    return rows


def main() -> None:
    parser = diagnostic_parser(__doc__)
    parser.set_defaults(episodes=10)  # the tables' recordings
    parser.add_argument("--powers", type=float, nargs="*", default=[1.5, 2.0])
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    rows = sharpness(scenario, args.bank, args.episodes, args.seed, tuple(args.powers))
    print(f"{scenario.name}: {args.episodes} planner recordings per θ (seed {args.seed})")
    for name, r in rows.items():
        extra = (f"; max P {r['max_p']:.3f}, entropy {r['entropy']:.3f} nats, mean log P(true θ) {r['log_p_true']:.3f}"
                 if "max_p" in r else "")
        print(f"  {name:10s} mean P(true θ) {r['mean_p_true']:.4f} ({r['of_exact']:.3f} of exact){extra}")


if __name__ == "__main__":
    main()
