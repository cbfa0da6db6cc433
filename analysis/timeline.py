"""Posterior traces (or plain recordings) to rerun, for step-by-step review.

Each recording gets its own subtree ``recordings/<name>/`` on one ``step`` timeline: the maze (walls,
injuries, start, uncertain cells labelled and coloured by their current marginal), the observed
position and, with ground truth, the true position and its trail; the posterior as a bar chart; the
cells' marginals (one entity ``marginals``, one named line per cell and option), ``p_true`` and the
entropy as series. :func:`blueprint` lays this out, one tab per
recording. Nothing here opens a viewer: the caller picks a sink (file, spawn, connect).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

STEP_TIMELINE = "step"
ROOT = "recordings"
PROPERTIES = "percept"  # the recording property (entity /__properties/percept) with version and command

# segmentation classes of the static maze
_EMPTY, _WALL, _INJURY, _START, _UNCERTAIN = 0, 1, 2, 3, 4
_CLASS_COLORS = {_EMPTY: (235, 235, 235), _WALL: (40, 40, 40), _INJURY: (220, 40, 40), _START: (60, 160, 60),
                 _UNCERTAIN: (240, 200, 60)}
OPTION_COLORS = {"empty": np.array([235, 235, 235]), "wall": np.array([40, 40, 40]), "injury": np.array([220, 40, 40])}
OBSERVED_COLOR, TRUE_COLOR, _ENTROPY = (40, 110, 230), (30, 170, 70), (240, 140, 40)
_SERIES_COLORS = ((228, 26, 28), (55, 126, 184), (77, 175, 74), (152, 78, 163), (255, 127, 0), (166, 86, 40),
                  (247, 129, 191), (153, 153, 153), (255, 255, 51))


def entity(name: str, *parts: str) -> str:
    import rerun as rr

    return "/".join([ROOT, rr.escape_entity_path_part(name), *parts])


def maze_image(scenario) -> np.ndarray:
    """[H, W] class ids of the static maze (uncertain cells as their own class)."""
    lut = {"#": _WALL, ".": _EMPTY, "S": _START, "H": _INJURY}
    return np.array([[lut.get(ch, _UNCERTAIN) for ch in row] for row in scenario.grid], dtype=np.uint8)


_STATIC: dict[str, dict] = {}  # scenario sha256 -> its static archetypes (rerun's constructors cost ~0.3 ms each)


def _static(scenario) -> dict:
    """The archetypes every recording of ``scenario`` logs as static, built once per scenario."""
    import rerun as rr

    if scenario.sha256 in _STATIC:
        return _STATIC[scenario.sha256]
    centers, _ = cell_centres(scenario)
    h, w = scenario.shape
    styles = {
        "maze": rr.AnnotationContext([
            rr.AnnotationInfo(id=i, label=label, color=_CLASS_COLORS[i])
            for i, label in ((_EMPTY, "empty"), (_WALL, "wall"), (_INJURY, "injury"), (_START, "start"),
                             (_UNCERTAIN, "uncertain"))]),
        "maze/grid": rr.SegmentationImage(maze_image(scenario), draw_order=0.0),
        "maze/observed": rr.Points2D.from_fields(colors=[OBSERVED_COLOR], radii=[0.3], draw_order=10.0),
        "maze/true": rr.Points2D.from_fields(colors=[TRUE_COLOR], radii=[0.22], draw_order=10.0),
        "maze/trail": rr.LineStrips2D.from_fields(colors=[TRUE_COLOR], radii=[0.05], draw_order=5.0),
        "maze/cells": rr.Boxes2D.from_fields(centers=centers, half_sizes=np.full_like(centers, 0.5), show_labels=True,
                                             colors=[_CLASS_COLORS[_UNCERTAIN]], draw_order=3.0),
        "maze/belief": rr.Image.from_fields(format=rr.components.ImageFormat(width=w, height=h, color_model="RGB",
                                                                             channel_datatype="U8"), draw_order=1.0),
        "p_true": rr.SeriesLines(names="P(true θ)", colors=[TRUE_COLOR]),
        "entropy": rr.SeriesLines(names="entropy (nats)", colors=[_ENTROPY]),
    }
    series = [(f"cell {label} {option}", _SERIES_COLORS[(j + o - 1) % len(_SERIES_COLORS)])
              for j, (label, options) in enumerate(scenario.cells) for o, option in enumerate(options[1:], start=1)]
    styles["marginals"] = rr.SeriesLines(names=[n for n, _ in series], colors=[c for _, c in series])
    if len(_STATIC) >= 16:
        _STATIC.clear()
    return _STATIC.setdefault(scenario.sha256, styles)


def _log_static(rec, name: str, scenario, part: str) -> str:
    """Log the static archetype of entity ``part`` of recording ``name``; returns the entity path."""
    path = entity(name, *part.split("/"))
    rec.log(path, _static(scenario)[part], static=True)
    return path


def log_maze(rec, name: str, scenario) -> None:
    """The static maze of recording ``name``: its annotation context and segmentation image."""
    _log_static(rec, name, scenario, "maze")
    _log_static(rec, name, scenario, "maze/grid")


def marginal_columns(scenario) -> list[int]:
    """Columns of :class:`~inference.Cells` shown as series: every option of each cell but its first,
    in the order of the ``marginals`` entity's lines."""
    out, col = [], 0
    for _, options in scenario.cells:
        out.extend(range(col + 1, col + len(options)))
        col += len(options)
    return out


def marginal_styles(scenario):
    """The ``SeriesLines`` of the ``marginals`` entity: one named, coloured line per entry of
    :func:`marginal_columns`."""
    return _static(scenario)["marginals"]


def cell_centres(scenario) -> tuple[np.ndarray, list[str]]:
    """Centres (x, y) [K, 2] of the uncertain cells in image coordinates, and their labels."""
    centers = np.array([[c + 0.5, r + 0.5] for r, c in map(scenario.cell_position, scenario.cell_labels)], dtype=np.float32)
    return centers, list(scenario.cell_labels)


_STATIC_COLUMNS: dict[str, dict] = {}  # scenario sha256 -> {part: [one-row component columns]}


def _static_columns(scenario) -> dict[str, list]:
    """The static archetypes of :func:`_static` as one-row component columns, built once per scenario."""
    import pyarrow as pa

    if scenario.sha256 not in _STATIC_COLUMNS:
        if len(_STATIC_COLUMNS) >= 16:
            _STATIC_COLUMNS.clear()
        _STATIC_COLUMNS[scenario.sha256] = {
            part: [_Column(batch.component_descriptor(),
                           pa.ListArray.from_arrays(pa.array([0, len(batch.as_arrow_array())], pa.int32()),
                                                    batch.as_arrow_array()))
                   for batch in archetype.as_component_batches()]
            for part, archetype in _static(scenario).items()}
    return _STATIC_COLUMNS[scenario.sha256]


class _Column:
    """A ready arrow list array (row k the instances at step k) as a rerun component column."""

    def __init__(self, descriptor, array):
        self._descriptor, self._array = descriptor, array

    def as_arrow_array(self):
        return self._array

    def component_descriptor(self):
        return self._descriptor


_DESCRIPTORS: dict[str, object] = {}  # descriptors of the per-step components


def _descriptor(component: str):
    import rerun as rr

    if not _DESCRIPTORS:
        _DESCRIPTORS.update(positions=rr.Points2D.descriptor_positions(), strips=rr.LineStrips2D.descriptor_strips(),
                            scalars=rr.Scalars.descriptor_scalars(), text=rr.TextLog.descriptor_text(),
                            labels=rr.Boxes2D.descriptor_labels(), buffer=rr.Image.descriptor_buffer(),
                            bars=rr.BarChart.descriptor_values())
    return _DESCRIPTORS[component]


_STEPS: dict[tuple[int, int], tuple] = {}  # (steps, instances per step) -> (step index column, list offsets)


def _steps(n: int, per_step: int = 1) -> tuple:
    """The ``step`` index 0..n-1 and the offsets [n+1] of ``per_step`` instances per step, built once
    per size (every recording of a length shares them)."""
    key = (n, per_step)
    if key not in _STEPS:
        import pyarrow as pa
        import rerun as rr

        if len(_STEPS) >= 4096:
            _STEPS.clear()
        _STEPS[key] = (rr.TimeColumn(STEP_TIMELINE, sequence=np.arange(n)),
                       pa.array(np.arange(n + 1, dtype=np.int32) * per_step))
    return _STEPS[key]


class _Columns:
    """One recording's entities as rerun chunks built from ready arrow columns: per entity its static
    archetype and one chunk per step-varying component. :meth:`send` sends them all at once (rerun's
    archetype constructors, ``log`` and one send per entity cost more than the data)."""

    def __init__(self, name: str, scenario):
        import rerun as rr

        self._name, self._static = name, _static_columns(scenario)
        self._chunk = rr.chunk.Chunk.from_columns
        self.chunks: list = []

    def static(self, part: str) -> None:
        """Entity ``part``'s static archetype (see :func:`_static`)."""
        self.chunks.append(self._chunk(entity(self._name, *part.split("/")), indexes=[], columns=self._static[part]))

    def add(self, part: str, component: str, values, per_step: int = 1) -> None:
        """Entity ``part``'s ``component`` at steps 0, 1, …: ``values`` an arrow array of ``per_step``
        instances per step."""
        import pyarrow as pa

        index, offsets = _steps(len(values) // per_step, per_step)
        self.chunks.append(self._chunk(entity(self._name, *part.split("/")), indexes=[index],
                                       columns=[_Column(_descriptor(component), pa.ListArray.from_arrays(offsets, values))]))

    def send(self, rec) -> None:
        """Send the chunks to ``rec``."""
        import rerun as rr

        rr.send_chunks(self.chunks, recording=rec)


_ARROW_TYPES: dict[str, object] = {}  # arrow types of rerun components, read off one sample each


def _arrow_type(component: str):
    import rerun as rr

    if component not in _ARROW_TYPES:
        sample = {"tensor": lambda: rr.components.TensorDataBatch(rr.components.TensorData(array=np.zeros(1))),
                  "strip": lambda: rr.components.LineStrip2DBatch([np.zeros((1, 2), np.float32)]),
                  "point": lambda: rr.components.Position2DBatch(np.zeros((1, 2), np.float32)),
                  "image": lambda: rr.components.ImageBufferBatch([np.zeros(1, np.uint8)])}[component]
        _ARROW_TYPES[component] = sample().as_arrow_array().type
    return _ARROW_TYPES[component]


def _points(rc: np.ndarray):
    """Cell (row, col) positions [N, 2] as N arrow ``Position2D`` values at the cell centres (x, y)."""
    import pyarrow as pa

    xy = np.stack([rc[:, 1] + 0.5, rc[:, 0] + 0.5], axis=1).astype(np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(xy.ravel()), type=_arrow_type("point"))


def trail_strips(xy: np.ndarray):
    """The trail so far at every step as N arrow ``LineStrip2D`` values: value k the strip xy[:k+1]
    ([N, 2] positions), written directly (the SDK converts strips one at a time)."""
    import pyarrow as pa

    n = len(xy)
    lengths = np.arange(1, n + 1)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    within = np.arange(offsets[-1]) - np.repeat(offsets[:-1], lengths)  # strip k holds points 0..k
    points = np.ascontiguousarray(xy[within], dtype=np.float32)  # [Σ_k (k+1), 2]
    kind = _arrow_type("strip")
    flat = pa.FixedSizeListArray.from_arrays(pa.array(points.ravel()), type=kind.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), flat, type=kind)


_TENSOR_PARTS: dict[tuple[int, int], tuple] = {}  # (n, width) -> the parts of n tensors of shape [width] but the values
_TENSOR_TYPE: list = []  # [(TensorData struct type, its buffer union, the union's F64 child)], read once


def _tensor_type() -> tuple:
    if not _TENSOR_TYPE:
        proto = _arrow_type("tensor")
        union = proto.field("buffer").type
        names = [union.field(i).name for i in range(union.num_fields)]
        _TENSOR_TYPE.append((proto, union, names.index("F64")))
    return _TENSOR_TYPE[0]


def bar_chart_tensors(values: np.ndarray):
    """``BarChart`` values [N, W] as N arrow ``TensorData`` values (value k the bars of step k).

    rerun's Python SDK builds tensors one at a time (≈ 0.13 ms each); the arrow array of N float64
    tensors of shape [W] is written here directly, in the layout of ``rr.components.TensorData``, from
    parts built once per (N, W) (≈ 10 µs for one tensor)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.float64)
    n, width = values.shape
    proto, union, f64 = _tensor_type()
    if (n, width) not in _TENSOR_PARTS:
        if len(_TENSOR_PARTS) >= 4096:
            _TENSOR_PARTS.clear()
        _TENSOR_PARTS[n, width] = (
            [pa.array([], type=union.field(i).type) for i in range(union.num_fields)],
            pa.array(np.arange(n + 1, dtype=np.int32) * width),  # offsets of the F64 child
            pa.array(np.full(n, union.type_codes[f64], dtype=np.int8)), pa.array(np.arange(n, dtype=np.int32)),
            pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32)), pa.array(np.full(n, width, dtype=np.uint64)),
                                     type=proto.field("shape").type),
            pa.nulls(n, type=proto.field("names").type), union.field(f64).type)
    empty, offsets, codes, rows, shape, no_names, f64_type = _TENSOR_PARTS[n, width]
    children = list(empty)
    children[f64] = pa.ListArray.from_arrays(offsets, pa.array(values.ravel()), type=f64_type)
    # from buffers: UnionArray.from_dense plus a view to rerun's union type cost 3x more
    buffer = pa.Array.from_buffers(union, n, [None, codes.buffers()[1], rows.buffers()[1]], children=children)
    return pa.Array.from_buffers(proto, n, [None], children=[shape, no_names, buffer])


def _image_buffers(pixels: np.ndarray):
    """Images [N, …] (uint8) as N arrow ``ImageBuffer`` values."""
    import pyarrow as pa

    n = len(pixels)
    flat = np.ascontiguousarray(pixels, dtype=np.uint8).reshape(n, -1)
    offsets = pa.array(np.arange(n + 1, dtype=np.int32) * flat.shape[1])
    return pa.ListArray.from_arrays(offsets, pa.array(flat.ravel()), type=_arrow_type("image"))


def _recording_columns(columns: _Columns, episode) -> None:
    """Maze, observed and true positions, trail, actions and rewards of one recording."""
    import pyarrow as pa

    from recorder import ACTION_NAMES

    columns.static("maze")
    columns.static("maze/grid")
    columns.static("maze/observed")
    columns.add("maze/observed", "positions", _points(np.asarray(episode.observations)))
    gt = episode.ground_truth
    if gt is not None and gt.positions is not None:
        columns.static("maze/true")
        columns.add("maze/true", "positions", _points(gt.positions))
        xy = np.stack([gt.positions[:, 1] + 0.5, gt.positions[:, 0] + 0.5], axis=1).astype(np.float32)
        columns.static("maze/trail")
        columns.add("maze/trail", "strips", trail_strips(xy))
        if gt.rewards is not None:
            columns.add("reward", "scalars", pa.array(np.asarray(gt.rewards, dtype=np.float64)))
    if episode.actions is not None and len(episode.actions):
        columns.add("actions", "text", pa.array([f"step {k}: {ACTION_NAMES[a]}" for k, a in enumerate(episode.actions)],
                                                pa.string()))


def log_recording(rec, name: str, episode) -> None:
    """Maze, observed and true positions, trail, actions and rewards of one recording."""
    columns = _Columns(name, episode.scenario)
    _recording_columns(columns, episode)
    columns.send(rec)


_HUNDREDTHS = np.array([f"{k / 100:.2f}" for k in range(101)], dtype=object)


def two_decimals(p: np.ndarray) -> np.ndarray:
    """``f"{x:.2f}"`` of every x in ``p`` [N] as an object array of str: values in [0, 1] by table, the
    rest (and those within 1e-6 of a rounding tie, where x·100 may round the other way) by Python."""
    scaled = p * 100
    q = np.rint(scaled)
    table = (np.abs(scaled - np.floor(scaled) - 0.5) > 1e-6) & (q >= 0) & (q <= 100) & ~np.signbit(p)
    out = np.empty(len(p), dtype=object)
    out[table] = _HUNDREDTHS[q[table].astype(np.intp)]
    for i in np.flatnonzero(~table):
        out[i] = f"{p[i]:.2f}"
    return out


def log_trace(rec, trace, name: str | None = None) -> None:
    """Log one posterior :class:`~inference.Trace` (and its recording) under ``recordings/<name>``."""
    import pyarrow as pa

    episode = trace.episode
    scenario = episode.scenario
    name = name or Path(episode.path).stem
    columns = _Columns(name, scenario)
    _recording_columns(columns, episode)
    n = len(trace.posterior)
    marg = trace.marginals  # [T+1, K]

    # uncertain cells filled with Σ_option P(option) · colour(option), and labelled with their top option
    _, labels = cell_centres(scenario)
    rc = np.array([scenario.cell_position(label) for label in labels])
    base = np.array([_CLASS_COLORS[c] for c in range(len(_CLASS_COLORS))], dtype=np.uint8)[maze_image(scenario)]
    fill = np.repeat(base[None], n, axis=0)  # [T+1, H, W, 3] the maze, uncertain cells blended below
    text = np.empty((n, len(labels)), dtype=object)  # [T+1, cells]
    col = 0
    for j, (label, options) in enumerate(scenario.cells):
        block = marg[:, col: col + len(options)]
        fill[:, rc[j, 0], rc[j, 1]] = (block @ np.stack([OPTION_COLORS[o] for o in options])).astype(np.uint8)
        top = block.argmax(axis=1)
        heads = np.array([f"{label}: {option} " for option in options], dtype=object)
        text[:, j] = heads[top] + two_decimals(block[np.arange(n), top])
        col += len(options)
    columns.static("maze/cells")
    columns.add("maze/cells", "labels", pa.array(text.ravel(), pa.string()), per_step=len(labels))
    columns.static("maze/belief")
    columns.add("maze/belief", "buffer", _image_buffers(fill))

    # the posterior over θ as a bar chart, one tensor per step
    columns.add("posterior", "bars", bar_chart_tensors(trace.posterior))

    # series: each cell's marginal of every option but the first (one entity, one line each), p_true, entropy
    shown = marginal_columns(scenario)
    columns.static("marginals")
    columns.add("marginals", "scalars", pa.array(marg[:, shown].ravel()), per_step=len(shown))
    if episode.ground_truth is not None:
        columns.static("p_true")
        columns.add("p_true", "scalars", pa.array(trace.posterior[:, episode.ground_truth.theta]))
    columns.static("entropy")
    columns.add("entropy", "scalars", pa.array(trace.entropy))
    columns.send(rec)


def blueprint(names: Sequence[str], with_posterior: bool = True, max_tabs: int = 64):
    """A review layout: per recording a tab with the maze beside the posterior, the marginals and
    p_true/entropy series."""
    import rerun.blueprint as rrb

    tabs = []
    for name in list(names)[:max_tabs]:
        maze = rrb.Spatial2DView(name="maze", origin=entity(name, "maze"))
        if not with_posterior:
            tabs.append(rrb.Horizontal(maze, rrb.Vertical(
                rrb.TimeSeriesView(name="reward", origin=entity(name, "reward")),
                rrb.TextLogView(name="actions", origin=entity(name, "actions"))), name=name))
            continue
        tabs.append(rrb.Horizontal(
            maze,
            rrb.Vertical(
                rrb.BarChartView(name="P(θ | Z)", origin=entity(name, "posterior")),
                rrb.TimeSeriesView(name="cell marginals", origin=entity(name, "marginals")),
                rrb.TimeSeriesView(name="P(true θ), entropy", contents=[entity(name, "p_true"), entity(name, "entropy")]),
            ),
            column_shares=[2, 3], name=name,
        ))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(state="expanded"), collapse_panels=False)


def _part(rrd: Path) -> Path:
    return Path(rrd).with_name(f".{Path(rrd).name}.part")


class StreamError(RuntimeError):
    """A rerun sink that cannot be reached or written (``--connect`` to no viewer, a bad endpoint)."""


def discard_stream(rrd: Path | None) -> None:
    """Remove the temporary file of an atomic ``.rrd`` that will not be completed (an error, Ctrl-C)."""
    if rrd is not None:
        _part(rrd).unlink(missing_ok=True)


def describe_sources(sources: Sequence, n_recordings: int, limit: int = 3) -> str:
    """What was replayed, for a recording name: the first ``limit`` sources and the count of recordings."""
    shown = [str(s) for s in list(sources)[:limit]] + (["…"] if len(sources) > limit else [])
    return f"{', '.join(shown)} ({n_recordings} recording{'s' if n_recordings != 1 else ''})"


def check_connect(url: str, timeout: float = 3.0):
    """The gRPC sink for ``--connect url``, or :class:`StreamError` if ``url`` is no viewer address or
    nothing accepts a TCP connection at its host and port. rerun's gRPC sink waits for a viewer without
    end (``set_sinks`` with a blueprint blocked over 10 minutes in rerun-sdk 0.41, deaf to SIGTERM), so an
    absent viewer is found here, before anything is logged; commands call it before their long work."""
    import socket
    from urllib.parse import urlsplit

    import rerun as rr

    try:
        sink = rr.GrpcSink(url)
    except (RuntimeError, ValueError) as e:
        raise StreamError(f"--connect {url}: {e} (a viewer's address looks like "
                          f"rerun+http://127.0.0.1:9876/proxy)") from None
    parts = urlsplit(url)
    host, port = parts.hostname or "127.0.0.1", parts.port or (443 if parts.scheme.endswith("https") else 9876)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as e:
        why = e.strerror or str(e) or type(e).__name__
        raise StreamError(f"--connect {url}: no rerun viewer is listening at {host}:{port} ({why}); start "
                          f"one first (`rerun`, whose address it prints), or write --rrd FILE and open it "
                          f"later") from None
    return sink


def open_stream(application_id: str, rrd: Path | None = None, spawn: bool = False, connect: str | None = None,
                default_blueprint=None, strict: bool | None = None, name: str | None = None,
                properties: dict | None = None, atomic: bool = False):
    """A rerun recording stream sinking where the user asked: an ``.rrd`` file, a spawned viewer,
    and/or a viewer at ``connect``. ``strict`` sets rerun's strict mode (None leaves it as it is).
    ``name`` becomes the recording's name in the viewer; the recording's ``percept`` property holds
    percept's version, the command line and ``properties`` (stringified; None values left out). With
    ``atomic`` the file is written under a temporary name that :func:`close_stream` renames, so a
    failure never leaves a half-written ``.rrd``. Returns None when no sink was asked for."""
    if rrd is None and not spawn and connect is None:
        return None
    import rerun as rr

    if strict is not None:
        rr.set_strict_mode(strict)
    rec = rr.RecordingStream(application_id)
    rec.set_log_time_enabled(False)
    sinks = []
    if rrd is not None:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(_part(rrd) if atomic else rrd)))
    if connect is not None:
        try:
            sinks.append(check_connect(connect))
        except StreamError:
            discard_stream(rrd if atomic else None)
            raise
    if spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    rec.set_sinks(*sinks, default_blueprint=default_blueprint)
    if name is not None:
        rec.send_recording_name(name)
    rec.send_property(PROPERTIES, rr.AnyValues(**recording_properties(properties)))
    return rec


def close_stream(rec, rrd: Path | None) -> None:
    """Flush and disconnect ``rec`` (writing the .rrd footer), then give an atomic .rrd its name."""
    import os

    try:
        rec.flush()
        rec.disconnect()
    except RuntimeError as e:  # a viewer that cannot be reached: the .rrd may lack what the viewer's sink held
        lost = rrd is not None and _part(rrd).exists()
        discard_stream(rrd)
        raise StreamError(f"the rerun stream failed ({str(e).splitlines()[0]})"
                          + (f"; {rrd} was not written" if lost else "")) from None
    if rrd is not None and _part(rrd).exists():
        os.replace(_part(rrd), rrd)


def recording_properties(extra: dict | None = None) -> dict[str, str]:
    """The ``percept`` recording property: version, command line, and ``extra`` as strings."""
    import shlex
    import sys

    from recorder._version import __version__

    command = shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else ""
    return {"version": __version__, "command": command, **{k: str(v) for k, v in (extra or {}).items() if v is not None}}


def log_traces(rec, traces: Sequence, progress=None) -> list[str]:
    """Log many traces; names are the recordings' file stems. Returns the names."""
    names = []
    for trace in traces:
        name = Path(trace.episode.path).stem
        log_trace(rec, trace, name)
        names.append(name)
        if progress is not None:
            progress(1)
    return names
