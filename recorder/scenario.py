"""Scenario files: a grid maze whose uncertain cells define the configurations θ.

A scenario is a TOML file (see ``recorder/scenarios/rescue.toml``). Parsing validates every field and
fails with a :class:`ScenarioError` that names the file and the field or grid line. The parsed
:class:`Scenario` is frozen; :func:`compile_world` turns it into the dense numpy tables that the
simulator, the planner and the exact filter share.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
import warnings
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

WALL, EMPTY, START, INJURY = "#", ".", "S", "H"
CELL_OPTIONS = ("empty", "wall", "injury")
ACTION_NAMES = ("up", "down", "left", "right")
# (d_row, d_col) of actions 0..3
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
# perpendicular directions of each action
PERPENDICULAR = np.array([(2, 3), (2, 3), (0, 1), (0, 1)], dtype=np.int64)

_DEFAULTS = {
    "dynamics": {"p_intended": 0.9},
    "observation": {"p_correct": 0.9},
    "reward": {"injury": 10.0, "step": -0.1, "exit": 10.0, "gamma": 0.95},
    "episode": {"horizon": 100},
    "human": {"eta": 10.0},
}
_TOP_KEYS = {"name", "grid", "cells", *_DEFAULTS}
# a name becomes part of file names: letters, digits, '_', '-', '.', starting with a letter or digit
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# (low, high) of every number, both inclusive; gamma's upper bound keeps value iteration short
_RANGES = {
    "dynamics.p_intended": (0.0, 1.0),
    "observation.p_correct": (0.0, 1.0),
    "reward.injury": (-1e6, 1e6),
    "reward.step": (-1e6, 1e6),
    "reward.exit": (-1e6, 1e6),
    "reward.gamma": (0.0, 0.999),
    "episode.horizon": (1, 10_000_000),
    "human.eta": (0.0, 1e4),
}
MODEL_BYTES_LIMIT = 4 << 30
"""The most memory a scenario's model tables (world, Q*, the exact filter) may need, in bytes."""


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file and the field or grid line."""


class ScenarioWarning(UserWarning):
    """A scenario is valid but some of its episodes cannot end as intended (an unreachable injury)."""


NO_CELLS = ("has no uncertain cell (a digit 1-9 with a [cells.N] table): with one configuration there is nothing "
            "to infer or train")


def check_has_cells(scenario: "Scenario") -> None:
    """A :class:`ScenarioError` naming the scenario's file where it has no uncertain cell: such a maze (one
    configuration) simulates and records, but the posterior over configurations and the bank need two or more."""
    if not scenario.cells:
        raise ScenarioError(f"{scenario.origin}: grid: {NO_CELLS}")


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario.

    ``grid`` holds the rows as strings (row 0 first); ``cells`` maps each uncertain cell's label
    ('1'..'9', ascending) to its options. ``source`` is the text of the file it came from.
    """

    name: str
    grid: tuple[str, ...]
    cells: tuple[tuple[str, tuple[str, ...]], ...]
    p_intended: float
    p_correct: float
    reward_injury: float
    reward_step: float
    reward_exit: float
    gamma: float
    horizon: int
    eta: float
    source: str
    origin: str

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.grid), len(self.grid[0])

    @property
    def cell_labels(self) -> tuple[str, ...]:
        return tuple(label for label, _ in self.cells)

    @property
    def radices(self) -> tuple[int, ...]:
        return tuple(len(options) for _, options in self.cells)

    @property
    def n_theta(self) -> int:
        return int(np.prod(self.radices, dtype=np.int64))

    def cell_position(self, label: str) -> tuple[int, int]:
        """(row, col) of the uncertain cell ``label``."""
        for r, row in enumerate(self.grid):
            c = row.find(label)
            if c >= 0:
                return r, c
        raise KeyError(label)

    def theta_digits(self, theta: int) -> tuple[int, ...]:
        """Option index of each cell (ascending label order) for configuration ``theta``."""
        if not 0 <= theta < self.n_theta:
            raise ValueError(f"theta {theta} is out of range 0..{self.n_theta - 1} for scenario {self.name!r}")
        digits = []
        for radix in self.radices:
            digits.append(theta % radix)
            theta //= radix
        return tuple(digits)

    def theta_index(self, digits: tuple[int, ...]) -> int:
        """Inverse of :meth:`theta_digits`: mixed radix, lowest label least significant."""
        theta, scale = 0, 1
        for digit, radix in zip(digits, self.radices, strict=True):
            theta += digit * scale
            scale *= radix
        return theta

    def theta_cells(self, theta: int) -> dict[str, str]:
        """{label: option} of configuration ``theta``."""
        return {label: options[d] for (label, options), d in zip(self.cells, self.theta_digits(theta))}

    def theta_of_cells(self, cells: dict[str, str]) -> int:
        """Configuration index of {label: option}."""
        return self.theta_index(tuple(options.index(cells[label]) for label, options in self.cells))

    @cached_property
    def digits_table(self) -> np.ndarray:
        """[n_theta, n_cells] option index of every cell in every configuration."""
        return np.array([self.theta_digits(t) for t in range(self.n_theta)], dtype=np.int64).reshape(
            self.n_theta, len(self.cells)
        )

    def resolved(self) -> dict:
        """Every field after defaults: what the hash covers and what recordings and banks store."""
        return {
            "name": self.name,
            "grid": list(self.grid),
            "cells": {label: list(options) for label, options in self.cells},
            "dynamics": {"p_intended": self.p_intended},
            "observation": {"p_correct": self.p_correct},
            "reward": {
                "injury": self.reward_injury,
                "step": self.reward_step,
                "exit": self.reward_exit,
                "gamma": self.gamma,
            },
            "episode": {"horizon": self.horizon},
            "human": {"eta": self.eta},
        }

    @cached_property
    def sha256(self) -> str:
        """Hash of the resolved scenario (canonical JSON), independent of formatting and comments."""
        canonical = json.dumps(self.resolved(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()

    @cached_property
    def world(self) -> World:
        return compile_world(self)


def shipped_scenarios() -> list[str]:
    """Names of the scenarios that ship with percept."""
    return sorted(p.name.removesuffix(".toml") for p in resources.files("recorder.scenarios").iterdir()
                  if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (``rescue``) or any scenario file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        ref = resources.files("recorder.scenarios") / f"{name_or_path}.toml"
        if not ref.is_file():
            raise ScenarioError(
                f"no scenario {str(name_or_path)!r}: not a file, and not one of the shipped scenarios "
                f"{', '.join(shipped_scenarios())}"
            )
        return parse_scenario(ref.read_text(), origin=f"<shipped>/{name_or_path}.toml")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read scenario file ({e.strerror})") from None
    return parse_scenario(decode_text(data, str(path)), origin=str(path))


def decode_text(data: bytes, origin: str) -> str:
    """``data`` as UTF-8 text (a leading byte-order mark, as Notepad writes, dropped: TOML would refuse it
    at line 1, column 1), or a :class:`ScenarioError` naming ``origin`` and the first bad byte."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{origin}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
                            f"save the file as UTF-8") from None


def parse_scenario(text: str, origin: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML ``text``; ``origin`` names the file in error messages."""

    def fail(where: str, why: str) -> ScenarioError:
        return ScenarioError(f"{origin}: {where}: {why}")

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{origin}: not valid TOML: {e}") from e

    for key in doc:
        if key not in _TOP_KEYS:
            raise fail(key, f"unknown key (expected one of {', '.join(sorted(_TOP_KEYS))})")
    if not isinstance(doc.get("name"), str) or not doc["name"]:
        raise fail("name", "missing or not a non-empty string")
    if not NAME_PATTERN.fullmatch(doc["name"]):
        raise fail("name", f"{doc['name']!r} is not a safe file name: use 1-64 letters, digits, '_', '-' or '.', "
                           f"starting with a letter or digit")
    if not isinstance(doc.get("grid"), str):
        raise fail("grid", "missing or not a string")

    rows = [line.rstrip() for line in doc["grid"].strip("\n").split("\n")]
    if not rows or not rows[0]:
        raise fail("grid", "is empty")
    width = len(rows[0])
    allowed = set(WALL + EMPTY + START + INJURY + "123456789")
    digits_seen: dict[str, tuple[int, int]] = {}
    starts = []
    for r, row in enumerate(rows):
        where = f"grid line {r + 1} {row!r}"
        if len(row) != width:
            raise fail(where, f"has {len(row)} columns, the first line has {width} (ragged rows)")
        for c, ch in enumerate(row):
            if ch not in allowed:
                raise fail(where, f"unknown character {ch!r} at column {c + 1} (allowed: # . S H 1-9)")
            if ch == START:
                starts.append((r, c))
            if ch.isdigit():
                if ch in digits_seen:
                    raise fail(where, f"uncertain cell {ch} appears twice")
                digits_seen[ch] = (r, c)
    if not starts:
        raise fail("grid", "has no start cell 'S'")
    if len(starts) > 1:
        raise fail("grid", f"has {len(starts)} start cells 'S'; exactly one is needed")

    cells_doc = doc.get("cells", {})
    if not isinstance(cells_doc, dict):
        raise fail("cells", "must be a table of [cells.N] tables")
    for label in cells_doc:
        if label not in digits_seen:
            raise fail(f"[cells.{label}]", f"has no digit {label!r} in the grid")
    cells = []
    for label in sorted(digits_seen):
        if label not in cells_doc:
            raise fail(f"grid cell {label}", f"has no [cells.{label}] table")
        table = cells_doc[label]
        if not isinstance(table, dict) or set(table) != {"options"}:
            raise fail(f"[cells.{label}]", "must hold exactly one key, 'options'")
        options = table["options"]
        if not isinstance(options, list):
            raise fail(f"cells.{label}.options", f"must be a list of option names such as [\"empty\", \"wall\"], "
                                                 f"got {options!r}")
        if len(options) < 2:
            raise fail(f"cells.{label}.options", "needs two or more options")
        for option in options:
            if option not in CELL_OPTIONS:
                raise fail(f"cells.{label}.options", f"unknown option {option!r} (allowed: {', '.join(CELL_OPTIONS)})")
        if len(set(options)) != len(options):
            raise fail(f"cells.{label}.options", "lists an option twice")
        cells.append((label, tuple(options)))

    values: dict[str, dict] = {}
    for table, defaults in _DEFAULTS.items():
        given = doc.get(table, {})
        if not isinstance(given, dict):
            raise fail(table, "must be a table")
        for key in given:
            if key not in defaults:
                raise fail(f"{table}.{key}", f"unknown key (expected {', '.join(defaults)})")
        values[table] = {**defaults, **given}
        for key, value in values[table].items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise fail(f"{table}.{key}", f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise fail(f"{table}.{key}", f"must be a finite number, got {value!r}")

    horizon = values["episode"]["horizon"]
    if not isinstance(horizon, int) or horizon < 1:
        raise fail("episode.horizon", f"must be an integer of at least 1, got {horizon!r}")
    for field, (low, high) in _RANGES.items():  # probabilities in [0, 1], γ in [0, 0.999], η in [0, 10⁴], …
        table, key = field.split(".")
        if not low <= values[table][key] <= high:
            raise fail(field, f"must lie in [{low:g}, {high:g}], got {values[table][key]!r}")
    needed = model_bytes(rows, cells)
    if needed > MODEL_BYTES_LIMIT:
        n_theta = math.prod(len(o) for _, o in cells)
        raise fail("cells", f"{n_theta} configurations of this grid need about {needed / 2**30:.1f} GiB for their "
                            f"model tables (configurations x rescued sets x cells x actions), over the limit of "
                            f"{MODEL_BYTES_LIMIT / 2**30:.0f} GiB: use fewer uncertain cells or options")
    scenario = Scenario(
        name=doc["name"],
        grid=tuple(rows),
        cells=tuple(cells),
        p_intended=float(values["dynamics"]["p_intended"]),
        p_correct=float(values["observation"]["p_correct"]),
        reward_injury=float(values["reward"]["injury"]),
        reward_step=float(values["reward"]["step"]),
        reward_exit=float(values["reward"]["exit"]),
        gamma=float(values["reward"]["gamma"]),
        horizon=int(horizon),
        eta=float(values["human"]["eta"]),
        source=text,
        origin=origin,
    )
    world = compile_world(scenario)
    no_injury = np.flatnonzero(world.full_mask == 0)
    if no_injury.size:
        raise fail("grid", f"configuration θ={int(no_injury[0])} has no injury, so the episode would end at the start")
    for message in unreachable_injuries(scenario, world):
        warnings.warn(f"{origin}: grid: {message}", ScenarioWarning, stacklevel=2)
    object.__setattr__(scenario, "world", world)  # seed the cached_property
    return scenario


def model_bytes(rows: list[str], cells: list[tuple[str, tuple[str, ...]]]) -> int:
    """Bytes the model tables of a grid need at their peak, estimated from Θ (configurations), M
    (rescued sets), F (free cells) and A = 4 actions: value iteration holds about ten [Θ, M, F, A]
    arrays, the exact filter two [Θ, F, A, F] tables and a [Θ, 32, M, F] block state four times over."""
    n_theta = math.prod(len(options) for _, options in cells)
    n_free = sum(ch != WALL for row in rows for ch in row)
    n_sites = sum(row.count(INJURY) for row in rows) + sum("injury" in options for _, options in cells)
    n_masks = 1 << n_sites
    return 8 * (10 * n_theta * n_masks * n_free * 4 + 9 * n_theta * n_free * n_free + 128 * n_theta * n_masks * n_free)


def unreachable_injuries(scenario: Scenario, world: World) -> list[str]:
    """One line per injury cell that some configuration walls off from the start (such episodes
    cannot terminate and run to the horizon), naming the cell and the first such θ."""
    n_theta, n_free = world.wall.shape
    reach = np.zeros((n_theta, n_free), dtype=bool)
    reach[:, world.start] = True
    rows = np.arange(n_theta)[:, None, None]
    for _ in range(n_free):
        grown = reach | np.zeros_like(reach)
        np.logical_or.at(grown, (np.broadcast_to(rows, world.next_pos.shape), world.next_pos),
                         np.broadcast_to(reach[:, :, None], world.next_pos.shape))
        if (grown == reach).all():
            break
        reach = grown
    cut = (world.site_bit > 0) & ~reach  # [Θ, F]
    out = []
    for f in np.flatnonzero(cut.any(axis=0)):
        thetas = np.flatnonzero(cut[:, f])
        r, c = (int(v) for v in world.cells_rc[f])
        where = "the start S is walled in" if not reach[thetas[0]].sum() > 1 else "it is walled off from the start S"
        out.append(f"the injury at row {r + 1}, column {c + 1} cannot be reached under {len(thetas)} of {n_theta} "
                   f"configurations (first θ={int(thetas[0])}: {where}); those episodes run to the horizon")
    return out


@dataclass(frozen=True, eq=False)
class World:
    """Dense tables of a scenario's model, with a leading θ axis where the layout matters.

    Positions are indexed over the grid's *free* cells (every cell that is not a fixed wall), in
    row-major order; ``F`` of them. Rescued sets are bit masks over the injury *sites* (fixed injuries
    and uncertain cells that can be an injury); ``M = 2**n_sites`` of them.
    """

    cells_rc: np.ndarray  # [F, 2] (row, col) of each free cell
    index_of: np.ndarray  # [H, W] free index of each grid cell, -1 for fixed walls
    start: int  # free index of the start cell
    wall: np.ndarray  # [Θ, F] bool, the cell is a wall under θ
    next_pos: np.ndarray  # [Θ, F, 4] free index after a move in each direction (blocked: stays)
    site_bit: np.ndarray  # [Θ, F] bit of the injury at the cell under θ, 0 if none
    full_mask: np.ndarray  # [Θ] mask with every injury of θ rescued
    neighbours: np.ndarray  # [Θ, F, 4] free index of the in-bounds non-wall 4-neighbours, -1 padding
    n_neighbours: np.ndarray  # [Θ, F]
    move_probs: np.ndarray  # [A, 4] probability of each actual move direction given the action
    obs_probs: np.ndarray  # [Θ, F, F] P(z | position) for every θ
    sites_rc: np.ndarray  # [n_sites, 2]

    @property
    def n_free(self) -> int:
        return len(self.cells_rc)

    @property
    def n_masks(self) -> int:
        return 1 << len(self.sites_rc)

    def terminal(self) -> np.ndarray:
        """[Θ, M, F] bool: on the start cell with every injury of θ rescued."""
        n_theta = self.wall.shape[0]
        term = np.zeros((n_theta, self.n_masks, self.n_free), dtype=bool)
        term[np.arange(n_theta), self.full_mask, self.start] = True
        return term


def compile_world(scenario: Scenario) -> World:
    """Build the :class:`World` tables of ``scenario`` for all its configurations at once."""
    grid = np.array([list(row) for row in scenario.grid])
    h, w = grid.shape
    free = grid != WALL
    index_of = np.full((h, w), -1, dtype=np.int64)
    cells_rc = np.argwhere(free)
    index_of[free] = np.arange(len(cells_rc))
    n_free = len(cells_rc)
    n_theta = scenario.n_theta
    digits = scenario.digits_table  # [Θ, n_cells]

    # what each free cell is under each θ
    kind = np.empty((n_theta, n_free), dtype="<U6")
    base = {WALL: "wall", EMPTY: "empty", START: "empty", INJURY: "injury"}
    chars = grid[free]
    for f, ch in enumerate(chars):
        kind[:, f] = base.get(ch, "")
    for j, (label, options) in enumerate(scenario.cells):
        f = index_of[scenario.cell_position(label)]
        kind[:, f] = np.array(options)[digits[:, j]]
    wall = kind == "wall"

    sites = [f for f, ch in enumerate(chars) if ch == INJURY]
    sites += [int(index_of[scenario.cell_position(label)]) for label, options in scenario.cells if "injury" in options]
    sites = sorted(sites)
    site_bit = np.zeros((n_theta, n_free), dtype=np.int64)
    for j, f in enumerate(sites):
        site_bit[:, f] = np.where(kind[:, f] == "injury", 1 << j, 0)
    full_mask = site_bit.sum(axis=1)

    # moves: blocked by fixed walls, the grid's edge, or walls under θ
    rc = cells_rc[:, None, :] + MOVES[None, :, :]  # [F, 4, 2]
    inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
    target = np.where(inside, index_of[rc[..., 0].clip(0, h - 1), rc[..., 1].clip(0, w - 1)], -1)  # [F, 4]
    open_ = (target >= 0)[None] & ~wall[:, np.where(target >= 0, target, 0)]  # [Θ, F, 4]
    next_pos = np.where(open_, target[None], np.arange(n_free)[None, :, None])

    order = np.argsort(~open_, axis=2, kind="stable")
    neighbours = np.where(np.take_along_axis(open_, order, 2), np.take_along_axis(np.broadcast_to(target, open_.shape), order, 2), -1)
    n_neighbours = open_.sum(axis=2)

    p = scenario.p_intended
    move_probs = np.zeros((4, 4))
    for a in range(4):
        move_probs[a, a] += p
        for d in PERPENDICULAR[a]:
            move_probs[a, d] += (1 - p) / 2

    # observation model: the true cell with p_correct, else a uniform non-wall neighbour
    q = scenario.p_correct
    obs = np.zeros((n_theta, n_free, n_free))
    t_idx, f_idx = np.nonzero(n_neighbours > 0)
    for k in range(4):
        nb = neighbours[t_idx, f_idx, k]
        ok = nb >= 0
        obs[t_idx[ok], f_idx[ok], nb[ok]] += (1 - q) / n_neighbours[t_idx[ok], f_idx[ok]]
    diag = np.where(n_neighbours > 0, q, 1.0)
    obs[:, np.arange(n_free), np.arange(n_free)] += diag
    return World(
        cells_rc=cells_rc,
        index_of=index_of,
        start=int(index_of[tuple(np.argwhere(grid == START)[0])]),
        wall=wall,
        next_pos=next_pos,
        site_bit=site_bit,
        full_mask=full_mask,
        neighbours=neighbours,
        n_neighbours=n_neighbours,
        move_probs=move_probs,
        obs_probs=obs,
        sites_rc=cells_rc[sites].reshape(-1, 2),
    )


def all_thetas(scenario: Scenario) -> list[int]:
    return list(range(scenario.n_theta))


def parse_theta_list(spec: str, scenario: Scenario) -> list[int]:
    """Parse a ``--theta`` value: ``all``, an index, or a comma-separated list (``0,7,21``)."""
    spec = spec.strip()
    if spec == "all":
        return all_thetas(scenario)
    try:
        thetas = [int(part) for part in spec.split(",")]
    except ValueError:
        raise ValueError(f"--theta {spec!r}: expected 'all', an index, or a comma-separated list like 0,7,21") from None
    for theta in thetas:
        if not 0 <= theta < scenario.n_theta:
            raise ValueError(f"--theta {theta}: scenario {scenario.name!r} has configurations 0..{scenario.n_theta - 1}")
    return list(dict.fromkeys(thetas))

