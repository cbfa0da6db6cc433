"""Keep freed memory in the process's heap instead of handing it back to the system at once.

torch allocates its CPU tensors with the C library's ``malloc``. glibc serves a block above its mmap threshold
(128 KiB at first, raised as such blocks are freed, at most 32 MiB) with a fresh ``mmap`` and unmaps it when
freed, and it hands the top of the heap back once more than the trim threshold is free there. Training frees
and reallocates blocks of megabytes every step (an LSTM's gates over a batch of episodes), so every step faults
fresh zeroed pages in: a short ``rescue`` run (``percept --threads 2 train --preset full --set
drqn.iterations=200 drqn.extra_rounds=0 blind.steps=200 predictor.steps=100``) made 13.6 million page faults and
spent 41 s in the kernel, 187 s in all; with the thresholds below, 0.87 million faults, 7 s and 166 s, the same
bits. The cost is memory the process keeps: at most ``trim_threshold`` of freed heap above what it uses.

A user's own ``MALLOC_*_`` variables win; other C libraries (macOS, musl) are left as they are.
"""

from __future__ import annotations

import ctypes
import os

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc's malloc.h
VARIABLES = {"MALLOC_MMAP_THRESHOLD_": M_MMAP_THRESHOLD, "MALLOC_TRIM_THRESHOLD_": M_TRIM_THRESHOLD,
             "MALLOC_TOP_PAD_": M_TOP_PAD}


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30, top_pad: int = 256 << 20,
                      libc: str = "libc.so.6") -> bool:
    """Set glibc's mmap threshold (its largest, 32 MiB), trim threshold and top pad for this process, and the
    ``MALLOC_*_`` variables for the processes it starts. Returns whether this process's malloc was changed:
    False where a ``MALLOC_*_`` variable is set already (the user's choice, read by glibc at start) or the C
    library is not glibc."""
    if any(name in os.environ for name in VARIABLES):
        return False
    try:
        mallopt = ctypes.CDLL(libc).mallopt
    except (OSError, AttributeError):
        return False
    values = dict(zip(VARIABLES, (mmap_threshold, trim_threshold, top_pad), strict=True))
    if not all(mallopt(VARIABLES[name], value) == 1 for name, value in values.items()):
        return False
    for name, value in values.items():
        os.environ[name] = str(value)
    return True
