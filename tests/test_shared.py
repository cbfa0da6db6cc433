"""Networks shared by every configuration θ (inference.shared): a per-θ reference, the member form a
bank is served in, training with the quick preset, shared banks on disk and through `percept infer`."""

import json

import numpy as np
import polars as pl
import pytest
import torch
from torch import nn

from inference.bank import META_FILE, BankError, load_bank
from inference.methods import make_method
from inference.models import NO_ACTION
from inference.shared import SharedDRQN, SharedPredictor, drqn_features, theta_features
from inference.training import demonstrations, networks, preset, train
from recorder import make_agent, parse_scenario, read, record

from conftest import TINY, assert_matches_reference, bank_with_architecture_field
from test_learned import TINY_EXIT


def reference_lstm(lstm, features: torch.Tensor, theta: int, z: torch.Tensor) -> torch.Tensor:
    """The shared LSTM for configuration ``theta`` as a plain nn.LSTM whose input is the one-hot of the
    observed cell with c_θ appended at every step."""
    n_in, four_h = lstm.w_x.shape
    ref = nn.LSTM(n_in + features.shape[1], four_h // 4, batch_first=True)
    with torch.no_grad():
        ref.weight_ih_l0.copy_(torch.cat([lstm.w_x, lstm.w_c]).T)
        ref.weight_hh_l0.copy_(lstm.w_h.T)
        ref.bias_ih_l0.copy_(lstm.bias[0])
        ref.bias_hh_l0.zero_()
    one_hot = nn.functional.one_hot(z, n_in).float()  # [B, T, F]
    x = torch.cat([one_hot, features[theta].expand(*z.shape, -1)], dim=-1)
    return ref(x)[0]


def linear(layer, features, theta, x):
    return x @ layer.weight + layer.bias[0] + features[theta] @ layer.w_c


def test_theta_features_are_the_cells_one_hot(tiny):
    """c_θ has one 1 per uncertain cell, at that cell's option in θ, and tells every θ apart."""
    f = theta_features(tiny)
    assert f.shape == (tiny.n_theta, sum(tiny.radices))
    assert torch.equal(f.sum(1), torch.full((tiny.n_theta,), float(len(tiny.cells))))
    assert len({tuple(row.tolist()) for row in f}) == tiny.n_theta
    for theta in range(tiny.n_theta):
        offset = 0
        for (label, options), digit in zip(tiny.cells, tiny.theta_digits(theta), strict=True):
            assert f[theta, offset + digit] == 1 and options[digit] == tiny.theta_cells(theta)[label]
            offset += len(options)


def test_drqn_theta_terms_add_pairs_of_cells_and_theta_itself(tiny):
    """``pairs`` appends, for each pair of cells, the products of their non-first options' indicators (tiny:
    a three-option cell and a two-option one, so 2 · 1 columns); ``own`` appends θ's one-hot; the terms come
    in one order whatever order they are named in, and an unknown one is refused with the choices."""
    base = theta_features(tiny)
    assert torch.equal(drqn_features(tiny), base) and torch.equal(drqn_features(tiny, ""), base)
    pairs = drqn_features(tiny, "pairs")
    assert pairs.shape == (tiny.n_theta, base.shape[1] + 2) and torch.equal(pairs[:, :base.shape[1]], base)
    for theta in range(tiny.n_theta):
        first, second = tiny.theta_digits(theta)
        assert pairs[theta, base.shape[1]:].tolist() == [float(first == 1 and second == 1), float(first == 2 and second == 1)]
    both = drqn_features(tiny, "own+pairs")
    assert torch.equal(both, drqn_features(tiny, ["pairs", "own"]))
    assert torch.equal(both[:, pairs.shape[1]:], torch.eye(tiny.n_theta))
    with pytest.raises(ValueError, match="pairs, own"):
        drqn_features(tiny, "triples")
    with pytest.raises(ValueError, match="pairs, own"):
        preset("quick", drqn={"theta_terms": "pairs+triples"})
    drqn = SharedDRQN(both, 7, 8, 6, seed=3, observation_skip=True)  # the terms are features like any other
    z = torch.randint(0, 7, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in drqn.parameters():
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        q = drqn(z)[0]
        assert torch.allclose(drqn.as_members()(z)[0], q, atol=1e-4)
        blank = both.clone()
        blank[:, pairs.shape[1]:] = 0  # the same weights without θ's own term: another Q
        without = SharedDRQN(blank, 7, 8, 6, seed=3, observation_skip=True)
        without.load_state_dict(drqn.state_dict())
        assert not torch.allclose(without(z)[0], q, atol=1e-3)


def test_shared_models_match_a_per_theta_reference_and_their_member_form(tiny):
    """The shared DRQN and predictor equal, in every θ, a plain nn.LSTM over (one-hot cell, c_θ) and
    linear layers with c_θ in their bias; their per-θ ensemble form (what a loaded bank serves) gives
    the same outputs; an explicit state carries over between calls."""
    f = theta_features(tiny)
    n, b, t, n_cells = tiny.n_theta, 2, 5, 7
    drqn, pred = SharedDRQN(f, n_cells, hidden=8, head_hidden=6, seed=3), SharedPredictor(f, n_cells, 8, 6, seed=3)
    z = torch.randint(0, n_cells, (n, b, t), generator=torch.Generator().manual_seed(0))
    actions = torch.randint(0, 4, (n, b, t), generator=torch.Generator().manual_seed(1))
    q = assert_matches_reference(drqn, pred, z, actions, lambda lstm, m, x: reference_lstm(lstm, f, m, x),
                                 lambda layer, m, x: linear(layer, f, m, x), lambda m: pred.action_embedding, NO_ACTION)
    with torch.no_grad():
        h, _ = pred(z)
        logits, mean = pred.heads(h, actions)
        end = pred.end_logit(h)
        q_half, state = drqn(z[:, :, :2])
        q_rest, _ = drqn(z[:, :, 2:], state)
        assert torch.allclose(torch.cat([q_half, q_rest], dim=2), q, atol=1e-6)
        drqn_m, pred_m = drqn.as_members(), pred.as_members()
        assert torch.allclose(drqn_m(z)[0], q, atol=1e-6)
        h_m, _ = pred_m(z)
        assert torch.allclose(h_m, h, atol=1e-6)
        for a, b_ in zip(pred_m.heads(h_m, actions) + pred_m.heads(h_m), (logits, mean) + pred.heads(h), strict=True):
            assert torch.allclose(a, b_, atol=1e-5)
        assert torch.allclose(pred_m.end_logit(h_m), end, atol=1e-5)
        assert torch.allclose(pred_m.heads(pred_m.initial_summary(b))[0], pred.heads(pred.initial_summary(b))[0],
                              atol=1e-6)
    with pytest.raises(ValueError, match="6 configurations"):
        drqn(z[:3])


@pytest.mark.parametrize("theta_weights", ["", "lstm_input+fc+q"])
def test_dueling_drqn_is_v_plus_centred_advantages_and_folds_into_members(tiny, theta_weights):
    """A dueling shared DRQN's Q is V + A - mean_a A of its two heads, and its per-θ member form (one q
    layer per θ, what a loaded bank serves) gives the same Q; without the mean's centring the fold
    would differ, so the check can fail."""
    f = theta_features(tiny)
    drqn = SharedDRQN(f, 7, hidden=8, head_hidden=6, seed=3, theta_weights=theta_weights, dueling=True)
    with torch.no_grad():
        for p in drqn.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())) * 0.2)
        z = torch.randint(0, 7, (tiny.n_theta, 2, 5), generator=torch.Generator().manual_seed(0))
        q, _ = drqn(z)
        h, _ = drqn.lstm(z, f)
        x = torch.relu(drqn.fc(h, f))
        adv = drqn.q(x, f)
        assert torch.allclose(q, drqn.v(x, f) + adv - adv.mean(-1, keepdim=True), atol=1e-6)
        assert not torch.allclose(q, drqn.v(x, f) + adv, atol=1e-3)
        assert torch.allclose(drqn.as_members()(z)[0], q, atol=1e-5)


def test_dueling_shared_bank_records_and_loads_its_heads(tiny, tmp_path):
    """The quick preset with a dueling shared DRQN writes ``drqn_dueling`` into the bank's architecture
    and loads back into the same Q; a dueling record on a bank without one is refused."""
    overrides = networks("shared")
    overrides["drqn"] |= {"dueling": True, "iterations": 3, "extra_rounds": 0}
    overrides["predictor"] |= {"steps": 2, "episodes": 4}
    config = preset("quick", seed=1, blind={"steps": 2, "episodes": 4}, schedule={"eval_episodes": 2}, **overrides)
    out = train(tiny, tmp_path / "bank", config, progress=False)
    meta = json.loads((out / META_FILE).read_text())
    assert meta["architecture"]["drqn_dueling"] is True and meta["train_config"]["drqn"]["dueling"] is True
    bank = load_bank(out, tiny)
    assert bank.meta["architecture"]["drqn_dueling"] is True
    broken = bank_with_architecture_field(out, tmp_path / "broken", "drqn_dueling", "yes")
    with pytest.raises(BankError, match="bank.json: field 'architecture.drqn_dueling'"):
        load_bank(broken, tiny)


def test_shared_parameters_do_not_grow_with_theta(tiny, rescue):
    """A shared DRQN for 6 and for 32 configurations of the same widths differs only in the size of
    c_θ's maps (the cells' options), not by a factor of Θ."""
    sizes = [sum(p.numel() for p in SharedDRQN(theta_features(s), 30, 16, 16).parameters()) for s in (tiny, rescue)]
    per_feature = 4 * 16 + 16 + 4  # a row of W_c in the LSTM, fc and q
    assert sizes[1] - sizes[0] == (sum(rescue.radices) - sum(tiny.radices)) * per_feature


@pytest.fixture(scope="module")
def shared_bank(tmp_path_factory):
    """The quick preset with shared networks on the tiny maze with time to come back, from reward alone."""
    scenario = parse_scenario(TINY_EXIT, origin="tiny_exit.toml")
    out = tmp_path_factory.mktemp("shared_bank") / "bank"
    overrides = networks("shared")
    overrides["drqn"] |= demonstrations(0)
    train(scenario, out, preset("quick", seed=2, **overrides), progress=False)
    return scenario, out


def test_shared_quick_preset_reaches_the_exit_in_every_theta(shared_bank):
    """One shared DRQN trained by the quick preset from reward alone reaches the exit (every injury
    rescued, back at the start) with its greedy policy in most episodes of every θ; bank.json records
    the shared architecture."""
    scenario, out = shared_bank
    meta = json.loads((out / META_FILE).read_text())
    arch = meta["architecture"]
    assert arch["drqn_model"] == arch["predictor_model"] == "shared"
    assert arch["theta_features"] == sum(scenario.radices)
    assert meta["train_config"]["drqn"]["model"] == "shared" and meta["train_config"]["drqn"]["demo_episodes"] == 0
    terminated = np.array(meta["metrics"]["greedy_terminated_per_theta"])
    assert terminated.shape == (scenario.n_theta,) and (terminated > 0.5).all(), terminated


def test_shared_bank_replays_through_percept_infer(shared_bank, tmp_path):
    """A shared bank loads, and `percept infer --method learned --bank` replays planner recordings with it:
    normalised posteriors, the bank's sha256 in every row, and more weight on the true θ than the prior."""
    from percept.cli import main

    scenario, out = shared_bank
    bank = load_bank(out, scenario)
    assert bank.drqn.lstm.w_h.shape[0] == scenario.n_theta  # served as the per-θ ensemble it equals
    paths = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), 4, 11, tmp_path / "rec",
                   {"test": True})
    assert main(["infer", str(tmp_path / "rec"), "--method", "learned", "--bank", str(out),
                 "--out", str(tmp_path / "r.parquet")]) == 0
    df = pl.read_parquet(tmp_path / "r.parquet")
    assert df["recording"].n_unique() == len(paths)
    assert set(df["bank_sha256"]) == {bank.meta["weights_sha256"]}
    assert np.allclose(np.stack(df["posterior"].to_numpy()).sum(1), 1.0, atol=1e-6)
    last = df.sort("step").group_by("recording").last()
    assert last["p_true"].mean() > 1.0 / scenario.n_theta
    method = make_method("learned", scenario, bank=out)
    assert method.name == "learned" and read(paths[0]).scenario.sha256 == scenario.sha256


@pytest.mark.parametrize("field, value, message", [
    ("drqn_model", "mixture", "architecture.drqn_model"),
    ("predictor_model", 3, "architecture.predictor_model"),
    ("theta_features", 99, "architecture.theta_features"),
    ("drqn_theta_terms", ["triples"], "architecture.drqn_theta_terms"),
    ("drqn_theta_terms", ["own", "pairs"], "architecture.drqn_theta_terms"),
    ("drqn_theta_terms", [], "architecture.drqn_theta_terms"),
])
def test_bad_shared_architecture_is_an_error(shared_bank, tmp_path, field, value, message):
    """A shared bank whose architecture record names an unknown kind of network or another number of
    cell options fails to load with an error naming bank.json and the field."""
    scenario, out = shared_bank
    broken = bank_with_architecture_field(out, tmp_path, field, value)
    with pytest.raises(BankError, match=f"bank.json: field '{message}'"):
        load_bank(broken, scenario)


def test_unknown_networks_are_an_error():
    """A config naming an unknown kind of network is refused with the choices."""
    with pytest.raises(ValueError, match="members, shared"):
        preset("quick", drqn={"model": "pooled"})
    with pytest.raises(ValueError, match="members, shared"):
        networks("pooled")


@pytest.mark.parametrize("field, value", [("theta_weights", "q"), ("theta_terms", "pairs"), ("dueling", True)])
def test_a_shared_drqns_options_are_refused_for_members(field, value):
    """What only a shared DRQN has is refused with per-θ members, naming the field, not silently ignored."""
    assert preset("quick", drqn={"model": "shared", field: value}).drqn.model == "shared"
    with pytest.raises(ValueError, match=f"drqn.{field} is a shared DRQN's"):
        preset("quick", drqn={"model": "members", field: value})


def test_train_command_with_shared_networks(tmp_path):
    """`percept train --networks shared` writes a shared bank that `percept infer` can use."""
    from percept.cli import main

    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    out = tmp_path / "bank"
    assert main(["train", "--scenario", str(scenario_file), "--out", str(out), "--preset", "quick", "--seed", "1",
                 "--networks", "shared"]) == 0
    assert load_bank(out, parse_scenario(TINY)).meta["architecture"]["drqn_model"] == "shared"


def test_drqn_agent_on_a_shared_network_in_any_layout(tiny):
    """A drqn agent driving a shared DRQN (as in training) acts the same in training's θ-major layout
    and in any other order of θ (where the episodes run on the equivalent per-θ members)."""
    from inference.learned import DrqnAgent

    drqn = SharedDRQN(theta_features(tiny), tiny.world.n_free, 8, 8, seed=5).eval().requires_grad_(False)
    agent = DrqnAgent(tiny, model=drqn, mode="greedy")
    major = np.repeat(np.arange(tiny.n_theta), 2)
    order = np.random.default_rng(0).permutation(len(major))
    z = np.random.default_rng(1).integers(0, tiny.world.n_free, (4, len(major)))
    act_major, act_any = agent.begin(major), agent.begin(major[order])
    zeros, u = np.zeros(len(major), np.int64), np.full(len(major), 0.5)
    for zk in z:
        assert np.array_equal(act_major(zk, zeros, u)[order], act_any(zk[order], zeros, u))


def test_train_command_refuses_shared_networks_in_groups(tmp_path, capsys):
    """`percept train --networks shared --groups 2` is refused before training: one network cannot be
    split into groups of θ."""
    from percept.cli import main

    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    assert main(["train", "--scenario", str(scenario_file), "--out", str(tmp_path / "bank"), "--preset", "quick",
                 "--networks", "shared", "--groups", "2"]) == 2
    assert "--networks shared" in capsys.readouterr().err
    assert not (tmp_path / "bank" / META_FILE).exists()


def test_shared_drqn_with_per_theta_predictors(tiny, tiny_recordings, tmp_path):
    """`shared-drqn`: the bank records a shared DRQN beside per-θ predictors, loads, and its learned
    posteriors over planner recordings are normalised."""
    from inference import run_batch

    overrides = networks("shared-drqn")
    overrides["drqn"] |= {"iterations": 4, "extra_rounds": 0}
    overrides["predictor"] |= {"steps": 4}
    train(tiny, tmp_path / "bank", preset("quick", seed=3, blind={"steps": 2}, **overrides), progress=False)
    arch = json.loads((tmp_path / "bank" / META_FILE).read_text())["architecture"]
    assert (arch["drqn_model"], arch["predictor_model"]) == ("shared", "members")
    method = make_method("learned", tiny, bank=tmp_path / "bank")
    for tr in run_batch(method, [read(p).without_ground_truth() for p in tiny_recordings[:6]]):
        assert np.allclose(tr.posterior.sum(1), 1.0, atol=1e-6)


def test_theta_rows_cover_every_theta_once_per_epoch():
    """A shared network's θ per step: each epoch of ⌈Θ / theta_batch⌉ steps is a permutation of every θ
    (the last share may be short), the same for a seed and another for another; every θ when the batch
    holds them all."""
    from inference.training.config import theta_rows

    n, k = 11, 4
    for epoch in range(3):
        shares = [theta_rows(n, k, 5, (1,), epoch * 3 + at) for at in range(3)]
        assert [len(s) for s in shares] == [4, 4, 3]
        assert all((np.diff(s) > 0).all() for s in shares)
        assert sorted(np.concatenate(shares).tolist()) == list(range(n))
    assert np.array_equal(theta_rows(n, k, 5, (1,), 7), theta_rows(n, k, 5, (1,), 7))
    assert any(not np.array_equal(theta_rows(n, k, 5, (1,), s), theta_rows(n, k, 6, (1,), s)) for s in range(6))
    assert theta_rows(n, 0, 5, (1,), 0) is None and theta_rows(n, n, 5, (1,), 0) is None


def test_episode_store_fills_and_samples_rows_on_their_own(tiny):
    """Episodes added to some θ rows fill those rows alone; sampling those rows draws only their
    episodes (success replay among their terminated ones); a row with nothing stored is an error."""
    from inference.training.draws import MemberDraws
    from inference.training.episodes import COLLECT, EpisodeStore, run_episodes

    store = EpisodeStore(tiny.n_theta, 5, tiny.horizon, states=True)
    rows = np.array([1, 4])
    ep = run_episodes(tiny, make_agent("planner", tiny), 3, COLLECT, 0, members=rows)
    store.add(ep, rows)
    assert store.size.tolist() == [0, 3, 0, 0, 3, 0] and store.ptr.tolist() == [0, 3, 0, 0, 3, 0]
    store.add(run_episodes(tiny, make_agent("planner", tiny), 3, COLLECT + 3, 0, members=rows[:1]), rows[:1])  # wraps
    assert store.size.tolist() == [0, 5, 0, 0, 3, 0] and store.ptr.tolist() == [0, 1, 0, 0, 3, 0]
    z, actions, rewards, length, terminated = store.sample(16, MemberDraws(0, (1,), rows), n_success=4, rows=rows)
    assert z.shape[:2] == (2, 16)
    stored = {(r, tuple(store.z[r, i, : tiny.horizon + 1].tolist())) for r in rows for i in range(store.size[r])}
    for j, r in enumerate(rows):
        assert all((r, tuple(z[j, b, : tiny.horizon + 1].tolist())) in stored for b in range(16))
        if store.terminated[r, : store.size[r]].any():  # success replay: the first 4 drawn among those that ended
            assert terminated[j, :4].all()
    with pytest.raises(ValueError, match="no stored episode"):
        store.sample(2, MemberDraws(0, (1,), np.array([0, 1])), rows=np.array([0, 1]))


def test_shared_networks_train_on_a_subset_of_theta_per_step(tmp_path):
    """With ``theta_batch`` below Θ, each DRQN iteration and predictor step trains that many θ (the
    curves hold NaN for the others), every θ once per epoch; the bank is complete and replays."""
    from inference import run_batch

    scenario = parse_scenario(TINY_EXIT, origin="tiny_exit.toml")
    overrides = networks("shared")
    overrides["drqn"] |= demonstrations(0) | {"theta_batch": 2, "iterations": 9, "extra_rounds": 0}
    overrides["predictor"] |= {"theta_batch": 4, "steps": 4, "episodes": 12, "min_episodes": 5}
    train(scenario, tmp_path / "bank", preset("quick", seed=1, blind={"steps": 2}, **overrides), progress=False)
    curves = pl.read_parquet(tmp_path / "bank" / "curves.parquet")
    drqn = curves.filter(pl.col("phase") == "drqn").sort("step", "theta")
    trained = drqn["episode_return"].is_not_null().to_numpy().reshape(9, scenario.n_theta)
    assert (trained.sum(1) == 2).all()
    assert (trained.reshape(3, 3, scenario.n_theta).sum(1) == 1).all()  # an epoch: 3 iterations of 2 of 6 θ
    pred = curves.filter(pl.col("phase") == "predictor").sort("step", "theta")
    trained = pred["predictor_ce"].is_not_null().to_numpy().reshape(4, scenario.n_theta)  # untrained θ: null
    assert trained.sum(1).tolist() == [3, 3, 3, 3]  # 6 θ in shares of at most 4: two even shares per epoch
    meta = json.loads((tmp_path / "bank" / META_FILE).read_text())
    assert meta["train_config"]["drqn"]["theta_batch"] == 2
    assert len(meta["metrics"]["greedy_return_ratio"]) == scenario.n_theta
    assert np.isfinite(meta["metrics"]["predictor_ce"])
    method = make_method("learned", scenario, bank=tmp_path / "bank")
    recs = record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), 1, 3, tmp_path / "rec",
                  {"test": True})
    for tr in run_batch(method, [read(p).without_ground_truth() for p in recs]):
        assert np.allclose(tr.posterior.sum(1), 1.0, atol=1e-6)


def test_default_networks_learn_from_reward_alone(tmp_path):
    """The presets' default (``auto``: a shared DRQN, per-θ predictors for a few θ, no planner
    demonstrations) on the tiny maze with time to come back: the greedy policy of the quick preset
    reaches the exit in most episodes of every θ (seeds 0-4 measured: the smallest per-θ share 0.62-1.0),
    and bank.json records the networks used and that no demonstrations were."""
    scenario = parse_scenario(TINY_EXIT, origin="tiny_exit.toml")
    train(scenario, tmp_path / "bank", preset("quick", seed=1), progress=False)
    meta = json.loads((tmp_path / "bank" / META_FILE).read_text())
    assert (meta["architecture"]["drqn_model"], meta["architecture"]["predictor_model"]) == ("shared", "members")
    drqn = meta["train_config"]["drqn"]
    assert drqn["demo_episodes"] == drqn["pretrain_episodes"] == 0 and meta["train_config"]["predictor"]["model"] == "members"
    terminated = np.array(meta["metrics"]["greedy_terminated_per_theta"])
    assert terminated.shape == (scenario.n_theta,) and (terminated > 0.5).all(), terminated



def test_derived_drqn_budget_gives_each_theta_its_rounds_when_a_shared_drqn_samples_theta():
    """A shared DRQN collects for ``theta_batch`` configurations per iteration, so with more θ than that
    the derived iterations grow by ⌈Θ / theta_batch⌉ (each θ gets the rounds the scenario's size calls for);
    per-θ members, or a batch covering every θ, keep the plain derivation."""
    from inference.training.config import resolve

    grid = "#######\n#S1234#\n#.....#\n#5...H#\n#######"
    cells = "".join(f'[cells.{c}]\noptions = ["empty", "wall"]\n' for c in "12345")
    scenario = parse_scenario(f'name = "five"\ngrid = """\n{grid}\n"""\n{cells}[episode]\nhorizon = 30\n')
    assert scenario.n_theta == 32
    world = scenario.world
    plain = round(0.08 * world.n_masks * world.n_free * 30)
    base = {"iterations_per_state_step": 0.08, "min_iterations": 1, "max_iterations": 10**6}

    def derived(**drqn):
        return resolve(scenario, preset("full", seed=0, drqn=base | drqn)).drqn.iterations

    assert derived(model="members", theta_batch=8) == plain
    assert derived(model="shared", theta_batch=32) == plain
    assert derived(model="shared", theta_batch=0) == plain
    assert derived(model="shared", theta_batch=8) == round(0.08 * world.n_masks * world.n_free * 30 * 4)
    assert derived(model="shared", theta_batch=8, max_iterations=plain) == plain  # the bound still holds
    # 12 of 32 per iteration: one θ is visited every ⌈32 / 12⌉ = 3 iterations (theta_rows' epoch), not 2.67
    assert derived(model="shared", theta_batch=12) == round(0.08 * world.n_masks * world.n_free * 30 * 3)


def test_the_budget_line_says_where_the_iterations_come_from():
    """``percept train`` prints, before a run, the iterations and their derivation: the product of the
    scenario's sizes, whether a bound took over, the extra rounds, the networks; iterations set by hand say so."""
    from inference.training.config import describe_budget

    grid = "#######\n#S1234#\n#.....#\n#5...H#\n#######"
    cells = "".join(f'[cells.{c}]\noptions = ["empty", "wall"]\n' for c in "12345")
    scenario = parse_scenario(f'name = "five"\ngrid = """\n{grid}\n"""\n{cells}[episode]\nhorizon = 30\n')
    world = scenario.world
    plain = round(0.08 * world.n_masks * world.n_free * 30)
    line = describe_budget(scenario, preset("full", seed=0, drqn={"min_iterations": 1, "theta_batch": 8}))
    product = f"0.08 · {world.n_masks} rescued sets · {world.n_free} cells · horizon 30 · 4 (⌈Θ / 8⌉) = {4 * plain}"
    assert line.startswith(f"five (32 configurations): shared DRQN, {4 * plain} iterations ({product})"), line
    assert f"then up to 2 more rounds of {round(0.25 * 4 * plain)}" in line and line.endswith(
        "per-θ predictors, 1955 steps")  # 31027200 / (32 θ · 31 · 16) = 1954.8
    cap = plain // 2
    capped = describe_budget(scenario, preset("full", seed=0, drqn={"min_iterations": 1, "max_iterations": cap}))
    assert (f"{cap} iterations (0.08 · {world.n_masks} rescued sets · {world.n_free} cells · horizon 30 = {plain}, at the "
            f"cap of {cap})") in capped
    floor = describe_budget(scenario, preset("full", seed=0, drqn={"min_iterations": 2 * plain, "extra_rounds": 0}))
    assert f"= {plain}, raised to the floor of {2 * plain})" in floor and "more round" not in floor
    assert "77 iterations (as set)" in describe_budget(scenario, preset("full", seed=0, drqn={"iterations": 77}))


def test_epsilon_boltzmann_collection_explores_then_draws_from_pi(tiny):
    """The ``epsilon-boltzmann`` collecting policy takes the uniform action ⌊4u/ε⌋ where u < ε, as
    ε-greedy does, and elsewhere draws from softmax(η Q) with u rescaled: at ε = 0 it is the
    ``boltzmann`` agent's draw, and its action shares follow (1 - ε) π + ε/4."""
    from inference.learned import DrqnAgent
    from recorder.agents import boltzmann

    drqn = SharedDRQN(theta_features(tiny), tiny.world.n_free, 8, 8, seed=3).eval().requires_grad_(False)
    thetas = np.repeat(np.arange(tiny.n_theta), 4000)
    z = np.random.default_rng(2).integers(0, tiny.world.n_free, len(thetas))
    zeros = np.zeros(len(thetas), np.int64)
    u = np.random.default_rng(3).random(len(thetas))
    eta = 3.0

    def act(mode, epsilon=0.0):
        return DrqnAgent(tiny, eta, model=drqn, mode=mode, epsilon=epsilon).begin(thetas)(z, zeros, u)

    assert np.array_equal(act("epsilon-boltzmann", 0.0), act("boltzmann"))
    eps = 0.4
    mixed, greedy = act("epsilon-boltzmann", eps), act("epsilon", eps)
    assert np.array_equal(mixed[u < eps], greedy[u < eps])  # the same exploring draws
    with torch.no_grad():
        q, _ = drqn(torch.from_numpy(z).reshape(tiny.n_theta, -1, 1))
    pi = boltzmann(q[:, :, 0].reshape(len(thetas), 4).double().numpy(), eta)
    expected = ((1 - eps) * pi + eps / 4).mean(0)
    share = np.bincount(mixed, minlength=4) / len(mixed)
    assert np.abs(share - expected).max() < 0.02, (share, expected)
    assert np.abs(share - np.bincount(greedy, minlength=4) / len(greedy)).max() > 0.02  # not ε-greedy's shares
    with pytest.raises(ValueError, match="η"):
        DrqnAgent(tiny, model=drqn, mode="epsilon-boltzmann", epsilon=0.1)


@pytest.mark.parametrize("theta_weights, dueling, skip, readout", [
    ("", False, False, False), ("lstm_input+lstm_recurrent+fc+q", True, True, True), ("lstm_input+fc", False, True, False)])
def test_drqn_stepper_is_forward_bit_for_bit(theta_weights, dueling, skip, readout):
    """A shared DRQN's ``stepper`` (what θ adds to its layers formed once, an agent's episodes) gives the
    forward pass's Q and state bit for bit, one observation a call, for the θ served when it was made;
    and the steps follow the whole sequence's forward pass."""
    from test_shared_theta_weights import randomised

    scenario = parse_scenario(TINY)
    f = theta_features(scenario)
    drqn = SharedDRQN(f, scenario.world.n_free, 8, 6, seed=1, theta_weights=theta_weights, dueling=dueling,
                      observation_skip=skip, observation_readout=readout)
    randomised(drqn, 2)
    rows = np.array([5, 0, 3])
    z = torch.randint(0, scenario.world.n_free, (len(rows), 2, 6), generator=torch.Generator().manual_seed(3))
    with torch.inference_mode(), drqn.serving(rows):
        step, whole = drqn.stepper(), drqn(z)[0]
        a = b = None
        for k in range(z.shape[-1]):
            qa, a = step(z[..., k: k + 1], a)
            qb, b = drqn(z[..., k: k + 1], b)
            assert torch.equal(qa, qb) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
            assert torch.allclose(qa[:, :, 0], whole[:, :, k], atol=1e-5)
        with pytest.raises(ValueError, match="serves its 3 configurations"):
            step(z[:2, :, :1])


def test_predictor_steps_come_from_the_budget(rescue):
    """``predictor.steps`` 0: per-θ predictors get ``budget / (Θ · (horizon + 1) · batch)`` steps (rescue:
    600, what it always had), within [min_steps, max_steps]; shared ones ``max_steps``; the blind predictor twice
    the predictor's; set steps are kept; bad values are refused."""
    import dataclasses

    from inference.training.config import resolve

    full = preset("full", seed=0, **networks("members"))
    r = resolve(rescue, full)
    assert (r.predictor.steps, r.predictor.batch, r.blind.steps) == (600, 16, 1200)
    half = dataclasses.replace(rescue, horizon=40)  # 31027200 / (32 · 41 · 16) = 1478
    assert resolve(half, full).predictor.steps == 1478
    assert resolve(half, full.replace(predictor={"max_steps": 1000})).predictor.steps == 1000
    assert resolve(rescue, full.replace(predictor={"budget": 1})).predictor.steps == 600  # the floor
    assert resolve(rescue, full.replace(predictor={"steps": 77})).predictor.steps == 77
    assert resolve(rescue, full.replace(predictor={"steps": 77}, blind={"steps": 5})).blind.steps == 5
    shared = resolve(rescue, preset("full", seed=0, **networks("shared")))
    assert (shared.predictor.steps, shared.blind.steps) == (2400, 4800)
    with pytest.raises(ValueError, match="predictor.steps must be non-negative"):
        full.replace(predictor={"steps": -1})
    with pytest.raises(ValueError, match="predictor.max_steps"):
        full.replace(predictor={"min_steps": 800, "max_steps": 400})
