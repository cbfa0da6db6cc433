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


def assert_matches_reference(drqn, pred, z, actions, lstm, linear, embedding, no_action: int):
    """A DRQN and a predictor over every θ, ``z`` and ``actions`` [Θ, B, T], equal a plain per-θ
    reading in every θ: ``lstm(module, θ, z[θ])`` a reference LSTM's outputs, ``linear(layer, θ, x)``
    a reference affine layer, ``embedding(θ)`` θ's action embedding table. Returns the batched Q."""
    import torch

    with torch.no_grad():
        q, _ = drqn(z)
        h, _ = pred(z)
        logits, mean = pred.heads(h, actions)
        logits_all, _ = pred.heads(h)
        end = pred.end_logit(h)
        for m in range(z.shape[0]):
            hq = lstm(drqn.lstm, m, z[m])
            assert torch.allclose(q[m], linear(drqn.q, m, torch.relu(linear(drqn.fc, m, hq))), atol=1e-5)
            hp = lstm(pred.lstm, m, z[m])
            assert torch.allclose(h[m], hp, atol=1e-5)
            feat = torch.relu(linear(pred.fc, m, hp) + embedding(m)[actions[m]])
            assert torch.allclose(logits[m], linear(pred.categorical, m, feat), atol=1e-5)
            assert torch.allclose(mean[m], linear(pred.mean, m, feat), atol=1e-5)
            ref_end = linear(pred.end, m, torch.relu(linear(pred.end_fc, m, hp)))[..., 0]
            assert torch.allclose(end[m], ref_end, atol=1e-5)
            feat_none = torch.relu(linear(pred.fc, m, hp) + embedding(m)[no_action])
            assert torch.allclose(logits_all[m, :, :, no_action], linear(pred.categorical, m, feat_none), atol=1e-5)
    return q


def bank_with_architecture_field(bank: Path, tmp_path: Path, field: str, value) -> Path:
    """A copy of the bank folder ``bank`` whose bank.json has ``architecture[field] = value``."""
    import json
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(bank, broken)
    meta = json.loads((broken / "bank.json").read_text())
    meta["architecture"][field] = value
    (broken / "bank.json").write_text(json.dumps(meta))
    return broken
