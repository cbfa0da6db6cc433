"""Which uncertain cells the learned behaviour model can tell apart: for each cell f, the behaviour evidence
of each fresh planner recording's true θ* against θ*'s neighbour θ' (θ* with f's option changed, every
other option in turn), summed over the recording's acted steps,

    Σ_k log π_θ*(a_k | Z_0:k) - log π_θ'(a_k | Z_0:k),

for the learned method and for the exact filter (the person's own Boltzmann policy seen through the exact
belief, so its expected evidence is a KL divergence, never negative). A cell whose learned evidence is
far below the exact one is one whose effect on the person's choices the DRQN blurs; the share of
recordings whose evidence points the wrong way (< 0) says whether what the learned model reads of the
cell is signal or noise. The evidence is also split by how far the person truly stands from the cell
(Manhattan distance of the simulator's position, 0-1, 2-3, 4 or more): near, the cell changes the next
move; far, only the route the person chose toward it.

Only the actions are scored: what the readings themselves say of θ (the prediction model, I) is left out.
Ground truth chooses θ* and the distances, so this is a diagnostic, never an inference method.

Usage: python benchmarks/behaviour_cells.py --scenario FILE --bank DIR [--episodes 5] [--seed 20251213]
"""

from __future__ import annotations

import numpy as np

from inference import run_batch
from inference.methods import make_method
from learned_quality import diagnostic_parser, planner_recordings
from recorder import load_scenario

BANDS = ((0, 1), (2, 3), (4, None))  # Manhattan distance of the person from the cell, inclusive
ALIVE = np.log(0.01)  # a neighbour whose posterior odds against θ* are below this is ruled out


def neighbours(scenario) -> list[tuple[int, np.ndarray]]:
    """(cell f, [Θ] θ with f's option moved on by one of its other options) for every cell and other option."""
    digits = scenario.digits_table
    out = []
    for f, radix in enumerate(scenario.radices):
        for shift in range(1, radix):
            moved = digits.copy()
            moved[:, f] = (moved[:, f] + shift) % radix
            out.append((f, np.array([scenario.theta_index(tuple(d)) for d in moved])))
    return out


def cell_evidence(scenario, recordings, traces: dict, alive_from: str = "exact") -> dict:
    """Per method in ``traces`` (name → one trace per recording, from ``run_batch``): ``evidence`` [F, R],
    each recording's summed behaviour evidence for θ* against its neighbours in cell f (mean over f's other
    options); ``alive`` [F, R], the same over the steps where the neighbour is still in the running (its
    posterior odds against θ* under ``alive_from``'s trace above ``ALIVE`` before the action: evidence against
    a configuration already ruled out moves no posterior); and ``bands`` [F, len(BANDS), R], the alive
    evidence split by the person's distance from the cell. ``steps`` [F, len(BANDS)]: the alive steps in each
    band, summed over f's other options."""
    pairs = neighbours(scenario)
    n_cells, n_rec = len(scenario.cells), len(recordings)
    where = np.array([scenario.cell_position(label) for label, _ in scenario.cells])  # [F, 2]
    shifts = np.bincount([f for f, _ in pairs], minlength=n_cells)  # other options per cell
    out = {name: {"evidence": np.zeros((n_cells, n_rec)), "alive": np.zeros((n_cells, n_rec)),
                  "bands": np.zeros((n_cells, len(BANDS), n_rec))} for name in traces}
    steps = np.zeros((n_cells, len(BANDS)))
    for r, rec in enumerate(recordings):
        a, th = np.asarray(rec.actions), rec.ground_truth.theta
        pos = np.asarray(rec.ground_truth.positions[: len(a)])
        dist = np.abs(pos[None] - where[:, None]).sum(-1)  # [F, K]
        band = np.stack([(dist >= lo) & (dist <= (np.inf if hi is None else hi)) for lo, hi in BANDS], 1)  # [F, bands, K]
        with np.errstate(divide="ignore"):
            log_post = np.log(traces[alive_from][r].posterior[: len(a)])  # [K, Θ] after z_0:k, before a_k
        log_pi = {name: np.log(tr[r].theta_action_probs[np.arange(len(a)), :, a] + 1e-12)  # [K, Θ] of the person's action
                  for name, tr in traces.items()}
        for f, other in pairs:
            alive = log_post[:, other[th]] - log_post[:, th] > ALIVE  # [K]
            steps[f] += (band[f] & alive).sum(-1)
            for name, lp in log_pi.items():
                ev = (lp[:, th] - lp[:, other[th]]) / shifts[f]  # [K]
                out[name]["evidence"][f, r] += ev.sum()
                out[name]["alive"][f, r] += ev[alive].sum()
                out[name]["bands"][f, :, r] += (band[f] & alive) @ ev
    return {**out, "steps": steps}


def main() -> None:
    args = diagnostic_parser(__doc__).parse_args()
    scenario = load_scenario(args.scenario)
    recordings = planner_recordings(scenario, args.episodes, args.seed)
    blind = [r.without_ground_truth() for r in recordings]  # inference never sees θ
    traces = {name: run_batch(make_method(name, scenario, **({"bank": args.bank} if name == "learned" else {})), blind)
              for name in ("learned", "exact")}
    r = cell_evidence(scenario, recordings, traces)
    learned, exact = r["learned"], r["exact"]
    print(f"{scenario.name}: {scenario.n_theta} configurations, {len(recordings)} planner recordings "
          f"({args.episodes} per θ, seed {args.seed}). Behaviour evidence for θ* against θ* with one cell's option "
          f"changed, summed over a recording (nats, mean over recordings); alive: only the steps where that neighbour's "
          f"exact posterior odds against θ* are above {np.exp(ALIVE):g}; ratio, < 0 and the distance bands: alive steps")
    bands = [f"d {lo}-{hi}" if hi is not None else f"d {lo}+" for lo, hi in BANDS]
    print(f"  {'cell':>4} {'options':20s} {'all steps: learned':>18} {'exact':>7} {'alive: learned':>15} {'exact':>7} "
          f"{'ratio':>6} {'< 0: learned':>13} {'exact':>6}  " + "  ".join(f"{b + ': learned / exact (steps)':>32}" for b in bands))
    for f, (label, options) in enumerate(scenario.cells):
        le, ex = learned["alive"][f], exact["alive"][f]
        share = r["steps"][f] / max(r["steps"][f].sum(), 1)
        split = "  ".join(f"{lb:15.2f} / {eb:6.2f} ({s:.2f})" for lb, eb, s in
                          zip(learned["bands"][f].mean(-1), exact["bands"][f].mean(-1), share))
        ratio = le.mean() / ex.mean() if ex.mean() > 0 else float("nan")
        print(f"  {label:>4} {'/'.join(options):20s} {learned['evidence'][f].mean():18.2f} {exact['evidence'][f].mean():7.2f} "
              f"{le.mean():15.2f} {ex.mean():7.2f} {ratio:6.2f} "
              f"{np.mean(le < 0):13.3f} {np.mean(ex < 0):6.3f}  {split}")


if __name__ == "__main__":
    main()
