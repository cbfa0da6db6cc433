"""Simulated humans. An agent ``begin``s a batch of episodes and returns a policy that maps the
current observation (and what the person knows besides) to actions.

- ``planner``: perceives the layout as θ and knows what it has rescued, not where it is; acts by
  a_k ~ softmax(η · Q*_θ(z_k, rescued_k, ·)).
- ``random``: uniform actions.

``drqn`` (the learned policy) and ``human`` (keyboard) are added by other modules through
:func:`register_agent`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from typing import Protocol

import numpy as np

from .scenario import Scenario
from .sim import boltzmann, sample_categorical, value_iteration


class Policy(Protocol):
    def __call__(self, z: np.ndarray, rescued: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Actions [E] from observations z [E] (free-cell index), rescued masks [E], uniforms u [E]."""


class Agent(Protocol):
    name: str
    eta: float | None

    def begin(self, thetas: np.ndarray) -> Policy: ...


@lru_cache(maxsize=8)
def planner_q(scenario: Scenario) -> np.ndarray:
    """Q*[Θ, M, F, A] of ``scenario``, computed once per scenario."""
    q = value_iteration(scenario)
    q.setflags(write=False)
    return q


class PlannerAgent:
    name = "planner"

    def __init__(self, scenario: Scenario, eta: float):
        self.scenario, self.eta = scenario, float(eta)
        self.q = planner_q(scenario)

    def begin(self, thetas: np.ndarray) -> Policy:
        thetas = np.asarray(thetas)

        def act(z: np.ndarray, rescued: np.ndarray, u: np.ndarray) -> np.ndarray:
            return sample_categorical(boltzmann(self.q[thetas, rescued, z], self.eta), u)

        return act


class RandomAgent:
    name = "random"
    eta = None

    def __init__(self, scenario: Scenario, eta: float | None = None):
        self.scenario = scenario

    def begin(self, thetas: np.ndarray) -> Policy:
        def act(z: np.ndarray, rescued: np.ndarray, u: np.ndarray) -> np.ndarray:
            return np.minimum((u * 4).astype(np.int64), 3)

        return act


_AGENTS: dict[str, Callable[..., Agent]] = {"planner": PlannerAgent, "random": RandomAgent}


def register_agent(name: str, factory: Callable[..., Agent]) -> None:
    """Make ``factory(scenario, eta, **options)`` available as agent ``name``."""
    _AGENTS[name] = factory


def agent_names() -> list[str]:
    return sorted(_AGENTS)


def make_agent(name: str, scenario: Scenario, eta: float | None = None, **options) -> Agent:
    """Build agent ``name`` for ``scenario``; η defaults to the scenario's ``human.eta``."""
    if name not in _AGENTS:
        raise ValueError(f"unknown agent {name!r}; choose one of {', '.join(agent_names())}")
    return _AGENTS[name](scenario, scenario.eta if eta is None else eta, **options)
