"""MCAP recordings: round trip, crash safety, clear errors, and the record/inspect commands."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from percept.cli import main
from recorder import RecordingError, RecordingWriter, make_agent, read, record, simulate, topics

PY = sys.executable


def test_round_trip_matches_the_simulation(tmp_path, rescue):
    """record → read gives back the simulated observations, actions, truth and metadata."""
    agent = make_agent("planner", rescue)
    paths = record(rescue, agent, [3, 21], 2, 11, tmp_path, {"note": "x"})
    sim = simulate(rescue, agent, np.array([3, 3, 21, 21]), np.array([0, 1, 0, 1]), seed=11)
    for i, path in enumerate(paths):
        ep = read(path)
        n = sim.length[i]
        assert ep.n_steps == n
        assert np.array_equal(ep.observations, rescue.world.cells_rc[sim.z[i, : n + 1]])
        assert np.array_equal(ep.actions, sim.actions[i, :n])
        assert ep.ground_truth.theta == sim.thetas[i]
        assert np.array_equal(ep.ground_truth.positions, rescue.world.cells_rc[sim.pos[i, : n + 1]])
        assert ep.end_reason == "terminated" and not ep.recovered
        for key in topics.REQUIRED_METADATA:
            assert key in ep.metadata
        assert ep.metadata["agent"] == "planner" and ep.metadata["seed"] == "11"
        assert ep.scenario.sha256 == rescue.sha256 == ep.metadata["scenario_sha256"]
        assert ep.channel_counts[topics.OBSERVATION] == n + 1


def test_files_open_in_standard_mcap_readers(rescue_recordings):
    """The summary, JSON Schema channels, metadata and the scenario attachment are standard MCAP."""
    with open(rescue_recordings[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics_seen = {c.topic for c in summary.channels.values()}
        assert {topics.OBSERVATION, topics.ACTION, topics.GT_STATE, topics.GT_THETA, topics.EPISODE_END} <= topics_seen
        ours = [c for c in summary.channels.values() if c.topic in topics.SCHEMAS]
        assert all(c.message_encoding == "json" for c in ours)
        assert all(summary.schemas[c.schema_id].encoding == "jsonschema" for c in ours)
        attachments = list(reader.iter_attachments())
        assert [a.name for a in attachments] == [topics.SCENARIO_ATTACHMENT]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta[topics.SESSION_METADATA]["agent"] == "planner"
        n_obs = sum(1 for _ in reader.iter_messages(topics=[topics.OBSERVATION]))
    assert n_obs == len(read(rescue_recordings[0]).observations)


def test_truncated_file_recovers_a_prefix(tmp_path, rescue_recordings):
    """A file cut anywhere after its first chunks reads back as a prefix of the full episode."""
    full = read(rescue_recordings[5])
    data = rescue_recordings[5].read_bytes()
    recovered = 0
    for frac in (0.3, 0.5, 0.7, 0.9, 0.97):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        ep = read(cut)
        n = len(ep.observations)
        assert ep.recovered  # no footer
        assert ep.end_reason == (full.end_reason if n == len(full.observations) else None)
        assert np.array_equal(ep.observations, full.observations[:n])
        assert np.array_equal(ep.actions, full.actions[: n - 1])
        recovered = max(recovered, n)
    assert recovered >= len(full.observations) - 8


KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    from recorder import RecordingWriter, load_scenario
    s = load_scenario("rescue")
    w = RecordingWriter(sys.argv[1], s, {"agent": "test", "eta": 1.0, "seed": 0, "horizon": 10_000,
                                         "created_at": "now"}, flush_every_steps=4)
    r, c = s.world.cells_rc[s.world.start]
    for k in range(10_000):
        w.write_step(k, (r, c), None if k == 0 else k % 4, (r, c), [], 0.0)
        print(k, flush=True)
        time.sleep(0.002)
""")


def test_sigkill_loses_at_most_the_unflushed_steps(tmp_path):
    """A writer killed with SIGKILL leaves a file holding every step up to its last flush."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([PY, "-c", KILL_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    last = -1
    while last < 200:
        last = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ep = read(path)
    assert ep.recovered and ep.end_reason is None
    assert last - 3 <= ep.n_steps <= last + 8  # flushed every 4 steps; it may have run on a little
    assert np.array_equal(ep.actions, np.arange(1, ep.n_steps + 1) % 4)


def test_ctrl_c_finishes_every_file_cleanly(tmp_path):
    """SIGINT during `percept record` ends the files as `interrupted`, with footer, exit 130."""
    long = tmp_path / "long.toml"  # the injury is walled in: a random walk never ends
    long.write_text('name = "long"\ngrid = """\nS1..#H\n"""\n[cells.1]\noptions = ["empty", "wall"]\n'
                    '[episode]\nhorizon = 1000000\n')
    out = tmp_path / "rec"
    proc = subprocess.Popen([PY, "-m", "percept", "record", "--scenario", str(long), "--agent", "random",
                             "--episodes", "2", "--theta", "0,1", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    while time.time() < deadline and (not out.exists() or len(list(out.glob("*.mcap"))) < 4
                                      or min(p.stat().st_size for p in out.glob("*.mcap")) < 45_000):  # > 100 steps, Foxglove channels included
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted; every episode begun is kept in --out up to its last step" in err  # what was kept
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 4
    for f in files:
        ep = read(f)
        assert ep.end_reason == "interrupted" and not ep.recovered and ep.n_steps > 100


def test_not_mcap_and_missing_observation_are_clear_errors(tmp_path, rescue):
    """Bad files fail with a RecordingError naming the file and what is wrong."""
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    with pytest.raises(RecordingError, match=r"junk\.mcap: not an MCAP file"):
        read(junk)
    empty = tmp_path / "empty.mcap"
    w = RecordingWriter(empty, rescue, {"agent": "x", "eta": 1, "seed": 0, "horizon": 1, "created_at": "now"})
    w.close("interrupted")
    with pytest.raises(RecordingError, match=r"empty\.mcap: no /observation messages"):
        read(empty)
    with pytest.raises(RecordingError, match="no such file"):
        from recorder import find_recordings
        find_recordings([tmp_path / "nope"])


def test_record_and_inspect_commands(tmp_path, capsys):
    """`percept record` writes one file per episode; `percept inspect` summarises one, or a folder's."""
    out = tmp_path / "rec"
    assert main(["record", "--theta", "0,7", "--episodes", "2", "--seed", "3", "--out", str(out)]) == 0
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 4
    capsys.readouterr()
    assert main(["inspect", str(files[2])]) == 0
    text = capsys.readouterr().out
    assert "rescue" in text and "planner" in text and "seed 3" in text and "true θ       7" in text
    assert "/observation" in text and "terminated" in text
    assert main(["inspect", str(out)]) == 0  # a folder: every recording in it, in order
    text = capsys.readouterr().out
    assert [line for line in text.splitlines() if line.endswith(".mcap")] == [str(f) for f in files]
    assert main(["record", "--theta", "99", "--out", str(out)]) == 2
    assert "configurations 0..31" in capsys.readouterr().err


def test_corrupt_metadata_and_chunks_are_reported(tmp_path, rescue_recordings):
    """A changed metadata value fails the session CRC; a flipped byte in a chunk is reported with its
    byte offset and the episode is read up to the chunks before it."""
    data = rescue_recordings[3].read_bytes()
    i = data.index(b"seed\x03\x00\x00\x00123")
    edited = tmp_path / "seed.mcap"
    edited.write_bytes(data[:i] + b"seed\x03\x00\x00\x00124" + data[i + 11:])
    with pytest.raises(RecordingError, match=r"seed\.mcap: metadata percept\.session fails its session_crc32 check"):
        read(edited)
    full = read(rescue_recordings[3])
    frames = [j for j in range(len(data)) if data.startswith(b"\x28\xb5\x2f\xfd", j)]  # zstd frames: chunks
    flipped = bytearray(data)
    flipped[frames[3] + 12] ^= 0x10
    (tmp_path / "flip.mcap").write_bytes(bytes(flipped))
    ep = read(tmp_path / "flip.mcap")
    assert ep.damage is not None and "chunk at byte" in ep.damage and ep.recovered
    assert 0 < len(ep.observations) < len(full.observations)
    assert np.array_equal(ep.observations, full.observations[: len(ep.observations)])


def test_a_damaged_recording_is_replayed_up_to_the_damage_and_refused_with_strict(tmp_path, rescue_recordings,
                                                                                   capsys):
    """Without --strict a damaged recording is read up to the chunk before the damage, with a warning that
    says so; with --strict the command stops, and its error says the recording was refused, not replayed."""
    data = bytearray(rescue_recordings[3].read_bytes())
    frames = [j for j in range(len(data)) if data.startswith(b"\x28\xb5\x2f\xfd", j)]
    data[frames[3] + 12] ^= 0x10
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    n = read(bad).n_steps
    assert main(["view", str(bad), "--rrd", str(tmp_path / "v.rrd")]) == 0
    assert f"replaying the {n} steps before it" in capsys.readouterr().err
    for command in (["view", str(bad), "--rrd", str(tmp_path / "s.rrd")],
                    ["infer", str(bad), "--out", str(tmp_path / "s.parquet")]):
        assert main([*command, "--strict"]) == 2
        err = capsys.readouterr().err
        assert f"{bad}: " in err and "--strict refuses a damaged recording" in err and "replaying" not in err


def test_record_progress_counts_the_steps_written(tmp_path, capsys):
    """The record bar's postfix counts the steps written (step 0 included), so episodes of a long horizon
    show they run; at the end it shows every step of every recording."""
    out = tmp_path / "runs"
    assert main(["record", "--theta", "0,3", "--episodes", "2", "--seed", "4", "--out", str(out)]) == 0
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    steps = sum(read(p).n_steps + 1 for p in sorted(out.glob("*.mcap")))
    assert "4/4 [" in bar and bar.endswith(f", {steps} steps]")
