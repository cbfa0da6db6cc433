"""Replay of recordings through a method, the orchestration every caller shares (``percept infer``,
the paper's experiment, the benchmarks): read and check recordings, group them by scenario and η,
strip ground truth before the method sees an episode and re-attach it to the traces for scoring,
and tabulate the traces with their provenance."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from recorder import ImpossibleRecording, RecordingError, read
from recorder.scenario import MODEL_BYTES_LIMIT, check_has_cells

from .engine import check_observations, run_batch, valid_weights
from .methods import make_method, method_provenance


class ReplayError(ValueError):
    """A replay that cannot run as asked (recordings that disagree, a bad prior, too much memory)."""


def read_all(paths, strict: bool = False, quiet: bool = False, on_skip=None, scenarios: dict | None = None):
    """Read ``paths`` and check their observations (:func:`inference.engine.check_observations`) and that
    their scenario has an uncertain cell; an unreadable file (or, with ``strict``, a damaged one) is a RecordingError
    when ``strict``, else it is passed to ``on_skip(path, message)`` and left out. A damaged file read
    up to its damage is kept and also reported; so is one cut off before its end message (a killed recorder:
    readable by design, so kept even with ``strict``). Episodes of one scenario share one
    :class:`~recorder.Scenario` (each file parses its own copy, ~0.5 MB of tables), the first read
    or the one in ``scenarios`` (sha256 -> scenario, updated). Returns the episodes read."""
    from tqdm import tqdm

    scenarios = {} if scenarios is None else scenarios
    episodes = []
    for p in tqdm(paths, desc="read", unit="file", disable=quiet):
        try:
            ep = read(p)
            ep = replace(ep, scenario=scenarios.setdefault(ep.scenario.sha256, ep.scenario))
            check_observations(ep)
            try:  # one configuration: nothing to infer, and no method can be built for it
                check_has_cells(ep.scenario)
            except ValueError as e:
                raise RecordingError(str(e)) from None
        except RecordingError as e:
            if strict:
                raise
            if on_skip is not None:
                on_skip(p, f"skipped {e}")
            continue
        if ep.damage is not None:
            if strict:
                raise RecordingError(f"{p}: {ep.damage}; --strict refuses a damaged recording (without it the "
                                     f"{ep.n_steps} steps before the damage are read)")
            if on_skip is not None:
                on_skip(p, f"{p}: {ep.damage}; replaying the {ep.n_steps} steps before it")
        elif ep.end_reason is None and on_skip is not None:  # readable by design (crash safety): said, not refused
            on_skip(p, f"{p}: cut off after step {ep.n_steps} with no end message (the recorder was stopped before "
                       f"the episode ended); replaying its {ep.n_steps} steps, its end unknown")
        episodes.append(ep)
    return episodes


def parse_prior(spec: str | None, n_theta: int | None):
    """The ``--prior`` weights [Θ] (comma-separated, or a JSON list in a file); a ValueError naming
    the flag (and file) unless they are finite, non-negative, with a positive sum and, when
    ``n_theta`` is given, one per configuration."""
    if spec is None:
        return None
    path = Path(spec)
    where = f"--prior {spec}"
    if not path.is_file() and (path.suffix == ".json" or "/" in spec):
        raise ValueError(f"{where}: no such file (the weights are comma-separated numbers or a JSON file)")
    try:
        if path.is_file():
            values = json.loads(path.read_bytes().decode("utf-8"))
        else:
            values = [float(v) for v in spec.split(",")]
        prior = np.asarray(values, dtype=np.float64)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError, TypeError) as e:
        raise ValueError(f"{where}: expected comma-separated weights or a JSON list of numbers ({e})") from None
    if not valid_weights(prior):
        raise ValueError(f"{where}: weights must be finite, non-negative numbers with a positive, finite sum")
    if n_theta is not None and prior.shape != (n_theta,):
        raise ValueError(f"--prior has {prior.size} values, the scenario has {n_theta} configurations")
    return prior


def check_replay_size(episodes, block_size: int = 32) -> None:
    """Refuse, before allocating, a replay whose traces ([T+1, Θ] posterior and [T+1, Θ, 4] action
    probabilities per recording, kept for every recording) and working arrays (a block of the longest
    recordings) would not fit the scenario memory limit."""
    if not episodes:
        return
    rows = sum((ep.n_steps + 1) * ep.scenario.n_theta for ep in episodes)
    longest = max(episodes, key=lambda ep: (ep.n_steps + 1) * ep.scenario.n_theta)
    block = block_size * (longest.n_steps + 1) * longest.scenario.n_theta
    needed = 8 * 6 * (rows + block)
    if needed > MODEL_BYTES_LIMIT:
        raise ReplayError(f"replaying {len(episodes)} recordings ({rows // longest.scenario.n_theta} steps; the "
                           f"longest, {longest.path}, has {longest.n_steps}) needs about {needed / 2**30:.1f} GiB, over "
                           f"the limit of {MODEL_BYTES_LIMIT / 2**30:.0f} GiB: infer fewer or shorter recordings at once")


class _Replayer:
    """Replays groups of episodes (same scenario and η) through one method each, built once per group
    and kept across blocks; scenarios of one name must agree everywhere."""

    def __init__(self, method: str, eta, use_actions: bool, prior, method_options: dict):
        self.method, self.eta, self.use_actions, self.prior, self.options = method, eta, use_actions, prior, method_options
        self._methods: dict[tuple, tuple] = {}
        self._by_name: dict[str, object] = {}

    def groups(self, episodes) -> dict[tuple, list]:
        out: dict[tuple, list] = {}
        for ep in episodes:
            first = self._by_name.setdefault(ep.scenario.name, ep)
            if first.scenario.sha256 != ep.scenario.sha256:
                raise ReplayError(f"{ep.path}: scenario {ep.scenario.name!r} ({ep.scenario.sha256[:12]}…) differs from "
                                  f"the scenario of the same name in {first.path} ({first.scenario.sha256[:12]}…); "
                                  f"infer them separately")
            recorded = ep.metadata_float("eta")  # η = 0 (a uniform simulated human) is a recorded value too
            ep_eta = self.eta if self.eta is not None else (recorded if recorded is not None else ep.scenario.eta)
            out.setdefault((ep.scenario.sha256, ep_eta), []).append(ep)
        return out

    def replay(self, key: tuple, eps, batch_size: int, on_chunk=None, progress=None):
        """Frames and traces of one group, in chunks of ``batch_size`` recordings (``progress``: see
        :func:`inference.engine.run_batch`)."""
        from analysis.results import traces_to_frame

        if key not in self._methods:
            scenario = eps[0].scenario
            try:
                check_has_cells(scenario)
                m = make_method(self.method, scenario, eta=key[1], **self.options)
                weights = parse_prior(self.prior, scenario.n_theta)
            except ValueError as e:
                raise ReplayError(str(e)) from None
            self._methods[key] = (m, weights, method_provenance(m))
        m, weights, provenance = self._methods[key]
        frames, traces = [], []
        for lo in range(0, len(eps), batch_size):
            chunk = eps[lo: lo + batch_size]
            blind = run_batch(m, [ep.without_ground_truth() for ep in chunk], prior=weights, use_actions=self.use_actions,
                              progress=progress)
            out = [replace(tr, episode=ep) for tr, ep in zip(blind, chunk)]  # ground truth back, for scoring only
            traces.extend(out)
            frames.append(traces_to_frame(out, eta=key[1], use_actions=self.use_actions, provenance=provenance))
            if on_chunk is not None:
                on_chunk(chunk)
        return frames, traces


def infer_episodes(episodes, method: str, eta: float | None = None, use_actions: bool = False,
                   prior: str | None = None, batch_size: int = 512, quiet: bool = False, on_skip=None,
                   **method_options):
    """Replay read episodes through ``method``, grouped by scenario and η (``eta`` overrides each
    recording's own). Methods see the episodes without ground truth; the traces come back with the
    full episodes, for scoring. Returns (results frame, traces); the frame is None where no recording is
    left. With ``on_skip``, a recording that no configuration explains goes to ``on_skip(path, message)``
    and is left out (see :func:`iter_replay`); without, it is an :class:`~recorder.ImpossibleRecording`.
    Everything stays in memory: for many recordings use :func:`iter_replay`."""
    import polars as pl
    from tqdm import tqdm

    replayer = _Replayer(method, eta, use_actions, prior, method_options)
    groups = replayer.groups(episodes)
    check_replay_size(episodes)
    frames, traces = [], []
    with tqdm(total=sum(ep.n_steps + 1 for ep in episodes), desc=f"infer {method}", unit="step",
              disable=quiet) as bar:
        for key, eps in groups.items():
            if on_skip is None:
                f, t = replayer.replay(key, eps, batch_size,
                                       lambda chunk: bar.update(sum(ep.n_steps + 1 for ep in chunk)))
            else:
                f, t = _replay_or_skip(replayer, key, eps, batch_size, False, on_skip)
                bar.update(sum(ep.n_steps + 1 for ep in eps))
            frames.extend(f)
            traces.extend(t)
    return (pl.concat(frames, how="diagonal_relaxed") if frames else None), traces


def _replay_or_skip(replayer: _Replayer, key: tuple, eps: list, block_size: int, strict: bool, on_skip,
                    progress=None):
    """``replayer.replay`` of one group; where a recording is impossible under the method (every θ rules a step
    out) and not ``strict``, the group again one recording at a time, each such recording passed to
    ``on_skip(path, message)`` and left out, so one recording does not cost the others their results."""
    counted = 0  # recordings the first pass told ``progress`` of: the pass one at a time does not count them again

    def first(k: int) -> None:
        nonlocal counted
        counted += k
        progress(k)

    def again(k: int) -> None:
        nonlocal counted
        if k > counted:
            progress(k - counted)
        counted = max(0, counted - k)

    try:
        return replayer.replay(key, eps, block_size, progress=None if progress is None else first)
    except ImpossibleRecording:
        if strict:
            raise
    frames, traces = [], []
    for ep in eps:
        try:
            f, t = replayer.replay(key, [ep], block_size, progress=None if progress is None else again)
        except ImpossibleRecording as e:
            if on_skip is not None:
                on_skip(ep.path, f"skipped {e}")
            continue
        frames.extend(f)
        traces.extend(t)
    return frames, traces


def iter_replay(paths, method: str, eta: float | None = None, use_actions: bool = False, prior: str | None = None,
                block_size: int = 512, strict: bool = False, quiet: bool = False, on_skip=None, **method_options):
    """Read, check and replay the recordings at ``paths`` ``block_size`` files at a time, so memory is
    bounded by a block whatever the number of files: yields (results frame, traces) per block, in file
    order within each (scenario, η) group of the block. A recording's rows equal those of one
    :func:`infer_episodes` over every file (each recording is replayed independently; methods are
    built once per scenario and η). Unreadable files go to ``on_skip`` as in :func:`read_all`."""
    import polars as pl
    from tqdm import tqdm

    replayer = _Replayer(method, eta, use_actions, prior, method_options)
    paths, scenarios = list(paths), {}
    with tqdm(total=len(paths), desc=f"infer {method}", unit="file", disable=quiet) as bar:
        done = 0  # files of this block the bar has counted: it moves with run_batch's blocks of recordings

        def advance(k: int) -> None:
            nonlocal done
            k = min(k, len(block) - done)  # never past the block's files
            done += k
            bar.update(k)

        for lo in range(0, len(paths), max(1, block_size)):
            block, done = paths[lo: lo + block_size], 0
            episodes = read_all(block, strict, quiet=True, on_skip=on_skip, scenarios=scenarios)
            if episodes:
                check_replay_size(episodes)
                frames, traces = [], []
                for key, eps in replayer.groups(episodes).items():
                    f, t = _replay_or_skip(replayer, key, eps, block_size, strict, on_skip, advance)
                    frames.extend(f)
                    traces.extend(t)
                if frames:
                    yield pl.concat(frames, how="diagonal_relaxed"), traces
            bar.update(len(block) - done)  # the files skipped, and any the replay did not count
