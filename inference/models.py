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
from torch.autograd.function import once_differentiable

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


def _recur(gx: torch.Tensor, w_h: torch.Tensor, h: torch.Tensor, c: torch.Tensor, keep: bool,
           active: Sequence[int] | None = None, cells: bool = False):
    """The recurrence of :func:`lstm_recurrence` with autograd off: the outputs [G, T, N, H] and c_T,
    and with ``keep`` what the backward pass reads: the gate activations [G, T, N, 4H] (i, f, g, o
    after their nonlinearities), the cell states and their tanh [G, T, N, H] (``cells``: the cell states
    alone). With ``active`` (rows sorted, see :func:`lstm_recurrence`) step k computes only its first
    active[k] rows; the outputs of the others are zero (their cell states too), and c_T is None."""
    g_, t, n, four = gx.shape
    hd = four // 4
    past_end = (lambda *shape: gx.new_empty(*shape)) if active is None else (lambda *shape: gx.new_zeros(*shape))
    hs = past_end(g_, t, n, hd)  # rows past their end: 0
    acts, cs, tcs = (gx.new_empty(g_, t, n, four), past_end(g_, t, n, hd), gx.new_empty(g_, t, n, hd)) if keep else (
        None, past_end(g_, t, n, hd) if cells else None, None)
    for k in range(t):
        m = n if active is None else active[k]
        if m == 0:
            break
        g = torch.baddbmm(gx[:, k, :m], h[:, :m], w_h)  # [G, m, 4H]
        g[..., :2 * hd].sigmoid_()
        g[..., 2 * hd: 3 * hd].tanh_()
        g[..., 3 * hd:].sigmoid_()
        c = torch.mul(g[..., hd: 2 * hd], c[:, :m], out=cs[:, k, :m] if cs is not None else None).addcmul_(
            g[..., :hd], g[..., 2 * hd: 3 * hd])
        tc = torch.tanh(c, out=tcs[:, k, :m] if keep else None)
        h = torch.mul(g[..., 3 * hd:], tc, out=hs[:, k, :m])
        if keep:
            acts[:, k, :m] = g
    return hs, (c if active is None else None), acts, cs, tcs


class _LSTMRecurrence(torch.autograd.Function):
    """The recurrence with a hand-written backward pass: the gates' gradients of every step go into one
    tensor, so the recurrent weights' gradient is one batched matmul over the whole sequence (autograd
    adds T small ones), and no graph is recorded per step. Tensors are [G, T, N, ...]."""

    @staticmethod
    def forward(ctx, gx, w_h, h0, c0, active=None):
        hs, c, acts, cs, tcs = _recur(gx, w_h, h0, c0, True, active)
        ctx.save_for_backward(w_h, h0, c0, hs, acts, cs, tcs)
        ctx.active = active
        ctx.mark_non_differentiable(cs)
        return hs, c, cs  # every step's cell state too (kept for the backward pass anyway), without a gradient

    @staticmethod
    @once_differentiable
    def backward(ctx, d_hs, d_c, d_cs):
        w_h, h0, c0, hs, acts, cs, tcs = ctx.saved_tensors
        active = ctx.active
        g_, t, n, hd = hs.shape
        d_hs = torch.zeros_like(hs) if d_hs is None else d_hs
        dgates = torch.empty_like(acts)  # [G, T, N, 4H]: ∂ / ∂(gate inputs) of every step
        dc = torch.zeros_like(c0) if d_c is None else d_c.clone()
        w_t = w_h.transpose(1, 2).contiguous()
        dh, u = torch.empty_like(c0), torch.empty_like(c0)
        after = 0  # rows active at step k + 1
        for k in range(t - 1, -1, -1):  # step by step, on tensors that stay in cache
            m = n if active is None else active[k]
            if m < n:  # rows past their last step: no gradient reaches their gates (their state is not returned)
                dgates[:, k, m:] = 0.0
            if m == 0:
                continue
            a, d = acts[:, k, :m].view(g_, m, 4, hd), dgates[:, k, :m].view(g_, m, 4, hd)
            i, f, gg, o = a.unbind(2)
            dh_k, u_k, dc_k, tc = dh[:, :m], u[:, :m], dc[:, :m], tcs[:, k, :m]
            if after:  # the rows active at step k + 1 carry its gates' gradient back
                torch.baddbmm(d_hs[:, k, :after], dgates[:, k + 1, :after], w_t, out=dh[:, :after])
            if after < m:  # rows whose last step is k
                dh[:, after:m].copy_(d_hs[:, k, after:m])
            torch.addcmul(_ONE, tc, tc, value=-1, out=u_k).mul_(o)  # ∂h / ∂c = o (1 - tanh² c)
            dc_k.addcmul_(dh_k, u_k)
            torch.addcmul(a, a, a, value=-1, out=d)  # σ' = σ (1 - σ) of i, f, o
            torch.addcmul(_ONE, gg, gg, value=-1, out=d[:, :, 2])  # tanh' = 1 - tanh² of g
            d[:, :, 0].mul_(gg).mul_(dc_k)  # ∂c / ∂i = g
            d[:, :, 1].mul_(cs[:, k - 1, :m] if k else c0[:, :m]).mul_(dc_k)  # ∂c / ∂f = c_prev
            d[:, :, 2].mul_(i).mul_(dc_k)  # ∂c / ∂g = i
            d[:, :, 3].mul_(tc).mul_(dh_k)  # ∂h / ∂o = tanh c
            dc_k.mul_(f)
            after = m
        d_h0 = torch.bmm(dgates[:, 0], w_t)
        h_prev = torch.cat([h0[:, None], hs[:, :-1]], dim=1).view(g_, t * n, hd)
        d_w = torch.bmm(h_prev.transpose(1, 2), dgates.view(g_, t * n, 4 * hd))
        return dgates, d_w, d_h0, dc, None


_ONE = torch.tensor(1.0)


def gate_inputs(z: torch.Tensor, theta_dim: int, w_x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """An LSTM's gate inputs W_x,θ[z] + b_θ [..., 4H] of the inputs ``z`` (long, θ along ``theta_dim``, any
    layout the caller's recurrence wants), with per-θ W_ih rows ``w_x`` [Θ, F, 4H] (or one table [F, 4H] for
    every θ) and per-θ biases ``bias`` [Θ, 4H]. A sequence with at least F inputs per θ takes one lookup in a
    table of the rows plus the bias (Θ · F sums); a shorter one adds the bias after its lookups. Either way
    each entry is the same single sum, bit for bit."""
    n, f = z.shape[theta_dim], w_x.shape[-2]
    at_theta = [n if d == theta_dim else 1 for d in range(z.dim())]
    if z.numel() >= n * f:
        return per_theta_lookup(w_x + bias[:, None], z, theta_dim)
    if w_x.dim() == 2:
        return F.embedding(z, w_x) + bias.view(*at_theta, -1)
    return per_theta_lookup(w_x, z, theta_dim) + bias.view(*at_theta, -1)


def per_theta_lookup(table: torch.Tensor, z: torch.Tensor, theta_dim: int = 0) -> torch.Tensor:
    """Rows ``table``[θ, z] [..., D] of a per-θ table [Θ, F, D] at inputs ``z`` (long, θ along ``theta_dim``):
    one lookup in the flattened table."""
    n, f = table.shape[:2]
    offsets = (torch.arange(n) * f).view([n if d == theta_dim else 1 for d in range(z.dim())])
    return F.embedding(z + offsets, table.reshape(n * f, -1))


def lstm_recurrence(gx: torch.Tensor, w_h: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
                    active: Sequence[int] | None = None) -> tuple[torch.Tensor, LSTMState | None]:
    """An LSTM's recurrence for G independent weight sets at once: gate inputs ``gx`` [G, T, N, 4H]
    (the input's and the bias's share, for the whole sequence), recurrent weights ``w_h``
    [G, H, 4H], initial state ``h0``, ``c0`` [G, N, H]. Returns (outputs h_1..h_T [G, N, T, H], (h_T, c_T));
    the outputs are a transposed view and h_T a view of them: change none of them in place.
    Gate order (i, f, g, o) as in :class:`torch.nn.LSTM`. With gradients, a hand-written backward
    pass (:class:`_LSTMRecurrence`); without, the same loop with nothing kept for it.

    ``active`` (T non-increasing counts, the rows sorted by how many steps they have): step k computes
    only its first active[k] rows, and the others' outputs are zero (for whole episodes of unequal
    length, a loss masked past each episode's end: a replayed batch is mostly padding once episodes
    finish early). The active rows' outputs and gradients are those of the full recurrence, to rounding
    (the matmuls change shape: float32 results differ by ~1e-7); the final state is then None (rows end
    at different steps)."""
    gx = gx.contiguous()
    if active is not None:
        active = [int(m) for m in active]
        t, n = gx.shape[1], gx.shape[2]
        if len(active) != t or any(b > a for a, b in zip(active, active[1:])) or (t and not n >= active[0] >= active[-1] >= 0):
            raise ValueError(f"active must be {t} non-increasing row counts in [0, {n}]")
    hs, c, _ = _recurrence(gx, w_h, h0, c0, active)
    return hs.transpose(1, 2), (None if active is not None else (hs[:, -1], c))


def _recurrence(gx: torch.Tensor, w_h: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
                active: list[int] | None, cells: bool = False):
    """(outputs, c_T, every step's cell state or None) [G, T, N, ...]: with gradients through
    :class:`_LSTMRecurrence` (which keeps the cell states whatever ``cells``), else :func:`_recur`."""
    if torch.is_grad_enabled() and any(x.requires_grad for x in (gx, w_h, h0, c0)):
        return _LSTMRecurrence.apply(gx, w_h, h0, c0, active)
    hs, c, _, cs, _ = _recur(gx, w_h, h0, c0, False, active, cells)
    return hs, c, cs


def lstm_states(gx: torch.Tensor, w_h: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
                active: Sequence[int] | None = None) -> LSTMState:
    """Every step's state of :func:`lstm_recurrence`: (h_1..h_T, c_1..c_T), each [G, N, T, H] (transposed
    views), from which the recurrence can go on one step in any direction (the all-action targets of
    ``drqn.branch_actions``). The outputs h carry gradients as :func:`lstm_recurrence`'s do; the cell
    states never do. ``active`` as :func:`lstm_recurrence` takes it: rows past their active steps are zero."""
    hs, _, cs = _recurrence(gx.contiguous(), w_h, h0, c0, None if active is None else [int(m) for m in active], True)
    return hs.transpose(1, 2), cs.transpose(1, 2)


def sorted_rows(steps: torch.Tensor, t: int) -> tuple[torch.Tensor, list[int]]:
    """The order of rows by decreasing ``steps`` (each row's steps that matter, [N]) and the active
    counts of :func:`lstm_recurrence` for ``t`` steps: (order [N], active [t])."""
    steps = steps.clamp(0, t)
    order = torch.argsort(steps, descending=True, stable=True)
    counts = torch.bincount(steps, minlength=t + 1)  # rows with exactly s steps
    active = (counts.sum() - torch.cumsum(counts, 0))[:t]  # rows with more than k steps
    return order, active.tolist()


class EnsembleLSTM(nn.Module):
    """Θ independent single-layer LSTMs over a discrete input in 0..n_inputs-1.

    The input's one-hot product with W_ih is an embedding lookup, done for the whole sequence at
    once; the recurrence (:func:`lstm_recurrence`) is one ``baddbmm`` per step over weights [Θ, H, 4H].
    Gate order (i, f, g, o) as in :class:`torch.nn.LSTM`.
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
        h, c = self.initial_state(z.shape[1]) if state is None else state
        gx = gate_inputs(z.transpose(1, 2), 0, self.w_x, self.bias[:, 0])  # [Θ, T, B, 4H]
        return lstm_recurrence(gx, self.w_h, h, c)

    def states(self, z: torch.Tensor) -> LSTMState:
        """Every step's state (h, c) [Θ, B, T, H] after z [Θ, B, T] from the zero state (see :func:`lstm_states`)."""
        h, c = self.initial_state(z.shape[1])
        return lstm_states(gate_inputs(z.transpose(1, 2), 0, self.w_x, self.bias[:, 0]), self.w_h, h, c)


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
                 seed: int = 0, members: Sequence[int] | None = None, observation_skip: bool = False,
                 observation_readout: bool = False):
        super().__init__()
        init = MemberInit(seed, 0, range(n_members) if members is None else members)
        self.lstm = EnsembleLSTM(n_cells, hidden, init)
        self.fc = EnsembleLinear(hidden, head_hidden, init)
        self.q = EnsembleLinear(head_hidden, N_ACTIONS, init)
        # the current observation straight into the head's hidden layer, a row per (θ, cell): fc(h_k) + S_θ[z_k]
        # (zero at the start, drawn from no generator, so a member starts as one without it)
        n = len(init.generators)
        self.skip = nn.Parameter(torch.zeros(n, n_cells, head_hidden)) if observation_skip else None
        # a readout of the hidden layer per (θ, cell) beside q's: Q_θ(h_k, a) = q(x)_a + x · R_θ[z_k][:, a]
        # (R_θ[z] a [D, A] matrix stored as a row of D·A; zero at the start, drawn from no generator)
        self.readout = nn.Parameter(torch.zeros(n, n_cells, head_hidden * N_ACTIONS)) if observation_readout else None

    def hidden_layer(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The head's hidden layer relu(fc(h_k) (+ S_θ[z_k])) [Θ, B, T, D] of summaries h [Θ, B, T, H]."""
        x = self.fc(h)
        if self.skip is not None:
            x = x + per_theta_lookup(self.skip, z)
        return torch.relu(x)

    def forward(self, z: torch.Tensor, state: LSTMState | None = None,
                steps: torch.Tensor | None = None, at: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """z [Θ, B, T] free-cell indices; returns (Q [Θ, B, T, A], state). ``steps`` [Θ, B] (the steps of
        each sequence that matter, see :class:`~inference.shared.SharedLSTM`): a per-θ ensemble computes
        every step anyway, and returns no state (None), as a shared network does. ``at`` [Θ, B, T]: the
        cells the skip and the readout read instead of z (the true cells in training, ``drqn.skip_position``)."""
        h, state = self.lstm(z, state)
        return self.head(h, z if at is None else at), (None if steps is not None else state)

    def head(self, h: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
        """Q [Θ, B, T, A] of LSTM outputs h [Θ, B, T, H] whose last observations are ``at`` [Θ, B, T]."""
        x = self.hidden_layer(h, at)
        return with_readout(self.q(x), x, self.readout, at)

    def states(self, z: torch.Tensor, steps: torch.Tensor | None = None) -> LSTMState:
        """The LSTM's state (h, c) [Θ, B, T, H] after each step of z [Θ, B, T] (gradients through h alone, see
        :func:`lstm_states`; a per-θ ensemble computes every step whatever ``steps``): :meth:`head` of h is
        :meth:`forward`'s Q."""
        return self.lstm.states(z)



class Predictor(nn.Module):
    """Prediction model (I): F_θ(Z_0:r-1, a_r-1) for every member θ (initial values from ``stream`` 1;
    the bank's blind predictor uses 2, so the two never start alike).

    The LSTM summarises the observations only (actions are unobserved at inference); the action enters
    the heads, so the prediction for every candidate action comes from one summary.
    """

    def __init__(self, n_members: int, n_cells: int, hidden: int = PREDICTOR_HIDDEN, head_hidden: int = HEAD_HIDDEN,
                 seed: int = 0, members: Sequence[int] | None = None, stream: int = 1, observation_skip: bool = False):
        super().__init__()
        init = MemberInit(seed, stream, range(n_members) if members is None else members)
        self.lstm = EnsembleLSTM(n_cells, hidden, init)
        self.fc = EnsembleLinear(hidden, head_hidden, init)
        self.action_embedding = init.uniform((N_ACTIONS + 1, head_hidden), 1.0 / math.sqrt(hidden))
        self.categorical = EnsembleLinear(head_hidden, n_cells, init)
        self.mean = EnsembleLinear(head_hidden, 2, init)
        self.end_fc = EnsembleLinear(hidden, head_hidden, init)
        self.end = EnsembleLinear(head_hidden, 1, init)
        # the summary's last observation z_k straight into both hidden layers, a row per (θ, cell) [Θ, F+1, 2D]
        # (fc's D, then end_fc's; row F: before any observation); zero at the start, drawn from no generator
        n = len(init.generators)
        self.skip = nn.Parameter(torch.zeros(n, n_cells + 1, 2 * head_hidden)) if observation_skip else None

    def forward(self, z: torch.Tensor, state: LSTMState | None = None,
                steps: torch.Tensor | None = None) -> tuple[torch.Tensor, LSTMState | None]:
        """z [Θ, B, T]; returns (summaries h [Θ, B, T, H] of Z_0:k, state); ``steps`` as :class:`DRQN`'s."""
        h, state = self.lstm(z, state)
        return h, (None if steps is not None else state)

    def initial_summary(self, batch: int) -> torch.Tensor:
        """The summary before any observation, [Θ, B, 1, H] (zeros), for predicting z_0."""
        return torch.zeros(self.fc.weight.shape[0], batch, 1, self.lstm.hidden)

    def _features(self, h: torch.Tensor, actions: torch.Tensor | None, z: torch.Tensor | None = None) -> torch.Tensor:
        base = with_observation_rows(self.fc(h), self.skip, z)  # [Θ, B, T, D]
        if actions is None:  # every action slot: [Θ, B, T, A+1, D]
            emb = self.action_embedding[:, None, None]
            return torch.relu(base[..., None, :] + emb)
        n = h.shape[0]
        emb = self.action_embedding[torch.arange(n)[:, None, None], actions]  # [Θ, B, T, D]
        return torch.relu(base + emb)

    def heads(self, h: torch.Tensor, actions: torch.Tensor | None = None,
              z: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictions of z_{k+1} from summaries h [Θ, B, T, H] and a_k: ``actions`` [Θ, B, T] long
        (NO_ACTION for z_0), or None for every slot (adds an axis of A+1 before the last); ``z`` [Θ, B, T]
        each summary's last observation z_k (n_cells before any), which a predictor with the skip needs.
        Returns (categorical logits [..., F], expected (row, col) [..., 2])."""
        x = self._features(h, actions, z)
        return self.categorical(x), self.mean(x)

    def end_logit(self, h: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """Logit [Θ, B, T] of P(the episode ends at step k | Z_0:k) (``z`` as in :meth:`heads`). A hidden
        layer of its own: the end is a conjunction (on the exit cell, every injury of θ rescued) that one
        affine map of the summary fits poorly."""
        return self.end(torch.relu(with_observation_rows(self.end_fc(h), self.skip, z, end=True)))[..., 0]


def with_readout(q: torch.Tensor, x: torch.Tensor, readout: torch.Tensor | None, z: torch.Tensor) -> torch.Tensor:
    """Q [Θ, B, T, A] plus the observation's readout of the hidden layer x [Θ, B, T, D]: Σ_d x_d R_θ[z]_{d,a},
    ``readout`` [Θ, F, D·A] (R_θ[z] row-major, d the slow axis); ``q`` itself without one."""
    if readout is None:
        return q
    rows = per_theta_lookup(readout, z)  # [Θ, B, T, D·A]
    return q + (x.unsqueeze(-2) @ rows.unflatten(-1, (x.shape[-1], q.shape[-1]))).squeeze(-2)


def with_observation_rows(x: torch.Tensor, skip: torch.Tensor | None, z: torch.Tensor | None,
                          end: bool = False) -> torch.Tensor:
    """A predictor's hidden layer ``x`` [Θ, B, T, D] (fc's; ``end``: end_fc's) plus its skip's rows at each
    summary's last observation ``z`` [Θ, B, T] (n_cells: the summary before any), from the per-θ table
    ``skip`` [Θ, F+1, 2D]; ``x`` itself without a skip. A skip needs ``z``."""
    if skip is None:
        return x
    if z is None:
        raise ValueError("a predictor with the observation skip needs each summary's last observation z")
    d = skip.shape[-1] // 2
    return x + per_theta_lookup(skip[..., d:] if end else skip[..., :d], z)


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


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to ``n`` while inside, the previous count restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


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
