"""Foxglove's well-known schemas beside the ``percept.*`` topics, so a recording renders in Foxglove's
3D panel (and decodes in any protobuf-aware MCAP reader) with no custom panel.

Every message is a ``foxglove.SceneUpdate``, built and encoded by Foxglove's own SDK (``foxglove-sdk``:
the schema is the protobuf descriptor Foxglove publishes), in one frame ``maze``: x = column + 0.5,
y = −(row + 0.5), so seen from above the maze reads as in its text grid. The ``percept.*`` topics stay
the source of truth for replay; nothing reads these back.

- ``/foxglove/maze`` (once, at the start): floor tiles, walls as unit cubes, the start (green), fixed
  injuries (red) and the uncertain cells (yellow, labelled with their digit);
- ``/foxglove/observation`` (every step): the observed position z_k, a blue sphere;
- ``/ground_truth/foxglove/scene``: at the start, the true layout θ of the uncertain cells (a wall
  cube, an injury tile or an empty tile); every step, the true position (a green sphere) and one more
  segment of its trail. Under ``/ground_truth/`` like every other piece of ground truth.
"""

from __future__ import annotations

import functools
from typing import Any

try:
    import foxglove.messages as fm
except ModuleNotFoundError as e:  # a core dependency, but fail with the fix if an environment lacks it
    raise ModuleNotFoundError(f"Foxglove channels need foxglove-sdk ({e}); install it with: pip install foxglove-sdk") from e

from mcap.writer import Writer

from . import topics
from .scenario import Scenario

FRAME = "maze"
_TILE, _WALL_HEIGHT = 0.04, 1.0
_COLORS = {
    "floor": (0.92, 0.92, 0.92, 1.0), "wall": (0.16, 0.16, 0.16, 1.0), "injury": (0.86, 0.16, 0.16, 1.0),
    "start": (0.24, 0.63, 0.24, 1.0), "uncertain": (0.94, 0.78, 0.24, 1.0), "empty": (0.92, 0.92, 0.92, 1.0),
    "observed": (0.16, 0.43, 0.9, 1.0), "true": (0.12, 0.67, 0.27, 1.0), "label": (0.1, 0.1, 0.1, 1.0),
}


def _color(name: str) -> fm.Color:
    r, g, b, a = _COLORS[name]
    return fm.Color(r=r, g=g, b=b, a=a)


def _xy(row: float, col: float) -> tuple[float, float]:
    return float(col) + 0.5, -(float(row) + 0.5)


def _pose(row: float, col: float, z: float) -> fm.Pose:
    x, y = _xy(row, col)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


_ORIGIN = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _tile(row: int, col: int, color: str) -> fm.CubePrimitive:
    return fm.CubePrimitive(pose=_pose(row, col, _TILE / 2), size=fm.Vector3(x=1.0, y=1.0, z=_TILE), color=_color(color))


def _block(row: int, col: int) -> fm.CubePrimitive:
    return fm.CubePrimitive(pose=_pose(row, col, _WALL_HEIGHT / 2), size=fm.Vector3(x=1.0, y=1.0, z=_WALL_HEIGHT),
                            color=_color("wall"))


def _sphere(row: int, col: int, diameter: float, color: str) -> fm.SpherePrimitive:
    return fm.SpherePrimitive(pose=_pose(row, col, diameter / 2), size=fm.Vector3(x=diameter, y=diameter, z=diameter),
                              color=_color(color))


def _segment(a: tuple[int, int], b: tuple[int, int]) -> fm.LinePrimitive:
    (x0, y0), (x1, y1) = _xy(*a), _xy(*b)
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_ORIGIN, thickness=0.08, scale_invariant=False,
                            color=_color("true"), points=[fm.Point3(x=x0, y=y0, z=0.1), fm.Point3(x=x1, y=y1, z=0.1)])


def _label(row: int, col: int, text: str) -> fm.TextPrimitive:
    return fm.TextPrimitive(pose=_pose(row, col, 0.3), billboard=True, font_size=0.5, scale_invariant=False,
                            color=_color("label"), text=text)


def maze_entity(scenario: Scenario, t_ns: int) -> fm.SceneEntity:
    """The static maze as the person is told it: walls, floor, start, injuries, uncertain cells."""
    cubes, texts = [], []
    kind = {"#": "wall", ".": "floor", "S": "start", "H": "injury"}
    for r, row in enumerate(scenario.grid):
        for c, ch in enumerate(row):
            what = kind.get(ch, "uncertain")
            cubes.append(_block(r, c) if what == "wall" else _tile(r, c, what))
            if what == "uncertain":
                texts.append(_label(r, c, ch))
    return fm.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id="maze", cubes=cubes, texts=texts,
                          metadata=[fm.KeyValuePair(key="scenario", value=scenario.name)])


def theta_entity(scenario: Scenario, theta: int, t_ns: int) -> fm.SceneEntity:
    """The true option of every uncertain cell under ``theta`` (ground truth)."""
    cubes, texts = [], []
    for label, option in scenario.theta_cells(theta).items():
        r, c = scenario.cell_position(label)
        cubes.append(_block(r, c) if option == "wall" else _tile(r, c, option))
        texts.append(_label(r, c, f"{label}: {option}"))
    return fm.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id="theta", cubes=cubes, texts=texts,
                          metadata=[fm.KeyValuePair(key="theta", value=str(theta))])


def _update(*entities: fm.SceneEntity) -> bytes:
    return fm.SceneUpdate(entities=list(entities)).encode()


class FoxgloveScene:
    """Registers the Foxglove channels on an open mcap ``writer`` and writes their messages; the
    :class:`~recorder.recording.RecordingWriter` calls it beside its own."""

    def __init__(self, writer: Writer, scenario: Scenario, theta: int | None, start_time_ns: int):
        self._writer = writer
        schema = fm.SceneUpdate.get_schema()
        sid = writer.register_schema(schema.name, schema.encoding, schema.data)
        self._channels = {topic: writer.register_channel(topic, schema.encoding, sid)
                          for topic in topics.FOXGLOVE_TOPICS if theta is not None or not topic.startswith(topics.GT_PREFIX)}
        self._write(topics.FOXGLOVE_MAZE, start_time_ns, _update(maze_entity(scenario, start_time_ns)))
        if theta is not None:
            self._write(topics.GT_FOXGLOVE_SCENE, start_time_ns, _update(theta_entity(scenario, int(theta), start_time_ns)))
        self._last_true: tuple[int, int] | None = None
        self._observed = functools.lru_cache(maxsize=None)(lambda r, c: _sphere(r, c, 0.6, "observed"))
        self._true = functools.lru_cache(maxsize=None)(lambda r, c: _sphere(r, c, 0.44, "true"))
        self._segment = functools.lru_cache(maxsize=None)(_segment)

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], t_ns, data, t_ns)

    def write_step(self, step: int, observation: tuple[int, int], state: tuple[int, int] | None, t_ns: int) -> None:
        """The observed position at ``step`` and, with ground truth, the true position and trail."""
        stamp = _stamp(t_ns)
        self._write(topics.FOXGLOVE_OBSERVATION, t_ns, _update(fm.SceneEntity(
            timestamp=stamp, frame_id=FRAME, id="observed", spheres=[self._observed(int(observation[0]), int(observation[1]))])))
        if state is None or topics.GT_FOXGLOVE_SCENE not in self._channels:
            return
        here = (int(state[0]), int(state[1]))
        entities: list[Any] = [fm.SceneEntity(timestamp=stamp, frame_id=FRAME, id="true", spheres=[self._true(*here)])]
        if self._last_true is not None:
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id=FRAME, id=f"trail/{step}",
                                           lines=[self._segment(self._last_true, here)]))
        self._last_true = here
        self._write(topics.GT_FOXGLOVE_SCENE, t_ns, _update(*entities))
