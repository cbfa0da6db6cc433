"""The paper's direct reading of the learned filter, for the benchmark's baseline: one separate
``nn.LSTM`` (and ``nn.Linear`` heads) per configuration θ, stepped one recording and one θ at a time.

Built from a bank's ensembles with the same weights, it plugs into the engine like any method (run it
with ``block_size=1``: the per-recording loop) and gives the same posteriors as ``learned``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from inference.models import N_ACTIONS, NO_ACTION
from recorder.agents import boltzmann


def _lstm(ens, member: int) -> nn.LSTM:
    n_in, four_h = ens.w_x.shape[1:]
    lstm = nn.LSTM(n_in, four_h // 4)
    with torch.no_grad():
        lstm.weight_ih_l0.copy_(ens.w_x[member].T)
        lstm.weight_hh_l0.copy_(ens.w_h[member].T)
        lstm.bias_ih_l0.copy_(ens.bias[member, 0])
        lstm.bias_hh_l0.zero_()
    return lstm


def _linear(ens, member: int) -> nn.Linear:
    n_in, n_out = ens.weight.shape[1:]
    lin = nn.Linear(n_in, n_out)
    with torch.no_grad():
        lin.weight.copy_(ens.weight[member].T)
        lin.bias.copy_(ens.bias[member, 0])
    return lin


class _Member:
    """The networks of one θ: predictor LSTM and heads, DRQN LSTM and heads."""

    def __init__(self, pred, drqn, m: int):
        self.n_cells = pred.lstm.w_x.shape[1]
        self.p_lstm, self.fc, self.cat = _lstm(pred.lstm, m), _linear(pred.fc, m), _linear(pred.categorical, m)
        self.end_fc, self.end = _linear(pred.end_fc, m), _linear(pred.end, m)
        self.emb = pred.action_embedding[m].detach()  # [A+1, D]
        self.q_lstm, self.q_fc, self.q = _lstm(drqn.lstm, m), _linear(drqn.fc, m), _linear(drqn.q, m)
        self.q_skip = None if drqn.skip is None else drqn.skip[m].detach()  # [F, D]: the observation's rows
        self.q_readout = None if drqn.readout is None else drqn.readout[m].detach()  # [F, D·A]: its readout
        self.p_skip = None if pred.skip is None else pred.skip[m].detach()  # [F+1, 2D]: fc's, then end_fc's
        self.d = self.fc.out_features

    def hidden(self, h: torch.Tensor, z: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-activations of fc and end_fc [D] of summary h, whose last observation is z (n_cells: none)."""
        base, end = self.fc(h), self.end_fc(h)
        if self.p_skip is not None:
            base, end = base + self.p_skip[z, : self.d], end + self.p_skip[z, self.d:]
        return base, end

    def advance(self, z: int, state):
        x = nn.functional.one_hot(torch.tensor([[z]]), self.n_cells).float()  # [1, 1, F]
        h, p_state = self.p_lstm(x, None if state is None else state[0])
        hq, q_state = self.q_lstm(x, None if state is None else state[1])
        pre = self.q_fc(hq[0, 0])
        x = torch.relu(pre if self.q_skip is None else pre + self.q_skip[z])
        q = self.q(x)
        if self.q_readout is not None:  # Σ_d x_d R[z]_{d,a}, R[z] row-major [D, A]
            q = q + x @ self.q_readout[z].reshape(x.shape[0], -1)
        return p_state, q_state, self.hidden(h[0, 0], z), q

    def log_pred(self, hidden: tuple[torch.Tensor, torch.Tensor], z: int, slots) -> torch.Tensor:
        feat = torch.relu(hidden[0][None] + self.emb[slots])  # [A', D]
        return torch.log_softmax(self.cat(feat), dim=-1)[:, z]


class PerThetaLSTM:
    """Method ``learned`` (categorical likelihood, Boltzmann behaviour) as a loop over recordings and
    θ of separate per-θ modules; the state is a list, per recording, of per-θ tuples."""

    def __init__(self, learned):
        if learned.likelihood != "categorical" or learned._drqn is None:
            raise ValueError("the per-θ reference covers learned with the categorical likelihood")
        self.scenario, self.name, self.eta = learned.scenario, "learned-per-theta", learned.eta
        self.members = [_Member(learned._pred, learned._drqn, m) for m in range(self.scenario.n_theta)]

    def start(self, z0):
        with torch.inference_mode():
            state, ll = [], np.zeros((len(z0), len(self.members)))
            for r, z in enumerate(z0):
                row = []
                for t, mem in enumerate(self.members):
                    zero = torch.zeros(mem.p_lstm.hidden_size)
                    ll[r, t] = float(mem.log_pred(mem.hidden(zero, mem.n_cells), int(z), [NO_ACTION])[0])
                    row.append(mem.advance(int(z), None))
                state.append(row)
        return state, ll

    def step(self, state, z_next, action):
        with torch.inference_mode():
            ll, new = np.zeros((len(z_next), len(self.members))), []
            for r, z in enumerate(z_next):
                row = []
                for t, mem in enumerate(self.members):
                    p_state, q_state, h, q = state[r][t]
                    joint = mem.log_pred(h, int(z), slice(0, N_ACTIONS)) + torch.log_softmax(self.eta * q.double(), -1).float()
                    lp = torch.logsumexp(joint, 0) if action is None else joint[int(action[r])]
                    not_end = nn.functional.logsigmoid(-mem.end(torch.relu(h[1])))[0]
                    ll[r, t] = float(lp + not_end)
                    row.append(mem.advance(int(z), (p_state, q_state)))
                new.append(row)
        return new, ll

    def action_probs(self, state):
        q = np.array([[m[3].double().numpy() for m in row] for row in state])  # [R, Θ, A]
        return boltzmann(q, self.eta)

    def end(self, state, terminated):
        with torch.inference_mode():
            logit = np.array([[float(mem.end(torch.relu(m[2][1]))[0]) for mem, m in zip(self.members, row)]
                              for row in state])
        return np.where(np.asarray(terminated)[:, None], -np.logaddexp(0, -logit), -np.logaddexp(0, logit))

    def select(self, state, rows):
        return state[rows] if isinstance(rows, slice) else [state[i] for i in rows]
