"""The DRQN's observation skip (``drqn.observation_skip``): the current observation's row S_θ[z_k] added to
the head's hidden layer, and its readout (``drqn.observation_readout``): x · R_θ[z_k] added to Q. Their
member forms, a bank's round trip, and the filter's fast paths against the module forward."""

import json

import numpy as np
import pytest
import torch

from inference import OnlineFilter, run_batch
from inference.bank import META_FILE, BankError, load_bank
from inference.learned import LearnedMethod
from inference.methods import make_method
from inference.shared import SharedDRQN, SharedPredictor, theta_features
from inference.training import networks, preset, train
from recorder import read, topics

from conftest import bank_with_architecture_field
from test_learned import ReferenceLearned
from test_shared_theta_weights import randomised


@pytest.mark.parametrize("theta_weights, dueling", [("", False), ("fc+q", True)])
def test_skip_adds_the_observations_theta_row_and_folds_into_members(tiny, theta_weights, dueling):
    """Q of a shared DRQN with the skip is q(relu(fc(h_k) + S[z_k] + Σ_f c_θf S_f[z_k])); it starts as the
    network without it (the same seed), and its member form gives the same Q for every θ."""
    f = theta_features(tiny)
    n_cells = 7
    plain = SharedDRQN(f, n_cells, 8, 6, seed=3, theta_weights=theta_weights, dueling=dueling)
    drqn = SharedDRQN(f, n_cells, 8, 6, seed=3, theta_weights=theta_weights, dueling=dueling, observation_skip=True)
    z = torch.randint(0, n_cells, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(drqn(z)[0], plain(z)[0])
        randomised(drqn, 0)
        drqn.skip.weight.copy_(torch.randn(drqn.skip.weight.shape, generator=torch.Generator().manual_seed(1)))
        q, _ = drqn(z)
        h, _ = drqn.lstm(z, f)
        rows = drqn.skip.weight[z] + torch.einsum("tc,cfd->tfd", f, drqn.skip.w_f)[torch.arange(tiny.n_theta)[:, None, None], z]
        x = torch.relu(drqn.fc(h, f) + rows)
        ref = drqn.q(x, f)
        if dueling:
            ref = drqn.v(x, f) + ref - ref.mean(-1, keepdim=True)
        assert torch.allclose(q, ref, atol=1e-5)
        assert not torch.allclose(q, plain(z)[0], atol=1e-3)
        members = drqn.as_members()
        assert members.skip.shape == (tiny.n_theta, n_cells, 6)
        assert torch.allclose(members(z)[0], q, atol=1e-5)
        with drqn.serving(np.array([4, 1])):
            assert torch.allclose(drqn(z[[4, 1]])[0], q[[4, 1]], atol=1e-5)


@pytest.mark.parametrize("skip, theta_weights, dueling", [(False, "", False), (True, "fc+q", True)])
def test_readout_adds_the_observations_matrix_times_the_hidden_layer(tiny, skip, theta_weights, dueling):
    """Q of a shared DRQN with the readout is q(x) + x · (R[z_k] + Σ_f c_θf R_f[z_k]) (the advantages' with
    dueling heads); it starts as the network without it, and its member form (the readout centred over
    the actions under dueling heads) gives the same Q for every θ and a served subset."""
    f = theta_features(tiny)
    n_cells, d = 7, 6
    kw = {"theta_weights": theta_weights, "dueling": dueling, "observation_skip": skip}
    plain = SharedDRQN(f, n_cells, 8, d, seed=3, **kw)
    drqn = SharedDRQN(f, n_cells, 8, d, seed=3, observation_readout=True, **kw)
    z = torch.randint(0, n_cells, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(drqn(z)[0], plain(z)[0])
        randomised(drqn, 0)
        for i, p in enumerate((drqn.readout.weight, drqn.readout.w_f) + ((drqn.skip.weight,) if skip else ())):
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(10 + i)))
        q, _ = drqn(z)
        h, _ = drqn.lstm(z, f)
        pre = drqn.fc(h, f)
        if skip:
            pre = pre + drqn.skip.table(f)[torch.arange(tiny.n_theta)[:, None, None], z]
        x = torch.relu(pre)
        table = (drqn.readout.weight + torch.einsum("tc,cfe->tfe", f, drqn.readout.w_f)).reshape(tiny.n_theta, n_cells, d, 4)
        ref = drqn.q(x, f) + torch.einsum("tbkd,tbkda->tbka", x, table[torch.arange(tiny.n_theta)[:, None, None], z])
        if dueling:
            ref = drqn.v(x, f) + ref - ref.mean(-1, keepdim=True)
        assert torch.allclose(q, ref, atol=1e-5)
        assert not torch.allclose(q, plain(z)[0], atol=1e-3)
        members = drqn.as_members()
        assert members.readout.shape == (tiny.n_theta, n_cells, d * 4)
        assert torch.allclose(members(z)[0], q, atol=1e-5)
        with drqn.serving(np.array([4, 1])):
            assert torch.allclose(drqn(z[[4, 1]])[0], q[[4, 1]], atol=1e-5)


def test_predictor_skip_adds_the_last_observations_rows_to_both_hidden_layers(tiny):
    """A shared predictor with the skip adds S_θ[z_k]'s first D entries to fc(h_k) and the last D to
    end_fc(h_k) (row n_cells: before any observation); its member form gives the same predictions, and a
    predictor with the skip refuses heads without z."""
    f = theta_features(tiny)
    n_cells, d = 7, 6
    pred = SharedPredictor(f, n_cells, 8, d, seed=3, theta_weights="fc+categorical", observation_skip=True)
    z = torch.randint(0, n_cells + 1, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(0))
    actions = torch.randint(0, 5, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        randomised(pred, 0)
        pred.skip.weight.copy_(torch.randn(pred.skip.weight.shape, generator=torch.Generator().manual_seed(2)))
        h = torch.randn(tiny.n_theta, 2, 5, 8, generator=torch.Generator().manual_seed(3))
        table = pred.skip.weight + torch.einsum("tc,cfd->tfd", f, pred.skip.w_f)  # [Θ, F+1, 2D]
        rows = table[torch.arange(tiny.n_theta)[:, None, None], z]
        x = torch.relu(pred.fc(h, f) + rows[..., :d] + pred.action_embedding[actions])
        logits, mean = pred.heads(h, actions, z)
        assert torch.allclose(logits, pred.categorical(x, f), atol=1e-5)
        assert torch.allclose(mean, pred.mean(x, f), atol=1e-5)
        end = pred.end(torch.relu(pred.end_fc(h, f) + rows[..., d:]), f)[..., 0]
        assert torch.allclose(pred.end_logit(h, z), end, atol=1e-5)
        members = pred.as_members()
        for a, b in zip(members.heads(h, actions, z) + members.heads(h, None, z), pred.heads(h, actions, z)
                        + pred.heads(h, None, z), strict=True):
            assert torch.allclose(a, b, atol=1e-5)
        assert torch.allclose(members.end_logit(h, z), end, atol=1e-5)
        with pytest.raises(ValueError, match="last observation"):
            pred.heads(h, actions)


@pytest.fixture(scope="module", params=["shared", "members"])
def skip_bank(request, tmp_path_factory, tiny):
    """A short training with both skips and the DRQN's readout (and a shared DRQN's extra θ terms), of shared
    networks or of per-θ members."""
    out = tmp_path_factory.mktemp(f"skip_bank_{request.param}") / "bank"
    overrides = networks(request.param)
    overrides["drqn"] |= {"observation_skip": True, "observation_readout": True, "iterations": 4, "extra_rounds": 0,
                          **({"theta_terms": "pairs+own"} if request.param == "shared" else {})}
    overrides["predictor"] |= {"observation_skip": True, "steps": 4, "episodes": 4}
    config = preset("quick", seed=2, blind={"steps": 2, "episodes": 4}, schedule={"eval_episodes": 2}, **overrides)
    return train(tiny, out, config, progress=False)


def test_skip_bank_records_trains_and_loads_it(skip_bank, tiny, tmp_path):
    """The bank records both skips and the readout, their trained rows are not zero, it loads into members
    that compute the trained networks' outputs, and a bad record is refused naming the file and the field."""
    meta = json.loads((skip_bank / META_FILE).read_text())
    for network in ("drqn", "predictor"):
        assert meta["architecture"][f"{network}_observation_skip"] is True
        assert meta["train_config"][network]["observation_skip"] is True
    assert meta["architecture"]["drqn_observation_readout"] is True
    # the DRQN's extra θ terms: recorded for a shared DRQN (which reads them); per-θ members are refused them
    assert meta["architecture"].get("drqn_theta_terms") == (["pairs", "own"] if "drqn_model" in meta["architecture"] else None)
    trained, bank = load_bank(skip_bank, tiny, as_trained=True), load_bank(skip_bank, tiny)
    for table in (trained.drqn.skip, trained.predictor.skip, trained.blind.skip, trained.drqn.readout):
        table = table.weight if hasattr(table, "weight") else table
        assert table.abs().max() > 0
    z = torch.randint(0, tiny.world.n_free, (tiny.n_theta, 3, 6), generator=torch.Generator().manual_seed(2))
    assert torch.allclose(bank.drqn(z)[0], trained.drqn(z)[0], atol=1e-5)
    h = trained.predictor(z)[0]
    assert torch.allclose(bank.predictor.heads(h, None, z)[0], trained.predictor.heads(h, None, z)[0], atol=1e-5)
    for field in ("drqn_observation_skip", "predictor_observation_skip", "drqn_observation_readout"):
        broken = bank_with_architecture_field(skip_bank, tmp_path / field, field, 1)
        with pytest.raises(BankError, match=f"bank.json: field 'architecture.{field}'"):
            load_bank(broken, tiny)


@pytest.mark.parametrize("use_actions", [False, True])
def test_filter_with_skips_equals_the_modules_batched_online_and_per_theta(skip_bank, tiny, tiny_recordings, use_actions):
    """With both skips (their rows drawn at random so that they matter), the batched filter equals the bank's
    modules run over each whole history and a loop of per-θ torch modules, and the one-recording step
    equals the batched one."""
    from benchmarks._reference import PerThetaLSTM

    bank = load_bank(skip_bank, tiny)
    with torch.no_grad():
        for seed, table in enumerate((bank.drqn.skip, bank.predictor.skip, bank.drqn.readout)):
            table.copy_(torch.randn(table.shape, generator=torch.Generator().manual_seed(seed)))
    fast = LearnedMethod(tiny, bank)
    episodes = [read(p) for p in tiny_recordings[:6]]
    ref = run_batch(ReferenceLearned(fast), episodes, use_actions=use_actions, block_size=1)
    loop = run_batch(PerThetaLSTM(fast), episodes[:2], use_actions=use_actions, block_size=1)
    plain = make_method("learned", tiny, bank=skip_bank)
    moved = False
    for block in (1, 3):
        for a, b, c in zip(run_batch(fast, episodes, use_actions=use_actions, block_size=block), ref,
                           run_batch(plain, episodes, use_actions=use_actions), strict=True):
            assert np.allclose(a.posterior, b.posterior, atol=1e-4)
            assert np.allclose(a.log_evidence, b.log_evidence, atol=1e-4, rtol=1e-5)
            assert np.allclose(a.theta_action_probs, b.theta_action_probs, atol=1e-4)
            moved |= not np.allclose(a.log_evidence, c.log_evidence, atol=1e-2)
    assert moved  # the random rows change both models, so the checks above can fail
    for a, b in zip(loop, ref[:2], strict=True):
        assert np.allclose(a.posterior, b.posterior, atol=1e-4)
    for ep in episodes[:3]:
        batched = run_batch(fast, [ep, ep], use_actions=use_actions)[0]
        online = OnlineFilter(fast)
        for k, z in enumerate(ep.observations):
            post = online.update(tuple(z), int(ep.actions[k - 1]) if use_actions and k else None)
            if k == ep.n_steps:
                post = online.finish(ep.end_reason == topics.TERMINATED)
            assert np.allclose(post.posterior, batched.posterior[k], rtol=0, atol=5e-5)
            assert np.allclose(online._belief.log_evidence(), batched.log_evidence[k], rtol=1e-5, atol=0)
            assert np.allclose(online._belief.action_probs()[0], batched.theta_action_probs[k], rtol=0, atol=1e-4)
