"""The paper's comparison on any scenario with a trained bank: fresh recordings (a seed the bank never
saw) through the six methods, each method beside its exact limit. Prints mean P(true θ) at steps
14/30/50/100 (those before the horizon, then the horizon) and over steps 1..horizon, and the comparison row (ratios to the limits, the two gaps).
``--eta-scales 0.5,1,2`` also replays ``learned`` with its behaviour model's η scaled (the bank's η × s):
a check of whether the learned π_θ falls short of the planner's by its temperature.
Usage: python benchmarks/comparison.py --scenario FILE --bank DIR [--agent planner] [--episodes 10] [--seed 31]
       [--eta-scales S,...]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import polars as pl

from analysis import metrics as M
from inference.replay import infer_episodes
from recorder import load_scenario, make_agent, read, record

METHODS = ("exact", "exact-blind", "learned", "trajectory", "trajectory-pi", "supervised")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--bank", type=Path, default=None, help="bank folder (default: the shipped one)")
    parser.add_argument("--agent", default="planner", help="planner, drqn or explorer")
    parser.add_argument("--episodes", type=int, default=10, help="recordings per θ")
    parser.add_argument("--seed", type=int, default=31, help="recording seed (unused in training)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated; the comparison needs the "
                        "first four")
    parser.add_argument("--eta-scales", default="", help="comma-separated factors of the bank's η for extra "
                        "`learned` replays (behaviour model's temperature)")
    args = parser.parse_args()
    import inference.learned  # noqa: F401  registers the drqn agent

    scenario = load_scenario(args.scenario)
    options = {"bank": args.bank} if args.agent == "drqn" else {}
    agent = make_agent(args.agent, scenario, **options)
    with tempfile.TemporaryDirectory() as tmp:
        paths = record(scenario, agent, list(range(scenario.n_theta)), args.episodes, args.seed, Path(tmp), {})
        episodes = [read(p) for p in paths]
    frames = []
    for method in args.methods.split(","):
        t0 = time.perf_counter()
        frames.append(infer_episodes(episodes, method, quiet=True, bank=args.bank)[0])
        print(f"{method:14s} {time.perf_counter() - t0:5.1f} s for {len(episodes)} recordings")
    results = pl.concat(frames, how="diagonal_relaxed")
    pl.Config.set_tbl_width_chars(160)
    pl.Config.set_tbl_hide_dataframe_shape(True)
    print(f"{scenario.name}: {scenario.n_theta} configurations, {len(episodes)} {args.agent} recordings, seed {args.seed}")
    print(M.headline(results))
    print(M.comparison(results))
    if args.eta_scales:
        from inference.bank import load_bank

        eta = load_bank(args.bank, scenario).eta  # the shipped bank's when --bank is not given
        rows = []
        for scale in (float(x) for x in args.eta_scales.split(",")):
            frame = infer_episodes(episodes, "learned", eta=eta * scale, quiet=True, bank=args.bank)[0]
            rows.append(M.headline(frame).with_columns(pl.lit(scale).alias("eta_scale"), pl.lit(eta * scale).alias("eta")))
        print("learned with the behaviour model's η scaled")
        print(pl.concat(rows).select("eta_scale", "eta", pl.exclude("eta_scale", "eta", M.R.METHOD)))


if __name__ == "__main__":
    main()
