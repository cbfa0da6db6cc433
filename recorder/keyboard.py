"""The keyboard session: a person plays the maze in a terminal and every step is recorded.

:class:`HumanEpisode` is the session without a screen: it runs one episode through the same pure
functions as the simulator (:mod:`recorder.sim`, batch size 1, the same per-episode uniforms as
:func:`~recorder.simulate.rollout`) and writes each step to a :class:`~recorder.recording.RecordingWriter`
as it happens, flushed to disk at once. :func:`play` is the full-screen ``curses`` front end around it.

Nothing is lost: ``q``, Ctrl-C, SIGTERM, a closed terminal (SIGHUP) and a crash all finish the open
file with end reason ``interrupted``; a killed process still leaves every step but the footer, which
:func:`~recorder.recording.read` recovers. The person sees the layout of θ (uncertain cells drawn as
their option under θ) and the *observed* position only, as in the model.

The session is not an :class:`~recorder.agents.Agent` (those are batch policies called by the
simulator); its recordings carry ``agent = "human"`` in their metadata instead.
"""

from __future__ import annotations

import curses
import datetime as _dt
import os
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from . import topics
from ._signals import signals_deferred
from .recording import RecordingWriter
from .scenario import Scenario
from .sim import U_MOVE, U_OBSERVE, episode_uniforms, observe, reset, step
from .simulate import recording_name

AGENT = "human"
# key -> action (0 up, 1 down, 2 left, 3 right)
KEY_ACTIONS = {
    curses.KEY_UP: 0, ord("w"): 0, ord("W"): 0,
    curses.KEY_DOWN: 1, ord("s"): 1, ord("S"): 1,
    curses.KEY_LEFT: 2, ord("a"): 2, ord("A"): 2,
    curses.KEY_RIGHT: 3, ord("d"): 3, ord("D"): 3,
}
HELP_LINES = (
    "How to play",
    "",
    "Rescue every injury (H) and come back to the start (S).",
    "@ is where you appear to be: the position sensor is sometimes",
    "off by one cell, and a move sometimes slips sideways.",
    "Each key press is one step; the episode ends when you are done",
    "or when the steps run out.",
    "",
    "  arrows or W A S D   move",
    "  n                   next episode (a new recording)",
    "  q                   quit (everything so far is saved)",
    "  ?                   this help",
    "",
    "Press any key to go back (q quits).",
)
KEYS_LINE = "arrows/WASD move  n next episode  q quit  ? help"
_MIN_COLS = 44


class Hangup(Exception):
    """The terminal went away (SIGHUP, or reads fail): finish the files and leave quietly."""


class Listener(Protocol):
    """Follows a live session (the play command streams it to rerun); failures do not stop the game."""

    def begin(self, episode: HumanEpisode) -> None: ...

    def step(self, episode: HumanEpisode, action: int | None) -> None:
        """After observation ``episode.k`` (``action`` is the one that led to it, None at k = 0)."""

    def end(self, episode: HumanEpisode, reason: str) -> None: ...


class HumanEpisode:
    """One keyboard episode of configuration ``theta``, recorded to ``path`` step by step.

    Uniforms come from :func:`~recorder.sim.episode_uniforms` keyed by (seed, θ, episode), as in
    :func:`~recorder.simulate.rollout`, so the same keys give
    the same episode a simulated agent would have had. ``k`` is the current step (observations
    z_0..z_k are written); ``end_reason`` is None while the episode runs.
    """

    def __init__(self, scenario: Scenario, theta: int, seed: int, episode: int, path: Path,
                 metadata: dict[str, Any]):
        self.scenario, self.theta, self.seed, self.episode = scenario, int(theta), int(seed), int(episode)
        self.path = Path(path)
        world = scenario.world
        self._u = episode_uniforms(seed, np.array([theta]), np.array([episode]), scenario.horizon)[0]  # [T+1, 3]
        self._sites_rc = [tuple(map(int, rc)) for rc in world.sites_rc]
        self.n_injuries = int(bin(int(world.full_mask[self.theta])).count("1"))
        self.state = reset(world, np.array([self.theta]))
        self.z = int(observe(world, self.state, self._u[0, U_OBSERVE:U_OBSERVE + 1])[0])
        self.k = 0
        self.total_reward = 0.0
        self.end_reason: str | None = None
        self._writer = RecordingWriter(self.path, scenario, metadata, theta=self.theta, flush_every_steps=1)
        self._writer.write_step(0, self.observed_rc, None, self.true_rc, self.rescued_rc, 0.0, time.time_ns())

    @property
    def observed_rc(self) -> tuple[int, int]:
        r, c = self.scenario.world.cells_rc[self.z]
        return int(r), int(c)

    @property
    def true_rc(self) -> tuple[int, int]:
        r, c = self.scenario.world.cells_rc[int(self.state.pos[0])]
        return int(r), int(c)

    @property
    def rescued_rc(self) -> list[tuple[int, int]]:
        mask = int(self.state.rescued[0])
        return [rc for j, rc in enumerate(self._sites_rc) if mask >> j & 1]

    @property
    def running(self) -> bool:
        return self.end_reason is None

    def move(self, action: int) -> None:
        """Take ``action`` (0..3): step the hidden state, observe, write step k + 1 (flushed), and
        finish the file when the episode terminates or reaches the horizon."""
        if not self.running:
            raise RuntimeError(f"episode {self.episode} has ended ({self.end_reason})")
        t = time.time_ns()
        a = np.array([int(action)])
        self.state, reward, terminated = step(self.scenario, self.state, a, self._u[self.k, U_MOVE:U_MOVE + 1])
        self.k += 1
        self.z = int(observe(self.scenario.world, self.state, self._u[self.k, U_OBSERVE:U_OBSERVE + 1])[0])
        self.total_reward += float(reward[0])
        self._writer.write_step(self.k, self.observed_rc, int(action), self.true_rc, self.rescued_rc,
                                float(reward[0]), t)
        if terminated[0]:
            self.close(topics.TERMINATED)
        elif self.k >= self.scenario.horizon:
            self.close(topics.TRUNCATED)

    def close(self, reason: str = topics.INTERRUPTED) -> None:
        """Finish the recording with ``reason`` (idempotent: the first reason stays)."""
        if self._writer.closed:
            return
        self._writer.close(reason)
        self.end_reason = reason


@dataclass(frozen=True)
class SessionSpec:
    """What a keyboard session needs: ``theta`` None draws a configuration per episode from
    ``default_rng([seed, episode])``; ``config`` (the resolved command config) goes into metadata."""

    scenario: Scenario
    out: Path
    seed: int = 0
    theta: int | None = None
    participant: str = "anonymous"
    config: dict[str, Any] = field(default_factory=dict)


class Session:
    """A sequence of episodes, one file each, named ``<scenario>_human-<participant>_theta.._ep.._seed...mcap``
    with the first episode index not yet used in ``out``."""

    def __init__(self, spec: SessionSpec, listener: Listener | None = None):
        self.spec = spec
        self.listener = listener
        self.listener_error: str | None = None
        self._pending: list[tuple] = []
        self.episodes: list[HumanEpisode] = []
        self._tag = f"{AGENT}-{re.sub(r'[^A-Za-z0-9]+', '-', spec.participant).strip('-') or 'anonymous'}"

    @property
    def current(self) -> HumanEpisode | None:
        return self.episodes[-1] if self.episodes else None

    def _free_episode(self) -> int:
        used = set()
        pattern = re.compile(rf"^{re.escape(self.spec.scenario.name)}_{re.escape(self._tag)}_theta\d+_ep(\d+)_seed"
                             rf"{self.spec.seed}\.mcap$")
        if self.spec.out.is_dir():
            for p in self.spec.out.iterdir():
                m = pattern.match(p.name)
                if m:
                    used.add(int(m.group(1)))
        e = (self.current.episode + 1) if self.current else 0
        while e in used:
            e += 1
        return e

    def next_episode(self) -> HumanEpisode:
        """Finish the current episode (``interrupted`` if it still runs) and start the next one."""
        self.finish_current()
        spec, scenario = self.spec, self.spec.scenario
        e = self._free_episode()
        theta = spec.theta if spec.theta is not None else int(np.random.default_rng([spec.seed, e]).integers(scenario.n_theta))
        meta = {
            "agent": AGENT, "participant": spec.participant,
            # the model's assumption about this person (the scenario's human.eta), not a measured value
            "eta": scenario.eta, "eta_source": "scenario human.eta (assumed)",
            "seed": spec.seed, "episode": e, "horizon": scenario.horizon,
            "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(), "config": spec.config,
            "scenario_origin": scenario.origin, "theta_choice": "fixed" if spec.theta is not None else "random",
            "log_time": "wall clock", "input": "keyboard",
        }
        path = spec.out / recording_name(scenario, self._tag, theta, e, spec.seed)
        episode = HumanEpisode(scenario, theta, spec.seed, e, path, meta)
        self.episodes.append(episode)
        self._notify("begin", episode)
        self._notify("step", episode, None)
        return episode

    def move(self, action: int) -> None:
        ep = self.current
        if ep is None or not ep.running:
            return
        ep.move(action)
        self._notify("step", ep, action)
        if not ep.running:
            self._notify("end", ep, ep.end_reason)

    def finish_current(self, reason: str = topics.INTERRUPTED) -> None:
        ep = self.current
        if ep is not None and ep.running:
            ep.close(reason)
            self._notify("end", ep, reason)

    def close(self) -> None:
        """Finish every open file as ``interrupted`` (safe to call more than once)."""
        for ep in self.episodes:
            if ep.running:
                ep.close(topics.INTERRUPTED)
                self._notify("end", ep, topics.INTERRUPTED)

    def _notify(self, what: str, *args) -> None:
        if self.listener is not None:
            self._pending.append((what, args))

    def deliver(self) -> None:
        """Pass what happened since the last call to the listener (the screen redraws first, so the
        person never waits for the live view)."""
        pending, self._pending = self._pending, []
        for what, args in pending:
            if self.listener is None:
                return
            try:
                getattr(self.listener, what)(*args)
            except Exception as e:  # the live view is a convenience: never lose the session over it
                self.listener_error = f"live view stopped: {type(e).__name__}: {e}"
                self.listener = None


# --------------------------------------------------------------------------------------------- screen

_PAIRS = {"wall": 1, "injury": 2, "rescued": 3, "start": 4, "agent": 5, "title": 6, "warn": 7}


def _init_colors() -> bool:
    if not curses.has_colors():
        return False
    try:
        curses.start_color()
        curses.use_default_colors()
        bg = -1
    except curses.error:
        bg = curses.COLOR_BLACK
    curses.init_pair(_PAIRS["wall"], curses.COLOR_WHITE, curses.COLOR_WHITE)
    curses.init_pair(_PAIRS["injury"], curses.COLOR_RED, bg)
    curses.init_pair(_PAIRS["rescued"], curses.COLOR_GREEN, bg)
    curses.init_pair(_PAIRS["start"], curses.COLOR_GREEN, bg)
    curses.init_pair(_PAIRS["agent"], curses.COLOR_WHITE, curses.COLOR_BLUE)
    curses.init_pair(_PAIRS["title"], curses.COLOR_CYAN, bg)
    curses.init_pair(_PAIRS["warn"], curses.COLOR_YELLOW, bg)
    return True


def layout(scenario: Scenario, theta: int) -> list[str]:
    """The maze as the person perceives it under θ: one character per cell (``#`` wall, ``.`` empty,
    ``H`` injury, ``S`` start)."""
    cells = scenario.theta_cells(theta)
    glyph = {"wall": "#", "empty": ".", "injury": "H"}
    return ["".join(glyph[cells[ch]] if ch in cells else ch for ch in row) for row in scenario.grid]


def required_size(scenario: Scenario) -> tuple[int, int]:
    """(rows, cols) the screen needs: two header lines, the maze (two columns per cell), keys, status."""
    h, w = scenario.shape
    return h + 6, max(2 * w + 4, _MIN_COLS)


class Screen:
    """Draws a :class:`Session` on a curses window."""

    def __init__(self, win, session: Session):
        self.win, self.session = win, session
        self.colors = _init_colors()
        self.mode = "play"  # play | help
        self.message = ""

    def _attr(self, name: str, extra: int = 0) -> int:
        return (curses.color_pair(_PAIRS[name]) if self.colors else 0) | extra

    def _put(self, y: int, x: int, text: str, attr: int = 0) -> None:
        rows, cols = self.win.getmaxyx()
        if not 0 <= y < rows or x >= cols:
            return
        text = text[: max(0, cols - x - (1 if y == rows - 1 else 0))]
        try:
            self.win.addstr(y, x, text, attr)
        except curses.error:
            pass

    def draw(self, full: bool = False) -> None:
        """Repaint; ``full`` clears the terminal first (after a resize or a change of screen)."""
        (self.win.clear if full else self.win.erase)()
        rows, cols = self.win.getmaxyx()
        need_rows, need_cols = required_size(self.session.spec.scenario)
        if rows < need_rows or cols < need_cols:
            self._too_small(rows, cols, need_rows, need_cols)
        elif self.mode == "help":
            self._help()
        else:
            self._play()
        self.win.refresh()

    def _too_small(self, rows: int, cols: int, need_rows: int, need_cols: int) -> None:
        words = (f"Terminal too small: {cols}x{rows}, the maze needs {need_cols}x{need_rows}. "
                 f"Enlarge the window to play; q quits.").split()
        lines, line = [], ""
        for word in words:
            if line and len(line) + 1 + len(word) > cols:
                lines.append(line)
                line = word
            else:
                line = f"{line} {word}".strip()
        lines.append(line)
        for y, text in enumerate(lines[:rows]):
            self._put(y, 0, text, self._attr("warn", curses.A_BOLD))

    def _help(self) -> None:
        for y, text in enumerate(HELP_LINES):
            self._put(y + 1, 2, text, curses.A_BOLD if y == 0 else 0)

    def _play(self) -> None:
        session = self.session
        ep = session.current
        scenario = session.spec.scenario
        self._put(0, 1, f"percept  {scenario.name}  participant {session.spec.participant}  episode {ep.episode}",
                  self._attr("title", curses.A_BOLD))
        self._put(1, 1, f"step {ep.k}/{scenario.horizon}   injuries rescued {len(ep.rescued_rc)}/{ep.n_injuries}")
        rescued = set(ep.rescued_rc)
        obs = ep.observed_rc
        for r, row in enumerate(layout(scenario, ep.theta)):
            for c, ch in enumerate(row):
                y, x = 3 + r, 2 + 2 * c
                if (r, c) == obs:
                    self._put(y, x, "@ ", self._attr("agent", curses.A_BOLD))
                elif ch == "#":
                    self._put(y, x, "##", self._attr("wall") if self.colors else curses.A_DIM)
                elif ch == "H":
                    done = (r, c) in rescued
                    self._put(y, x, "+ " if done else "H ", self._attr("rescued" if done else "injury", curses.A_BOLD))
                elif ch == "S":
                    self._put(y, x, "S ", self._attr("start", curses.A_BOLD))
                else:
                    self._put(y, x, ". ", curses.A_DIM)
        h = scenario.shape[0]
        self._put(4 + h, 1, KEYS_LINE)
        status = self.message
        if not ep.running:
            why = {topics.TERMINATED: "everyone rescued and back at the start",
                   topics.TRUNCATED: f"out of steps ({scenario.horizon})",
                   topics.INTERRUPTED: "stopped"}[ep.end_reason]
            status = f"Episode over: {why}. n: next episode, q: quit"
        elif session.listener_error:
            status = session.listener_error
        self._put(5 + h, 1, status, self._attr("warn", curses.A_BOLD))


def _raise_hangup(signum, frame):
    raise Hangup


def play(session: Session) -> str:
    """Run the full-screen session until the person quits; returns ``"quit"``.

    Raises :class:`Hangup` when the terminal goes away and KeyboardInterrupt on Ctrl-C (or SIGTERM
    through the CLI); every file is finished before either leaves this function.
    """
    os.environ.setdefault("ESCDELAY", "25")
    previous = signal.signal(signal.SIGHUP, _raise_hangup)
    win = None
    try:
        win = curses.initscr()
        curses.noecho()
        curses.cbreak()
        win.keypad(True)
        try:
            curses.curs_set(0)
        except curses.error:
            pass
        win.timeout(250)
        return _loop(win, session)
    finally:
        with signals_deferred():
            session.close()
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # the teardown below may touch a dead terminal
        if win is not None:
            try:
                win.keypad(False)
                curses.nocbreak()
                curses.echo()
                curses.endwin()
            except curses.error:
                pass
        signal.signal(signal.SIGHUP, previous)


def _loop(win, session: Session) -> str:
    screen = Screen(win, session)
    if session.current is None:
        with signals_deferred():
            session.next_episode()
    screen.draw(full=True)
    session.deliver()
    fast_errors = 0
    while True:
        t = time.monotonic()
        key = win.getch()
        if key == -1:
            # a dead terminal returns errors at once instead of waiting out the timeout
            fast_errors = fast_errors + 1 if time.monotonic() - t < 0.05 else 0
            if fast_errors > 50:
                raise Hangup
            continue
        fast_errors = 0
        if key == curses.KEY_RESIZE:
            curses.update_lines_cols()
            screen.draw(full=True)
            continue
        if key == 3:  # Ctrl-C arriving as a character (raw terminals)
            raise KeyboardInterrupt
        rows, cols = win.getmaxyx()
        need_rows, need_cols = required_size(session.spec.scenario)
        too_small = rows < need_rows or cols < need_cols
        if key in (ord("q"), ord("Q")):
            return "quit"
        if too_small:
            continue
        if screen.mode == "help":
            screen.mode = "play"
            screen.draw(full=True)
            continue
        if key == ord("?"):
            screen.mode = "help"
            screen.draw(full=True)
        elif key in (ord("n"), ord("N")):
            with signals_deferred():
                session.next_episode()
            screen.draw(full=True)
        elif key in KEY_ACTIONS:
            ep = session.current
            if ep.running:
                with signals_deferred():
                    session.move(KEY_ACTIONS[key])
                screen.draw(full=not ep.running)
        session.deliver()


def summary(session: Session) -> list[str]:
    """One line per recording written: path, steps, end reason."""
    return [f"{ep.path}: {ep.k} steps, {ep.end_reason or 'open'}" for ep in session.episodes]


