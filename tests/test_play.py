"""The keyboard session, driven for real in a pseudo-terminal (pexpect), and its live view."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pexpect
import pytest

from recorder import make_agent, read, simulate, topics
from recorder.human import HumanEpisode, Session, SessionSpec

REPO = Path(__file__).resolve().parents[1]
# what xterm sends for the arrow keys once curses has switched the keypad to application mode
UP, DOWN, LEFT, RIGHT = "\x1bOA", "\x1bOB", "\x1bOD", "\x1bOC"
SHORT = """
name = "short"
grid = '''
#####
#S.H#
#.1.#
#####
'''
[cells.1]
options = ["empty", "wall"]
[episode]
horizon = 3
"""


def spawn(tmp_path: Path, *args: str, rows: int = 30, cols: int = 90) -> pexpect.spawn:
    env = {**os.environ, "TERM": "xterm", "PYTHONUNBUFFERED": "1", "LC_ALL": "C.UTF-8"}
    return pexpect.spawn(sys.executable, ["-m", "percept", "play", "--out", str(tmp_path / "out"), *args],
                         cwd=REPO, env=env, dimensions=(rows, cols), encoding="utf-8", timeout=15)


def recordings(tmp_path: Path) -> list[Path]:
    return sorted((tmp_path / "out").glob("*.mcap"))


def wait_steps(path_glob, n: int, timeout_s: float = 10.0):
    """Poll until the (flushed, still open) recording holds ``n`` steps; returns it read back."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        paths = path_glob()
        if paths:
            try:
                episode = read(paths[-1])
                if episode.n_steps == n:
                    return episode
            except Exception:
                pass
        time.sleep(0.05)
    raise AssertionError(f"the recording did not reach {n} steps")


def finish(child: pexpect.spawn) -> int | str:
    """Wait for the program to end; its exit status, or ``"signal N"`` when a signal killed it."""
    child.expect(pexpect.EOF)
    child.close()
    return child.exitstatus if child.signalstatus is None else f"signal {child.signalstatus}"


def test_keys_help_and_q_record_every_step_with_live_view(tmp_path):
    """Arrows and WASD each take one step, ? shows help without a step, q quits; the file and live .rrd are complete."""
    rrd = tmp_path / "live.rrd"
    child = spawn(tmp_path, "--theta", "3", "--seed", "5", "--participant", "P07", "--live", "exact", "--rrd", str(rrd))
    child.expect("participant P07")
    child.expect("step 0/100")
    for key in (DOWN, "s", RIGHT, "d", UP, "a"):
        child.send(key)
    wait_steps(lambda: recordings(tmp_path), 6)
    child.send("?")
    child.expect("How to play")
    child.send("x")  # closes the help; not a move
    child.expect("arrows/WASD move")
    child.send("q")
    child.expect("wrote 1 recording")
    child.expect(r"live updates \(exact\): median")
    assert finish(child) == 0

    [path] = recordings(tmp_path)
    ep = read(path)
    assert ep.n_steps == 6 and ep.actions.tolist() == [1, 1, 3, 3, 0, 2]
    assert ep.end_reason == topics.INTERRUPTED and not ep.recovered
    assert (ep.agent, ep.metadata["participant"], ep.metadata["seed"]) == ("human", "P07", "5")
    assert ep.metadata["eta"] == str(ep.scenario.eta) and ep.ground_truth.theta == 3
    assert "P07" in path.name and ep.ground_truth.positions.shape == (7, 2)

    from rerun.chunk import RrdReader

    entities = {str(c.entity_path) for c in RrdReader(rrd).stream().to_chunks()}
    assert f"/recordings/{path.stem}/posterior" in entities
    assert f"/recordings/{path.stem}/next_action" in entities


def test_ctrl_c_finishes_the_file_as_interrupted(tmp_path):
    """Ctrl-C exits with status 130 and leaves a complete recording of every step taken."""
    child = spawn(tmp_path, "--seed", "2")
    child.expect("step 0/100")
    child.send("dds")
    wait_steps(lambda: recordings(tmp_path), 3)
    child.sendintr()
    child.expect("wrote 1 recording")
    assert finish(child) == 130
    ep = read(recordings(tmp_path)[0])
    assert ep.n_steps == 3 and ep.end_reason == topics.INTERRUPTED and not ep.recovered
    assert ep.metadata["theta_choice"] == "random" and ep.metadata["participant"] == "anonymous"


@pytest.mark.parametrize("how", ["close the terminal", "send SIGHUP"])
def test_closed_terminal_sighup_finishes_the_file(tmp_path, how):
    """A closed terminal (or SIGHUP) ends the program with status 129 and a complete, readable recording."""
    child = spawn(tmp_path, "--theta", "0")
    child.expect("step 0/100")
    child.send("ddsa")
    wait_steps(lambda: recordings(tmp_path), 4)
    if how == "send SIGHUP":
        child.kill(signal.SIGHUP)
        assert finish(child) == 129
    else:
        child.ptyproc.fileobj.close()  # the pty master goes away (closed through its file object, so GC never closes a reused fd)
        deadline = time.monotonic() + 10
        while child.isalive() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert (child.exitstatus, child.signalstatus) == (129, None)
    ep = read(recordings(tmp_path)[0])
    assert ep.n_steps == 4 and ep.end_reason == topics.INTERRUPTED and not ep.recovered


def test_killed_process_leaves_every_step_recoverable(tmp_path):
    """Even SIGKILL (no chance to clean up) loses no step: each one is flushed as it is taken."""
    child = spawn(tmp_path, "--theta", "1")
    child.expect("step 0/100")
    child.send("sdd")
    wait_steps(lambda: recordings(tmp_path), 3)
    child.kill(signal.SIGKILL)
    assert finish(child) == f"signal {signal.SIGKILL.value}"
    ep = read(recordings(tmp_path)[0])
    assert ep.n_steps == 3 and ep.recovered and ep.end_reason is None


CRASH_AFTER_2 = """
import sys
import recorder.human as kb
from percept.cli import main
move = kb.HumanEpisode.move
def crashing(self, action):
    if self.k == 2:
        raise RuntimeError("boom")
    move(self, action)
kb.HumanEpisode.move = crashing
sys.exit(main(["play", "--theta", "6", "--out", sys.argv[1]]))
"""


def test_crash_finishes_the_file_and_shows_the_traceback(tmp_path):
    """An exception mid-session restores the terminal, prints the traceback and leaves a complete recording."""
    env = {**os.environ, "TERM": "xterm"}
    child = pexpect.spawn(sys.executable, ["-c", CRASH_AFTER_2, str(tmp_path / "out")], cwd=REPO, env=env,
                          dimensions=(30, 90), encoding="utf-8", timeout=15)
    child.expect("step 0/100")
    child.send("ddd")
    child.expect("RuntimeError: boom")
    assert finish(child) == 1
    ep = read(recordings(tmp_path)[0])
    assert ep.n_steps == 2 and ep.end_reason == topics.INTERRUPTED and not ep.recovered


def test_too_small_terminal_shows_a_message_then_plays_after_resize(tmp_path):
    """A terminal smaller than the maze gets a message and ignores moves; after enlarging it, play goes on."""
    child = spawn(tmp_path, "--theta", "2", rows=8, cols=30)
    child.expect("too small")
    child.send("dd")  # ignored: the person cannot see the maze
    child.setwinsize(30, 90)
    child.expect("step 0/100")
    child.send("s")
    wait_steps(lambda: recordings(tmp_path), 1)
    child.send("q")
    assert finish(child) == 0
    ep = read(recordings(tmp_path)[0])
    assert ep.n_steps == 1 and ep.actions.tolist() == [1]


def test_episode_end_and_next_episode_make_two_files(tmp_path):
    """At the horizon the file ends as truncated; n starts the next episode in a new file."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    child = spawn(tmp_path, "--scenario", str(scenario), "--theta", "1", "--seed", "3")
    child.expect("step 0/3")
    child.send("sss")  # down into the wall three times: never terminates
    child.expect("Episode over")
    child.send("d")  # ignored after the end
    child.send("n")
    child.expect("episode 1")
    child.send("d")
    wait_steps(lambda: recordings(tmp_path), 1)
    child.send("q")
    child.expect("wrote 2 recording")
    assert finish(child) == 0
    first, second = (read(p) for p in recordings(tmp_path))
    assert (first.n_steps, first.end_reason) == (3, topics.TRUNCATED)
    assert (second.n_steps, second.end_reason, second.metadata["episode"]) == (1, topics.INTERRUPTED, "1")


def test_keyboard_episode_matches_the_simulator(rescue, tmp_path):
    """Pressing the planner's keys reproduces its simulated episode: same simulator, same uniforms."""
    roll = simulate(rescue, make_agent("planner", rescue), np.array([5]), episodes=np.array([2]), seed=11)
    ep = HumanEpisode(rescue, 5, 11, 2, tmp_path / "h.mcap", {"agent": "human", "eta": rescue.eta, "seed": 11,
                                                                "horizon": rescue.horizon, "created_at": "now"})
    for a in roll.actions[0, : roll.length[0]]:
        ep.move(int(a))
    assert ep.end_reason == (topics.TERMINATED if roll.terminated[0] else topics.TRUNCATED)
    back = read(tmp_path / "h.mcap")
    cells_rc = rescue.world.cells_rc
    assert np.array_equal(back.observations, cells_rc[roll.z[0, : roll.length[0] + 1]])


def test_session_never_overwrites_and_survives_a_failing_live_view(rescue, tmp_path):
    """A second session picks the next free episode index; a live view that raises is switched off, not fatal."""

    class Broken:
        def begin(self, episode):
            raise RuntimeError("viewer gone")

    spec = SessionSpec(rescue, tmp_path, seed=0, theta=4, participant="P 1")
    for expected in (0, 1):
        session = Session(spec, listener=Broken())
        ep = session.next_episode()
        session.deliver()
        session.move(3)
        session.deliver()
        session.close()
        assert ep.episode == expected and ep.k == 1
        assert session.listener is None and "viewer gone" in session.listener_error
    assert [read(p).metadata["episode"] for p in sorted(tmp_path.glob("rescue_human-P-1_*.mcap"))] == ["0", "1"]


def test_live_view_logs_strictly(rescue, tmp_path):
    """LiveView's per-step logging passes rerun's strict mode and writes the posterior and prediction each step."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from analysis.live import LiveView, live_blueprint
    from inference import OnlineFilter
    from inference.methods import make_method

    rr.set_strict_mode(True)
    try:
        rec = rr.RecordingStream("test_live")
        rec.set_log_time_enabled(False)
        rec.save(str(tmp_path / "live.rrd"), default_blueprint=live_blueprint(["ep"]))
        view = LiveView(rec, rescue, "ep", theta_true=0)
        view.begin()
        filt = OnlineFilter(make_method("exact", rescue))
        for k, rc in enumerate([(1, 1), (1, 2), (1, 2)]):
            view.log_step(k, rc, filt.update(rc), None if k == 0 else 3)
        view.end(2, topics.INTERRUPTED)
        rec.disconnect()
    finally:
        rr.set_strict_mode(False)
    rows = {}
    for chunk in RrdReader(tmp_path / "live.rrd").stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert rows["/recordings/ep/posterior"] == 3 and rows["/recordings/ep/next_action"] == 3
    assert rows["/recordings/ep/marginals"] == 1 + 3 and rows["/recordings/ep/actions"] == 3  # static styles + 3 steps


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # `rerun --save` streams without one
def test_live_view_streams_to_a_viewer_at_connect(tmp_path):
    """`--live exact --connect URL` reaches a real rerun gRPC server (a headless `rerun --save`, standing in
    for the experimenter's viewer): what it received holds the posterior of every step played."""
    port, saved = _free_port(), tmp_path / "received.rrd"
    server = pexpect.spawn(sys.executable, ["-m", "rerun", "--port", str(port), "--save", str(saved)],
                           encoding="utf-8", timeout=20)
    try:
        server.expect("Listening for gRPC connections")
        child = spawn(tmp_path, "--theta", "5", "--seed", "1", "--live", "exact",
                      "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
        child.expect("step 0/100")
        for key in (DOWN, RIGHT, "d"):
            child.send(key)
        wait_steps(lambda: recordings(tmp_path), 3)
        child.send("q")
        child.expect(r"live updates \(exact\): median")
        assert finish(child) == 0
    finally:
        time.sleep(0.5)  # let the server write what it received before it stops
        server.kill(signal.SIGINT)
        server.expect(pexpect.EOF)
    [path] = recordings(tmp_path)
    from rerun.chunk import RrdReader

    chunks = [c for c in RrdReader(saved).stream().to_chunks()
              if str(c.entity_path) == f"/recordings/{path.stem}/posterior"]
    steps = sorted(s for c in chunks if not c.is_static for s in c.to_record_batch().column("step").to_pylist())
    assert steps == [0, 1, 2, 3], steps
