"""Foxglove's well-known-schema channels: every message decodes against the schema Foxglove publishes
(the protobuf descriptor that foxglove-sdk writes) and shows what the percept.* topics hold."""

import numpy as np
import pytest
from mcap.reader import make_reader

from recorder import read, topics
from recorder.foxglove_scene import FRAME

pytest.importorskip("google.protobuf", reason="the schema check decodes with protobuf: pip install protobuf")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402


def _decoder(schema):
    """The message class of ``schema`` (a protobuf FileDescriptorSet, as Foxglove publishes it)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _scene_messages(path):
    """{topic: [decoded SceneUpdate]} of every Foxglove channel, each checked against its schema."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        classes = {sid: _decoder(s) for sid, s in summary.schemas.items() if s.encoding == "protobuf"}
        for schema, channel, message in reader.iter_messages(topics=list(topics.FOXGLOVE_TOPICS)):
            assert schema.name == "foxglove.SceneUpdate" and channel.message_encoding == "protobuf"
            decoded = classes[schema.id].FromString(message.data)
            assert decoded.SerializeToString() == message.data, "bytes outside the published schema"
            out.setdefault(channel.topic, []).append(decoded)
    return out


def _xy_to_rc(p):
    return int(round(-p.y - 0.5)), int(round(p.x - 0.5))


def test_every_foxglove_message_matches_the_published_schema_and_the_recording(rescue_recordings, rescue):
    """Maze once, the observed position each step, and under /ground_truth/ the true layout, the true
    position and one trail segment per move, all decoding against foxglove.SceneUpdate."""
    path = rescue_recordings[7]
    ep = read(path)
    msgs = _scene_messages(path)
    assert set(msgs) == set(topics.FOXGLOVE_TOPICS)
    assert topics.GT_FOXGLOVE_SCENE.startswith(topics.GT_PREFIX)  # stripped with the rest of the ground truth

    (maze,) = msgs[topics.FOXGLOVE_MAZE]
    (entity,) = maze.entities
    h, w = rescue.shape
    assert entity.frame_id == FRAME and len(entity.cubes) == h * w
    assert sorted(t.text for t in entity.texts) == list(rescue.cell_labels)
    walls = {_xy_to_rc(c.pose.position) for c in entity.cubes if c.size.z > 0.5}
    assert walls == {(r, c) for r, row in enumerate(rescue.grid) for c, ch in enumerate(row) if ch == "#"}

    observed = [_xy_to_rc(m.entities[0].spheres[0].pose.position) for m in msgs[topics.FOXGLOVE_OBSERVATION]]
    np.testing.assert_array_equal(np.array(observed), ep.observations)

    theta, *steps = msgs[topics.GT_FOXGLOVE_SCENE]
    assert theta.entities[0].id == "theta"
    assert {t.text for t in theta.entities[0].texts} == {f"{k}: {v}" for k, v in ep.ground_truth.cells.items()}
    true = [_xy_to_rc(m.entities[0].spheres[0].pose.position) for m in steps]
    np.testing.assert_array_equal(np.array(true), ep.ground_truth.positions)
    trail = [e for m in steps for e in m.entities if e.id.startswith("trail/")]
    assert len(trail) == ep.n_steps
    for k, segment in enumerate(trail, start=1):
        a, b = segment.lines[0].points
        assert [_xy_to_rc(a), _xy_to_rc(b)] == [tuple(ep.ground_truth.positions[k - 1]), tuple(ep.ground_truth.positions[k])]
    stamps = [m.entities[0].timestamp.ToNanoseconds() for m in msgs[topics.FOXGLOVE_OBSERVATION]]
    assert stamps == sorted(stamps)


def test_recordings_without_foxglove_channels_read_the_same(tmp_path, rescue):
    """The Foxglove channels are extra: a file written without them reads back identically."""
    from recorder import RecordingWriter

    eps = []
    for foxglove in (True, False):
        path = tmp_path / f"fox{foxglove}.mcap"
        meta = {"agent": "test", "eta": 1.0, "seed": 0, "horizon": 3, "created_at": "now"}
        with RecordingWriter(path, rescue, meta, theta=3, foxglove=foxglove) as w:
            w.write_step(0, (1, 1), None, (1, 1), [], 0.0, 10)
            w.write_step(1, (1, 2), 3, (1, 2), [], -0.1, 20)
            w.close(topics.TRUNCATED, 30)
        eps.append(read(path))
    assert np.array_equal(eps[0].observations, eps[1].observations) and eps[0].end_reason == eps[1].end_reason
    assert topics.FOXGLOVE_OBSERVATION in eps[0].channel_counts and topics.FOXGLOVE_OBSERVATION not in eps[1].channel_counts


def test_record_no_foxglove_leaves_the_channels_out(tmp_path):
    """`percept record --no-foxglove` writes only the percept.* topics."""
    from percept.cli import main

    assert main(["record", "--theta", "3", "--episodes", "1", "--no-foxglove", "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("*.mcap")
    assert set(read(path).channel_counts) <= set(topics.SCHEMAS)
