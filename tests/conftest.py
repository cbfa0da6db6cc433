from pathlib import Path

import numpy as np
import pytest

from recorder import make_agent, parse_scenario, record
from recorder.scenario import load_scenario

TINY = """
name = "tiny"
grid = '''
S1.
.#2
..H
'''
[cells.1]
options = ["empty", "wall", "injury"]
[cells.2]
options = ["wall", "empty"]
[dynamics]
p_intended = 0.8
[observation]
p_correct = 0.7
[reward]
injury = 5.0
step = -0.2
exit = 3.0
gamma = 0.9
[episode]
horizon = 12
[human]
eta = 2.0
"""


@pytest.fixture(scope="session")
def tiny():
    """A 3×3 maze with a three-option cell and a two-option cell (6 configurations)."""
    return parse_scenario(TINY, origin="tiny.toml")


@pytest.fixture(scope="session")
def rescue():
    return load_scenario("rescue")


@pytest.fixture(scope="session")
def rescue_recordings(tmp_path_factory, rescue) -> list[Path]:
    """One seeded planner episode per configuration of rescue."""
    out = tmp_path_factory.mktemp("rescue_rec")
    return record(rescue, make_agent("planner", rescue), list(range(rescue.n_theta)), 1, 123, out, {"test": True})


@pytest.fixture(scope="session")
def tiny_recordings(tmp_path_factory, tiny) -> list[Path]:
    out = tmp_path_factory.mktemp("tiny_rec")
    return record(tiny, make_agent("planner", tiny), list(range(tiny.n_theta)), 3, 7, out, {"test": True})


@pytest.fixture(scope="session")
def tiny_bank(tmp_path_factory, tiny):
    """A bank of per-θ members trained on the tiny scenario with the quick preset (the one run that θ
    groups trained apart must equal)."""
    from inference.training import networks, preset, train

    out = tmp_path_factory.mktemp("tiny_bank")
    return train(tiny, out, preset("quick", seed=1, **networks("members")), progress=False)


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)
