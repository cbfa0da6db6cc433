"""Recording-steps per second of the exact filter: 320 recordings (10 per θ) in one batch, and with a
per-recording loop, and the ratio.

    python benchmarks/infer.py [--episodes 10] [--repeats 3]
"""

import argparse
import statistics
import tempfile
import time

from inference import ExactMethod, run_batch
from recorder import load_scenario, make_agent, read, record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="rescue")
    p.add_argument("--episodes", type=int, default=10, help="episodes per configuration")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    s = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        paths = record(s, make_agent("planner", s), list(range(s.n_theta)), args.episodes, 2, tmp, {})
        eps = [read(q) for q in paths]
    method = ExactMethod(s)
    steps = sum(e.n_steps + 1 for e in eps)
    batch, loop = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        run_batch(method, eps)
        batch.append(steps / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for e in eps:
            run_batch(method, [e])
        loop.append(steps / (time.perf_counter() - t0))
    b, l = statistics.median(batch), statistics.median(loop)
    print(f"exact filter on {len(eps)} recordings, {steps} recording-steps (medians of {args.repeats} runs)")
    print(f"  one batch:          {b:>10,.0f} recording-steps/s")
    print(f"  per-recording loop: {l:>10,.0f} recording-steps/s")
    print(f"  batch / loop:       {b / l:>10.1f}x")


if __name__ == "__main__":
    main()
