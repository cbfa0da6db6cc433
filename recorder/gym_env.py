"""The maze as a gymnasium environment, ``percept/Rescue-v0``, on the simulator's own pure functions.

Importing this module registers the id; ``gymnasium.make("percept/Rescue-v0")`` builds the shipped
``rescue`` scenario, ``gymnasium.make("percept/Rescue-v0", scenario="path/to/file.toml")`` any other
(a name, a path or the TOML text itself, so an env spec can carry a scenario with no file).
An episode is the simulator's :func:`~recorder.rollout.rollout` at batch size 1 with the caller's
actions (:class:`~recorder.rollout.Stepper`), driven by the same per-episode uniforms (keyed by seed,
θ and episode index): an episode reset with ``seed=s`` and ``options={"theta": t, "episode": e}`` and stepped with the actions of
``percept record --seed s`` episode ``e`` of θ = t yields that recording's observations and rewards.

- observation: the noisy position reading z_k as ``[row, col]`` (``MultiDiscrete([H, W])``), what the
  person sees; the true state stays in ``info`` (``theta``, ``position``, ``rescued``), for scoring;
- action: ``Discrete(4)``, 0..3 = up, down, left, right;
- reward: the scenario's step, injury and exit rewards; ``terminated`` back at the start with every
  injury rescued, ``truncated`` at the scenario's horizon.

``reset(seed=s)`` starts episode 0 of seed s; each later ``reset()`` without a seed starts the next
episode index of the same seed. θ is ``options["theta"]``, else drawn uniformly from the env's seeded
generator.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ModuleNotFoundError as e:  # an optional dependency: fail at once with the fix
    raise ModuleNotFoundError(
        f"the percept gymnasium environment needs gymnasium ({e}); install it with: pip install 'percept-lab[gym]'"
    ) from e

from .scenario import ACTION_NAMES, Scenario, load_scenario, parse_scenario
from .rollout import Stepper

ENV_ID = "percept/Rescue-v0"
ENTRY_POINT = "recorder.gym_env:RescueEnv"


class RescueEnv(gym.Env):
    """One episode at a time of a percept scenario (see the module docstring)."""

    metadata = {"render_modes": ["ansi"], "render_fps": 10}

    def __init__(self, scenario: str | Path | Scenario = "rescue", render_mode: str | None = None):
        """``scenario``: a shipped scenario's name, a scenario file's path, its TOML text, or a
        :class:`Scenario`."""
        self.scenario = as_scenario(scenario)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: choose one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        h, w = self.scenario.shape
        self.observation_space = spaces.MultiDiscrete([h, w], dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._seed: int | None = None
        self._episode = -1
        self._episode_steps: Stepper | None = None
        self._theta = -1

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; returns (z_0 as [row, col], info)."""
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._seed, self._episode = int(seed), -1
        elif self._seed is None:
            self._seed = int(self.np_random.integers(2**31))
        self._episode = int(options.get("episode", self._episode + 1))
        theta = options.get("theta")
        theta = int(self.np_random.integers(self.scenario.n_theta)) if theta is None else int(theta)
        if not 0 <= theta < self.scenario.n_theta:
            raise ValueError(f"options['theta'] {theta}: scenario {self.scenario.name!r} has configurations "
                             f"0..{self.scenario.n_theta - 1}")
        self._theta = theta
        self._episode_steps = Stepper(self.scenario, theta, self._episode, self._seed)
        return self._observation(), self._info()

    def step(self, action):
        """Apply ``action`` (0..3); returns (z_{k+1}, reward, terminated, truncated, info)."""
        if self._episode_steps is None:
            raise RuntimeError("call reset() before step()")
        last = self._episode_steps.last
        if last.terminated[0] or last.truncated[0]:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not one of 0..{self.action_space.n - 1}")
        b = self._episode_steps.step(int(action))
        return self._observation(), float(b.reward[0]), bool(b.terminated[0]), bool(b.truncated[0]), self._info()

    def _observation(self) -> np.ndarray:
        return self.scenario.world.cells_rc[int(self._episode_steps.last.z[0])].astype(np.int64)

    def _info(self) -> dict[str, Any]:
        world = self.scenario.world
        b = self._episode_steps.last
        mask = int(b.rescued[0])
        return {"step": b.k, "theta": self._theta, "seed": self._seed, "episode": self._episode,
                "position": world.cells_rc[int(b.pos[0])].astype(np.int64),
                "rescued": [tuple(map(int, rc)) for j, rc in enumerate(world.sites_rc) if mask >> j & 1]}

    def render(self) -> str | None:
        """``ansi``: the maze of the current θ, ``@`` the true position, ``o`` the reading."""
        if self.render_mode != "ansi" or self._episode_steps is None:
            return None
        world = self.scenario.world
        theta, b = self._theta, self._episode_steps.last
        rows = [list(r) for r in self.scenario.grid]
        for label in self.scenario.cell_labels:
            r, c = self.scenario.cell_position(label)
            option = self.scenario.theta_cells(theta)[label]
            rows[r][c] = {"empty": ".", "wall": "#", "injury": "H"}[option]
        (zr, zc), (pr, pc) = world.cells_rc[int(b.z[0])], world.cells_rc[int(b.pos[0])]
        rows[zr][zc] = "o"
        rows[pr][pc] = "@"
        return "\n".join("".join(r) for r in rows) + "\n"


def as_scenario(scenario: str | Path | Scenario) -> Scenario:
    """A :class:`Scenario` from a name, a path, TOML text (anything with a newline) or a Scenario."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str) and "\n" in scenario:
        name = re.search(r'^name\s*=\s*"([^"]*)"', scenario, re.MULTILINE)  # for the messages only
        return parse_scenario(scenario, origin=f"<env kwargs: scenario {name.group(1)!r}>" if name else "<env kwargs>")
    return load_scenario(scenario)


def register() -> None:
    """Register ``percept/Rescue-v0`` with gymnasium (done on import; idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, kwargs={"scenario": "rescue"})


register()
