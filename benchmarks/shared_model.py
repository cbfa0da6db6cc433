"""Per-θ members against one shared model (issue 10, "many configurations"): trains a bank with the
networks of ``--model`` (auto, the default: the DRQN shared, the predictors per θ up to 64 θ and shared
beyond; members: one DRQN and predictor pair per θ; shared: one of each for every θ, conditioned on
θ's cells; shared-drqn: the DRQN shared, the predictors per θ;
:func:`inference.training.networks`), then prints its wall
time, the greedy DRQN / planner return per θ (min, mean, θ below 0.9) and, on fresh planner
recordings at a seed unused in training, the mean over steps 1..horizon of P(true θ) for ``exact``
and ``learned`` and their ratio.

    python benchmarks/shared_model.py --model auto --out runs/bench/auto [--preset full] [--seed 0]
        [--scenario rescue] [--episodes 10] [--record-seed 20251213] [--demos N] [--set drqn.iterations=240 ...]
        [--skip-train] [--drqn-from DIR]

``--drqn-from DIR`` takes the trained DRQN of the run in DIR (its checkpoint; the DRQN config must be the
same) and fits only the predictors: the prediction model's settings compared on one behaviour model, e.g.
``--drqn-from runs/hundred --set predictor.steps=2400 --seed 1`` (the seed then draws the predictors'
data and initial weights only).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from inference import run_batch
from inference.bank import META_FILE
from inference.methods import make_method
from inference.training import demonstrations, networks, preset, train
from inference.training.config import NETWORKS, parse_overrides
from percept.heap import keep_freed_memory
from learned_quality import p_true_scores, ratio_text
from recorder import load_scenario, make_agent, read, record

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=NETWORKS, default="auto")
    parser.add_argument("--out", type=Path, required=True, help="bank folder to write (or read with --skip-train)")
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--preset", default="full")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--demos", type=int, default=None, help="planner demonstrations per θ (default: the preset's)")
    parser.add_argument("--episodes", type=int, default=10, help="fresh planner recordings per θ")
    parser.add_argument("--record-seed", type=int, default=20251213, help="seed of the fresh recordings")
    parser.add_argument("--set", nargs="*", default=[], metavar="GROUP.FIELD=VALUE",
                        help="config overrides on top of the preset, JSON values or bare strings, e.g. "
                             "drqn.iterations=240 predictor.steps=200 drqn.theta_weights=fc+q")
    parser.add_argument("--skip-train", action="store_true", help="evaluate the bank already in --out")
    parser.add_argument("--drqn-from", type=Path, default=None,
                        help="a finished run's folder: take its DRQN and fit only the predictors")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the percept command does
    scenario = load_scenario(args.scenario)
    overrides = networks(args.model)
    if args.demos is not None:
        overrides["drqn"] |= demonstrations(args.demos)
    parse_overrides(args.set, into=overrides)
    if not args.skip_train:
        t0 = time.perf_counter()
        train(scenario, args.out, preset(args.preset, seed=args.seed, **overrides), progress=False,
              drqn_from=args.drqn_from)
        print(f"trained {args.model} ({args.preset}, seed {args.seed}, overrides {args.set}"
              f"{f', DRQN of {args.drqn_from}' if args.drqn_from else ''}) on {scenario.name} "
              f"({scenario.n_theta} θ): {time.perf_counter() - t0:.0f} s wall")
    meta = json.loads((args.out / META_FILE).read_text())
    m = meta["metrics"]
    ratio = np.array(m["greedy_return_ratio"])
    print(f"bank {args.out}: architecture {meta['architecture']}; train_time_s {m['train_time_s']:.0f}")
    print(f"greedy DRQN / planner return per θ: min {ratio.min():.3f} mean {ratio.mean():.3f} "
          f"(θ below 0.9: {np.flatnonzero(ratio < 0.9).tolist()})")
    with tempfile.TemporaryDirectory() as tmp:
        paths = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), args.episodes,
                       args.record_seed, Path(tmp), {"benchmark": True})
        episodes = [read(p) for p in paths]
        blind = [ep.without_ground_truth() for ep in episodes]
        scores = {}
        for name in ("exact", "learned"):
            method = make_method(name, scenario, bank=args.out)
            t0 = time.perf_counter()
            traces = run_batch(method, blind)
            scores[name] = p_true_scores([t.posterior for t in traces], episodes, scenario.horizon)
            print(f"  {name:8s} mean P(true θ) steps 1..{scenario.horizon} on {len(paths)} planner recordings "
                  f"(seed {args.record_seed}): {scores[name].mean():.4f} ({time.perf_counter() - t0:.1f} s)")
    truth = np.array([ep.ground_truth.theta for ep in episodes])  # for scoring only
    print(f"learned / exact: {ratio_text(scores['learned'], scores['exact'], truth)}")


if __name__ == "__main__":
    main()
