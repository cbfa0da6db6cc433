"""Batched ensembles of the paper's networks: one member per configuration θ, every parameter with a
leading θ axis, so all configurations train and infer together (no Python loop over θ).

- :class:`DRQN`: the behaviour model (II), a recurrent Q-network Q_θ(h_k, ·) over the observation
  history h_k = Z_0:k (eq. 8-9 turn it into π_θ = softmax(η Q_θ)).
- :class:`Predictor`: the prediction model (I), an LSTM F_θ(Z_0:r-1, a_r-1) with three heads: the
  expected next observation (row, col) of eq. (11) (``paper`` likelihood, eq. 12), a softmax over free
  cells (``categorical`` likelihood, cross-entropy), and the probability that the episode ends at the
  current step.

Inputs are free-cell indices (see :class:`~recorder.scenario.World`). Tensors are member-major:
``[Θ, B, T, ...]``. Recurrent state is passed explicitly: ``forward(z, state) -> (out, state)``.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

N_ACTIONS = 4
NO_ACTION = N_ACTIONS  # the action slot of z_0's prediction (no action led to it)

DRQN_HIDDEN = 32  # LSTM width of the DRQN (the training config's default too)
PREDICTOR_HIDDEN = 64  # LSTM width of the predictors
HEAD_HIDDEN = 64  # width of every head's hidden layer

LSTMState = tuple[torch.Tensor, torch.Tensor]  # (h, c), each [Θ, B, H]


class MemberInit:
    """The initial values of an ensemble, drawn per member: member θ's parameters come from a generator
    seeded by (``seed``, ``stream``, θ) alone, so a member starts alike whichever members are built
    beside it (θ groups trained on separate workers, see :mod:`inference.training.draws`).
    ``members``: the members' θ indices."""

    def __init__(self, seed: int, stream: int, members: Sequence[int]):
        self.generators = [torch.Generator().manual_seed(int(np.random.SeedSequence([seed, stream, int(t)])
                                                                .generate_state(1)[0])) for t in members]

    def uniform(self, shape: tuple[int, ...], bound: float) -> nn.Parameter:
        """A parameter [Θ, *shape] uniform in [-bound, bound], member by member."""
        return nn.Parameter(torch.stack([(torch.rand(shape, generator=g) * 2 - 1) * bound for g in self.generators]))


class EnsembleLSTM(nn.Module):
    """Θ independent single-layer LSTMs over a discrete input in 0..n_inputs-1.

    The input's one-hot product with W_ih is an embedding lookup, done for the whole sequence at
    once; the recurrence is one ``baddbmm`` per step over weights [Θ, H, 4H]. Gate order (i, f, g, o)
    as in :class:`torch.nn.LSTM`.
    """

    def __init__(self, n_inputs: int, hidden: int, init: MemberInit):
        super().__init__()
        bound = 1.0 / math.sqrt(hidden)
        self.hidden = hidden
        self.w_x = init.uniform((n_inputs, 4 * hidden), bound)  # W_ih^T rows
        self.w_h = init.uniform((hidden, 4 * hidden), bound)  # W_hh^T
        bias = init.uniform((1, 4 * hidden), bound)
        with torch.no_grad():
            bias[..., hidden: 2 * hidden] += 1.0  # forget gate starts open
        self.bias = bias

    def initial_state(self, batch: int) -> LSTMState:
        zeros = torch.zeros(self.w_h.shape[0], batch, self.hidden)
        return zeros, zeros.clone()

    def forward(self, z: torch.Tensor, state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """z [Θ, B, T] long; returns (hidden outputs [Θ, B, T, H], final state)."""
        n, b, t = z.shape
        h, c = self.initial_state(b) if state is None else state
        n_inputs = self.w_x.shape[1]
        offsets = (torch.arange(n) * n_inputs)[:, None, None]
        gx = F.embedding(z + offsets, self.w_x.reshape(n * n_inputs, -1)) + self.bias[:, :, None]  # [Θ, B, T, 4H]
        hd = self.hidden
        outs = []
        for gx_k in gx.unbind(2):  # unbind: one backward op for the whole sequence
            g = torch.baddbmm(gx_k, h, self.w_h)  # [Θ, B, 4H]
            s = torch.sigmoid(g)
            c = s[..., hd: 2 * hd] * c + s[..., :hd] * torch.tanh(g[..., 2 * hd: 3 * hd])
            h = s[..., 3 * hd:] * torch.tanh(c)
            outs.append(h)
        return torch.stack(outs, dim=2), (h, c)


class EnsembleLinear(nn.Module):
    """Θ independent affine maps: x [Θ, ..., in] -> [Θ, ..., out]."""

    def __init__(self, n_in: int, n_out: int, init: MemberInit):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight = init.uniform((n_in, n_out), bound)
        self.bias = init.uniform((1, n_out), bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(shape[0], -1, shape[-1])  # [Θ, N, in]
        return torch.baddbmm(self.bias, flat, self.weight).reshape(*shape[:-1], -1)


class DRQN(nn.Module):
    """Behaviour model (II): Q_θ(h_k, a) from the observation history, for every member θ."""

    def __init__(self, n_members: int, n_cells: int, hidden: int = DRQN_HIDDEN, head_hidden: int = HEAD_HIDDEN,
                 seed: int = 0, members: Sequence[int] | None = None):
        super().__init__()
        init = MemberInit(seed, 0, range(n_members) if members is None else members)
        self.lstm = EnsembleLSTM(n_cells, hidden, init)
        self.fc = EnsembleLinear(hidden, head_hidden, init)
        self.q = EnsembleLinear(head_hidden, N_ACTIONS, init)

    def forward(self, z: torch.Tensor, state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """z [Θ, B, T] free-cell indices; returns (Q [Θ, B, T, A], state)."""
        h, state = self.lstm(z, state)
        return self.q(torch.relu(self.fc(h))), state


class Predictor(nn.Module):
    """Prediction model (I): F_θ(Z_0:r-1, a_r-1) for every member θ (initial values from ``stream`` 1;
    the bank's blind predictor uses 2, so the two never start alike).

    The LSTM summarises the observations only (actions are unobserved at inference); the action enters
    the heads, so the prediction for every candidate action comes from one summary.
    """

    def __init__(self, n_members: int, n_cells: int, hidden: int = PREDICTOR_HIDDEN, head_hidden: int = HEAD_HIDDEN,
                 seed: int = 0, members: Sequence[int] | None = None, stream: int = 1):
        super().__init__()
        init = MemberInit(seed, stream, range(n_members) if members is None else members)
        self.lstm = EnsembleLSTM(n_cells, hidden, init)
        self.fc = EnsembleLinear(hidden, head_hidden, init)
        self.action_embedding = init.uniform((N_ACTIONS + 1, head_hidden), 1.0 / math.sqrt(hidden))
        self.categorical = EnsembleLinear(head_hidden, n_cells, init)
        self.mean = EnsembleLinear(head_hidden, 2, init)
        self.end_fc = EnsembleLinear(hidden, head_hidden, init)
        self.end = EnsembleLinear(head_hidden, 1, init)

    def forward(self, z: torch.Tensor, state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """z [Θ, B, T]; returns (summaries h [Θ, B, T, H] of Z_0:k, state)."""
        return self.lstm(z, state)

    def initial_summary(self, batch: int) -> torch.Tensor:
        """The summary before any observation, [Θ, B, 1, H] (zeros), for predicting z_0."""
        return torch.zeros(self.fc.weight.shape[0], batch, 1, self.lstm.hidden)

    def _features(self, h: torch.Tensor, actions: torch.Tensor | None) -> torch.Tensor:
        base = self.fc(h)  # [Θ, B, T, D]
        if actions is None:  # every action slot: [Θ, B, T, A+1, D]
            emb = self.action_embedding[:, None, None]
            return torch.relu(base[..., None, :] + emb)
        n = h.shape[0]
        emb = self.action_embedding[torch.arange(n)[:, None, None], actions]  # [Θ, B, T, D]
        return torch.relu(base + emb)

    def heads(self, h: torch.Tensor, actions: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictions of z_{k+1} from summaries h [Θ, B, T, H] and a_k: ``actions`` [Θ, B, T] long
        (NO_ACTION for z_0), or None for every slot (adds an axis of A+1 before the last).
        Returns (categorical logits [..., F], expected (row, col) [..., 2])."""
        x = self._features(h, actions)
        return self.categorical(x), self.mean(x)

    def end_logit(self, h: torch.Tensor) -> torch.Tensor:
        """Logit [Θ, B, T] of P(the episode ends at step k | Z_0:k). A hidden layer of its own: the
        end is a conjunction (on the exit cell, every injury of θ rescued) that one affine map of
        the summary fits poorly."""
        return self.end(torch.relu(self.end_fc(h)))[..., 0]


_DENORMAL = threading.local()  # per thread (the flag is a CPU register's): depth of flush_denormal blocks


@contextlib.contextmanager
def flush_denormal():
    """Flush denormal floats to zero while inside: saturated LSTM gates otherwise produce denormals
    that make CPU matmuls up to 5x slower. Re-entrant: a nested block (a DRQN agent acting inside
    training) leaves the flag on for the block around it; the outermost block turns it off."""
    depth = getattr(_DENORMAL, "depth", 0)
    if depth == 0:
        torch.set_flush_denormal(True)
    _DENORMAL.depth = depth + 1
    try:
        yield
    finally:
        _DENORMAL.depth = depth
        if depth == 0:
            torch.set_flush_denormal(False)


def take_members(module: nn.Module, index: torch.Tensor) -> nn.Module:
    """A copy of an ensemble ``module`` whose members are ``module``'s members ``index`` [E] (repeats
    allowed): every parameter is gathered along its leading θ axis."""
    import copy

    out = copy.deepcopy(module)
    with torch.no_grad():
        for name, p in out.named_parameters():
            parent = out
            *path, leaf = name.split(".")
            for part in path:
                parent = getattr(parent, part)
            setattr(parent, leaf, nn.Parameter(dict(module.named_parameters())[name][index].clone(), requires_grad=False))
    return out
