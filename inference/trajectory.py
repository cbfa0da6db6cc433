"""Baseline ``trajectory`` (Trajectory Likelihood Estimation): the prediction model (I) alone.

The posterior factor of a step is Σ_a ϑ_θ(Z_r | Z_0:r-1, a) · 1/|A|: the unobserved action is weighted
uniformly instead of by the behaviour model (II), so the person's perception of the layout plays no
part; only how observations follow each other under θ does. It uses the bank's predictor.
"""

from __future__ import annotations

from pathlib import Path

from recorder import Scenario

from .bank import load_bank
from .learned import LearnedMethod
from .methods import register_method


class TrajectoryMethod(LearnedMethod):
    """Eq. (13) with π_θ replaced by the uniform distribution over actions."""

    name = "trajectory"
    uniform_behaviour = True


def make_trajectory(scenario: Scenario, eta: float | None = None, bank: Path | str | None = None,
                    likelihood: str | None = None, xi: float | None = None, **_) -> TrajectoryMethod:
    """Factory of method ``trajectory`` (η plays no part)."""
    return TrajectoryMethod(scenario, load_bank(bank, scenario), eta=eta, likelihood=likelihood, xi=xi)


register_method("trajectory", make_trajectory)
