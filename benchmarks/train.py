"""Wall time of the training presets on this machine: `quick` (tests; budget 60 s) and `full` (the
shipped bank; budget 15 min), the bank and its supervised baseline, as `percept train` makes them.
Usage: python benchmarks/train.py [--scenario rescue] [--skip-full] [--threads N]"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from percept import heap, threads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--skip-full", action="store_true", help="time only the quick preset")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: as percept chooses)")
    args = parser.parse_args()
    threads.configure(args.threads)  # as the percept command does, before torch loads
    heap.keep_freed_memory()
    from inference.bank import META_FILE
    from inference.training import preset, train
    from recorder import load_scenario

    scenario = load_scenario(args.scenario)
    names = ["quick"] if args.skip_full else ["quick", "full"]
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            train(scenario, Path(tmp), preset(name), progress=False, supervised=True)
            wall = time.perf_counter() - t0
            m = json.loads((Path(tmp) / META_FILE).read_text())["metrics"]
        budget = 60 if name == "quick" else 900
        print(f"{name:6s} {scenario.name}: {wall:6.1f} s (budget {budget} s){'' if wall <= budget else '  OVER BUDGET'}; "
              f"greedy/planner return per θ min {m['greedy_return_ratio_min']:.2f} mean {m['greedy_return_ratio_mean']:.2f}")


if __name__ == "__main__":
    main()
