"""How identifiable θ is in a scenario: the average probability the exact filter (a perfect observer)
puts on the true θ after 14, 50 and 100 steps, over planner episodes (finished ones carried forward).

    python benchmarks/identifiability.py [--scenario rescue] [--episodes 10] [--seed 1]
"""

import argparse
import tempfile
import time

import numpy as np
import polars as pl

from analysis.metrics import mean_p_true
from analysis.results import traces_to_frame
from inference import ExactMethod, run_batch
from recorder import load_scenario, make_agent, read, record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="rescue")
    p.add_argument("--episodes", type=int, default=10, help="episodes per configuration")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    s = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = record(s, make_agent("planner", s), list(range(s.n_theta)), args.episodes, args.seed, tmp, {})
        eps = [read(q) for q in paths]
        traces = run_batch(ExactMethod(s), eps)
        frame = traces_to_frame(traces, eta=s.eta)
        dt = time.perf_counter() - t0
    table = mean_p_true(frame, [0, 14, 50, 100])
    print(f"scenario {s.name} ({s.n_theta} configurations), {len(eps)} planner episodes, seed {args.seed}")
    print(f"mean episode length {np.mean([e.n_steps for e in eps]):.1f} steps, "
          f"{np.mean([e.end_reason == 'terminated' for e in eps]):.0%} terminated")
    for row in table.iter_rows(named=True):
        print(f"  mean P(true θ) after {row['step']:>3} steps: {row['mean_p_true']:.3f}")
    last = frame.sort("step").group_by("recording").last()
    print(f"  MAP = true θ at the end: {(last['theta_map'] == last['theta_true']).mean():.1%}")
    per_cell = last.select(pl.col(r"^cell\d_p_true$").mean())
    print("  per-cell mean P(true option) at the end: " + ", ".join(f"{c[4]}: {v:.3f}" for c, v in zip(per_cell.columns, per_cell.row(0))))
    print(f"  ({dt:.1f} s)")


if __name__ == "__main__":
    main()
