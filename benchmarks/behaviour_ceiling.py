"""How near a bank's DRQN *architecture* can come to the simulated person, taught the person's own policy:
the ceiling of any reward-trained DRQN of that shape, and so whether a behaviour model's gap is in what
reinforcement learning finds or in what the network can represent from the readings alone.

The bank's DRQN (as trained, shared or per θ) is fitted further, by supervision, to the planner's
π*_θ = softmax(η Q*_θ(z_k, m_k)) along planner episodes of every θ (``--loss pi``: the cross-entropy of
softmax(η Q_θ(h_k)) to π*, what inference reads; ``--loss q``: the squared error of Q_θ(h_k) to Q*). The
person acts on the rescued set m_k it knows; the DRQN sees only the readings, so even a perfect fit of this
kind keeps what the readings leave unsure. The planner here is a teacher for a diagnostic, never part of
the learned method. ``--teacher empirical`` fits to softmax(η Q_emp) instead, the value of the empirical MDP
of the bank's own training replay (its checkpoint; :func:`inference.training.distill.empirical_q`), the
teacher ``drqn.distill_steps`` trains with (along planner episodes here, to compare the two teachers alike).
The fitted DRQN goes into a copy of the bank (its predictors kept), which
``learned_quality.py`` or ``shared_model.py``'s scoring reads like any bank.

Usage: python benchmarks/behaviour_ceiling.py --scenario FILE --bank DIR --out DIR [--loss pi|q] [--teacher planner|empirical]
       [--steps 3000]
       [--episodes 16] [--seed 4242]
then   python benchmarks/learned_quality.py --scenario FILE --bank OUT --episodes 1 --agents planner
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from inference.bank import (META_FILE, WEIGHTS_FILE, ensembles, load_bank, read_model_files, read_torch_checkpoint,
                            write_model_files)
from inference.shared import serving
from inference.training.distill import empirical_q, teacher_pi
from inference.training.episodes import run_episodes
from recorder import load_scenario
from recorder.agents import PlannerAgent, planner_q


def fit_to_person(scenario, bank, loss: str, steps: int, episodes: int, seed: int, theta_batch: int = 32,
                  batch: int = 8, lr: float = 1e-3, teacher: np.ndarray | None = None) -> list[float]:
    """Fit ``bank.drqn`` (as trained) in place to the planner's policy (or to softmax(η ``teacher``), a Q
    [Θ, M, F, A] read like the planner's at the reading and rescued set); returns the loss every 100 steps."""
    ep = run_episodes(scenario, PlannerAgent(scenario, bank.eta), episodes, 0, seed)
    q_star = torch.tensor(planner_q(scenario) if teacher is None else teacher, dtype=torch.float32)  # [Θ, M, F, A]
    theta = torch.arange(scenario.n_theta)[:, None, None]
    z, rescued = torch.from_numpy(ep.z).long(), torch.from_numpy(ep.rescued).long()
    target = q_star[theta, rescued, z]  # [Θ, B, T+1, A]: the person's Q at its reading and rescued set
    length = torch.from_numpy(ep.length).long()
    drqn = bank.drqn.train().requires_grad_(True)
    opt = torch.optim.Adam(drqn.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    shared = getattr(drqn, "shared", False)
    log = []
    for step in tqdm(range(steps), desc=f"fit {scenario.name}", unit="step", mininterval=5):
        rows = np.sort(rng.choice(scenario.n_theta, min(theta_batch, scenario.n_theta), replace=False)) if shared else None
        r = torch.arange(scenario.n_theta) if rows is None else torch.from_numpy(rows)
        idx = torch.from_numpy(rng.integers(0, episodes, (len(r), batch)))
        zb, tb, lb = z[r[:, None], idx], target[r[:, None], idx], length[r[:, None], idx]
        with serving((drqn,), rows):
            q, _ = drqn(zb, steps=lb + 1)
        seen = torch.isfinite(tb)  # the teacher's tried actions (all of them for the planner's)
        valid = ((torch.arange(zb.shape[-1]) < lb[..., None]) & seen.any(-1)).float()  # the acted steps
        if loss == "pi":
            per = -(teacher_pi(tb, bank.eta) * F.log_softmax(bank.eta * q, -1)).sum(-1)
        else:
            per = torch.where(seen, (q - tb.nan_to_num(neginf=0.0)) ** 2, 0.0).sum(-1) / seen.sum(-1).clamp(min=1)
        value = (per * valid).sum() / valid.sum()
        opt.zero_grad(set_to_none=True)
        value.backward()
        opt.step()
        if step % 100 == 0 or step == steps - 1:
            log.append(value.item())
    drqn.eval().requires_grad_(False)
    return log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="rescue")
    parser.add_argument("--bank", required=True, help="bank folder whose DRQN is fitted (not changed)")
    parser.add_argument("--out", required=True, help="folder of the copy with the fitted DRQN")
    parser.add_argument("--loss", choices=("pi", "q"), default="pi")
    parser.add_argument("--teacher", choices=("planner", "empirical"), default="planner",
                        help="planner: the simulated person's own Q*; empirical: the Q of the empirical MDP of the "
                             "bank's own training replay (its checkpoint.pt: true states and rewards, no planner)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--episodes", type=int, default=16, help="planner episodes per θ to fit on")
    parser.add_argument("--seed", type=int, default=4242, help="seed of those episodes and the batches")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    bank = load_bank(args.bank, scenario, as_trained=True)
    t0 = time.perf_counter()
    teacher = None
    if args.teacher == "empirical":
        replay = read_torch_checkpoint(Path(args.bank) / "checkpoint.pt")["replay"]
        teacher = empirical_q(scenario, replay)
        print(f"empirical MDP of {args.bank}'s replay: {np.isfinite(teacher).mean():.3f} of (state, action) pairs "
              f"tried; solved in {time.perf_counter() - t0:.0f} s")
    log = fit_to_person(scenario, bank, args.loss, args.steps, args.episodes, args.seed, teacher=teacher)
    print(f"{scenario.name}: fitted the DRQN of {args.bank} to the {args.teacher} {'π' if args.loss == 'pi' else 'Q'} "
          f"({args.steps} steps, {args.episodes} episodes per θ) in {time.perf_counter() - t0:.0f} s; "
          f"loss {log[0]:.4f} -> {log[-1]:.4f}")
    meta, tensors, _, _ = read_model_files(args.bank, WEIGHTS_FILE, META_FILE, scenario, (), "not a bank")
    tensors = {k: v for k, v in tensors.items() if not k.startswith("drqn.")}
    prefix, drqn = ensembles(bank.drqn, bank.predictor, bank.blind)[0]
    tensors |= {prefix + k: v for k, v in drqn.state_dict().items()}
    meta = {k: v for k, v in meta.items() if k not in ("version", "weights_sha256")}
    meta["metrics"] = {**meta["metrics"], "behaviour_ceiling": {"source": str(args.bank), **vars(args), "loss_log": log}}
    write_model_files(Path(args.out), WEIGHTS_FILE, META_FILE, tensors, meta, {"scenario_sha256": scenario.sha256})
    print(f"wrote {args.out} ({json.dumps({'loss': args.loss, 'final': round(log[-1], 4)})})")


if __name__ == "__main__":
    main()
