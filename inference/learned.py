"""Method ``learned`` (the paper's eq. 13) and agent ``drqn``, both from a model bank.

For every configuration θ the posterior factor of step r is

    Σ_a ϑ_θ(Z_r | Z_0:r-1, a) π_θ(a | h_r-1) · (1 - P_θ(end at r-1 | Z_0:r-1))

with the behaviour model (II) π_θ = softmax(η Q_θ) of eq. (8)-(9) from the DRQN, and the prediction
model (I) ϑ_θ from the predictor: ``categorical`` (a softmax over free cells, a proper likelihood of
Z_r) or ``paper`` (eq. 12: softmax over actions of -ξ ‖Z_r - F_θ(Z_0:r-1, a)‖₂ on the expected
(row, col) of eq. 11). With recorded actions the sum is replaced by the recorded a. The end head
models how the episode stops (the exact filter's terminal states). Nothing here reads ground truth.

``behaviour="uniform"`` weights the unobserved action uniformly instead of by π_θ; with the bank's
behaviour-blind predictor (``predictor="blind"``) that is the ``trajectory`` baseline, with the
predictor trained on π_θ it is the ablation ``trajectory-pi`` (see :mod:`inference.trajectory`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from recorder import Scenario
from recorder.agents import register_agent
from recorder.agents import boltzmann, log_boltzmann
from recorder.env import sample_categorical

from .bank import LIKELIHOODS, Bank, load_bank
from .methods import register_method
from .models import DRQN, N_ACTIONS, NO_ACTION, LSTMState, flush_denormal, take_members
from .shared import as_members, is_shared


@dataclass(frozen=True)
class LearnedState:
    """Per (θ, recording): both LSTM states and what the next step needs from the summary of Z_0:k: the
    first layer of the prediction heads (before the action enters), the end logit and Q_θ(h_k, ·) (the
    DRQN's parts are None with a uniform behaviour model). The LSTM states are recordings-major; the
    heads' outputs put recordings last (a transposed ``baddbmm`` of weights [Θ, out, in]), so the
    reductions over cells and actions run over contiguous rows."""

    q_state: LSTMState | None  # [Θ, R, H] each
    p_state: LSTMState
    base: torch.Tensor  # [Θ, D, R] fc(summary)
    end_logit: torch.Tensor  # [Θ, R] logit of P(the episode ends at step k | Z_0:k)
    q: torch.Tensor | None  # [Θ, A, R]
    log_pi: np.ndarray | None = None  # [Θ, R, A] float64: log π_θ(a | h_k) of ``q`` (eq. 8), once per step


def _t(x: torch.Tensor) -> torch.Tensor:
    """[Θ, in, out] weights (or [Θ, 1, out] biases) -> [Θ, out, in] (or [Θ, out, 1]), contiguous."""
    return x.detach().transpose(1, 2).contiguous()


_CACHE_ROWS = 8192  # θ × recordings per replayed block, see LearnedMethod.max_block
_FLAT_GATHER = 16  # recordings from which _Cell gathers from its flat table


class _Cell:
    """One step of an :class:`~inference.models.EnsembleLSTM` on free-cell inputs: the input's W_ih row
    and the bias come from one table lookup, the recurrence is one ``baddbmm`` (none from the zero
    state) accumulating into the looked-up rows in place. Gates are stored in the order (i, f, o, g),
    so one sigmoid covers all four: g's columns are stored doubled and tanh(x) = 2 σ(2x) - 1 (torch's
    tanh costs ~6x its sigmoid per element on a 2-core AMD EPYC: 2.9 against 0.46 ns at [32, 256, 64])."""

    def __init__(self, lstm):
        hd = lstm.hidden
        order = torch.cat([torch.arange(0, 2 * hd), torch.arange(3 * hd, 4 * hd), torch.arange(2 * hd, 3 * hd)])
        scale = torch.ones(4 * hd)
        scale[3 * hd:] = 2.0  # g's pre-activation doubled (exact in floating point)
        table = (lstm.w_x + lstm.bias).detach()[..., order] * scale  # [Θ, F, 4H]
        n_theta, n_free, _ = table.shape
        # many recordings: rows θ·F + z of the flat table, a gather of whole rows along dim 0 (index_select
        # along dim 1 of [Θ, F, 4H] was 5x slower at 256 recordings); a few: along dim 1, which costs
        # fewer small ops
        self.table = table.reshape(n_theta * n_free, 4 * hd).contiguous()  # [Θ·F, 4H]
        self.table3 = self.table.view(n_theta, n_free, 4 * hd)  # [Θ, F, 4H], the same memory
        self.row0 = (torch.arange(n_theta) * n_free)[:, None]  # [Θ, 1]
        self.w_h = (lstm.w_h.detach()[..., order] * scale).contiguous()  # [Θ, H, 4H]
        self.table3_np, self.w_h_np = self.table3.numpy(), self.w_h.numpy()  # the same memory
        self.hidden = hd

    def __call__(self, z: torch.Tensor, state: LSTMState | None) -> LSTMState:
        hd = self.hidden
        if len(z) < _FLAT_GATHER:
            g = self.table3.index_select(1, z)  # [Θ, R, 4H]
        else:
            g = self.table.index_select(0, (self.row0 + z).reshape(-1)).view(self.row0.shape[0], len(z), 4 * hd)
        if state is not None:
            g = g.baddbmm_(state[0], self.w_h)
        return self._gates(g, state)

    def one(self, z: int, state: LSTMState | None) -> LSTMState:
        """The step of one recording at input ``z``: the recurrence's product by numpy's matmul (see
        :class:`_OneLayout`), plus the table's row; the gates by :meth:`_gates_one`."""
        if state is None:
            return self._gates_one(self.table3_np[:, z: z + 1], None)  # [Θ, 1, 4H], a view: read, never written
        g = np.matmul(state[0].numpy(), self.w_h_np)  # [Θ, 1, 4H]
        g += self.table3_np[:, z: z + 1]
        return self._gates_one(g, state[1].numpy())

    def _gates_one(self, g: np.ndarray, c_prev: np.ndarray | None) -> LSTMState:
        """:meth:`_gates` of one recording in numpy, with numpy's tanh (g's columns hold 2g): on [Θ, 1, 4H]
        torch's per-call cost outweighs the arithmetic (21 against 31 µs at H = 64, 17 against 28 at 32)."""
        hd = self.hidden
        s = np.tanh(g[..., : 3 * hd] * np.float32(0.5))  # σ(x) = (1 + tanh(x / 2)) / 2 of i, f, o: no overflow
        s *= np.float32(0.5)
        s += np.float32(0.5)
        c = np.tanh(g[..., 3 * hd:] * np.float32(0.5))
        c *= s[..., :hd]
        if c_prev is not None:
            c += s[..., hd: 2 * hd] * c_prev
        h = np.tanh(c)
        h *= s[..., 2 * hd:]
        return torch.from_numpy(h), torch.from_numpy(c)

    def _gates(self, g: torch.Tensor, state: LSTMState | None) -> LSTMState:
        hd = self.hidden
        s = torch.sigmoid(g)  # i, f, o and σ(2 g)
        i = s[..., :hd]
        c = torch.mul(s[..., 3 * hd:], i).mul_(2).sub_(i)  # i tanh(g) = i (2 σ(2g) - 1)
        if state is not None:
            c = c.addcmul_(s[..., hd: 2 * hd], state[1])
        o = s[..., 2 * hd: 3 * hd]
        return torch.mul(c, 2).sigmoid_().mul_(o).mul_(2).sub_(o), c  # o tanh(c)


def _logsumexp(x: np.ndarray) -> np.ndarray:
    """log Σ exp over the last axis of finite ``x`` (a new array)."""
    top = x.max(axis=-1, keepdims=True)
    total = np.exp(x - top).sum(axis=-1)
    return np.log(total, out=total) + top[..., 0]


class _OneLayout:
    """The heads' weights for one recording, as the bank's modules hold them ([Θ, in, out], biases
    [Θ, 1, out]), as numpy arrays: the state multiplies each matrix as one row ([Θ, 1, in] @ [Θ, in,
    out]) with numpy's matmul. At one recording torch's ``baddbmm`` (MKL) took ~2x numpy's time on
    these shapes, and the batched layout ([Θ, out, in] @ [Θ, in, R]) ~6x."""

    def __init__(self, pred, drqn):
        w = lambda t: t.detach().contiguous().numpy()  # noqa: E731
        self.head_w = np.concatenate([w(pred.fc.weight), w(pred.end_fc.weight)], axis=2)  # [Θ, H, 2D]
        self.head_b = np.concatenate([w(pred.fc.bias), w(pred.end_fc.bias)], axis=2)  # [Θ, 1, 2D]
        self.end_w, self.end_b = w(pred.end.weight), w(pred.end.bias)  # [Θ, D, 1], [Θ, 1, 1]
        self.emb = w(pred.action_embedding[:, :N_ACTIONS])  # [Θ, A, D]
        self.cat_w, self.cat_b = w(pred.categorical.weight), w(pred.categorical.bias)  # [Θ, D, F], [Θ, 1, F]
        self.mean_w, self.mean_b = w(pred.mean.weight), w(pred.mean.bias)  # [Θ, D, 2], [Θ, 1, 2]
        self.head_skip = None if pred.skip is None else w(pred.skip)  # [Θ, F+1, 2D]: the observation's rows
        if drqn is not None:
            self.q_fc_w, self.q_fc_b = w(drqn.fc.weight), w(drqn.fc.bias)  # [Θ, H, D], [Θ, 1, D]
            self.q_out_w, self.q_out_b = w(drqn.q.weight), w(drqn.q.bias)  # [Θ, D, A], [Θ, 1, A]
            self.q_skip = None if drqn.skip is None else w(drqn.skip)  # [Θ, F, D]: the observation's rows
            r = drqn.readout  # [Θ, F, D·A] as [Θ, F, D, A]: the observation's readout of the hidden layer
            self.q_readout = None if r is None else w(r).reshape(*r.shape[:2], -1, N_ACTIONS)

    @staticmethod
    def affine(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        """x [Θ, N, in] @ w [Θ, in, out] + b [Θ, 1, out], a new array."""
        y = np.matmul(x, w)
        y += b
        return y


PREDICTORS = ("policy", "blind")  # trained on trajectories of π_θ, or of the θ-blind explorer
BEHAVIOURS = ("boltzmann", "uniform")
_NAMES = {("policy", "boltzmann"): "learned", ("blind", "uniform"): "trajectory",
          ("policy", "uniform"): "trajectory-pi"}


class LearnedMethod:
    """Eq. (13) with the DRQN behaviour model (or uniform actions) and an LSTM prediction model of a
    :class:`Bank`: ``predictor`` ``"policy"`` (trained on π_θ) or ``"blind"`` (trained on the explorer)."""

    def __init__(self, scenario: Scenario, bank: Bank, eta: float | None = None, likelihood: str | None = None,
                 xi: float | None = None, predictor: str = "policy", behaviour: str = "boltzmann"):
        if predictor not in PREDICTORS:
            raise ValueError(f"predictor {predictor!r}: choose one of {', '.join(PREDICTORS)}")
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"--behaviour {behaviour!r}: choose one of {', '.join(BEHAVIOURS)}")
        self.name, self.behaviour = _NAMES[predictor, behaviour], behaviour
        self.scenario, self.bank = scenario, bank
        self.eta = bank.eta if eta is None else float(eta)
        self.likelihood = bank.likelihood if likelihood is None else likelihood
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"--likelihood {self.likelihood!r}: choose one of {', '.join(LIKELIHOODS)}")
        self.xi = bank.xi if xi is None else float(xi)
        self._rc = torch.from_numpy(scenario.world.cells_rc).float()  # [F, 2]
        self._drqn = None if behaviour == "uniform" else bank.drqn  # None: π_θ uniform
        self._pred = bank.predictor if predictor == "policy" else bank.blind
        self._log_uniform = -float(np.log(N_ACTIONS))
        # recordings replayed at once (run_batch splits larger blocks): the step's [Θ, R, 4H] gates and
        # products stay in cache up to Θ · R ≈ 8192. Measured at one thread, recording-steps/s: rescue
        # (32 θ) 9.2-9.8k at R = 256 against 7.0-7.2k at 1024; hundred (128 θ) 1176 at 64, 911 at 256.
        self.max_block = max(8, _CACHE_ROWS // scenario.n_theta)
        self._build()

    @property
    def provenance(self) -> dict:
        """The bank folder, its weights' sha256, the likelihood and ξ (see :func:`~inference.methods.method_provenance`)."""
        return {"bank": str(self.bank.path), "bank_sha256": str(self.bank.meta["weights_sha256"]),
                "likelihood": self.likelihood, "xi": self.xi}

    def _build(self) -> None:
        """Per-step weights in the layout the filter uses (float32, [Θ, out, in], heads fused)."""
        pred = self._pred
        with torch.no_grad():
            self._p_cell = _Cell(pred.lstm)
            self._d = pred.fc.weight.shape[-1]
            self._head_w = torch.cat([_t(pred.fc.weight), _t(pred.end_fc.weight)], dim=1)  # [Θ, 2D, H]
            self._head_b = torch.cat([_t(pred.fc.bias), _t(pred.end_fc.bias)], dim=1)  # [Θ, 2D, 1]
            self._end_w, self._end_b = _t(pred.end.weight), _t(pred.end.bias)  # [Θ, 1, D], [Θ, 1, 1]
            self._emb = _t(pred.action_embedding[:, :N_ACTIONS])[..., None]  # [Θ, D, A, 1]
            self._cat_w, self._cat_b = _t(pred.categorical.weight), _t(pred.categorical.bias)  # [Θ, F, D]
            self._mean_w, self._mean_b = _t(pred.mean.weight), _t(pred.mean.bias)  # [Θ, 2, D]
            self._head_skip = None if pred.skip is None else pred.skip.detach().contiguous()  # [Θ, F+1, 2D]
            if self._drqn is not None:
                self._q_cell = _Cell(self._drqn.lstm)
                self._q_fc = (_t(self._drqn.fc.weight), _t(self._drqn.fc.bias))
                self._q_out = (_t(self._drqn.q.weight), _t(self._drqn.q.bias))  # [Θ, A, D]
                skip = self._drqn.skip
                self._q_skip = None if skip is None else skip.detach().contiguous()  # [Θ, F, D]
                readout = self._drqn.readout  # [Θ, F, D·A] as [Θ, F, D, A]
                self._q_readout = None if readout is None else readout.detach().unflatten(-1, (-1, N_ACTIONS))
            self._one = _OneLayout(pred, self._drqn)

    def _advance(self, state: LearnedState | None, z: np.ndarray) -> LearnedState:
        """Both LSTMs one observation on, and the parts of the heads that do not depend on z_{k+1}."""
        zt = torch.from_numpy(np.asarray(z, dtype=np.int64))
        p_state = self._p_cell(zt, None if state is None else state.p_state)
        y = torch.baddbmm(self._head_b, self._head_w, p_state[0].transpose(1, 2))  # [Θ, 2D, R]: fc and end_fc together
        if self._head_skip is not None:  # the observation's rows of both hidden layers
            y += self._head_skip[:, zt].transpose(1, 2)
        base = y[:, : self._d]
        end_logit = torch.baddbmm(self._end_b, self._end_w, y[:, self._d:].relu_())[:, 0]  # [Θ, R]
        if self._drqn is None:
            return LearnedState(None, p_state, base, end_logit, None)
        q_state = self._q_cell(zt, None if state is None else state.q_state)
        hq = torch.baddbmm(self._q_fc[1], self._q_fc[0], q_state[0].transpose(1, 2))  # [Θ, D, R]
        if self._q_skip is not None:  # the observation's row of the head's hidden layer
            hq += self._q_skip[:, zt].transpose(1, 2)
        hq = hq.relu_()
        q = torch.baddbmm(self._q_out[1], self._q_out[0], hq)  # [Θ, A, R]
        if self._q_readout is not None:  # x · R_θ[z]: [Θ, R, 1, D] @ [Θ, R, D, A]
            q += (hq.transpose(1, 2).unsqueeze(2) @ self._q_readout[:, zt]).squeeze(2).transpose(1, 2)
        log_pi = log_boltzmann(q.double().numpy().transpose(0, 2, 1), self.eta)  # eq. 8's one home, [Θ, R, A]
        return LearnedState(q_state, p_state, base, end_logit, q, log_pi)

    def _advance_one(self, state: LearnedState | None, z: int) -> LearnedState:
        """:meth:`_advance` of one recording (the live view's step), the products as rows by numpy's
        matmul (:class:`_OneLayout`); the state's tensors are views of what the products wrote. The
        products sum in another order than the batched ``baddbmm`` (float32 rounding)."""
        one, affine = self._one, _OneLayout.affine
        p_state = self._p_cell.one(z, None if state is None else state.p_state)
        y = affine(p_state[0].numpy(), one.head_w, one.head_b)  # [Θ, 1, 2D]: fc and end_fc together
        if one.head_skip is not None:
            y += one.head_skip[:, z][:, None]
        end_logit = affine(np.maximum(y[..., self._d:], 0), one.end_w, one.end_b)[..., 0]  # [Θ, 1]
        base = torch.from_numpy(y[..., : self._d]).transpose(1, 2)  # [Θ, D, 1]
        if self._drqn is None:
            return LearnedState(None, p_state, base, torch.from_numpy(end_logit), None)
        q_state = self._q_cell.one(z, None if state is None else state.q_state)
        hq = affine(q_state[0].numpy(), one.q_fc_w, one.q_fc_b)  # [Θ, 1, D]
        if one.q_skip is not None:
            hq += one.q_skip[:, z][:, None]
        q = affine(np.maximum(hq, 0, out=hq), one.q_out_w, one.q_out_b)  # [Θ, 1, A]
        if one.q_readout is not None:
            q += np.matmul(hq, one.q_readout[:, z])  # [Θ, 1, D] @ [Θ, D, A]
        log_pi = log_boltzmann(q.astype(np.float64), self.eta)  # [Θ, 1, A]
        return LearnedState(q_state, p_state, base, torch.from_numpy(end_logit), torch.from_numpy(q).transpose(1, 2), log_pi)

    def _log_pred_one(self, base: torch.Tensor, z: int) -> np.ndarray:
        """:meth:`_log_pred` of one recording [Θ, A] in numpy, the heads' products as rows (:class:`_OneLayout`)."""
        one = self._one
        x = base.numpy().transpose(0, 2, 1) + one.emb  # [Θ, A, D]
        x = np.maximum(x, 0, out=x)
        if self.likelihood == "categorical":
            logits = _OneLayout.affine(x, one.cat_w, one.cat_b)  # [Θ, A, F]
            return logits[..., z] - _logsumexp(logits)
        mean = _OneLayout.affine(x, one.mean_w, one.mean_b)  # [Θ, A, 2]
        dist = torch.linalg.vector_norm(torch.from_numpy(mean) - self._rc[z], dim=2)  # [Θ, A]
        return torch.log_softmax(-self.xi * dist, dim=1).numpy()  # eq. (12): normalised over actions

    def _step_one(self, state: LearnedState, z: int, action: int | None) -> np.ndarray:
        """log P(z_{k+1} (, a_k) | Z_0:k, θ) [1, Θ] of one recording: :meth:`step`'s terms, float32, in
        numpy (torch's per-call cost is most of the time on arrays of Θ × A)."""
        log_pred = self._log_pred_one(state.base, z)  # (I) [Θ, A]
        if state.log_pi is None:
            joint = log_pred + np.float32(self._log_uniform)
        else:  # (II) eq. (8)-(9), in float32 as in step
            joint = log_pred + state.log_pi[:, 0].astype(np.float32)
        ll = _logsumexp(joint) if action is None else joint[:, action]
        ll -= np.logaddexp(np.float32(0), state.end_logit.numpy()[:, 0])  # log σ(-end logit): not ended at k
        return ll.astype(np.float64)[None]

    def _log_pred(self, base: torch.Tensor, z: np.ndarray) -> torch.Tensor:
        """log ϑ_θ(z | Z_0:k, a) [Θ, A, R] for the 4 actions, from the heads' first layer ``base`` [Θ, D, R]."""
        n, d, r = base.shape
        x = torch.add(base[:, :, None], self._emb).relu_().reshape(n, d, N_ACTIONS * r)  # [Θ, D, A·R]
        zt = torch.from_numpy(np.asarray(z, dtype=np.int64)).repeat(N_ACTIONS)  # [A·R]
        if self.likelihood == "categorical":
            logits = torch.baddbmm(self._cat_b, self._cat_w, x)  # [Θ, F, A·R]
            top = logits.amax(dim=1, keepdim=True)
            lse = torch.sub(logits, top).exp_().sum(dim=1).log_().add_(top[:, 0])  # [Θ, A·R]
            picked = logits.gather(1, zt[None, None].expand(n, 1, -1))[:, 0]
            return picked.sub_(lse).reshape(n, N_ACTIONS, r)
        mean = torch.baddbmm(self._mean_b, self._mean_w, x)  # [Θ, 2, A·R]
        dist = torch.linalg.vector_norm(mean - self._rc[zt].T[None], dim=1).reshape(n, N_ACTIONS, r)
        return torch.log_softmax(-self.xi * dist, dim=1)  # eq. (12): normalised over actions

    def start(self, z0: np.ndarray) -> tuple[LearnedState, np.ndarray]:
        with torch.inference_mode(), flush_denormal():
            state = self._advance_one(None, int(z0[0])) if len(z0) == 1 else self._advance(None, z0)
            if self.likelihood == "categorical":  # log P(z_0 | θ) from the summary before any observation
                before = torch.full((self.scenario.n_theta, len(z0), 1), self.scenario.world.n_free)  # no observation yet
                logits, _ = self._pred.heads(self._pred.initial_summary(len(z0)), z=before)  # [Θ, R, 1, A+1, F]
                logp = torch.log_softmax(logits[:, :, 0, NO_ACTION], dim=-1)  # [Θ, R, F]
                ll = logp.gather(-1, torch.from_numpy(np.asarray(z0, dtype=np.int64))[None, :, None]
                                 .expand(logp.shape[0], -1, 1))[..., 0]
            else:
                ll = torch.zeros(self.scenario.n_theta, len(z0))
        return state, ll.T.double().numpy()

    def step(self, state: LearnedState, z_next: np.ndarray, action: np.ndarray | None) -> tuple[LearnedState, np.ndarray]:
        if len(z_next) == 1:  # one recording (a live session): products as rows, fewer calls
            z = int(z_next[0])
            with torch.inference_mode(), flush_denormal():
                ll = self._step_one(state, z, None if action is None else int(action[0]))
                return self._advance_one(state, z), ll
        with torch.inference_mode(), flush_denormal():
            log_pred = self._log_pred(state.base, z_next)  # (I) [Θ, R, A]
            log_pi = self._log_behaviour(state.log_pi, log_pred)  # (II) eq. (8)-(9)
            joint = log_pred + log_pi  # [Θ, A, R]
            if action is None:
                ll = torch.logsumexp(joint, dim=1)  # eq. (13): the unobserved action marginalised
            else:
                a = torch.from_numpy(np.asarray(action, dtype=np.int64))
                ll = joint.gather(1, a[None, None].expand(joint.shape[0], 1, -1))[:, 0]
            ll = ll + torch.nn.functional.logsigmoid(-state.end_logit)  # not ended at k
            new_state = self._advance(state, z_next)
        return new_state, ll.T.double().numpy()

    def _log_behaviour(self, log_pi: np.ndarray | None, like: torch.Tensor) -> torch.Tensor:
        """log π_θ(a | h_k) [Θ, A, R] float32 from the state's ``log_pi`` [Θ, R, A], or uniform (shaped ``like``)."""
        if log_pi is None:
            return torch.full_like(like, self._log_uniform)
        return torch.from_numpy(np.ascontiguousarray(log_pi.transpose(0, 2, 1))).float()

    def action_probs(self, state: LearnedState) -> np.ndarray:
        if state.log_pi is None:
            return np.full((state.base.shape[2], self.scenario.n_theta, N_ACTIONS), 1.0 / N_ACTIONS)
        return np.exp(state.log_pi).transpose(1, 0, 2)  # [R, Θ, A]: softmax(η Q), eq. (8)

    def end(self, state: LearnedState, terminated: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            logit = state.end_logit.double()  # [Θ, R]
            term = torch.from_numpy(np.asarray(terminated, dtype=bool))[None]
            ll = torch.where(term, torch.nn.functional.logsigmoid(logit), torch.nn.functional.logsigmoid(-logit))
        return ll.T.numpy()

    def select(self, state: LearnedState, rows) -> LearnedState:
        sel = lambda t: None if t is None else t[:, rows]  # noqa: E731
        last = lambda t: None if t is None else t[..., rows]  # noqa: E731
        q_state = None if state.q_state is None else (sel(state.q_state[0]), sel(state.q_state[1]))
        return LearnedState(q_state, (sel(state.p_state[0]), sel(state.p_state[1])), last(state.base),
                            last(state.end_logit), last(state.q), None if state.log_pi is None else state.log_pi[:, rows])


def make_learned(scenario: Scenario, eta: float | None = None, bank: Path | str | None = None,
                 likelihood: str | None = None, xi: float | None = None, behaviour: str = "boltzmann",
                 **_) -> LearnedMethod:
    """Factory of method ``learned``: ``bank`` folder (None: the bank shipped for the scenario);
    ``behaviour="uniform"`` gives the ablation ``trajectory-pi``."""
    return LearnedMethod(scenario, load_bank(bank, scenario), eta=eta, likelihood=likelihood, xi=xi,
                         behaviour=behaviour)


DRQN_MODES = ("boltzmann", "greedy", "epsilon", "epsilon-boltzmann")


class DrqnAgent:
    """A simulated human acting by the DRQN, which sees only the observations: by π_θ(a | h) =
    softmax(η Q_θ(h, ·)) (``boltzmann``, the paper's test setting), by argmax Q_θ (``greedy``), or
    ε-greedily (``epsilon``: with the step's uniform u < ε the action ⌊4u/ε⌋, else the argmax), or with
    ``epsilon-boltzmann`` the same uniform actions and else a draw from softmax(η Q_θ) (with u rescaled). The
    DRQN is a bank's (``bank``) or, during training, the ensemble being trained (``model``), whose
    members are the θ ``members`` (default: every θ, in order)."""

    name = "drqn"

    def __init__(self, scenario: Scenario, eta: float | None = None, bank: Path | str | None = None, *,
                 model: DRQN | None = None, mode: str = "boltzmann", epsilon: float = 0.0,
                 members: np.ndarray | None = None):
        if mode not in DRQN_MODES:
            raise ValueError(f"drqn agent mode {mode!r}: choose one of {', '.join(DRQN_MODES)}")
        self.scenario, self.mode, self.epsilon = scenario, mode, float(epsilon)
        if model is None:
            b = load_bank(bank, scenario)
            model, eta = b.drqn, b.eta if eta is None else eta
        self.model = model
        self.members = np.arange(scenario.n_theta) if members is None else np.asarray(members, dtype=np.int64)
        self.eta = None if eta is None else float(eta)
        if mode in ("boltzmann", "epsilon-boltzmann") and self.eta is None:
            raise ValueError("a drqn agent acting by softmax(η Q) needs η")

    def begin(self, thetas: np.ndarray):
        thetas = np.asarray(thetas, dtype=np.int64)
        n = len(thetas)
        shape, members = _member_layout(thetas, self.members)
        if members is not None:
            model = take_members(as_members(self.model), torch.from_numpy(members))
        elif is_shared(self.model):  # what θ adds to its layers, formed once for the episodes, not at every step
            with torch.inference_mode():
                model = self.model.stepper()
        else:
            model = self.model
        state = None

        def act(z: np.ndarray, rescued: np.ndarray, u: np.ndarray) -> np.ndarray:
            nonlocal state
            with torch.inference_mode(), flush_denormal():
                zt = torch.from_numpy(np.asarray(z, dtype=np.int64)).reshape(*shape, 1)
                q, state = model(zt, state)
            q = q[:, :, 0].reshape(n, N_ACTIONS).double().numpy()
            if self.mode == "greedy":
                return q.argmax(-1)
            if self.mode == "boltzmann":
                return sample_categorical(boltzmann(q, self.eta), u)
            explore = u < self.epsilon
            uniform = np.minimum((u / max(self.epsilon, 1e-12) * N_ACTIONS).astype(np.int64), N_ACTIONS - 1)
            if self.mode == "epsilon":
                return np.where(explore, uniform, q.argmax(-1))
            rest = np.clip((u - self.epsilon) / max(1.0 - self.epsilon, 1e-12), 0.0, 1.0 - 1e-12)
            return np.where(explore, uniform, sample_categorical(boltzmann(q, self.eta), rest))

        return act


def _member_layout(thetas: np.ndarray, members: np.ndarray) -> tuple[tuple[int, int], np.ndarray | None]:
    """How a batch of episodes maps onto the ensemble's members (their θ ``members``): ([members, per
    member], member index or None for all members in order). θ-major batches with the same count per
    member (training's layout) run as [Θ, B] on the ensemble itself; any other batch as one member per
    episode."""
    n, m = len(thetas), len(members)
    if n and n % m == 0 and np.array_equal(thetas, np.repeat(members, n // m)):
        return (m, n // m), None
    position = np.full(int(max(members.max(), thetas.max(initial=0))) + 1, -1)
    position[members] = np.arange(m)
    index = position[thetas]
    if (index < 0).any():
        raise ValueError(f"θ {int(thetas[index < 0][0])} is not a member of this DRQN ensemble")
    return (n, 1), index


register_method("learned", make_learned)
register_agent("drqn", DrqnAgent)
