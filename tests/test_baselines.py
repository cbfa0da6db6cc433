"""The baselines: `trajectory` (a behaviour-blind prediction model), its ablation `trajectory-pi`, and
`supervised` (a recurrent classifier)."""

import dataclasses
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
                                  is_trained_for, load_supervised, predictor_budget, train_classifier,
                                  train_supervised_bank)
from recorder import load_scenario, make_agent, parse_scenario, read, simulate


def test_trajectory_weights_the_action_uniformly(rescue, rescue_recordings):
    """`trajectory` is eq. (13) with π_θ uniform: its step factor is the mean over actions of the
    prediction model, and its next-action prediction is uniform."""
    eps = [read(p) for p in rescue_recordings[:4]]
    traj = make_method("trajectory", rescue)
    learned = make_method("learned", rescue)
    assert isinstance(traj, LearnedMethod) and traj.name == "trajectory"
    assert traj._pred is traj.bank.blind and traj._drqn is None  # the explorer-trained predictor, no DRQN
    pi = make_method("trajectory-pi", rescue)
    assert pi.name == "trajectory-pi" and pi._pred is pi.bank.predictor and pi._drqn is None
    assert make_method("learned", rescue, behaviour="uniform").name == "trajectory-pi"
    z = np.array([rescue.world.index_of[tuple(ep.observations[k])] for ep in eps for k in (0, 1)]).reshape(4, 2)
    state, _ = traj.start(z[:, 0])
    _, ll = traj.step(state, z[:, 1], None)
    with torch.inference_mode():  # the bank's modules on z_0, read directly
        h, _ = traj._pred(torch.from_numpy(z[:, 0])[None, :, None].expand(rescue.n_theta, -1, 1))  # [Θ, R, 1, H]
        logits, mean = traj._pred.heads(h)  # [Θ, R, 1, A+1, F], [..., 2]
        if traj.likelihood == "categorical":
            logp = torch.log_softmax(logits[:, :, 0, :4], dim=-1)  # [Θ, R, A, F]
            log_pred = logp[:, torch.arange(len(eps)), :, torch.from_numpy(z[:, 1])].transpose(0, 1)  # [Θ, R, A]
        else:
            dist = (mean[:, :, 0, :4] - traj._rc[torch.from_numpy(z[:, 1])][None, :, None]).norm(dim=-1)
            log_pred = torch.log_softmax(-traj.xi * dist, dim=-1)
        not_end = torch.nn.functional.logsigmoid(-traj._pred.end_logit(h)[..., 0])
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
    assert meta["source"]["episodes_per_theta"] == predictor_budget(bank["train_config"], rescue.n_theta)[0]
    assert meta["scenario_sha256"] == rescue.sha256


def test_supervised_budget_is_the_predictors_dataset_and_presentations():
    """The classifier sees the predictor's dataset as many times over as the predictor's steps presented
    trajectories: per-θ predictors (rescue's full preset, as its bank.json resolves it: 600 steps of 16
    episodes) 800 per θ, 12 epochs; shared predictors on 512 θ train 32 θ per step on 200 trajectories per θ
    (800 · 128 / 512), 3 epochs, not 800 per θ of all 512; a bank written before ``data_thetas`` held those of
    its step's 32 θ (50 per θ)."""
    from inference.supervised import supervised_epochs
    from inference.training import networks, preset
    from inference.training.config import resolved_config

    rescue = load_scenario("rescue")
    members = resolved_config(rescue, preset("full", **networks("members")))
    assert predictor_budget(members, 32) == (800, 600 * 16 * 32)
    assert supervised_epochs(members, 32) == 12
    shared = dataclasses.asdict(preset("full").replace(predictor={"model": "shared", "steps": 2400}))  # as resolved
    assert predictor_budget(shared, 512) == (200, 2400 * 4 * 32)
    assert supervised_epochs(shared, 512) == 3
    older = {**shared, "predictor": {k: v for k, v in shared["predictor"].items() if k != "data_thetas"}}
    assert predictor_budget(older, 512) == (50, 2400 * 4 * 32)
    assert predictor_budget(shared, 20) == (800, 2400 * 4 * 20)  # fewer θ than a step's share: every θ, every step
    legacy = {"predictor_episodes": 200, "predictor_steps": 300, "predictor_batch": 8}
    assert predictor_budget(legacy, 32) == (200, 300 * 8 * 32)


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
    train_supervised_bank(folder, tiny)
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


def _posteriors(method, episodes) -> np.ndarray:
    """Every step's posterior of every episode, stacked: [Σ (T+1), Θ]."""
    return np.concatenate([t.posterior for t in run_batch(method, episodes)])


def test_trajectory_baseline_is_invariant_to_the_theta_blind_policy_that_made_its_data(tmp_path, tiny, tiny_recordings):
    """Blind predictors trained on two different θ-independent policies (the explorer and uniform random
    actions) give the same mean P(true θ) as each other and as `exact-blind` on planner recordings, within
    0.025; one trained on the θ-dependent planner is more than 0.025 above `exact-blind` and farther from
    its posteriors (behaviour leaks into it), so a leak would not go unnoticed. Measured at seeds 3, 4, 5:
    blind models within 0.014 of exact-blind, the planner-trained one 0.033-0.052 above."""
    from inference.bank import load_bank
    from inference.training import preset, train

    full = [read(p) for p in tiny_recordings]
    episodes = [ep.without_ground_truth() for ep in full]
    truth = np.concatenate([np.full(ep.n_steps + 1, ep.ground_truth.theta) for ep in full])
    p_true = lambda post: float(post[np.arange(len(post)), truth].mean())  # noqa: E731
    tv = lambda p, q: float(0.5 * np.abs(p - q).sum(axis=1).mean())  # noqa: E731  mean total variation per step
    exact_blind = _posteriors(make_method("exact-blind", tiny), episodes)
    assert np.allclose(_posteriors(make_method("exact", tiny, behaviour="uniform"), episodes), exact_blind)
    assert p_true(_posteriors(make_method("exact", tiny), episodes)) > p_true(exact_blind) + 0.05  # behaviour informs
    post = {}
    for agent in ("explorer", "random", "planner"):
        config = preset("quick", seed=3, blind={"agent": agent, "episodes": 512, "steps": 800},
                        drqn={"iterations": 5, "pretrain_steps": 5}, predictor={"steps": 5})
        bank = load_bank(train(tiny, tmp_path / agent, config, progress=False), tiny)
        post[agent] = _posteriors(LearnedMethod(tiny, bank, predictor="blind", behaviour="uniform"), episodes)
    for agent in ("explorer", "random"):
        assert abs(p_true(post[agent]) - p_true(exact_blind)) < 0.025, agent
        assert tv(post[agent], exact_blind) < tv(post["planner"], exact_blind), agent
    assert abs(p_true(post["explorer"]) - p_true(post["random"])) < 0.025
    assert p_true(post["planner"]) > p_true(exact_blind) + 0.025


def test_explorer_actions_do_not_depend_on_theta(rescue):
    """Fed the same observations and uniforms, the explorer acts the same whatever the true θ (and rescued
    set) it is told; and since it guesses a layout per episode, where cell 5 holds an injury it walks in
    there in some episodes and not in others (about half of its guesses have that injury)."""
    from recorder.agents import ExplorerAgent

    gen = np.random.default_rng(0)
    agent = ExplorerAgent(rescue, rescue.eta)
    n = 64
    a, b = agent.begin(np.zeros(n, dtype=np.int64)), agent.begin(np.arange(n) % rescue.n_theta)
    for _ in range(20):
        z = gen.integers(0, rescue.world.n_free, n)
        rescued = gen.integers(0, rescue.world.n_masks, n)
        u = gen.random(n)
        assert np.array_equal(a(z, rescued, u), b(z, np.zeros(n, dtype=np.int64), u))
    theta = rescue.theta_of_cells({"1": "empty", "2": "empty", "3": "empty", "4": "empty", "5": "injury"})
    cell5 = rescue.world.index_of[rescue.cell_position("5")]
    r = simulate(rescue, agent, np.full(200, theta), seed=0)
    visited = np.array([(r.pos[i, : r.length[i] + 1] == cell5).any() for i in range(200)])
    assert 0.2 < visited.mean() < 0.8  # 0.435 measured


def test_training_data_is_the_same_whatever_the_chunking(tiny):
    """The explorer's episodes for the blind predictor, stored in chunks, equal one whole batch: every
    episode depends on (seed, θ, episode index) alone."""
    from inference.training.episodes import BLIND, EpisodeStore, run_episodes

    agent = make_agent("explorer", tiny, tiny.eta)
    whole, chunked = EpisodeStore(tiny.n_theta, 100, tiny.horizon), EpisodeStore(tiny.n_theta, 100, tiny.horizon)
    whole.add(run_episodes(tiny, agent, 100, BLIND, seed=3))
    chunked.fill(tiny, agent, BLIND, seed=3)  # chunks of 64
    for key in ("z", "actions", "rewards", "length", "terminated"):
        assert torch.equal(getattr(whole, key), getattr(chunked, key)), key
    assert whole.terminated.any() and not whole.terminated.all()
