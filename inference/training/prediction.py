"""Supervised training of the prediction model (I): the predictor ensemble's losses on whole episodes
(cross-entropy over free cells for ``categorical``, the MSE of eq. (11) on the expected next (row,
col) for ``paper``, a binary cross-entropy for the episode's end), and its fit with a cosine
learning-rate decay. The same code trains the predictor (on π_θ) and the blind predictor (on a
θ-blind agent)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..models import NO_ACTION, Predictor
from .config import PredictorConfig
from .draws import MemberDraws
from .episodes import EpisodeStore


def predictor_losses(predictor: Predictor, batch, cells_rc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-θ losses [Θ] of the predictor on whole episodes: cross-entropy of z_{k+1} given (Z_0:k, a_k)
    (and of z_0), the eq. (11) squared error of the expected (row, col), and the end's BCE."""
    z, actions, _, length, terminated = batch
    n, b, t1 = z.shape
    h, _ = predictor(z, steps=length + 1)  # [Θ, B, T+1, H] summaries of Z_0:k (z_0 .. z_length matter)
    h_prev = torch.cat([predictor.initial_summary(b), h[:, :, :-1]], dim=2)
    acts = torch.cat([torch.full((n, b, 1), NO_ACTION), actions], dim=2)  # [Θ, B, T+1]
    before = predictor.categorical.weight.shape[-1]  # the observation "before any" (n_cells) of h_prev's first
    z_prev = torch.cat([torch.full((n, b, 1), before), z[:, :, :-1]], dim=2)  # each summary's last observation
    logits, mean = predictor.heads(h_prev, acts, z_prev)
    k = torch.arange(t1)
    valid = (k <= length[..., None]).float()  # z_0..z_len
    denom = valid.sum((1, 2))
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), z.reshape(-1), reduction="none").reshape(z.shape)
    mse = ((mean - cells_rc[z]) ** 2).sum(-1)
    end_target = ((k == length[..., None]) & terminated[..., None]).float()
    bce = F.binary_cross_entropy_with_logits(predictor.end_logit(h, z), end_target, reduction="none")
    per = lambda x: (x * valid).sum((1, 2)) / denom  # noqa: E731
    return per(ce), per(mse), per(bce)


class PredictorFit:
    """Gradient steps of a predictor ensemble on a dataset, with the learning rate of step k at
    ``lr · (1 + cos(π k / steps)) / 2``."""

    def __init__(self, model: Predictor, config: PredictorConfig, steps: int, cells_rc: torch.Tensor):
        self.model, self.config, self.steps, self.cells_rc = model, config, steps, cells_rc
        self.opt = torch.optim.Adam(model.parameters(), lr=config.lr)

    def step(self, data: EpisodeStore, step: int, draws: MemberDraws,
             rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """One step (on θ ``rows`` of ``data``, default all: the model then serves those θ); returns the
        losses per θ by name."""
        for g in self.opt.param_groups:
            g["lr"] = float(self.config.lr * 0.5 * (1 + np.cos(np.pi * step / self.steps)))
        ce, mse, bce = predictor_losses(self.model, data.sample(self.config.step_batch, draws, rows=rows), self.cells_rc)
        self.opt.zero_grad(set_to_none=True)
        (ce + self.config.paper_weight * mse + bce).sum().backward()
        self.opt.step()
        return {"predictor_ce": ce.detach().numpy(), "predictor_mse": mse.detach().numpy(),
                "predictor_end_bce": bce.detach().numpy()}
