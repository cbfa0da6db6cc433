"""The heap keeps freed memory (percept.heap): blocks freed and allocated again every step do not fault
fresh pages in, and a user's own malloc variables win."""

import os
import platform
import subprocess
import sys

import pytest

from percept import heap

CHURN = """
import resource, sys
import numpy as np
from percept.heap import keep_freed_memory
print(keep_freed_memory() if sys.argv[1] == "keep" else None)
def churn():  # a training step's pattern: blocks of megabytes allocated, then all freed
    for _ in range(50):
        blocks = [np.ones(1 << 20, dtype=np.float32) for _ in range(10)]
        del blocks
churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _churn(mode: str, **env: str) -> tuple[str, int]:
    clean = {k: v for k, v in os.environ.items() if k not in heap.VARIABLES} | env
    out = subprocess.run([sys.executable, "-c", CHURN, mode], env=clean, capture_output=True, text=True, check=True)
    kept, faults = out.stdout.split()
    return kept, int(faults)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc (this CI's Linux has it)")
def test_freed_blocks_are_reused_without_page_faults():
    """With glibc's defaults the 40 MiB freed at the heap's top go back to the system and fault in again
    (a page per 4 KiB, about 200,000 here); kept, the same churn faults almost nothing."""
    _, default = _churn("default")
    kept, faults = _churn("keep")
    assert kept == "True"
    assert default > 50_000
    assert faults < default / 20


def test_a_users_malloc_variable_wins():
    """A MALLOC_*_ variable set by the user: nothing is changed, and it is left as it was."""
    kept, _ = _churn("keep", MALLOC_TRIM_THRESHOLD_="131072")
    assert kept == "False"


def test_another_c_library_is_left_alone(monkeypatch):
    for name in heap.VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert heap.keep_freed_memory(libc="libnot-a-libc.so.0") is False
    assert not any(name in os.environ for name in heap.VARIABLES)
