"""Self-describing MCAP recordings: one episode per file, JSON messages with JSON Schema.

:class:`RecordingWriter` writes the session metadata and the scenario file first, then one step at a
time, flushing a chunk every ``flush_every_steps`` steps so a killed process loses at most that many
steps; a file takes its final name only once z_0 is flushed into it. :func:`read` returns a typed
:class:`Episode`: it checks every chunk's CRC, recovers what it can from a file that was cut off (no
footer) or holds a corrupt chunk (the steps before it, the damage named with its byte offset), and
fails with a :class:`RecordingError` that names the file and the field.
"""

from __future__ import annotations

import io
import re
import struct
import time
import warnings
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Statistics
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from . import topics
from ._version import __version__
from .scenario import ACTION_NAMES, Scenario, ScenarioError, ScenarioWarning, decode_text, parse_scenario
from .storage import find, is_dir, is_file, is_url, location, read_bytes


class RecordingError(ValueError):
    """A file is not a readable percept recording; the message names the file and the field."""


class ImpossibleRecording(RecordingError):
    """A readable recording that no configuration explains under a method (every θ rules some step out):
    ``infer`` leaves it out with a warning, where other recording errors stop the batch."""


class RecordingWriter:
    """Writes one episode to ``path``.

    ``metadata`` goes into the ``percept.session`` record (values are stringified; dicts and lists as
    JSON). ``theta`` (ground truth) is written once under ``/ground_truth/theta`` when given.
    ``foxglove`` adds Foxglove's scene channels (:mod:`recorder.foxglove_scene`).
    Use as a context manager, or call :meth:`close` with the end reason.

    The file is written under a hidden temporary name (``.NAME.part`` beside ``path``) and renamed to
    ``path`` once step 0 is flushed (or at :meth:`close`), so a file under its final name is readable
    from its first byte on: a process killed earlier leaves only the ``.part`` file, which no reader
    picks up.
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
        self._part = self.path.with_name(f".{self.path.name}.part")
        self._file = open(self._part, "wb")
        self.published = False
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
        session = {k: _to_str(v) for k, v in meta.items() if k != topics.SESSION_CRC}
        # the CRC first: a corrupt length that cuts the map short drops other entries, never the CRC
        self._writer.add_metadata(topics.SESSION_METADATA, {topics.SESSION_CRC: session_crc(session), **session})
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
        if (step + 1) % self._flush_every == 0 or not self.published:
            self._writer.flush()
        if not self.published:
            self._publish()

    def _publish(self) -> None:
        """Give the file its final name (what it holds so far is flushed)."""
        self._part.replace(self.path)
        self.published = True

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
        if not self.published:
            self._publish()
        self.closed = True

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.closed:
            self.close(topics.INTERRUPTED)


def session_crc(session: dict[str, str]) -> str:
    """CRC-32 of the ``percept.session`` entries (all but the CRC itself) as sorted-key JSON, in hex."""
    body = {k: v for k, v in session.items() if k != topics.SESSION_CRC}
    return f"{zlib.crc32(orjson.dumps(body, option=orjson.OPT_SORT_KEYS)):08x}"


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
    rewards: np.ndarray | None  # [T+1], reward of the transition into each step


@dataclass(frozen=True)
class Episode:
    """One recording, read back.

    ``observations`` [T+1, 2] (row, col) for z_0..z_T; ``actions`` [T] (None when the file has no
    ``/action``); ``end_reason`` is None when the file was cut off before its end; ``recovered`` says
    the file had no footer and was read up to its last complete chunk. ``damage`` describes a corrupt
    record (with its byte offset) where reading stopped; the episode holds every step before it.
    """

    path: Path | str  # a str for a URL (see recorder.storage)
    scenario: Scenario
    observations: np.ndarray
    actions: np.ndarray | None
    end_reason: str | None
    metadata: dict[str, str]
    ground_truth: GroundTruth | None
    recovered: bool
    channel_counts: dict[str, int] = field(default_factory=dict)
    damage: str | None = None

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


_MAGIC = b"\x89MCAP0\r\n"
_METADATA_KEY = re.compile(r"[a-z0-9_.-]{1,64}")
_PARSE_ERRORS = (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError, IndexError, KeyError,
                 OverflowError, MemoryError)
_FOOTER_TAIL = 9 + 20 + len(_MAGIC)  # footer record (opcode, length, 20-byte body) and the closing magic


class _Stop(Exception):
    """Reading stops at byte ``offset``: the file is cut off there (``cut``) or a record is corrupt."""

    def __init__(self, offset: int, why: str, cut: bool):
        super().__init__(why)
        self.offset, self.why, self.cut = offset, why, cut


def _inflate(chunk: Chunk, offset: int) -> bytes:
    """The checked, decompressed records of ``chunk`` (at byte ``offset``); output is never
    preallocated from the header, so a corrupt size cannot exhaust memory."""
    limit = max(1 << 20, 1024 * len(chunk.data))
    if chunk.uncompressed_size > limit:
        raise _Stop(offset, f"chunk at byte {offset} claims {chunk.uncompressed_size} bytes uncompressed", False)
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _Stop(offset, f"chunk at byte {offset} has unknown compression {chunk.compression[:20]!r}", False)
    except _Stop:
        raise
    except Exception as e:  # noqa: BLE001 - zstd and lz4 raise their own error types for bad input
        raise _Stop(offset, f"chunk at byte {offset} does not decompress ({type(e).__name__})", False) from None
    if len(data) != chunk.uncompressed_size:
        raise _Stop(offset, f"chunk at byte {offset} decompresses to {len(data)} bytes, its header says "
                            f"{chunk.uncompressed_size}", False)
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Stop(offset, f"chunk at byte {offset} fails its CRC check", False)
    return data


def _records(data: bytes) -> Iterator[tuple[int, object]]:
    """(byte offset, record) of every data-section record of an MCAP file in memory, chunks opened
    and checked (CRC); a :class:`_Stop` where the file is cut off or a record is corrupt. The
    summary section is walked but not parsed; a ``None`` record marks the footer."""
    n = len(data)
    laid_out = n >= 8 + _FOOTER_TAIL and data.endswith(_MAGIC) and data[-_FOOTER_TAIL] == Opcode.FOOTER
    pos, in_summary = 8, False
    while True:
        if pos + 9 > n:
            raise _Stop(pos, f"cut off at byte {pos}", cut=not laid_out)
        opcode, length = data[pos], int.from_bytes(data[pos + 1: pos + 9], "little")
        body = data[pos + 9: pos + 9 + length]
        if pos + 9 + length > n:
            raise _Stop(pos, f"cut off at byte {pos}" if not laid_out else
                        f"record at byte {pos} claims {length} bytes, past the end of the file", cut=not laid_out)
        if opcode == Opcode.FOOTER:
            if laid_out and pos != n - _FOOTER_TAIL:  # a flipped opcode (chunk 0x06 -> 0x02) ends the walk early
                raise _Stop(pos, f"record at byte {pos} has the footer's opcode, but the footer is at byte "
                                 f"{n - _FOOTER_TAIL}", False)
            yield pos, None
            return
        try:
            if in_summary:
                if opcode == Opcode.STATISTICS:  # to check that no data record was skipped (a flipped opcode)
                    yield pos, Statistics.read(ReadDataStream(io.BytesIO(body)))
            elif opcode == Opcode.DATA_END:
                in_summary = True
            elif opcode == Opcode.CHUNK:
                inner = _inflate(Chunk.read(ReadDataStream(io.BytesIO(body))), pos)
                for record in _chunk_records(inner, pos):
                    yield pos, record
            elif opcode == Opcode.ATTACHMENT:
                record = Attachment.read(ReadDataStream(io.BytesIO(body)))
                crc = int.from_bytes(body[-4:], "little")
                if crc and zlib.crc32(body[:-4]) != crc:
                    raise _Stop(pos, f"attachment at byte {pos} fails its CRC check", False)
                yield pos, record
            elif opcode == Opcode.METADATA:
                yield pos, Metadata.read(ReadDataStream(io.BytesIO(body)))
            elif opcode in (Opcode.CHANNEL, Opcode.MESSAGE):
                yield pos, _parse_inner(opcode, body)
        except _Stop:
            raise
        except _PARSE_ERRORS as e:
            raise _Stop(pos, f"record at byte {pos} is corrupt ({type(e).__name__})", False) from None
        pos += 9 + length


def _parse_inner(opcode: int, body: bytes):
    stream = ReadDataStream(io.BytesIO(body))
    return Channel.read(stream) if opcode == Opcode.CHANNEL else Message.read(stream, len(body))


def _chunk_records(data: bytes, offset: int) -> Iterator[object]:
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise _Stop(offset, f"chunk at byte {offset} holds a cut record", False)
        opcode, length = data[pos], int.from_bytes(data[pos + 1: pos + 9], "little")
        if pos + 9 + length > n:
            raise _Stop(offset, f"chunk at byte {offset} holds a cut record", False)
        if opcode in (Opcode.CHANNEL, Opcode.MESSAGE):
            yield _parse_inner(opcode, data[pos + 9: pos + 9 + length])
        pos += 9 + length


def read(path: str | Path, scenario: Scenario | None = None) -> Episode:
    """Read the recording at ``path``.

    The scenario comes from the file's ``scenario.toml`` attachment unless ``scenario`` is given (in
    which case its hash must match the file's). Every chunk's CRC is checked. A file cut off (a
    killed writer) or with a corrupt chunk reads back up to the last intact chunk before the cut, the
    episode marked cut there (``recovered``, ``end_reason`` None, ``damage`` naming the byte offset of
    a corrupt record). Raises :class:`RecordingError`, naming the file, for a file that is not MCAP,
    is cut or corrupt before its first observation, or holds malformed messages.
    """
    path = location(path)
    try:
        data = read_bytes(path)
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror or e})") from None
    if not data.startswith(_MAGIC):
        raise RecordingError(f"{path}: not an MCAP file (its first bytes are {data[:8]!r})")
    channels: dict[int, str] = {}
    messages: dict[str, list[dict]] = {}
    metadata: dict[str, str] | None = None
    scenario_text: str | None = None
    complete = False
    stop: _Stop | None = None
    statistics: Statistics | None = None
    try:
        for offset, record in _records(data):
            if record is None:
                complete = True
            elif isinstance(record, Statistics):
                statistics = record
            elif isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is None:
                    raise RecordingError(f"{path}: message on unknown channel {record.channel_id} (byte {offset})")
                if topic not in topics.SCHEMAS:  # another schema's channel (Foxglove's): counted, not decoded
                    messages.setdefault(topic, []).append(None)
                    continue
                try:
                    message = orjson.loads(record.data)
                except orjson.JSONDecodeError as e:
                    raise RecordingError(f"{path}: {topic} message is not JSON ({e})") from None
                if not isinstance(message, dict):
                    raise RecordingError(f"{path}: {topic} message is not a JSON object")
                messages.setdefault(topic, []).append(message)
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Metadata) and record.name == topics.SESSION_METADATA:
                metadata = dict(record.metadata)
            elif isinstance(record, Attachment) and record.name == topics.SCENARIO_ATTACHMENT:
                try:
                    scenario_text = decode_text(record.data, f"{path}:{topics.SCENARIO_ATTACHMENT}")
                except ScenarioError as e:
                    raise RecordingError(str(e)) from None
    except _Stop as e:
        stop = e
    if stop is not None:
        missing = ("its percept.session metadata" if metadata is None else
                   f"its {topics.SCENARIO_ATTACHMENT} attachment" if scenario_text is None and scenario is None else
                   f"its first {topics.OBSERVATION}" if not messages.get(topics.OBSERVATION) else None)
        if missing is not None:
            what = f"file is cut off at byte {stop.offset}" if stop.cut else f"file is corrupt: {stop.why}"
            raise RecordingError(f"{path}: {what}, before {missing}")
    if complete and statistics is not None:
        held = sum(len(v) for v in messages.values())
        if held != statistics.message_count:  # a record the walk could not see as a chunk or message
            raise RecordingError(f"{path}: file is corrupt: its summary counts {statistics.message_count} messages, "
                                 f"its data section holds {held} (a record's opcode or length is damaged)")
    damage = None if stop is None or stop.cut else stop.why
    return _build_episode(path, scenario, channels, messages, metadata, scenario_text, recovered=not complete,
                          damage=damage)


_SCENARIOS: dict[str, Scenario] = {}  # attachment text -> parsed scenario (most recordings share one)
_SCENARIO_CACHE_SIZE = 32


def _attached_scenario(path: Path, text: str) -> Scenario:
    """The scenario of a ``scenario.toml`` attachment, parsed once per distinct text: parsing and
    building its tables is most of the cost of reading a short recording. The scenario's ``origin``
    names the first file it was read from."""
    scenario = _SCENARIOS.get(text)
    if scenario is None:
        try:
            with warnings.catch_warnings():  # the recorder warned already, when it used the scenario
                warnings.simplefilter("ignore", ScenarioWarning)
                scenario = parse_scenario(text, origin=f"{path}:{topics.SCENARIO_ATTACHMENT}")
        except ScenarioError as e:
            raise RecordingError(str(e)) from None
        if len(_SCENARIOS) >= _SCENARIO_CACHE_SIZE:
            _SCENARIOS.pop(next(iter(_SCENARIOS)))
        _SCENARIOS[text] = scenario
    return scenario


def _lost_crc_key(key: str) -> bool:
    """Whether ``key``, the first of a ``percept.session`` record without the CRC, is the CRC's key (written
    first) after one flipped bit: in its name (one character changed) or in its length (a prefix). Such a
    record would otherwise read as one from before the CRC, which is not checked."""
    crc = topics.SESSION_CRC
    if len(key) == len(crc):
        return sum(a != b for a, b in zip(key, crc)) == 1
    return 4 <= len(key) < len(crc) and crc.startswith(key) and bin(len(key) ^ len(crc)).count("1") == 1


def _build_episode(path, scenario, channels, messages, metadata, scenario_text, recovered, damage=None) -> Episode:
    if metadata is None:
        raise RecordingError(f"{path}: no {topics.SESSION_METADATA} metadata record: not a percept recording")
    bad_key = next((k for k in metadata if not _METADATA_KEY.fullmatch(k)), None)
    if bad_key is not None:
        raise RecordingError(f"{path}: metadata {topics.SESSION_METADATA} has key {bad_key[:40]!r}, not a lowercase "
                             f"name: the metadata record is corrupt")
    if topics.SESSION_CRC in metadata:
        if metadata[topics.SESSION_CRC] != session_crc(metadata):
            raise RecordingError(f"{path}: metadata {topics.SESSION_METADATA} fails its {topics.SESSION_CRC} check: "
                                 f"the metadata record is corrupt")
    elif _lost_crc_key(next(iter(metadata), "")):
        raise RecordingError(f"{path}: metadata {topics.SESSION_METADATA} has no {topics.SESSION_CRC} but begins with "
                             f"key {next(iter(metadata))!r}, its key damaged (a character or the length changed): "
                             f"the metadata record is corrupt")
    if scenario is None:
        if scenario_text is None:
            raise RecordingError(f"{path}: no {topics.SCENARIO_ATTACHMENT} attachment and no scenario given")
        scenario = _attached_scenario(path, scenario_text)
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
        end_reason = messages[topics.EPISODE_END][-1].get("reason")
        if end_reason not in topics.END_REASONS:
            raise RecordingError(f"{path}: {topics.EPISODE_END}.reason {end_reason!r} is not one of {topics.END_REASONS}")

    truth = None
    if messages.get(topics.GT_THETA):
        gt = messages[topics.GT_THETA][0]
        if not isinstance(gt.get("theta"), int) or not 0 <= gt["theta"] < scenario.n_theta:
            raise RecordingError(f"{path}: {topics.GT_THETA}.theta {gt.get('theta')!r} is not a configuration of {scenario.name!r}")
        if not isinstance(gt.get("cells"), dict):
            raise RecordingError(f"{path}: {topics.GT_THETA}.cells is missing or not an object")
        positions = rewards = None
        if messages.get(topics.GT_STATE):
            positions, rewards = _ground_truth_states(path, messages[topics.GT_STATE], n_steps)
        truth = GroundTruth(theta=gt["theta"], cells=dict(gt["cells"]), positions=positions, rewards=rewards)

    counts = Counter()
    for topic, msgs in messages.items():
        counts[topic] = len(msgs)
    return Episode(path=path, scenario=scenario, observations=obs[:, 1:].copy(), actions=actions,
                   end_reason=end_reason, metadata=metadata, ground_truth=truth, recovered=recovered,
                   channel_counts=dict(counts), damage=damage)


def _ground_truth_states(path: Path, msgs: list[dict], n_steps: int):
    """(positions [T+1, 2], rewards [T+1]) of the ``/ground_truth/state`` messages (each message's
    fields checked, its rescued list included)."""
    for i, m in enumerate(msgs):
        for key, kind in (("step", int), ("row", int), ("col", int), ("rescued", list), ("reward", int | float)):
            if key not in m:
                raise RecordingError(f"{path}: {topics.GT_STATE} message {i} lacks field {key!r}")
            if isinstance(m[key], bool) or not isinstance(m[key], kind):
                raise RecordingError(f"{path}: {topics.GT_STATE} message {i}: field {key!r} has the wrong type "
                                     f"({type(m[key]).__name__})")
    states = sorted(msgs, key=lambda m: m["step"])[: n_steps + 1]
    return (np.array([(m["row"], m["col"]) for m in states], dtype=np.int64).reshape(-1, 2),
            np.array([m["reward"] for m in states], dtype=np.float64))


def _table(path: Path, topic: str, msgs: list[dict], keys: tuple[str, ...]) -> np.ndarray:
    try:
        table = np.array([[m[k] for k in keys] for m in msgs])
    except (KeyError, TypeError) as e:
        raise RecordingError(f"{path}: a {topic} message lacks field {e}") from None
    if table.dtype.kind not in "iu":
        bad = next(i for i, m in enumerate(msgs) if not all(isinstance(m[k], int) for k in keys))
        raise RecordingError(f"{path}: {topic} message {bad}: fields {', '.join(keys)} must be integers")
    return table.astype(np.int64).reshape(-1, len(keys))


def find_recordings(paths: list[str | Path]) -> list[Path | str]:
    """Expand files and folders (paths, or fsspec URLs: :mod:`recorder.storage`) into a sorted list of
    ``.mcap`` files, each once (a file named twice, or inside a folder also given, would count twice in the
    statistics); a missing path is an error."""
    found: list[Path | str] = []
    for p in map(location, paths):
        if is_url(p):
            try:
                if is_dir(p):
                    found.extend(find(p, ".mcap"))
                elif is_file(p):
                    found.append(p)
                else:
                    raise RecordingError(f"{p}: no such file or folder")
            except OSError as e:
                raise RecordingError(f"{p}: cannot read ({e.strerror or e})") from None
        elif p.is_dir():
            found.extend(sorted(f for f in p.rglob("*.mcap") if f.is_file()))
        elif p.is_file():
            found.append(p)
        else:
            raise RecordingError(f"{p}: no such file or folder")
    seen: set[str] = set()
    unique = []
    for f in found:
        key = f if isinstance(f, str) else str(f.resolve())
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique
