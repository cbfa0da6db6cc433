"""What conditioning on the episode's end adds, for `exact-blind` and `trajectory`: fresh planner
recordings (10 per θ), P(true θ) at each recording's last step before and after the end term, overall
and split by the options of one uncertain cell. Usage:
python benchmarks/end_effect.py [--scenario rescue] [--bank DIR] [--seed 77] [--cell 5]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from inference import OnlineFilter
from inference.methods import make_method
from recorder import load_scenario, make_agent, read, record


def before_after(method, episodes) -> np.ndarray:
    """[R, 2]: P(true θ) after the last observation, before and after conditioning on the end (the
    engine's own online filter; ground truth only scores)."""
    out = []
    for ep in episodes:
        live = OnlineFilter(method)
        for rc in ep.without_ground_truth().observations:
            before = live.update(tuple(rc))
        after = live.finish(ep.end_reason == "terminated")
        out.append((before.posterior[ep.ground_truth.theta], after.posterior[ep.ground_truth.theta]))
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--bank", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument("--cell", default=None, help="uncertain cell to split by (default: the last one)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    cell = args.cell or scenario.cell_labels[-1]
    with tempfile.TemporaryDirectory() as tmp:
        paths = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), 10, args.seed,
                       Path(tmp), {})
        episodes = [read(p) for p in paths]
    options = np.array([ep.ground_truth.cells[cell] for ep in episodes])
    for name in ("exact-blind", "trajectory"):
        ba = before_after(make_method(name, scenario, bank=args.bank), episodes)
        line = f"{name:12s} all {len(ba)}: {ba[:, 0].mean():.3f} -> {ba[:, 1].mean():.3f}"
        for option in sorted(set(options)):
            s = ba[options == option]
            line += f" | cell {cell} {option} ({len(s)}): {s[:, 0].mean():.3f} -> {s[:, 1].mean():.3f}"
        print(line)


if __name__ == "__main__":
    main()
