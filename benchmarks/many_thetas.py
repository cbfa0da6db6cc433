"""The exact filter and the rerun timeline at many configurations (issue 10: 512 θ): records
``--episodes`` planner recordings per θ of ``--scenario`` (default the 9-binary-cell ``nine``, 512 θ),
then runs ``percept infer --method exact`` on them as a user would, once per ``--batch-size``, each in
its own process, and prints its wall time and peak memory (the child's maximum resident set, GiB); then
once more with ``--rrd`` and prints the timeline's size and logging time.

    python benchmarks/many_thetas.py [--scenario benchmarks/scenarios/nine.toml] [--episodes 1]
        [--batch-size 32 256] [--seed 20251213]

With 512 θ the timeline's posterior bar chart has 512 bars (a θ's index along the axis, no labels); the
``marginals`` entity, one line per uncertain cell and option (18 for ``nine``), is the readable view.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from recorder import load_scenario, make_agent, record


def run_percept(args: list[str]) -> tuple[float, float]:
    """Wall seconds and peak resident memory (GiB) of one ``percept`` command in its own process."""
    with tempfile.TemporaryFile() as err:  # a file, not a pipe: a chatty child never blocks on it
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "percept", "--threads", "1", *args], stdout=subprocess.DEVNULL,
                                stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        if status != 0:
            err.seek(0)
            raise SystemExit(f"percept {' '.join(args)} failed: {err.read().decode()[-2000:]}")
    return wall, usage.ru_maxrss / 2**20  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="benchmarks/scenarios/nine.toml")
    parser.add_argument("--episodes", type=int, default=1, help="planner recordings per θ")
    parser.add_argument("--batch-size", type=int, nargs="+", default=[32, 256])
    parser.add_argument("--seed", type=int, default=20251213)
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        paths = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), args.episodes,
                       args.seed, tmp / "rec", {"benchmark": True})
        print(f"{scenario.name}: {scenario.n_theta} θ, {len(paths)} planner recordings in "
              f"{time.perf_counter() - t0:.1f} s")
        for batch in args.batch_size:
            wall, peak = run_percept(["infer", str(tmp / "rec"), "--method", "exact", "--batch-size", str(batch),
                                      "--out", str(tmp / f"exact{batch}.parquet")])
            print(f"  percept infer --method exact --batch-size {batch:4d}: {wall:6.1f} s wall (set-up included), "
                  f"peak memory {peak:.2f} GiB")
        wall, peak = run_percept(["infer", str(tmp / "rec"), "--method", "exact", "--out", str(tmp / "r.parquet"),
                                  "--rrd", str(tmp / "timeline.rrd")])
        size = (tmp / "timeline.rrd").stat().st_size / 2**20
        print(f"  the same with --rrd: {wall:6.1f} s wall, peak {peak:.2f} GiB, timeline {size:.1f} MB for {len(paths)} "
              f"recordings ({scenario.n_theta} bars per step in the posterior bar chart, "
              f"{sum(scenario.radices)} marginal lines)")


if __name__ == "__main__":
    main()
