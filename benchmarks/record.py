"""Simulated-and-recorded steps per second, MCAP writing included, on one core.

    taskset -c 0 python benchmarks/record.py [--episodes 10] [--repeats 5]

Target (issue 2): at least 20,000 steps/s on one core.
"""

import argparse
import os
import statistics
import tempfile
import time

from recorder import load_scenario, make_agent, read, record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="rescue")
    p.add_argument("--episodes", type=int, default=10, help="episodes per configuration")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--flush-every-steps", type=int, default=4)
    p.add_argument("--foxglove", action=argparse.BooleanOptionalAction, default=True,
                   help="write Foxglove's scene channels too (the recorder's default)")
    args = p.parse_args()
    s = load_scenario(args.scenario)
    agent = make_agent("planner", s)  # value iteration happens here, outside the timed part
    thetas = list(range(s.n_theta))
    rates, steps, size = [], 0, 0
    for r in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            paths = record(s, agent, thetas, args.episodes, r, tmp, {}, flush_every_steps=args.flush_every_steps,
                           foxglove=args.foxglove)
            dt = time.perf_counter() - t0
            steps = sum(read(q).n_steps for q in paths)
            size = sum(os.path.getsize(q) for q in paths)
        rates.append(steps / dt)
    print(f"{len(paths)} episodes, {steps} steps, {size / 1e6:.2f} MB, flush every {args.flush_every_steps} steps, "
          f"Foxglove channels {'on' if args.foxglove else 'off'}, "
          f"cores allowed {len(os.sched_getaffinity(0))}")
    print(f"recorded steps/s: median {statistics.median(rates):,.0f} (min {min(rates):,.0f}, max {max(rates):,.0f}) "
          f"over {args.repeats} runs")


if __name__ == "__main__":
    main()
