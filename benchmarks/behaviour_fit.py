"""How well a bank's behaviour model (II) fits the simulated person it is scored on: the DRQN's Q_θ(h, ·)
against the planner's Q*_θ(z, m, ·) along fresh planner episodes of every θ (the planner acts by
softmax(η Q*) at its reading z and rescued set m; the DRQN sees only the readings).

Prints, over every step of those episodes: the median gap between the best and the second-best action's
Q (the DRQN's and the planner's), how often their best actions agree and the KL divergence from the
planner's π to the learned one, each at the steps whose reading is the true cell and at those where it is
not (the planner takes the reading for its position; a DRQN trained by reward in the noisy maze weighs it
against the history), and the mean log-probability that
the learned π_θ = softmax(s·η Q_θ) gives the action the planner took, for a few scales s of η (the
planner's own policy beside it), with the share of actions it gives less than e^-3. A learned Q whose gaps
are much wider than the planner's makes π_θ confidently wrong wherever their best actions differ.

Usage: python benchmarks/behaviour_fit.py [--scenario FILE] [--bank DIR] [--episodes 4] [--seed 777]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from inference.bank import load_bank
from inference.training.episodes import run_episodes
from recorder import load_scenario, make_agent
from recorder.agents import log_boltzmann, planner_q

SCALES = (0.25, 0.5, 1.0, 2.0)


def behaviour_fit(scenario, bank, episodes: int, seed: int) -> dict:
    """The figures the script prints, as a dict (see the module's docstring)."""
    ep = run_episodes(scenario, make_agent("planner", scenario), episodes, 0, seed)
    with torch.inference_mode():
        q = bank.drqn(torch.from_numpy(ep.z).long())[0].double().numpy()  # [Θ, B, T+1, A]
    q_star = planner_q(scenario)[np.arange(scenario.n_theta)[:, None, None], ep.rescued, ep.z]
    steps = ep.actions.shape[-1]
    acted = np.arange(steps)[None, None] < ep.length[..., None]  # the steps an action followed
    right = (ep.z == ep.pos)[..., :steps][acted]  # the reading is the person's true cell
    q, q_star, actions = q[..., :steps, :][acted], q_star[..., :steps, :][acted], ep.actions[acted]

    def gap(x):
        top = np.sort(x, axis=-1)
        return float(np.median(top[:, -1] - top[:, -2]))

    def log_pi(x, eta):
        return log_boltzmann(x, eta)[np.arange(len(actions)), actions]

    agree = q.argmax(-1) == q_star.argmax(-1)
    out = {"steps": int(acted.sum()), "gap_drqn": gap(q), "gap_planner": gap(q_star), "argmax_agree": float(agree.mean()),
           "log_pi_planner": float(log_pi(q_star, bank.eta).mean()), "share_wrong": float(np.mean(~right))}
    person, learned = log_boltzmann(q_star, bank.eta), log_boltzmann(q, bank.eta)
    kl = (np.exp(person) * (person - learned)).sum(-1)  # KL(person's π || learned π) per step
    out["kl_share_wrong"] = float(kl[~right].sum() / max(kl.sum(), 1e-12))
    for name, where in (("right", right), ("wrong", ~right)):
        out[f"kl_{name}"], out[f"argmax_agree_{name}"] = ((float(kl[where].mean()), float(agree[where].mean()))
                                                          if where.any() else (float("nan"), float("nan")))
    for s in SCALES:
        lp = log_pi(q, s * bank.eta)
        out[f"log_pi_eta_x{s:g}"], out[f"share_below_e-3_eta_x{s:g}"] = float(lp.mean()), float(np.mean(lp < -3))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--bank", default=None, help="bank folder (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=4, help="planner episodes per θ")
    parser.add_argument("--seed", type=int, default=777, help="episode seed (unused in training)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    bank = load_bank(args.bank, scenario)
    r = behaviour_fit(scenario, bank, args.episodes, args.seed)
    print(f"{scenario.name}: {scenario.n_theta} configurations, bank {bank.path}, η {bank.eta:g}, {r['steps']} steps "
          f"of {args.episodes} planner episodes per θ (seed {args.seed})")
    print(f"  best - second-best Q, median: DRQN {r['gap_drqn']:.3f}, planner {r['gap_planner']:.3f}")
    print(f"  best actions agree: {r['argmax_agree']:.3f} (reading right {r['argmax_agree_right']:.3f}, "
          f"wrong {r['argmax_agree_wrong']:.3f})")
    print(f"  KL(planner's π || learned π) a step: reading right {r['kl_right']:.3f}, wrong {r['kl_wrong']:.3f} "
          f"(wrong at {r['share_wrong']:.3f} of steps, {r['kl_share_wrong']:.2f} of the KL)")
    print(f"  mean log π(planner's action): planner's own {r['log_pi_planner']:.3f}; learned "
          + ", ".join(f"η×{s:g} {r[f'log_pi_eta_x{s:g}']:.3f} (< e^-3: {r[f'share_below_e-3_eta_x{s:g}']:.3f})"
                      for s in SCALES))


if __name__ == "__main__":
    main()
