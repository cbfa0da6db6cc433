"""Timing helpers of ``python -m benchmarks``: medians over repeats, the machine, the matmul ceiling,
CPU-bound competitors for the busy-machine figures."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 0) -> float:
    """Median wall time in seconds of ``fn()`` over ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_ceiling_gflops(repeats: int, n: int = 1024) -> float:
    """Achieved GFLOP/s of a plain n×n fp32 matmul (torch, this process's threads): the ceiling the
    learned filter is measured against."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    reps = 8
    dt = median_time(lambda: [a @ b for _ in range(reps)], repeats, warmup=1)
    return 2 * n**3 * reps / dt / 1e9


def machine(threads: int) -> dict:
    """What the figures were measured on: CPUs from the affinity and the cgroup quota, threads, load."""
    import numpy as np
    import torch

    from percept.threads import available_cpus, cgroup_cpu_quota

    return {"cpu": platform.processor() or platform.machine(), "cpus_affinity": len(os.sched_getaffinity(0)),
            "cgroup_quota_cpus": cgroup_cpu_quota(), "cpus_available": available_cpus(), "threads": threads,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__, "load_average_1min_start": os.getloadavg()[0]}


# a busy loop that ends when the process that started it is gone (a session of its own gets no hangup)
_SPIN = "import os, sys\nparent = int(sys.argv[1])\nwhile os.getppid() == parent:\n    for _ in range(200_000):\n        pass\n"


@contextmanager
def competitors(n: int, settle_s: float = 0.5):
    """``n`` CPU-bound processes (one busy loop each) for the duration of the block.

    They run in a session of their own, as other people's work does. Started in this process's
    session, Linux's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``) would count
    them as this process's own threads: the session's CPU share would be split three ways and a
    one-thread process would keep at most a third of it whatever its code does (measured with
    training: 0.28 of idle speed in this session, 0.52 in their own, interleaved)."""
    procs = [subprocess.Popen([sys.executable, "-c", _SPIN, str(os.getpid())], start_new_session=True) for _ in range(n)]
    try:
        time.sleep(settle_s)
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def cpu_loop(n: int = 3_000_000) -> None:
    """A fixed single-threaded CPU-bound loop: beside competitors, its busy/idle speed is what the
    scheduler leaves any one-thread process (the bound for the replay and training figures)."""
    x = 0
    for i in range(n):
        x += i * i
