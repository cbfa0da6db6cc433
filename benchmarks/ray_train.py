"""`percept train` in θ groups on Ray against one local process, on this machine's CPUs (issue 14).

    python benchmarks/ray_train.py [--scenario rescue] [--groups 2] [--cpus 2] [--iterations 120]

Trains the same config (the quick preset with ``--iterations`` DRQN iterations, seed 0) once in one
process and once as ``--groups`` groups of θ, one Ray task each, on a local Ray instance of ``--cpus``
CPUs; prints both wall times, the speed-up (Ray's start-up apart), and checks that the two banks hold
bit-identical weights.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="rescue")
    p.add_argument("--groups", type=int, default=2)
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--iterations", type=int, default=120)
    args = p.parse_args()

    import torch

    from cluster import RayExecutor
    from cluster.jobs import train_sharded
    from inference.bank import load_bank
    from inference.training import networks, preset, train
    from recorder import load_scenario

    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    members = networks("members")  # θ groups train apart: per-θ members
    config = preset("quick", seed=0, **(members | {"drqn": members["drqn"] | {"iterations": args.iterations}}))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        one = train(scenario, tmp / "one", config, progress=False)
        local_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        executor = RayExecutor(num_cpus=args.cpus, quiet=True)
        start_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        grouped, = train_sharded(executor, [(scenario, tmp / "ray", config)], args.groups)
        ray_s = time.perf_counter() - t0
        executor.close()
        a, b = load_bank(one, scenario), load_bank(grouped, scenario)
        same = all(torch.equal(getattr(a, m).state_dict()[k], getattr(b, m).state_dict()[k])
                   for m in ("drqn", "predictor", "blind") for k in getattr(a, m).state_dict())
    print(f"{scenario.name}: {scenario.n_theta} θ, {args.iterations} DRQN iterations; one process {local_s:.1f} s, "
          f"{args.groups} groups on Ray ({args.cpus} CPUs) {ray_s:.1f} s: {local_s / ray_s:.2f}x "
          f"(Ray start-up {start_s:.1f} s apart); weights bit-identical: {same}")


if __name__ == "__main__":
    main()
