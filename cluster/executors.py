"""Executors: run a function over shards and return the results in shard order, with one progress
bar on the driver.

- :class:`LocalExecutor`: a loop in this process.
- :class:`RayExecutor`: one Ray task per shard (``num_cpus`` each, one by default), every worker's
  torch/OpenMP threads set to the CPUs Ray gives it; a task whose worker dies is retried by Ray
  (``max_retries``). Each attempt leaves a marker in ``attempts_dir`` (a folder the workers share), so
  the driver can count the retries. Shard functions must write their outputs under a temporary name
  and rename on success, so a killed attempt never leaves a half-written file.

Shard functions must be importable module-level functions of picklable arguments.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

EXECUTORS = ("local", "ray")
INSTALL_RAY = "pip install 'percept-lab[ray]'"


class ExecutorError(RuntimeError):
    """An executor that cannot run (Ray missing or unreachable) or a shard that failed for good."""


class Executor(Protocol):
    name: str
    retries: int

    @property
    def parallelism(self) -> int:
        """How many shards run at once."""

    def map(self, fn: Callable[..., Any], shards: Sequence[Any], *, desc: str, weights: Sequence[int] | None = None,
            attempts_dir: Path | None = None, **common) -> list[Any]:
        """``[fn(shard, **common) for shard in shards]``; ``weights`` (per shard) drive the progress bar;
        each attempt of a shard is marked in ``attempts_dir`` where the executor retries (Ray)."""

    def close(self) -> None: ...


def _bar(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=quiet)


class LocalExecutor:
    name = "local"

    parallelism = 1

    def __init__(self, quiet: bool = False):
        self.quiet, self.retries = quiet, 0

    def map(self, fn, shards, *, desc, weights=None, attempts_dir: Path | None = None, **common):
        weights = list(weights) if weights is not None else [1] * len(shards)
        out = []
        with _bar(sum(weights), desc, self.quiet) as bar:
            for shard, w in zip(shards, weights, strict=True):
                out.append(fn(shard, **common))
                bar.update(w)
        return out

    def close(self) -> None:
        pass


def _attempt(fn, shard_id: int, shard, attempts_dir: str | None, threads: int, common: dict):
    """Run one shard in a Ray worker: threads pinned to the task's CPUs, the attempt marked."""
    if attempts_dir is not None:  # first, so an attempt that dies at any point is counted
        (Path(attempts_dir) / f"shard{shard_id:06d}-{os.getpid()}-{uuid.uuid4().hex[:8]}").touch()
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:
        pass
    return fn(shard, **common)


class RayExecutor:
    """Shards as Ray tasks. ``address`` None does what ``ray.init()`` does: joins the cluster named by
    ``RAY_ADDRESS`` or the latest ``ray start`` on this machine, else starts a local instance
    (``num_cpus`` CPUs, all of the machine's by default), stopped on :meth:`close`; ``"auto"`` or
    ``"ray://host:port"`` joins a running cluster. In a process where Ray already runs, that instance
    is used. Shards get paths as the driver resolved them: workers may run in another directory."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_task: int = 1,
                 max_retries: int = 3, quiet: bool = False):
        try:
            import ray
        except ImportError:
            raise ExecutorError(f"--executor ray needs Ray: {INSTALL_RAY}") from None
        self._ray, self.quiet, self.retries = ray, quiet, 0
        self.cpus_per_task, self.max_retries = int(cpus_per_task), int(max_retries)
        self._owns = False
        if not ray.is_initialized():
            env = {"env_vars": {v: str(self.cpus_per_task) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}}
            try:
                ray.init(address=address, num_cpus=num_cpus if address is None else None, runtime_env=env,
                         include_dashboard=False, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise ExecutorError(f"--address {address}: cannot reach a Ray cluster ({e})") from None
            self._owns = True

    def map(self, fn, shards, *, desc, weights=None, attempts_dir: Path | None = None, **common):
        ray = self._ray
        weights = list(weights) if weights is not None else [1] * len(shards)
        task = ray.remote(_attempt).options(num_cpus=self.cpus_per_task, max_retries=self.max_retries,
                                            retry_exceptions=False)
        marks = None if attempts_dir is None else str(attempts_dir)
        if marks is not None:
            Path(marks).mkdir(parents=True, exist_ok=True)
        refs = [task.remote(fn, i, shard, marks, self.cpus_per_task, common) for i, shard in enumerate(shards)]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[Any] = [None] * len(refs)
        pending = list(refs)
        with _bar(sum(weights), desc, self.quiet) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayTaskError as e:  # the shard raised: its own error, one line
                        self._cancel(pending)
                        cause = e.cause if isinstance(e.cause, BaseException) else e
                        raise cause.with_traceback(None) from None
                    except ray.exceptions.RayError as e:
                        self._cancel(pending)
                        raise ExecutorError(f"{desc}: shard {i} failed after {self.max_retries} retries ({e})") from None
                    bar.update(weights[i])
        if marks is not None:
            attempts = sum(1 for _ in Path(marks).iterdir())
            self.retries += max(0, attempts - len(shards))
        return results

    @property
    def parallelism(self) -> int:
        """Tasks the cluster runs at once: its CPUs over each task's."""
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)) // self.cpus_per_task)

    def _cancel(self, pending: list) -> None:
        """Stop the shards still queued or running and wait for them, so none writes after a failure."""
        for ref in pending:
            self._ray.cancel(ref, force=True)
        if pending:
            self._ray.wait(pending, num_returns=len(pending), timeout=60)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()


def make_executor(name: str, address: str | None = None, num_cpus: int | None = None, quiet: bool = False) -> Executor:
    """``local`` or ``ray`` (see :class:`RayExecutor` for ``address`` and ``num_cpus``)."""
    if name == "local":
        if address is not None:
            raise ExecutorError("--address needs --executor ray")
        return LocalExecutor(quiet)
    if name == "ray":
        return RayExecutor(address, num_cpus, quiet=quiet)
    raise ExecutorError(f"--executor {name!r}: choose one of {', '.join(EXECUTORS)}")
