"""Quality of the learned method against the exact filter on recordings the models never saw.

For planner and drqn recordings of a scenario (10 per θ, a seed unused in training), prints the mean
over steps 1..horizon of the average true-θ probability (a finished episode's last posterior carried to
the horizon) for `exact` and `learned` with both likelihoods, and their ratios; the behaviour-blind pair
`trajectory` / `exact-blind` (and the ablation `trajectory-pi`); and the bank's greedy DRQN / planner
return ratio per θ. Usage: python benchmarks/learned_quality.py [--bank DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from analysis.metrics import ratio_interval
import inference.learned  # noqa: F401  registers the drqn agent (for --agents drqn alone)
from inference import run_batch
from inference.bank import load_bank
from inference.methods import make_method
from recorder import load_scenario, make_agent, read, record


def planner_recordings(scenario, episodes: int, seed: int) -> list:
    """``episodes`` fresh planner recordings of every θ, written to a temporary folder and read back (ground
    truth kept, for scoring only)."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), episodes, seed,
                       Path(tmp), {})
        return [read(p) for p in paths]


def diagnostic_parser(doc: str, banks: bool = False) -> argparse.ArgumentParser:
    """The options of the behaviour diagnostics: scenario, bank (several, required, where ``banks``), planner
    recordings per θ, seed."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="rescue")
    if banks:
        parser.add_argument("--bank", nargs="+", required=True, help="two or more bank folders of the scenario")
    else:
        parser.add_argument("--bank", default=None, help="bank folder (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=5, help="planner recordings per θ")
    parser.add_argument("--seed", type=int, default=20251213, help="recording seed (unused in training)")
    return parser


def p_true_scores(posteriors, episodes, horizon: int) -> np.ndarray:
    """Each recording's mean over steps 1..horizon of P(true θ) [R], its finished episode's last posterior
    carried forward (``posteriors``: each recording's [T+1, Θ]; ``episodes``: the recordings, for their θ)."""
    scores = []
    for post, ep in zip(posteriors, episodes, strict=True):
        p = post[:, ep.ground_truth.theta]
        scores.append(np.concatenate([p, np.full(max(0, horizon + 1 - len(p)), p[-1])])[1: horizon + 1].mean())
    return np.array(scores)


def mean_p_true(posteriors, episodes, horizon: int) -> float:
    """Mean over steps 1..horizon of the average over recordings of P(true θ) (:func:`p_true_scores`)."""
    return float(p_true_scores(posteriors, episodes, horizon).mean())


def ratio_text(numer: np.ndarray, denom: np.ndarray, thetas: np.ndarray) -> str:
    """``numer``'s mean over ``denom``'s (per-recording scores), with the 95 % interval of a paired
    bootstrap over the recordings within each true θ (:func:`analysis.metrics.ratio_interval`)."""
    ratio, lo, hi = ratio_interval(numer, denom, thetas)
    return f"{ratio:.3f} (95 % interval over recordings {lo:.3f}-{hi:.3f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--bank", type=Path, default=None, help="bank folder (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=10, help="recordings per θ and agent")
    parser.add_argument("--seed", type=int, default=20251213, help="recording seed (unused in training)")
    parser.add_argument("--use-actions", action="store_true")
    parser.add_argument("--xi", type=float, nargs="*", default=[None], help="ξ values of the paper likelihood to try")
    parser.add_argument("--agents", nargs="*", default=["planner", "drqn"])
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    bank = load_bank(args.bank, scenario)
    m = bank.meta["metrics"]
    ratio = np.array(m["greedy_return_ratio"])
    print(f"bank {bank.path} (preset {bank.meta['train_config']['preset']}, default likelihood {bank.likelihood})")
    print(f"greedy DRQN / planner mean return per θ: min {ratio.min():.3f} mean {ratio.mean():.3f} "
          f"(θ below 0.9: {np.flatnonzero(ratio < 0.9).tolist()})")
    thetas = list(range(scenario.n_theta))
    with tempfile.TemporaryDirectory() as tmp:
        for agent_name in args.agents:
            agent = make_agent(agent_name, scenario, bank=args.bank) if agent_name == "drqn" else make_agent(agent_name, scenario)
            paths = record(scenario, agent, thetas, args.episodes, args.seed, Path(tmp) / agent_name, {"benchmark": True})
            episodes = [read(p) for p in paths]
            blind = [ep.without_ground_truth() for ep in episodes]
            scores = {}
            truth = np.array([ep.ground_truth.theta for ep in episodes])  # for scoring only
            variants = [("exact", {}), ("learned/categorical", {"likelihood": "categorical"})]
            variants += [("learned/paper" + ("" if xi is None else f" ξ={xi:g}"), {"likelihood": "paper", "xi": xi})
                         for xi in args.xi]
            blind_variants = [("exact-blind", {}), ("trajectory", {}), ("trajectory-pi", {})]
            for name, kwargs in variants + blind_variants:
                method = make_method(name.split("/")[0], scenario, bank=args.bank, **kwargs)
                t0 = time.perf_counter()
                traces = run_batch(method, blind, use_actions=args.use_actions)
                scores[name] = p_true_scores([t.posterior for t in traces], episodes, scenario.horizon)
                print(f"  {agent_name:7s} {name:20s} mean P(true θ) steps 1..{scenario.horizon}: {scores[name].mean():.4f}"
                      f"  ({time.perf_counter() - t0:.1f} s for {len(paths)} recordings)")
            for name, _ in variants[1:]:
                print(f"  {agent_name:7s} {name:20s} ratio to exact: {ratio_text(scores[name], scores['exact'], truth)}")
            for name, _ in blind_variants[1:]:
                print(f"  {agent_name:7s} {name:20s} ratio to exact-blind: {ratio_text(scores[name], scores['exact-blind'], truth)}")


if __name__ == "__main__":
    main()
