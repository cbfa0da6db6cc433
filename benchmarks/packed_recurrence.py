"""What skipping the padding of replayed episodes saves a shared network's training step.

A replayed batch holds whole episodes padded to the horizon; once episodes end early most of it is
padding. With ``steps`` a shared LSTM runs each (θ, episode) row only to its end (:func:`inference.models.
lstm_recurrence`'s ``active`` counts). This times one gradient step of the shared DRQN (:func:`td_loss`)
and of the shared predictor (:func:`predictor_losses`) on the same batches with every step computed and with
the padding skipped, alternating the two, one thread, and prints the medians and their ratio. The batches
are planner episodes (the planner only supplies episodes that end, as a trained policy's do), 32 θ per
step as in training, untrained networks of the default widths (the cost does not depend on the weights).

    python benchmarks/packed_recurrence.py [--scenario benchmarks/scenarios/hundred.toml] [--reps 12]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from inference.shared import build_bank_models
from inference.training import networks, preset
from inference.training.config import architecture, resolve
from inference.training.draws import MemberDraws
from inference.training.episodes import EpisodeStore
from inference.training.prediction import predictor_losses
from inference.training.rl import td_loss
from recorder import load_scenario, make_agent


class EveryStep:
    """A network called without ``steps``: the recurrence computes the padding too."""

    def __init__(self, module):
        self.module = module

    def __call__(self, z, state=None, steps=None):
        return self.module(z, state)

    def __getattr__(self, name):
        return getattr(self.module, name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="benchmarks/scenarios/hundred.toml")
    parser.add_argument("--reps", type=int, default=12)
    parser.add_argument("--episodes", type=int, default=64, help="planner episodes per θ in the store")
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    config = resolve(scenario, preset("full", **networks("shared")))
    drqn, predictor, _ = build_bank_models(architecture(scenario, config), scenario)
    target, _, _ = build_bank_models(architecture(scenario, config), scenario, seed=1)
    rows = np.arange(min(config.drqn.theta_batch, scenario.n_theta))
    store = EpisodeStore(len(rows), args.episodes, scenario.horizon)
    store.fill(scenario, make_agent("planner", scenario), 0, 0, rows)
    cells = torch.from_numpy(scenario.world.cells_rc).float()
    length = store.length.numpy()
    print(f"{scenario.name}: {scenario.n_theta} θ, {len(rows)} per step, horizon {scenario.horizon}; planner episodes "
          f"of mean length {length.mean():.1f} (median {np.median(length):.0f})")
    times = {}
    for rep in range(args.reps + 2):
        draws = MemberDraws(0, (rep,), rows)
        drqn_batch = store.sample(config.drqn.replay_batch, draws)
        predictor_batch = store.sample(config.predictor.step_batch, draws)
        kinds = (("every step", EveryStep), ("padding skipped", lambda m: m))
        for name, wrap in kinds if rep % 2 else kinds[::-1]:
            with drqn.serving(rows), target.serving(rows), predictor.serving(rows):
                t0 = time.perf_counter()
                td_loss(wrap(drqn), wrap(target), drqn_batch, scenario.gamma, config.drqn.lam).sum().backward()
                t1 = time.perf_counter()
                sum(x.sum() for x in predictor_losses(wrap(predictor), predictor_batch, cells)).backward()
                t2 = time.perf_counter()
            if rep >= 2:  # the first two warm up
                times.setdefault(name, []).append((t1 - t0, t2 - t1))
    med = {k: np.median(np.array(v), axis=0) for k, v in times.items()}
    for name, (d, p) in med.items():
        print(f"  {name:16s} DRQN step {d * 1e3:6.1f} ms   predictor step {p * 1e3:6.1f} ms   (median of {args.reps})")
    ratio = med["every step"] / med["padding skipped"]
    print(f"  speed-up: DRQN {ratio[0]:.2f}x, predictor {ratio[1]:.2f}x")


if __name__ == "__main__":
    main()
