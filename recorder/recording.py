"""Self-describing MCAP recordings: one episode per file, JSON messages with JSON Schema.

:class:`RecordingWriter` writes the session metadata and the scenario file first, then one step at a
time, flushing a chunk every ``flush_every_steps`` steps so a killed process loses at most that many
steps. :func:`read` returns a typed :class:`Episode`, recovering what it can from a file that was cut
off (no footer) and failing with a :class:`RecordingError` that names the file and the field.
"""

from __future__ import annotations

import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from . import topics
from ._version import __version__
from .scenario import ACTION_NAMES, Scenario, ScenarioError, parse_scenario


class RecordingError(ValueError):
    """A file is not a readable percept recording; the message names the file and the field."""


class RecordingWriter:
    """Writes one episode to ``path``.

    ``metadata`` goes into the ``percept.session`` record (values are stringified; dicts and lists as
    JSON). ``theta`` (ground truth) is written once under ``/ground_truth/theta`` when given.
    ``foxglove`` adds Foxglove's scene channels (:mod:`recorder.foxglove_scene`).
    Use as a context manager, or call :meth:`close` with the end reason.
    """

    def __init__(
        self,
        path: str | Path,
        scenario: Scenario,
        metadata: dict[str, Any],
        theta: int | None = None,
        flush_every_steps: int = 1,
        start_time_ns: int | None = None,
        foxglove: bool = True,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile=topics.PROFILE, library=f"percept {__version__}")
        self._flush_every = max(1, int(flush_every_steps))
        self._start_ns = time.time_ns() if start_time_ns is None else start_time_ns
        self._channels = {}
        for topic, schema in topics.SCHEMAS.items():
            if topic == topics.GT_THETA and theta is None:
                continue
            sid = self._writer.register_schema(schema["title"], SchemaEncoding.JSONSchema, orjson.dumps(schema))
            self._channels[topic] = self._writer.register_channel(topic, MessageEncoding.JSON, sid)
        meta = {"percept_version": __version__, "scenario": scenario.name, "scenario_sha256": scenario.sha256,
                **metadata}
        missing = [k for k in topics.REQUIRED_METADATA if k not in meta]
        if missing:
            raise ValueError(f"recording metadata lacks {', '.join(missing)}")
        self._writer.add_metadata(topics.SESSION_METADATA, {k: _to_str(v) for k, v in meta.items()})
        self._writer.add_attachment(self._start_ns, self._start_ns, topics.SCENARIO_ATTACHMENT,
                                    "application/toml", scenario.source.encode())
        if theta is not None:
            self._write(topics.GT_THETA, self._start_ns, {"theta": int(theta), "cells": scenario.theta_cells(theta)})
        self._foxglove = None
        if foxglove:  # Foxglove's scene channels beside ours (recorder.foxglove_scene)
            from .foxglove_scene import FoxgloveScene

            self._foxglove = FoxgloveScene(self._writer, scenario, theta, self._start_ns)
        self._writer.flush()
        self.steps_written = -1
        self.closed = False

    def _write(self, topic: str, log_time_ns: int, message: dict) -> None:
        self._writer.add_message(self._channels[topic], log_time_ns, orjson.dumps(message), log_time_ns)

    def write_step(
        self,
        step: int,
        observation: tuple[int, int],
        prev_action: int | None = None,
        state: tuple[int, int] | None = None,
        rescued: list[tuple[int, int]] | None = None,
        reward: float = 0.0,
        log_time_ns: int | None = None,
    ) -> None:
        """Write step ``step``: the action taken after observation ``step - 1`` (when ``step > 0``),
        the true state (when given) and observation z_step as (row, col)."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        if prev_action is not None:
            a = int(prev_action)
            self._write(topics.ACTION, t, {"step": step - 1, "action": a, "name": ACTION_NAMES[a]})
        if state is not None:
            self._write(topics.GT_STATE, t, {"step": step, "row": int(state[0]), "col": int(state[1]),
                                             "rescued": [[int(r), int(c)] for r, c in (rescued or [])],
                                             "reward": float(reward)})
        self._write(topics.OBSERVATION, t, {"step": step, "row": int(observation[0]), "col": int(observation[1])})
        if self._foxglove is not None:
            self._foxglove.write_step(step, observation, state, t)
        self.steps_written = step
        if (step + 1) % self._flush_every == 0:
            self._writer.flush()

    def close(self, reason: str, log_time_ns: int | None = None) -> None:
        """Write ``/episode_end`` with ``reason`` and finish the file (summary and footer). Idempotent."""
        if self.closed:
            return
        if reason not in topics.END_REASONS:
            raise ValueError(f"end reason {reason!r} is not one of {topics.END_REASONS}")
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self._write(topics.EPISODE_END, t, {"step": max(self.steps_written, 0), "reason": reason})
        self._writer.finish()
        self._file.close()
        self.closed = True

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.closed:
            self.close(topics.INTERRUPTED)


def _to_str(value: Any) -> str:
    if isinstance(value, str):
        return value
    return orjson.dumps(value, option=orjson.OPT_SORT_KEYS).decode()


@dataclass(frozen=True)
class GroundTruth:
    """What only the simulator knew: for scoring, never for computing a posterior."""

    theta: int
    cells: dict[str, str]
    positions: np.ndarray | None  # [T+1, 2] true (row, col)
    rescued_counts: np.ndarray | None  # [T+1]
    rewards: np.ndarray | None  # [T+1], reward of the transition into each step


@dataclass(frozen=True)
class Episode:
    """One recording, read back.

    ``observations`` [T+1, 2] (row, col) for z_0..z_T; ``actions`` [T] (None when the file has no
    ``/action``); ``end_reason`` is None when the file was cut off before its end; ``recovered`` says
    the file had no footer and was read up to its last complete chunk.
    """

    path: Path
    scenario: Scenario
    observations: np.ndarray
    actions: np.ndarray | None
    end_reason: str | None
    metadata: dict[str, str]
    ground_truth: GroundTruth | None
    recovered: bool
    channel_counts: dict[str, int] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """T: the number of actions (observations minus one)."""
        return len(self.observations) - 1

    @property
    def agent(self) -> str:
        return self.metadata.get("agent", "unknown")

    def metadata_float(self, key: str) -> float | None:
        value = self.metadata.get(key)
        try:
            return None if value in (None, "", "null") else float(value)
        except ValueError:
            raise RecordingError(f"{self.path}: metadata {topics.SESSION_METADATA}.{key} is not a number: {value!r}") from None

    def without_ground_truth(self) -> Episode:
        """A copy with the ground truth removed (what an inference method is allowed to see)."""
        from dataclasses import replace

        return replace(self, ground_truth=None)


_CUT_ERRORS = (McapError, struct.error, EOFError, ValueError)


def read(path: str | Path, scenario: Scenario | None = None) -> Episode:
    """Read the recording at ``path``.

    The scenario comes from the file's ``scenario.toml`` attachment unless ``scenario`` is given (in
    which case its hash must match the file's). Raises :class:`RecordingError` for a file that is not
    MCAP, lacks ``/observation`` or holds malformed messages.
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from e
    channels: dict[int, str] = {}
    messages: dict[str, list[dict]] = {}
    metadata: dict[str, str] | None = None
    scenario_text: str | None = None
    complete = False
    n_records = 0
    with fh:
        head = fh.read(8)
        if head != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file (its first bytes are {head[:8]!r})")
        fh.seek(0)
        try:
            for record in StreamReader(fh, record_size_limit=1 << 30).records:
                n_records += 1
                if isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is None:
                        raise RecordingError(f"{path}: message on unknown channel {record.channel_id}")
                    if topic not in topics.SCHEMAS:  # another schema's channel (Foxglove's): counted, not decoded
                        messages.setdefault(topic, []).append(None)
                        continue
                    try:
                        messages.setdefault(topic, []).append(orjson.loads(record.data))
                    except orjson.JSONDecodeError as e:
                        raise RecordingError(f"{path}: {topic} message is not JSON ({e})") from None
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Metadata) and record.name == topics.SESSION_METADATA:
                    metadata = dict(record.metadata)
                elif isinstance(record, Attachment) and record.name == topics.SCENARIO_ATTACHMENT:
                    scenario_text = record.data.decode()
                elif isinstance(record, Footer):
                    complete = True
                elif isinstance(record, Schema):
                    pass
        except RecordingError:
            raise
        except _CUT_ERRORS:
            if n_records == 0:
                raise RecordingError(f"{path}: MCAP file holds no readable record") from None
    return _build_episode(path, scenario, channels, messages, metadata, scenario_text, recovered=not complete)


def _build_episode(path, scenario, channels, messages, metadata, scenario_text, recovered) -> Episode:
    if metadata is None:
        raise RecordingError(f"{path}: no {topics.SESSION_METADATA} metadata record: not a percept recording")
    if scenario is None:
        if scenario_text is None:
            raise RecordingError(f"{path}: no {topics.SCENARIO_ATTACHMENT} attachment and no scenario given")
        try:
            scenario = parse_scenario(scenario_text, origin=f"{path}:{topics.SCENARIO_ATTACHMENT}")
        except ScenarioError as e:
            raise RecordingError(str(e)) from None
    recorded_sha = metadata.get("scenario_sha256")
    if recorded_sha and recorded_sha != scenario.sha256:
        raise RecordingError(
            f"{path}: metadata scenario_sha256 {recorded_sha[:12]}… does not match scenario "
            f"{scenario.name!r} ({scenario.sha256[:12]}…): the recording is of another scenario"
        )
    if topics.OBSERVATION not in set(channels.values()) or not messages.get(topics.OBSERVATION):
        raise RecordingError(f"{path}: no {topics.OBSERVATION} messages: nothing to replay")

    obs = _table(path, topics.OBSERVATION, messages[topics.OBSERVATION], ("step", "row", "col"))
    obs = obs[np.argsort(obs[:, 0], kind="stable")]
    if not np.array_equal(obs[:, 0], np.arange(len(obs))):
        bad = int(np.flatnonzero(obs[:, 0] != np.arange(len(obs)))[0])
        raise RecordingError(f"{path}: {topics.OBSERVATION} steps are not 0..T: step {bad} is missing or repeated")
    n_steps = len(obs) - 1

    actions = None
    if messages.get(topics.ACTION):
        act = _table(path, topics.ACTION, messages[topics.ACTION], ("step", "action"))
        act = act[np.argsort(act[:, 0], kind="stable")]
        act = act[act[:, 0] < n_steps]  # an action whose next observation was cut off
        if not np.array_equal(act[:, 0], np.arange(len(act))) or len(act) != n_steps:
            raise RecordingError(f"{path}: {topics.ACTION} steps do not match the observations 0..{n_steps}")
        if ((act[:, 1] < 0) | (act[:, 1] > 3)).any():
            step = int(act[(act[:, 1] < 0) | (act[:, 1] > 3)][0, 0])
            raise RecordingError(f"{path}: {topics.ACTION} at step {step}: action must be 0..3")
        actions = act[:, 1].copy()

    end_reason = None
    if messages.get(topics.EPISODE_END):
        end = messages[topics.EPISODE_END][-1]
        end_reason = end.get("reason")
        if end_reason not in topics.END_REASONS:
            raise RecordingError(f"{path}: {topics.EPISODE_END}.reason {end_reason!r} is not one of {topics.END_REASONS}")

    truth = None
    if messages.get(topics.GT_THETA):
        gt = messages[topics.GT_THETA][0]
        if not isinstance(gt.get("theta"), int) or not 0 <= gt["theta"] < scenario.n_theta:
            raise RecordingError(f"{path}: {topics.GT_THETA}.theta {gt.get('theta')!r} is not a configuration of {scenario.name!r}")
        positions = rescued = rewards = None
        if messages.get(topics.GT_STATE):
            states = sorted(messages[topics.GT_STATE], key=lambda m: m["step"])[: n_steps + 1]
            positions = np.array([(m["row"], m["col"]) for m in states], dtype=np.int64)
            rescued = np.array([len(m["rescued"]) for m in states], dtype=np.int64)
            rewards = np.array([m["reward"] for m in states], dtype=np.float64)
        truth = GroundTruth(theta=gt["theta"], cells=dict(gt["cells"]), positions=positions,
                            rescued_counts=rescued, rewards=rewards)

    counts = Counter()
    for topic, msgs in messages.items():
        counts[topic] = len(msgs)
    return Episode(path=path, scenario=scenario, observations=obs[:, 1:].copy(), actions=actions,
                   end_reason=end_reason, metadata=metadata, ground_truth=truth, recovered=recovered,
                   channel_counts=dict(counts))


def _table(path: Path, topic: str, msgs: list[dict], keys: tuple[str, ...]) -> np.ndarray:
    try:
        table = np.array([[m[k] for k in keys] for m in msgs])
    except (KeyError, TypeError) as e:
        raise RecordingError(f"{path}: a {topic} message lacks field {e}") from None
    if table.dtype.kind not in "iu":
        bad = next(i for i, m in enumerate(msgs) if not all(isinstance(m[k], int) for k in keys))
        raise RecordingError(f"{path}: {topic} message {bad}: fields {', '.join(keys)} must be integers")
    return table.astype(np.int64).reshape(-1, len(keys))


def find_recordings(paths: list[str | Path]) -> list[Path]:
    """Expand files and folders into a sorted list of ``.mcap`` files; a missing path is an error."""
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found.extend(sorted(p.rglob("*.mcap")))
        elif p.is_file():
            found.append(p)
        else:
            raise RecordingError(f"{p}: no such file or folder")
    return found
