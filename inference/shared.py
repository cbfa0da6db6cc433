"""Models shared across configurations: one network for every θ, conditioned on θ's cell options.

A per-θ ensemble (:mod:`inference.models`) has Θ copies of every parameter; here every parameter is
shared and θ enters as a feature vector c_θ, the one-hot of each uncertain cell's option
(:func:`theta_features`, [Θ, C], C = Σ options). c_θ is added, through a learned map, to the LSTM's
gate inputs at every step and to every head layer's bias:

    gates_k = W_x[z_k] + W_h h_k-1 + b + c_θ W_c        (the recurrence sees θ at every step)
    layer(x) = x W + b + c_θ U

so the number of parameters does not grow with Θ, and what is learned in one θ (how to walk the
maze, what an observation means) serves every θ.

θ may also enter a layer's weights (``theta_weights``, :data:`THETA_LAYERS`): W_θ = W + Σ_f c_θf W_f,
one matrix per cell option f (zero at the start). Such a layer forms the products of its input (where
the robot is, what it did) with θ's cells, which a bias alone cannot: measured on ``hundred`` (128 θ),
θ in every head layer of the predictors took the prediction model alone from 0.5 to 0.9 of the exact
observation model's mean P(true θ).

The interfaces are the ensembles' (``forward(z [Θ, B, T], state) -> (out [Θ, B, T, ...], state)``,
the predictor's ``heads`` / ``end_logit`` / ``initial_summary``), so training runs unchanged. Since θ
enters each member's parameters as a function of c_θ alone, :meth:`SharedDRQN.as_members` /
:meth:`SharedPredictor.as_members` give the per-θ ensemble that computes exactly the same function
(c_θ W_c folded into member θ's biases, W_θ into its weights): a loaded shared bank is served by the
same batched filter as a per-θ one.

A bank records which kind each network is in its ``architecture`` (``drqn_model``,
``predictor_model``: ``members`` or ``shared``; absent: ``members``, the banks written before) and
``theta_features`` (C), with θ-conditioned weights ``drqn_theta_weights`` / ``predictor_theta_weights``
(the layers; absent: none), a shared DRQN's extra terms of c_θ ``drqn_theta_terms`` (:func:`drqn_features`;
absent: none), and with dueling heads ``drqn_dueling`` (true; absent: one q head);
:func:`check_architecture` checks them on load. The observation skips (:class:`ObservationSkip`, rows
S_θ[z] added to a head's hidden layer) are recorded as ``drqn_observation_skip`` /
``predictor_observation_skip`` for shared and per-θ networks alike (checked by
:func:`inference.bank.load_bank`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from recorder import Scenario

from .models import (DRQN, N_ACTIONS, LSTMState, Predictor, gate_inputs, lstm_recurrence, lstm_states, per_theta_lookup,
                     sorted_rows, with_observation_rows, with_readout)

MODELS = ("members", "shared")
"""kinds of network: one per θ (an ensemble), or one shared by every θ, conditioned on θ's cells"""

THETA_LAYERS = {"drqn": ("lstm_input", "lstm_recurrent", "fc", "q"),
                "predictor": ("lstm_input", "lstm_recurrent", "fc", "categorical", "mean", "end_fc", "end")}
"""the layers of each shared network whose weights θ may enter (``theta_weights``): lstm_input /
lstm_recurrent the LSTM's input / recurrent weights (:class:`ThetaLSTM`), the others head layers
(:class:`SharedLinear`); a layer not named takes θ in its bias only"""


def theta_layers(network: str, spec: str | list | tuple) -> tuple[str, ...]:
    """The layers of a shared ``network`` (drqn or predictor) named by ``spec`` (a +-joined string such as
    ``categorical+end``, or a list; "" or [] none) whose weights are θ-conditioned, in the network's order;
    a ValueError for a name it does not have."""
    return _named_subset(spec, THETA_LAYERS[network], f"{network} theta_weights")


def _named_subset(spec: str | list | tuple, known: tuple[str, ...], what: str) -> tuple[str, ...]:
    """The names in ``spec`` (+-joined or a list; "" none) in ``known``'s order; a ValueError naming ``what``
    for a name not in ``known``."""
    names = [x for x in spec.split("+") if x] if isinstance(spec, str) else list(spec)
    for name in names:
        if not isinstance(name, str) or name not in known:
            raise ValueError(f"{what}: {name!r} is not one of {', '.join(known)}")
    return tuple(x for x in known if x in names)


def _is_named_list(value, known: tuple[str, ...]) -> bool:
    """Whether a bank's record ``value`` is a non-empty list of distinct names among ``known``, in its order (what
    :func:`_named_subset` returns for it)."""
    try:
        return isinstance(value, list) and bool(value) and list(_named_subset(value, known, "")) == value
    except ValueError:
        return False


def theta_features(scenario: Scenario) -> torch.Tensor:
    """c_θ of every configuration [Θ, C]: for each uncertain cell (ascending label), the one-hot of its
    option in θ (C = Σ options over the cells)."""
    digits = torch.from_numpy(scenario.digits_table)  # [Θ, cells]
    return torch.cat([F.one_hot(digits[:, j], radix).float() for j, radix in enumerate(scenario.radices)], dim=1)


THETA_TERMS = ("pairs", "own")
"""terms a shared DRQN may add to c_θ (``theta_terms``): ``pairs`` the products of two cells' options (for each
pair of cells, an indicator per pair of non-first options: what the layout makes of two cells together, which a
sum over single cells cannot weigh), ``own`` the one-hot of θ itself (a term, and so a bias and a skip table, per
configuration: parameters then grow with Θ, the cost of a step hardly)"""


def theta_terms(spec: str | list | tuple) -> tuple[str, ...]:
    """The extra terms named by ``spec`` (+-joined or a list; "" none), in :data:`THETA_TERMS`' order; a
    ValueError for a name it does not have."""
    return _named_subset(spec, THETA_TERMS, "drqn theta_terms")


def drqn_features(scenario: Scenario, terms: str | list | tuple = ()) -> torch.Tensor:
    """The shared DRQN's c_θ [Θ, C'] : :func:`theta_features` followed by the columns of each of ``terms``
    (:data:`THETA_TERMS`)."""
    base = theta_features(scenario)
    columns = [base]
    for term in theta_terms(terms):
        if term == "pairs":
            digits = torch.from_numpy(scenario.digits_table)  # [Θ, cells]
            single = [F.one_hot(digits[:, j], radix)[:, 1:].float() for j, radix in enumerate(scenario.radices)]
            columns += [(a[:, :, None] * b[:, None, :]).flatten(1) for j, a in enumerate(single) for b in single[j + 1:]]
        else:  # own
            columns.append(torch.eye(scenario.n_theta))
    return torch.cat(columns, dim=1)


def _uniform(generator: torch.Generator, shape: tuple[int, ...], bound: float) -> nn.Parameter:
    return nn.Parameter((torch.rand(shape, generator=generator) * 2 - 1) * bound)


def _theta_weights(base: torch.Tensor, maps: torch.Tensor | None, features: torch.Tensor) -> torch.Tensor:
    """W_θ = W + Σ_f c_θf W_f of every θ [Θ, *W's shape], one matmul (``base`` W, ``maps`` the W_f
    [C, *W's shape]); ``base`` for every θ (a view) where ``maps`` is None."""
    n = features.shape[0]
    if maps is None:
        return base.expand(n, *base.shape)
    return torch.addmm(base.reshape(1, -1), features, maps.reshape(maps.shape[0], -1)).reshape(n, *base.shape)


class SharedLSTM(nn.Module):
    """One single-layer LSTM over a discrete input 0..n_inputs-1 for every θ, θ's features c_θ added to
    the gate inputs at every step. Gate order (i, f, g, o) as in :class:`torch.nn.LSTM`."""

    def __init__(self, n_features: int, n_inputs: int, hidden: int, generator: torch.Generator):
        super().__init__()
        bound = 1.0 / math.sqrt(hidden)
        self.hidden = hidden
        self.w_x = _uniform(generator, (n_inputs, 4 * hidden), bound)  # W_ih^T rows
        self.w_c = _uniform(generator, (n_features, 4 * hidden), bound)
        self.w_h = _uniform(generator, (hidden, 4 * hidden), bound)  # W_hh^T
        bias = _uniform(generator, (1, 4 * hidden), bound)
        with torch.no_grad():
            bias[:, hidden: 2 * hidden] += 1.0  # forget gate starts open
        self.bias = bias

    def theta_bias(self, features: torch.Tensor) -> torch.Tensor:
        """b + c_θ W_c of every θ, [Θ, 4H]."""
        return torch.addmm(self.bias, features, self.w_c)

    def inputs(self, features: torch.Tensor) -> torch.Tensor:
        """W_ih rows: one table [F, 4H] for every θ (:class:`ThetaLSTM`: per θ, [Θ, F, 4H])."""
        return self.w_x

    def recurrent(self, features: torch.Tensor) -> torch.Tensor | None:
        """Recurrent weights per θ [Θ, H, 4H], or None: ``w_h`` for every θ (:class:`ThetaLSTM`: per θ)."""
        return None

    def forward(self, z: torch.Tensor, features: torch.Tensor, state: LSTMState | None = None,
                steps: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """z [Θ, B, T] long, ``features`` [Θ, C]; returns (hidden outputs [Θ, B, T, H], final state).
        ``steps`` [Θ, B]: only each sequence's first steps matter (a masked loss on whole episodes);
        the one recurrence for every θ then computes just those (:func:`sorted_rows`; the same outputs
        there to rounding), the outputs after them are zero, and no final state is returned (None).
        Per-θ recurrent weights compute every step (the outputs past ``steps`` are then the padding's)."""
        return self.run(z, self.weights(features), state, steps)

    def weights(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """(W_ih rows, recurrent weights per θ or None, b + c_θ W_c) of the θ ``features``: what :meth:`run` takes."""
        return self.inputs(features), self.recurrent(features), self.theta_bias(features)

    def run(self, z: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor],
            state: LSTMState | None = None, steps: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """:meth:`forward` with the θ rows' ``weights`` (:meth:`weights`) formed already."""
        n, b, t = z.shape
        hd = self.hidden
        h, c = (self.w_h.new_zeros(n, b, hd), self.w_h.new_zeros(n, b, hd)) if state is None else state
        w_x, w_h, bias = weights
        if w_h is not None:  # per-θ recurrent weights: the recurrence of a per-θ ensemble
            out, state = lstm_recurrence(gate_inputs(z.transpose(1, 2), 0, w_x, bias), w_h, h, c)
            return out, (None if steps is not None else state)
        h, c = h.reshape(1, n * b, hd), c.reshape(1, n * b, hd)
        if steps is not None:  # rows (θ, episode) by decreasing length: step k runs the rows that reach it
            order, active = sorted_rows(steps.reshape(-1), t)
            f = w_x.shape[-2]
            rows = (torch.arange(n) * f).repeat_interleave(b)[order]  # each sorted row's θ block in the table
            table = (w_x + bias[:, None]).reshape(n * f, 4 * hd)  # gate_inputs' table: the same sums
            gx = F.embedding(z.reshape(n * b, t)[order].T + rows, table)[None]  # [1, T, Θ·B sorted, 4H]
            out, _ = lstm_recurrence(gx, self.w_h[None], h[:, order], c[:, order], active)
            return out[:, torch.argsort(order)].reshape(n, b, t, hd), None
        gx = gate_inputs(z.permute(2, 0, 1), 1, w_x, bias).reshape(1, t, n * b, 4 * hd)  # [1, T, Θ·B, 4H]
        out, (h, c) = lstm_recurrence(gx, self.w_h[None], h, c)  # one matmul per step for every θ
        return out.reshape(n, b, t, hd), (h.reshape(n, b, hd), c.reshape(n, b, hd))

    def states(self, z: torch.Tensor, weights: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor],
               steps: torch.Tensor | None = None) -> LSTMState:
        """Every step's state (h, c) [Θ, B, T, H] after z [Θ, B, T] from the zero state (gradients through h
        alone, see :func:`~inference.models.lstm_states`; ``weights`` as :meth:`run` takes them; ``steps`` as
        :meth:`forward`'s: the states after a sequence's steps are then zero, or the padding's with per-θ
        recurrent weights)."""
        n, b, t = z.shape
        hd = self.hidden
        w_x, w_h, bias = weights
        if w_h is not None:
            zero = self.w_h.new_zeros(n, b, hd)
            return lstm_states(gate_inputs(z.transpose(1, 2), 0, w_x, bias), w_h, zero, zero)
        zero = self.w_h.new_zeros(1, n * b, hd)
        if steps is None:
            gx = gate_inputs(z.permute(2, 0, 1), 1, w_x, bias).reshape(1, t, n * b, 4 * hd)
            hs, cs = lstm_states(gx, self.w_h[None], zero, zero)
            return hs.reshape(n, b, t, hd), cs.reshape(n, b, t, hd)
        order, active = sorted_rows(steps.reshape(-1), t)  # as run: only the steps that matter
        f = w_x.shape[-2]
        rows = (torch.arange(n) * f).repeat_interleave(b)[order]
        table = (w_x + bias[:, None]).reshape(n * f, 4 * hd)
        gx = F.embedding(z.reshape(n * b, t)[order].T + rows, table)[None]
        back = torch.argsort(order)
        return tuple(x[:, back].reshape(n, b, t, hd) for x in lstm_states(gx, self.w_h[None], zero, zero, active))

    def member_state(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state dict of the equivalent :class:`~inference.models.EnsembleLSTM` of Θ members."""
        n = features.shape[0]
        return {"w_x": self.w_x.detach().expand(n, -1, -1).clone(), "w_h": self.w_h.detach().expand(n, -1, -1).clone(),
                "bias": self.theta_bias(features).detach()[:, None].clone()}


class ThetaLSTM(SharedLSTM):
    """A :class:`SharedLSTM` whose input weights (``input_weights``) and/or recurrent weights
    (``recurrent_weights``) θ enters as well: W_x,θ = W_x + Σ_f c_θf W_x,f, W_h,θ = W_h + Σ_f c_θf W_h,f
    (each W_·,f initially zero, so it starts as the additive LSTM of the same seed). The gates then hold
    products of what is observed (and what the summary holds) with θ's cells. W_·,θ of the served θ
    rows are formed once per call; the input part is one lookup for the whole sequence."""

    def __init__(self, n_features: int, n_inputs: int, hidden: int, generator: torch.Generator,
                 input_weights: bool = True, recurrent_weights: bool = False):
        super().__init__(n_features, n_inputs, hidden, generator)
        self.w_xf = nn.Parameter(torch.zeros(n_features, n_inputs, 4 * hidden)) if input_weights else None
        self.w_hf = nn.Parameter(torch.zeros(n_features, hidden, 4 * hidden)) if recurrent_weights else None

    def theta_inputs(self, features: torch.Tensor) -> torch.Tensor:
        """W_x,θ of every θ, [Θ, n_inputs, 4H]."""
        return _theta_weights(self.w_x, self.w_xf, features)

    def theta_recurrent(self, features: torch.Tensor) -> torch.Tensor:
        """W_h,θ of every θ, [Θ, H, 4H]."""
        return _theta_weights(self.w_h, self.w_hf, features)

    def inputs(self, features: torch.Tensor) -> torch.Tensor:
        return self.w_x if self.w_xf is None else self.theta_inputs(features)

    def recurrent(self, features: torch.Tensor) -> torch.Tensor | None:
        return None if self.w_hf is None else self.theta_recurrent(features)

    def member_state(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"w_x": self.theta_inputs(features).detach().clone(),
                "w_h": self.theta_recurrent(features).detach().clone(),
                "bias": self.theta_bias(features).detach()[:, None].clone()}


def _lstm(n_features: int, n_inputs: int, hidden: int, generator: torch.Generator,
          layers: tuple[str, ...]) -> SharedLSTM:
    """The shared LSTM, with θ in its input / recurrent weights where ``layers`` name lstm_input / lstm_recurrent."""
    if "lstm_input" in layers or "lstm_recurrent" in layers:
        return ThetaLSTM(n_features, n_inputs, hidden, generator, "lstm_input" in layers, "lstm_recurrent" in layers)
    return SharedLSTM(n_features, n_inputs, hidden, generator)


class SharedLinear(nn.Module):
    """One affine map for every θ, c_θ U added to the bias: x [Θ, ..., in] -> [Θ, ..., out].

    With ``theta_weights`` θ enters the weight too, multiplicatively: W_θ = W + Σ_f c_θf W_f (one
    [in, out] matrix per cell option f, initially zero, so the layer starts as the additive one), and
    x W_θ holds the products x_i c_θf that an additive bias cannot form (where the robot is and what it
    does, times which cells θ opens). W_θ of the served θ rows is formed once per call (one matmul)."""

    def __init__(self, n_features: int, n_in: int, n_out: int, generator: torch.Generator,
                 theta_weights: bool = False):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight = _uniform(generator, (n_in, n_out), bound)
        self.w_c = _uniform(generator, (n_features, n_out), bound)
        self.bias = _uniform(generator, (1, n_out), bound)
        self.w_f = nn.Parameter(torch.zeros(n_features, n_in, n_out)) if theta_weights else None

    def theta_bias(self, features: torch.Tensor) -> torch.Tensor:
        """b + c_θ U of every θ, [Θ, out]."""
        return torch.addmm(self.bias, features, self.w_c)

    def theta_weight(self, features: torch.Tensor) -> torch.Tensor:
        """W_θ = W + Σ_f c_θf W_f of every θ, [Θ, in, out] (W for every θ without ``theta_weights``)."""
        return _theta_weights(self.weight, self.w_f, features)

    def forward(self, x: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return self.apply_to(x, self.weights(features))

    def weights(self, features: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """(W_θ [Θ, in, out], or None without ``theta_weights``; b + c_θ U [Θ, out]) of the θ ``features``."""
        return (None if self.w_f is None else self.theta_weight(features)), self.theta_bias(features)

    def apply_to(self, x: torch.Tensor, weights: tuple[torch.Tensor | None, torch.Tensor]) -> torch.Tensor:
        """:meth:`forward` with the θ rows' ``weights`` (:meth:`weights`) formed already."""
        shape = x.shape
        weight, bias = weights
        if weight is None:
            return (x @ self.weight) + bias.reshape(shape[0], *[1] * (x.dim() - 2), -1)
        flat = x.reshape(shape[0], -1, shape[-1])  # [Θ, N, in]
        return torch.baddbmm(bias[:, None], flat, weight).reshape(*shape[:-1], -1)

    def member_state(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state dict of the equivalent :class:`~inference.models.EnsembleLinear` of Θ members."""
        return {"weight": self.theta_weight(features).detach().clone(),
                "bias": self.theta_bias(features).detach()[:, None].clone()}


class ObservationSkip(nn.Module):
    """A per-θ table of rows S_θ[z] = S[z] + Σ_f c_θf S_f[z] over the inputs z ([Θ, F, D]; every entry zero
    at the start): what the current observation adds to a head's hidden layer, times which cells θ opens (the
    skips), or the observation's readout matrix R_θ[z] flattened to a row of D · A (the DRQN's readout)."""

    def __init__(self, n_features: int, n_inputs: int, n_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(n_inputs, n_out))
        self.w_f = nn.Parameter(torch.zeros(n_features, n_inputs, n_out))

    def table(self, features: torch.Tensor) -> torch.Tensor:
        """S_θ of every θ [Θ, F, D] (one matmul)."""
        return _theta_weights(self.weight, self.w_f, features)


class _Conditioned(nn.Module):
    """A shared network that holds the features c_θ [Θ, C] of the configurations it serves (a buffer
    rebuilt from the scenario, not saved: the bank's θ order fixes it)."""

    def __init__(self, features: torch.Tensor):
        super().__init__()
        self.register_buffer("features", features.float().clone(), persistent=False)

    @property
    def n_theta(self) -> int:
        return self.features.shape[0]

    @contextmanager
    def serving(self, rows: np.ndarray) -> Iterator[None]:
        """Within the block the network serves only its configurations ``rows`` (positions in its θ
        order), in that order: a leading axis of ``len(rows)`` (training on a subset of θ per step)."""
        full = self.features
        self.features = full[torch.as_tensor(rows, dtype=torch.long)]
        try:
            yield
        finally:
            self.features = full

    def _check(self, z: torch.Tensor) -> None:
        if z.shape[0] != self.n_theta:
            raise ValueError(f"a shared model serves its {self.n_theta} configurations in order; got a leading "
                             f"axis of {z.shape[0]}")

    def _member_dict(self, parts: dict[str, nn.Module]) -> dict[str, torch.Tensor]:
        return {f"{name}.{k}": v for name, part in parts.items() for k, v in part.member_state(self.features).items()}


class SharedDRQN(_Conditioned):
    """Behaviour model (II) shared by every θ: Q(h_k, c_θ, a)."""

    shared = True

    def __init__(self, features: torch.Tensor, n_cells: int, hidden: int, head_hidden: int, seed: int = 0,
                 theta_weights: str | tuple[str, ...] = (), dueling: bool = False, observation_skip: bool = False,
                 observation_readout: bool = False):
        super().__init__(features)
        g = torch.Generator().manual_seed(seed)
        c = features.shape[1]
        self.n_cells, self.head_hidden, self.dueling = n_cells, head_hidden, bool(dueling)
        self.theta_weights = tw = theta_layers("drqn", theta_weights)
        self.lstm = _lstm(c, n_cells, hidden, g, tw)
        self.fc = SharedLinear(c, hidden, head_hidden, g, "fc" in tw)
        self.q = SharedLinear(c, head_hidden, N_ACTIONS, g, "q" in tw)
        # dueling heads (Wang et al. 2016): Q = V + A - mean_a A, ``q`` the advantages A and ``v`` the value
        self.v = SharedLinear(c, head_hidden, 1, g, "q" in tw) if self.dueling else None
        # the current observation straight into the hidden layer, θ in its rows: S_θ[z] = S[z] + Σ_f c_θf S_f[z]
        # (zero at the start and drawn from no generator, so the network starts as the one without it)
        self.skip = ObservationSkip(c, n_cells, head_hidden) if observation_skip else None
        # a readout of the hidden layer per (θ, cell) beside q's (the advantages' with dueling heads):
        # x · R_θ[z_k] with R_θ = R + Σ_f c_θf R_f, a [D, A] matrix per cell (zero at the start)
        self.readout = ObservationSkip(c, n_cells, head_hidden * N_ACTIONS) if observation_readout else None

    def forward(self, z: torch.Tensor, state: LSTMState | None = None,
                steps: torch.Tensor | None = None, at: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """z [Θ, B, T] free-cell indices of every θ in order; returns (Q [Θ, B, T, A], state). With
        ``steps`` [Θ, B] the recurrence runs only each sequence's first ``steps`` (:class:`SharedLSTM`).
        ``at`` [Θ, B, T]: the cells the skip and the readout read instead of z (``drqn.skip_position``)."""
        self._check(z)
        return self._run(z, self._weights(), state, steps, at)

    def _weights(self) -> dict:
        """Every layer's weights for the θ served now (what θ adds to them, formed once)."""
        f = self.features
        parts = {"lstm": self.lstm, "fc": self.fc, "q": self.q, "v": self.v}
        return ({name: part.weights(f) for name, part in parts.items() if part is not None}
                | {name: part.table(f) for name, part in (("skip", self.skip), ("readout", self.readout))
                   if part is not None})

    def _run(self, z: torch.Tensor, w: dict, state: LSTMState | None, steps: torch.Tensor | None = None,
             at: torch.Tensor | None = None):
        h, state = self.lstm.run(z, w["lstm"], state, steps)
        return self._head(h, z if at is None else at, w), state

    def head(self, h: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
        """Q [Θ, B, T, A] of LSTM outputs h [Θ, B, T, H] (:meth:`states`) whose last observations are ``at``."""
        return self._head(h, at, self._weights())

    def _head(self, h: torch.Tensor, at: torch.Tensor, w: dict) -> torch.Tensor:
        x = self.fc.apply_to(h, w["fc"])
        if self.skip is not None:
            x = x + per_theta_lookup(w["skip"], at)
        x = torch.relu(x)
        q = self.q.apply_to(x, w["q"])
        if self.readout is not None:
            q = with_readout(q, x, w["readout"], at)
        if self.v is not None:
            q = self.v.apply_to(x, w["v"]) + (q - q.mean(-1, keepdim=True))
        return q

    def states(self, z: torch.Tensor, steps: torch.Tensor | None = None) -> LSTMState:
        """The LSTM's state (h, c) [Θ, B, T, H] after each step of z [Θ, B, T] (gradients through h alone;
        ``steps`` as :meth:`forward` takes them): :meth:`head` of h is :meth:`forward`'s Q."""
        self._check(z)
        return self.lstm.states(z, self.lstm.weights(self.features), steps)

    def stepper(self):
        """:meth:`forward` for the θ served now with what θ adds to every layer formed once, not at every
        call: ``step(z, state) -> (Q, state)``, the same values bit for bit (an agent's episodes, one
        observation a call, where forming them took a third of each step). Valid while the weights and the
        served θ stay as they are."""
        w = {k: tuple(x.detach() if x is not None else None for x in v) if isinstance(v, tuple) else v.detach()
             for k, v in self._weights().items()}

        def step(z: torch.Tensor, state: LSTMState | None = None):
            self._check(z)
            return self._run(z, w, state)

        return step

    def as_members(self) -> DRQN:
        """The per-θ :class:`~inference.models.DRQN` ensemble computing the same Q (eval mode, no grad): the
        dueling heads' V + A - mean A is affine in the hidden layer, so it folds into one q layer per θ."""
        out = DRQN(self.n_theta, self.n_cells, self.lstm.hidden, self.head_hidden, observation_skip=self.skip is not None,
                   observation_readout=self.readout is not None)
        state = self._member_dict({"lstm": self.lstm, "fc": self.fc, "q": self.q})
        if self.skip is not None:
            state["skip"] = self.skip.table(self.features).detach().clone()
        if self.readout is not None:
            state["readout"] = self.readout.table(self.features).detach().clone()
        if self.v is not None:
            v = self.v.member_state(self.features)
            for k in ("weight", "bias"):
                a = state[f"q.{k}"]
                state[f"q.{k}"] = v[k] + (a - a.mean(-1, keepdim=True))
            if self.readout is not None:  # the advantages' readout, centred over the actions as they are
                r = state["readout"].unflatten(-1, (self.head_hidden, N_ACTIONS))
                state["readout"] = (r - r.mean(-1, keepdim=True)).flatten(-2)
        out.load_state_dict(state)
        return out.eval().requires_grad_(False)


class SharedPredictor(_Conditioned):
    """Prediction model (I) shared by every θ: F(Z_0:r-1, a_r-1, c_θ), the heads of
    :class:`~inference.models.Predictor` (categorical, eq. 11's mean, the end)."""

    shared = True

    def __init__(self, features: torch.Tensor, n_cells: int, hidden: int, head_hidden: int, seed: int = 0,
                 theta_weights: str | tuple[str, ...] = (), observation_skip: bool = False):
        super().__init__(features)
        g = torch.Generator().manual_seed(seed + 1)
        c = features.shape[1]
        self.n_cells, self.head_hidden = n_cells, head_hidden
        self.theta_weights = tw = theta_layers("predictor", theta_weights)
        self.lstm = _lstm(c, n_cells, hidden, g, tw)
        self.fc = SharedLinear(c, hidden, head_hidden, g, "fc" in tw)
        self.action_embedding = _uniform(g, (N_ACTIONS + 1, head_hidden), 1.0 / math.sqrt(hidden))
        self.categorical = SharedLinear(c, head_hidden, n_cells, g, "categorical" in tw)
        self.mean = SharedLinear(c, head_hidden, 2, g, "mean" in tw)
        self.end_fc = SharedLinear(c, hidden, head_hidden, g, "end_fc" in tw)
        self.end = SharedLinear(c, head_hidden, 1, g, "end" in tw)
        # the summary's last observation into fc's and end_fc's hidden layers (Predictor.skip), θ in its rows
        self.skip = ObservationSkip(c, n_cells + 1, 2 * head_hidden) if observation_skip else None

    def forward(self, z: torch.Tensor, state: LSTMState | None = None,
                steps: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """z [Θ, B, T]; returns (summaries h [Θ, B, T, H] of Z_0:k, state); ``steps`` as :class:`SharedDRQN`'s."""
        self._check(z)
        return self.lstm(z, self.features, state, steps)

    def initial_summary(self, batch: int) -> torch.Tensor:
        """The summary before any observation, [Θ, B, 1, H] (zeros), for predicting z_0."""
        return torch.zeros(self.n_theta, batch, 1, self.lstm.hidden)

    def _skip_table(self) -> torch.Tensor | None:
        """The skip's per-θ table [Θ, F+1, 2D] of the served θ (None without a skip)."""
        return None if self.skip is None else self.skip.table(self.features)

    def heads(self, h: torch.Tensor, actions: torch.Tensor | None = None,
              z: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`inference.models.Predictor.heads`: (categorical logits [..., F], expected (row, col) [..., 2])."""
        base = with_observation_rows(self.fc(h, self.features), self._skip_table(), z)  # [Θ, B, T, D]
        if actions is None:  # every action slot: [Θ, B, T, A+1, D]
            x = torch.relu(base[..., None, :] + self.action_embedding)
        else:
            x = torch.relu(base + self.action_embedding[actions])
        return self.categorical(x, self.features), self.mean(x, self.features)

    def end_logit(self, h: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """Logit [Θ, B, T] of P(the episode ends at step k | Z_0:k)."""
        return self.end(torch.relu(with_observation_rows(self.end_fc(h, self.features), self._skip_table(), z, end=True)),
                        self.features)[..., 0]

    def as_members(self) -> Predictor:
        """The per-θ :class:`~inference.models.Predictor` ensemble computing the same predictions."""
        out = Predictor(self.n_theta, self.n_cells, self.lstm.hidden, self.head_hidden, observation_skip=self.skip is not None)
        state = self._member_dict({name: getattr(self, name) for name in ("lstm", "fc", "categorical", "mean",
                                                                          "end_fc", "end")})
        state["action_embedding"] = self.action_embedding.detach().expand(self.n_theta, -1, -1).clone()
        if self.skip is not None:
            state["skip"] = self._skip_table().detach().clone()
        out.load_state_dict(state)
        return out.eval().requires_grad_(False)


def is_shared(module: nn.Module) -> bool:
    """Whether ``module`` is a shared (θ-conditioned) network rather than a per-θ ensemble."""
    return bool(getattr(module, "shared", False))


def model_kinds(architecture: dict) -> tuple[str, str]:
    """(DRQN kind, predictors' kind) of a bank's architecture record; ``members`` where not recorded."""
    return architecture.get("drqn_model", "members"), architecture.get("predictor_model", "members")


def shared_architecture(scenario: Scenario, drqn_model: str, predictor_model: str,
                        drqn_theta_weights: str = "", predictor_theta_weights: str = "",
                        drqn_theta_terms: str = "") -> dict:
    """The architecture fields a bank with a shared network adds (none for per-θ members only); a shared
    network with θ-conditioned weights adds ``drqn_theta_weights`` / ``predictor_theta_weights``, the
    list of those layers (absent: none, θ in the biases only, as every bank written before), and a shared DRQN with
    extra terms of c_θ ``drqn_theta_terms`` (:func:`drqn_features`; absent: none)."""
    if (drqn_model, predictor_model) == ("members", "members"):
        return {}
    out = {"drqn_model": drqn_model, "predictor_model": predictor_model, "theta_features": int(sum(scenario.radices))}
    for network, model, spec in (("drqn", drqn_model, drqn_theta_weights),
                                 ("predictor", predictor_model, predictor_theta_weights)):
        layers = theta_layers(network, spec)
        if layers and model == "shared":
            out[f"{network}_theta_weights"] = list(layers)
    terms = theta_terms(drqn_theta_terms)
    if terms and drqn_model == "shared":
        out["drqn_theta_terms"] = list(terms)
    return out


def check_architecture(architecture: dict, scenario: Scenario, meta_path: Path, error: type[Exception]) -> None:
    """The shared-model fields of a bank's ``architecture``: each kind one of :data:`MODELS`, and with a
    shared network ``theta_features`` equal to the scenario's C; an ``error`` naming file and field."""
    for key in ("drqn_model", "predictor_model"):
        if key in architecture and architecture[key] not in MODELS:
            raise error(f"{meta_path}: field 'architecture.{key}' is {architecture[key]!r}, expected one of "
                        f"{', '.join(MODELS)}")
    for network, kind in zip(("drqn", "predictor"), model_kinds(architecture), strict=True):
        key = f"{network}_theta_weights"
        if key in architecture and not (kind == "shared" and _is_named_list(architecture[key], THETA_LAYERS[network])):
            raise error(f"{meta_path}: field 'architecture.{key}' is {architecture[key]!r}, expected a non-empty list of "
                        f"distinct layers of a shared {network} in order, among {', '.join(THETA_LAYERS[network])}")
    if "drqn_theta_terms" in architecture:
        value = architecture["drqn_theta_terms"]
        if not (model_kinds(architecture)[0] == "shared" and _is_named_list(value, THETA_TERMS)):
            raise error(f"{meta_path}: field 'architecture.drqn_theta_terms' is {value!r}, expected a non-empty list of "
                        f"distinct terms of a shared drqn in order, among {', '.join(THETA_TERMS)} (absent: none)")
    if "drqn_dueling" in architecture and (architecture["drqn_dueling"] is not True
                                           or model_kinds(architecture)[0] != "shared"):
        raise error(f"{meta_path}: field 'architecture.drqn_dueling' is {architecture['drqn_dueling']!r}, expected true "
                    "with a shared drqn (absent: one q head)")
    if "shared" in model_kinds(architecture):
        expected = int(sum(scenario.radices))
        value = architecture.get("theta_features")
        if isinstance(value, bool) or value != expected:
            raise error(f"{meta_path}: field 'architecture.theta_features' is {value!r}; scenario {scenario.name!r} "
                        f"has {expected} cell options (a shared model is conditioned on them)")


def build_bank_models(architecture: dict, scenario: Scenario, seed: int = 0) -> tuple[nn.Module, nn.Module, nn.Module]:
    """Fresh DRQN, predictor and blind predictor of a bank's ``architecture``: the per-θ ensembles of
    :func:`inference.bank.build_models`, with the networks recorded as ``shared`` replaced by
    :class:`SharedDRQN` / :class:`SharedPredictor` over ``scenario``'s θ features."""
    from .bank import build_models

    a = architecture
    drqn, predictor, blind = build_models(a, seed=seed)
    drqn_kind, predictor_kind = model_kinds(a)
    if "shared" in (drqn_kind, predictor_kind):
        features = theta_features(scenario)
        if drqn_kind == "shared":
            drqn = SharedDRQN(drqn_features(scenario, a.get("drqn_theta_terms", ())), a["n_cells"], a["hidden"],
                              a["head_hidden"], seed=seed,
                              theta_weights=a.get("drqn_theta_weights", ()), dueling=a.get("drqn_dueling", False),
                              observation_skip=a.get("drqn_observation_skip", False),
                              observation_readout=a.get("drqn_observation_readout", False))
        if predictor_kind == "shared":
            tw = a.get("predictor_theta_weights", ())
            skip = a.get("predictor_observation_skip", False)
            predictor = SharedPredictor(features, a["n_cells"], a["predictor_hidden"], a["head_hidden"], seed=seed,
                                        theta_weights=tw, observation_skip=skip)
            blind = SharedPredictor(features, a["n_cells"], a["predictor_hidden"], a["head_hidden"], seed=seed + 2,
                                    theta_weights=tw, observation_skip=skip)
    return drqn, predictor, blind


@contextmanager
def serving(modules: tuple[nn.Module, ...], rows: np.ndarray | None) -> Iterator[None]:
    """A context in which the shared networks ``modules`` serve only their θ ``rows`` (None: all, as they are)."""
    with ExitStack() as stack:
        if rows is not None:
            for module in modules:
                stack.enter_context(module.serving(rows))
        yield


def as_members(module: nn.Module) -> nn.Module:
    """``module`` as a per-θ ensemble (a shared network's equivalent one; an ensemble itself)."""
    return module.as_members() if is_shared(module) else module
