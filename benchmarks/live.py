"""Latency of one live update in ``percept play --live``: the online engine's update plus logging the
step to rerun (maze point, cell boxes, posterior and next-action bar charts, marginals, entropy).

Replays seeded planner episodes of the scenario step by step, as a keyboard session would feed them,
into an .rrd file sink, and prints the median and p95 per step for each method asked for, with the
engine alone and the logging alone (the issue's target: update + log ≤ 1 ms median) and the load
average the figures were taken at (other processes on the machine slow both).

    .venv/bin/python benchmarks/live.py [--scenario rescue] [--methods exact,learned] [--episodes 8] [--pause 0]

``--pause S`` waits S seconds before each step, as a player does: the step then starts with cold
caches (other work ran meanwhile), which a back-to-back replay does not show.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--methods", default="exact", help="comma-separated posterior methods")
    parser.add_argument("--episodes", type=int, default=8, help="planner episodes (one per θ, cycling)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pause", type=float, default=0.0, help="seconds to wait before each step (a player's pace)")
    args = parser.parse_args()

    from analysis.live import LiveView
    from analysis.timeline import open_stream
    from inference import OnlineFilter
    from inference.methods import make_method
    from recorder import load_scenario, make_agent, simulate

    scenario = load_scenario(args.scenario)
    thetas = np.arange(args.episodes) % scenario.n_theta
    roll = simulate(scenario, make_agent("planner", scenario), thetas, seed=args.seed)
    cells_rc = scenario.world.cells_rc
    print(f"scenario {scenario.name}: {scenario.n_theta} configurations, {args.episodes} planner episodes, "
          f"{int(roll.length.sum() + len(thetas))} steps; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for name in args.methods.split(","):
        try:
            method = make_method(name, scenario, eta=scenario.eta)
        except Exception as e:  # a method whose model bank is not installed here
            print(f"{name:>8}: skipped ({type(e).__name__}: {e})")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            rec = open_stream("percept_live_bench", Path(tmp) / "live.rrd")
            engine_s, total_s = [], []
            for i, theta in enumerate(thetas):
                view = LiveView(rec, scenario, f"bench_{name}_{i}", theta_true=int(theta))
                view.begin()
                filt = OnlineFilter(method)
                for k in range(int(roll.length[i]) + 1):
                    rc = tuple(int(v) for v in cells_rc[roll.z[i, k]])
                    action = None if k == 0 else int(roll.actions[i, k - 1])
                    if args.pause > 0:
                        time.sleep(args.pause)
                    t0 = time.perf_counter()
                    post = filt.update(rc)
                    t1 = time.perf_counter()
                    view.log_step(k, rc, post, action)
                    t2 = time.perf_counter()
                    engine_s.append(t1 - t0)
                    total_s.append(t2 - t0)
                view.end(int(roll.length[i]), "terminated" if roll.terminated[i] else "truncated")
            rec.flush()
        ms, eng = np.array(total_s) * 1e3, np.array(engine_s) * 1e3
        print(f"{name:>8}: update+log median {np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms, "
              f"max {ms.max():.2f} ms, {(ms > 50).sum()} over 50 ms (engine alone: median {np.median(eng):.2f} ms, p95 {np.percentile(eng, 95):.2f} ms; "
              f"logging alone: median {np.median(ms - eng):.2f} ms) over {len(ms)} steps; target 1 ms median, budget 50 ms; "
              f"load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
