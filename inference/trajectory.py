"""Baseline ``trajectory`` (Trajectory Likelihood Estimation): a prediction model of the maze alone.

The posterior factor of a step is Σ_a ϑ_θ(Z_r | Z_0:r-1, a) · 1/|A| · (1 - P_θ(end at r-1 | Z_0:r-1)):
the unobserved action weighted uniformly, with the bank's *blind* predictor, trained on trajectories of
the θ-blind ``explorer`` agent, whose actions never depend on θ. So neither the weights nor the
training data carry the person's θ-specific behaviour; what is left is how observations (and the
episode's end) follow each other under θ's dynamics and sensing. Its exact limit is ``exact-blind``.

``trajectory-pi`` is an ablation: the same uniform weighting over the predictor that learned from
trajectories of π_θ (the paper's training data for (I)). It is *not* behaviour-blind: that predictor
learned where π_θ goes under each θ, and its end head learned when π_θ stops.
"""

from __future__ import annotations

from pathlib import Path

from recorder import Scenario

from .bank import load_bank
from .learned import LearnedMethod
from .methods import register_method


def _factory(predictor: str, name: str):
    """The factory of method ``name``: uniform actions over the bank's ``predictor`` (η plays no part)."""

    def make(scenario: Scenario, eta: float | None = None, bank: Path | str | None = None,
             likelihood: str | None = None, xi: float | None = None, **_) -> LearnedMethod:
        return LearnedMethod(scenario, load_bank(bank, scenario), eta=eta, likelihood=likelihood, xi=xi,
                             predictor=predictor, behaviour="uniform")

    make.__name__ = f"make_{name.replace('-', '_')}"
    return make


register_method("trajectory", _factory("blind", "trajectory"))
register_method("trajectory-pi", _factory("policy", "trajectory-pi"))
