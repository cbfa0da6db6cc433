"""Whether a θ the distilled DRQN leaves short had a teacher that met the bar: per θ, greedy / planner return of
the bank's DRQN (its bank.json) beside that of the distillation's teacher, Q_emp of the run's replay (its
checkpoint.pt), acting by argmax Q_emp and by softmax(η Q_emp) at the readings, over the same evaluation episodes;
and the bank's DRQN on the episodes of the distillation's own check (``drqn.distill_extra_rounds``), as training ran
it (the shared network as trained, one torch thread): below the bar there, that check trained the θ further.
Usage:
python benchmarks/distill_teacher.py --scenario FILE --bank DIR [--episodes 64]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from inference.bank import META_FILE, load_bank, read_torch_checkpoint
from inference.models import torch_threads
from inference.training import episodes as E
from inference.training.distill import TableAgent, empirical_q
from inference.training.episodes import run_episodes
from inference.training.pipeline import CHECKPOINT_FILE, evaluate, explored_scenario, return_floor, return_ratio
from recorder import load_scenario
from recorder.agents import PlannerAgent

GREEDY_ETA = 1e4  # softmax(η Q) at this η is argmax Q (ties aside)


def teacher_ratios(scenario, bank: Path, episodes: int = 64) -> dict[str, np.ndarray]:
    """Greedy / planner return per θ [Θ] by name: the bank's distilled DRQN (as its bank.json records it, over
    its 64 evaluation episodes, and on the check's episodes), and the teacher Q_emp of the run's replay acting by argmax and by softmax(η ·),
    over ``episodes`` evaluation episodes per θ (the bank's own with 64)."""
    meta = json.loads((bank / META_FILE).read_text())
    config, eta = meta["train_config"], meta["eta"]
    explored = explored_scenario(scenario, bool(config["drqn"].get("trusted_readings")))
    q = empirical_q(explored, read_torch_checkpoint(bank / CHECKPOINT_FILE)["replay"])
    members = np.arange(scenario.n_theta)
    run = lambda agent: run_episodes(scenario, agent, episodes, E.EVAL, config["seed"],  # noqa: E731
                                     members=members).returns().mean(1, dtype=np.float64)
    planner = run(PlannerAgent(scenario, eta))
    rows = {"distilled DRQN, greedy (bank.json)": np.asarray(meta["metrics"]["greedy_return_ratio"])}
    for name, e in (("teacher, argmax Q_emp", GREEDY_ETA), (f"teacher, softmax({eta:g} Q_emp)", eta)):
        rows[name] = return_ratio(run(TableAgent(q, e, members)), planner, return_floor(scenario))
    with torch_threads(1):  # as the distillation runs with one or two torch threads
        rows["distilled DRQN, greedy (the check's episodes)"] = evaluate(
            scenario, load_bank(bank, scenario, as_trained=True).drqn, eta, config["schedule"]["eval_episodes"],
            config["seed"], first=E.CHECK, members=members, per_theta_only=True)["greedy_return_ratio"]
    rows["tried share"] = np.isfinite(q).reshape(len(q), -1).mean(1)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", required=True)
    parser.add_argument("--bank", type=Path, required=True, help="a bank folder with its checkpoint.pt")
    parser.add_argument("--episodes", type=int, default=64, help="evaluation episodes per θ (the bank's: 64)")
    args = parser.parse_args()
    rows = teacher_ratios(load_scenario(args.scenario), args.bank, args.episodes)
    tried = rows.pop("tried share")
    bar = json.loads((args.bank / META_FILE).read_text())["train_config"]["drqn"]["min_return_ratio"]
    for name, ratio in rows.items():
        short = np.flatnonzero(ratio < bar)
        print(f"{name:36s} min {ratio.min():.3f} mean {ratio.mean():.3f}; θ below {bar:g}: "
              + (", ".join(f"{t} ({ratio[t]:.3f})" for t in short) or "none"))
    worst = np.argsort(rows["distilled DRQN, greedy (bank.json)"])[:4]
    print("share of (rescued set, cell, action) the replay tried, the DRQN's four lowest θ: "
          + ", ".join(f"θ {t} {tried[t]:.3f}" for t in worst))


if __name__ == "__main__":
    main()
