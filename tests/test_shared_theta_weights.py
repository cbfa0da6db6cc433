"""Shared networks whose weights θ enters (W_θ = W + Σ_f c_θf W_f, ``theta_weights``): a per-θ
reference, the member form a bank is served in, the architecture record and a bank's round trip."""

import json

import numpy as np
import pytest
import torch

from inference.bank import META_FILE, BankError, load_bank
from inference.models import NO_ACTION
from inference.shared import SharedDRQN, SharedPredictor, shared_architecture, theta_features, theta_layers
from inference.training import networks, preset, train
from recorder import parse_scenario

from conftest import TINY, assert_matches_reference, bank_with_architecture_field
from test_shared import reference_lstm


def theta_reference_lstm(lstm, features, theta, z):
    """LSTM θ as a plain nn.LSTM over (one-hot cell, c_θ) with its weights W_x,θ and W_h,θ (the additive
    LSTM's reference where θ enters no weight)."""
    from inference.shared import ThetaLSTM

    if not isinstance(lstm, ThetaLSTM):
        return reference_lstm(lstm, features, theta, z)
    n_in, four_h = lstm.w_x.shape
    ref = torch.nn.LSTM(n_in + features.shape[1], four_h // 4, batch_first=True)
    with torch.no_grad():
        ref.weight_ih_l0.copy_(torch.cat([lstm.theta_inputs(features)[theta], lstm.w_c]).T)
        ref.weight_hh_l0.copy_(lstm.theta_recurrent(features)[theta].T)
        ref.bias_ih_l0.copy_(lstm.bias[0])
        ref.bias_hh_l0.zero_()
    x = torch.cat([torch.nn.functional.one_hot(z, n_in).float(), features[theta].expand(*z.shape, -1)], dim=-1)
    return ref(x)[0]

HEADS = {"drqn": "fc+q", "predictor": "fc+categorical+mean+end_fc+end"}
ALL = {k: "lstm_input+lstm_recurrent+" + v for k, v in HEADS.items()}


def theta_linear(layer, features, theta, x):
    """Layer θ as a plain affine map: x (W + Σ_f c_θf W_f) + b + c_θ U."""
    w = layer.weight if layer.w_f is None else layer.weight + torch.einsum("c,cio->io", features[theta], layer.w_f)
    return x @ w + layer.bias[0] + features[theta] @ layer.w_c


def randomised(module, seed):
    """``module`` with its (zero-initialised) θ weight maps W_f drawn at random, so a test sees them act."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith(("w_f", "w_xf", "w_hf")):
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    return module


@pytest.mark.parametrize("drqn_layers, predictor_layers", [
    (ALL["drqn"], ALL["predictor"]),
    (HEADS["drqn"], HEADS["predictor"]),
    ("q", "categorical+end"),
    ("lstm_recurrent", "lstm_input+fc"),
    ("", "fc"),
])
def test_theta_weights_match_a_per_theta_reference_and_their_member_form(tiny, drqn_layers, predictor_layers):
    """With θ-conditioned weights, the shared DRQN and predictor equal in every θ a plain LSTM and
    affine layers whose weights are W + Σ_f c_θf W_f; their per-θ ensemble form (what a loaded bank
    serves) gives the same outputs, for every θ and for a served subset of θ."""
    f = theta_features(tiny)
    n, b, t, n_cells = tiny.n_theta, 2, 5, 7
    drqn = randomised(SharedDRQN(f, n_cells, 8, 6, seed=3, theta_weights=drqn_layers), 0)
    pred = randomised(SharedPredictor(f, n_cells, 8, 6, seed=3, theta_weights=predictor_layers), 1)
    assert pred.theta_weights == theta_layers("predictor", predictor_layers)
    assert sum(name.endswith(("w_f", "w_xf", "w_hf")) for name, _ in pred.named_parameters()) == len(pred.theta_weights)
    z = torch.randint(0, n_cells, (n, b, t), generator=torch.Generator().manual_seed(0))
    actions = torch.randint(0, 4, (n, b, t), generator=torch.Generator().manual_seed(1))
    q = assert_matches_reference(drqn, pred, z, actions, lambda lstm, m, x: theta_reference_lstm(lstm, f, m, x),
                                 lambda layer, m, x: theta_linear(layer, f, m, x), lambda m: pred.action_embedding,
                                 NO_ACTION)
    with torch.no_grad():
        h, _ = pred(z)
        drqn_m, pred_m = drqn.as_members(), pred.as_members()
        assert torch.allclose(drqn_m(z)[0], q, atol=1e-5)
        h_m, _ = pred_m(z)
        assert torch.allclose(h_m, h, atol=1e-5)
        for a, b_ in zip(pred_m.heads(h_m, actions) + pred_m.heads(h_m), pred.heads(h, actions) + pred.heads(h),
                         strict=True):
            assert torch.allclose(a, b_, atol=1e-5)
        assert torch.allclose(pred_m.end_logit(h_m), pred.end_logit(h), atol=1e-5)
        rows = np.array([4, 1])
        with drqn.serving(rows), pred.serving(rows):
            assert torch.allclose(drqn(z[rows])[0], q[rows], atol=1e-5)
            assert torch.allclose(pred.heads(h[rows])[0], pred_m.heads(h_m)[0][rows], atol=1e-5)


def test_theta_weights_start_as_the_additive_network(tiny):
    """W_f start at zero, and the other parameters draw as before: a network with θ weights starts as the
    additive one of the same seed, and has C·in·out more parameters per θ-conditioned layer."""
    f = theta_features(tiny)
    plain, tw = SharedPredictor(f, 7, 8, 6, seed=2), SharedPredictor(f, 7, 8, 6, seed=2, theta_weights="categorical")
    z = torch.randint(0, 7, (tiny.n_theta, 2, 4), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        h, _ = plain(z)
        assert torch.equal(tw(z)[0], h)
        assert torch.allclose(tw.heads(h)[0], plain.heads(h)[0], atol=1e-6)
    extra = sum(p.numel() for p in tw.parameters()) - sum(p.numel() for p in plain.parameters())
    assert extra == f.shape[1] * 6 * 7


def test_theta_weights_names_and_record(tiny):
    """Layers are named +-joined or as a list and come out in the network's order; an unknown name is an
    error; the architecture record lists them only for a shared network that has some."""
    assert theta_layers("predictor", "end+categorical") == ("categorical", "end")
    assert theta_layers("drqn", ["q"]) == ("q",) and theta_layers("drqn", "") == ()
    with pytest.raises(ValueError, match="fc, q"):
        theta_layers("drqn", "categorical")
    with pytest.raises(ValueError, match="categorical"):
        preset("quick", predictor={"theta_weights": "lstm"})
    rec = shared_architecture(tiny, "shared", "shared", "", "end+categorical")
    assert rec["predictor_theta_weights"] == ["categorical", "end"] and "drqn_theta_weights" not in rec
    assert "predictor_theta_weights" not in shared_architecture(tiny, "shared", "members", "q", "end")
    assert shared_architecture(tiny, "shared", "members", "q", "end")["drqn_theta_weights"] == ["q"]
    assert shared_architecture(tiny, "members", "members", "q", "end") == {}


@pytest.fixture(scope="module")
def theta_bank(tmp_path_factory):
    """A short training run with both networks shared and θ in the weights of every head layer."""
    scenario = parse_scenario(TINY, origin="tiny.toml")
    out = tmp_path_factory.mktemp("theta_bank") / "bank"
    overrides = networks("shared")
    overrides["drqn"] |= {"iterations": 4, "extra_rounds": 0, "theta_weights": ALL["drqn"]}
    overrides["predictor"] |= {"steps": 6, "theta_weights": ALL["predictor"]}
    train(scenario, out, preset("quick", seed=4, blind={"steps": 3}, **overrides), progress=False)
    return scenario, out


def test_theta_weights_bank_round_trips(theta_bank):
    """The bank records the θ-conditioned layers, loads into per-θ members equal to the trained shared
    networks rebuilt from its weights, and trained W_f are not zero."""
    from safetensors.torch import load_file

    from inference.shared import build_bank_models

    scenario, out = theta_bank
    meta = json.loads((out / META_FILE).read_text())
    arch = meta["architecture"]
    assert arch["drqn_theta_weights"] == ["lstm_input", "lstm_recurrent", "fc", "q"]
    assert arch["predictor_theta_weights"] == ["lstm_input", "lstm_recurrent", "fc", "categorical", "mean", "end_fc",
                                               "end"]
    assert meta["train_config"]["predictor"]["theta_weights"] == ALL["predictor"]
    tensors = load_file(out / "weights.safetensors")
    for key in ("w_f", "w_xf", "w_hf"):
        assert any(k.endswith(key) and v.abs().sum() > 0 for k, v in tensors.items()), key
    bank = load_bank(out, scenario)
    drqn, pred, blind = build_bank_models(arch, scenario)
    for prefix, module in (("drqn.", drqn), ("predictor.", pred), ("blind.", blind)):
        module.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)})
        module.eval()
    z = torch.randint(0, scenario.world.n_free, (scenario.n_theta, 3, 6), generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.allclose(bank.drqn(z)[0], drqn(z)[0], atol=1e-5)
        for served, shared in ((bank.predictor, pred), (bank.blind, blind)):
            h, _ = shared(z)
            assert torch.allclose(served(z)[0], h, atol=1e-5)
            assert torch.allclose(served.heads(h)[0], shared.heads(h)[0], atol=1e-5)
            assert torch.allclose(served.end_logit(h), shared.end_logit(h), atol=1e-5)


@pytest.mark.parametrize("field, value", [
    ("predictor_theta_weights", ["lstm"]),
    ("predictor_theta_weights", "categorical"),
    ("drqn_theta_weights", ["q", "fc"]),
    ("drqn_theta_weights", ["fc", "fc", "q"]),
    ("predictor_theta_weights", []),
])
def test_bad_theta_weights_record_is_an_error(theta_bank, tmp_path, field, value):
    """A record naming an unknown layer, not a list, out of order or empty fails to load, naming the field."""
    scenario, out = theta_bank
    broken = bank_with_architecture_field(out, tmp_path, field, value)
    with pytest.raises(BankError, match=f"bank.json: field 'architecture.{field}'"):
        load_bank(broken, scenario)
