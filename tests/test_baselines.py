"""The baselines: `trajectory` (prediction model alone) and `supervised` (a recurrent classifier)."""

import json
import shutil

import numpy as np
import pytest
import torch

from inference import run_batch
from inference.bank import BankError
from inference.learned import LearnedMethod
from inference.methods import make_method
from inference.supervised import (META_FILE, WEIGHTS_FILE, Classifier, SupervisedConfig, SupervisedMethod,
                                  is_trained_for, load_supervised, train_classifier, train_supervised_bank)
from recorder import make_agent, parse_scenario, read, simulate


def test_trajectory_weights_the_action_uniformly(rescue, rescue_recordings):
    """`trajectory` is eq. (13) with π_θ uniform: its step factor is the mean over actions of the
    prediction model, and its next-action prediction is uniform."""
    eps = [read(p) for p in rescue_recordings[:4]]
    traj = make_method("trajectory", rescue)
    learned = make_method("learned", rescue)
    assert isinstance(traj, LearnedMethod) and traj.name == "trajectory"
    z = np.array([rescue.world.index_of[tuple(ep.observations[k])] for ep in eps for k in (0, 1)]).reshape(4, 2)
    state, _ = traj.start(z[:, 0])
    _, ll = traj.step(state, z[:, 1], None)
    with torch.inference_mode():
        log_pred = traj._log_pred(state.summary, z[:, 1], slice(0, 4))  # [Θ, R, A]
        not_end = torch.nn.functional.logsigmoid(-traj._pred.end_logit(state.summary)[..., 0])
        expected = (torch.logsumexp(log_pred, dim=-1) - np.log(4) + not_end).T.double().numpy()
    assert np.allclose(ll, expected, atol=1e-5)
    a, b = run_batch(traj, eps), run_batch(learned, eps)
    for ta, tb in zip(a, b):
        assert np.allclose(ta.posterior.sum(axis=1), 1.0)
        assert np.allclose(ta.theta_action_probs, 0.25)
        assert not np.allclose(ta.posterior, tb.posterior)  # perception (the behaviour model) matters


def test_supervised_posterior_is_the_classifier_softmax(rescue, rescue_recordings):
    """Under the uniform prior the engine's posterior at every step is the classifier's softmax."""
    method = make_method("supervised", rescue)
    assert isinstance(method, SupervisedMethod)
    ep = read(rescue_recordings[9])
    trace = run_batch(method, [ep])[0]
    z = torch.as_tensor(rescue.world.index_of[ep.observations[:, 0], ep.observations[:, 1]])[None]
    with torch.no_grad():
        logits, _ = method.model(z)
    assert np.allclose(trace.posterior, torch.softmax(logits[0].double(), -1).numpy(), atol=1e-6)
    assert np.allclose(trace.action_probs, 0.25)


def test_shipped_bank_has_the_supervised_baseline_of_its_own_trajectories(rescue):
    """The shipped bank's classifier was trained on its π_θ with the predictor's trajectory budget."""
    from inference.bank import shipped_bank

    folder = shipped_bank("rescue")
    assert is_trained_for(folder)
    meta = json.loads((folder / META_FILE).read_text())
    bank = json.loads((folder / "bank.json").read_text())
    assert meta["source"]["agent"] == "drqn"
    assert meta["source"]["episodes_per_theta"] == bank["train_config"]["predictor_episodes"]
    assert meta["scenario_sha256"] == rescue.sha256


def test_supervised_learns_on_a_small_scenario(tiny):
    """Trained on labelled planner trajectories of a 3×3 scenario, the classifier beats chance."""
    agent = make_agent("planner", tiny)
    thetas = np.repeat(np.arange(tiny.n_theta), 60)
    data = simulate(tiny, agent, thetas, np.tile(np.arange(60), tiny.n_theta), seed=3)
    model, losses = train_classifier(tiny, data.z, data.length, data.thetas, SupervisedConfig(epochs=8), seed=0)
    assert losses[-1] < losses[0]
    test = simulate(tiny, agent, np.repeat(np.arange(tiny.n_theta), 20), np.tile(np.arange(20), tiny.n_theta) + 1000, seed=3)
    zt = torch.as_tensor(np.where(test.z >= 0, test.z, 0))
    with torch.no_grad():
        logits, _ = model(zt)
    last = torch.softmax(logits[torch.arange(len(zt)), torch.as_tensor(test.length)], -1).numpy()
    assert last[np.arange(len(zt)), test.thetas].mean() > 1.5 / tiny.n_theta  # chance is 1/6


def test_supervised_bank_round_trip_and_errors(tiny_bank, tiny, tmp_path):
    """Training beside a bank writes a loadable classifier; another scenario or corrupted weights fail."""
    folder = tmp_path / "bank"
    shutil.copytree(tiny_bank, folder)
    assert not is_trained_for(folder)
    train_supervised_bank(folder, tiny, seed=0)
    assert is_trained_for(folder)
    model = load_supervised(folder, tiny)
    assert isinstance(model, Classifier)
    other = parse_scenario(tiny.source.replace('name = "tiny"', 'name = "other"'))
    with pytest.raises(BankError, match="scenario_sha256"):
        load_supervised(folder, other)
    data = (folder / WEIGHTS_FILE).read_bytes()
    (folder / WEIGHTS_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(BankError, match="sha256 differs"):
        load_supervised(folder, tiny)
    with pytest.raises(BankError, match="no supervised baseline"):
        load_supervised(tiny_bank, tiny)
