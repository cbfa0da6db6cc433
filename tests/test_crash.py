"""Crash test: `percept record` killed with SIGKILL, SIGTERM, SIGINT or SIGHUP at many moments, including the
first hundred milliseconds after its first file appears. Every file left is readable, `percept infer`
over the folder succeeds, and each file holds a prefix of the episode the simulator would have given
(a kill loses at most the steps after the last flush, and never corrupts the ones before).

The default run kills at 9 moments; `-m slow` adds 27 more."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from percept.cli import main
from recorder import load_scenario, make_agent, read, simulate, topics

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
# the injury is walled off from the start under θ=1, so a random walk there never ends before the horizon
ENDLESS = """
name = "endless"
grid = '''
S..1H
'''
[cells.1]
options = ["empty", "wall"]
[episode]
horizon = 3000
"""
EPISODES = 40  # per configuration: 80 files, written in one lockstep batch
FLUSH = 4


def _kill_recorder(tmp: Path, sig: int, delay_s: float) -> tuple[Path, int]:
    """Start `percept record`, wait for its first .mcap file, sleep ``delay_s``, send ``sig``.
    Returns the output folder and the exit status."""
    scenario = tmp / "endless.toml"
    scenario.write_text(ENDLESS)
    out = tmp / "rec"
    proc = subprocess.Popen(
        [PY, "-m", "percept", "record", "--scenario", str(scenario), "--agent", "random", "--theta", "all",
         "--episodes", str(EPISODES), "--seed", "5", "--flush-every-steps", str(FLUSH), "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if out.is_dir() and any(p.suffix == ".mcap" for p in out.iterdir()):
            break
        time.sleep(0.001)
    time.sleep(delay_s)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert "Traceback" not in err.decode(), err.decode()
    return out, proc.returncode


def _check_folder(out: Path, sig: int, tmp: Path) -> int:
    """Every file left is readable and a prefix of its simulated episode; infer over the folder works.
    Returns the number of files."""
    s = load_scenario(out.parent / "endless.toml")
    files = sorted(out.glob("*.mcap"))
    assert files, "the recorder was killed after its first file appeared"
    eps = [read(f) for f in files]
    thetas = np.array([ep.ground_truth.theta for ep in eps])
    episodes = np.array([int(ep.metadata["episode"]) for ep in eps])
    sim = simulate(s, make_agent("random", s), thetas, episodes, seed=5)
    for i, (f, ep) in enumerate(zip(files, eps)):
        n = len(ep.observations)
        assert n >= 1 and ep.damage is None
        assert np.array_equal(ep.observations, s.world.cells_rc[sim.z[i, :n]]), f
        if sig == signal.SIGKILL:
            assert ep.end_reason in (None, topics.TERMINATED, topics.TRUNCATED)
        else:
            assert ep.end_reason in (topics.INTERRUPTED, topics.TERMINATED, topics.TRUNCATED) and not ep.recovered
    # the episodes run in lockstep: the unfinished ones were cut at the same step, to within one flush
    # (SIGKILL: the steps after each file's last flush are lost) or exactly (the others land between steps)
    open_lengths = [ep.n_steps for ep in eps if ep.end_reason in (None, topics.INTERRUPTED)]
    if open_lengths:
        spread = max(open_lengths) - min(open_lengths)
        assert spread <= (FLUSH if sig == signal.SIGKILL else 0), open_lengths
    assert main(["infer", str(out), "--out", str(tmp / "results.parquet"), "--strict"]) == 0
    return len(files)


MOMENTS = [(signal.SIGKILL, 0.0), (signal.SIGKILL, 0.03), (signal.SIGKILL, 0.3),
           (signal.SIGTERM, 0.0), (signal.SIGTERM, 0.05), (signal.SIGTERM, 0.3),
           (signal.SIGINT, 0.0), (signal.SIGINT, 0.08), (signal.SIGINT, 0.3), (signal.SIGHUP, 0.05)]
MORE = [(sig, d) for sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
        for d in (0.001, 0.005, 0.01, 0.02, 0.04, 0.06, 0.1, 0.5, 1.0)]


def _case(tmp_path, sig, delay_s, capsys):
    out, rc = _kill_recorder(tmp_path, sig, delay_s)
    assert rc == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    n = _check_folder(out, sig, tmp_path)
    capsys.readouterr()
    assert not list(out.glob(".*.part")) or sig == signal.SIGKILL  # only a SIGKILL can leave a temporary file
    return n


@pytest.mark.parametrize("sig, delay_s", MOMENTS, ids=[f"{signal.Signals(s).name}-{d * 1000:.0f}ms" for s, d in MOMENTS])
def test_killed_recorder_leaves_readable_files(tmp_path, sig, delay_s, capsys):
    """A recorder killed at this moment leaves only readable prefixes of the true episodes."""
    _case(tmp_path, sig, delay_s, capsys)


@pytest.mark.slow
@pytest.mark.parametrize("sig, delay_s", MORE, ids=[f"{signal.Signals(s).name}-{d * 1000:.0f}ms" for s, d in MORE])
def test_killed_recorder_leaves_readable_files_at_more_moments(tmp_path, sig, delay_s, capsys):
    """As above, at 36 more moments."""
    _case(tmp_path, sig, delay_s, capsys)
