"""`python -m benchmarks` runs and writes its table (a behaviour check: no timings are asserted)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_quick_writes_its_table(tmp_path):
    """A tiny `--quick` run prints every section and writes the JSON table with the machine stated, and
    the per-θ nn.LSTM reference agrees with `learned`."""
    out = tmp_path / "bench.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--batches", "1,4", "--recordings", "8",
                          "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    table = json.loads(out.read_text())
    assert table["machine"]["threads"] == 1 and table["machine"]["cpus_affinity"] >= 1
    assert {r["section"] for r in table["rows"]} == {"machine", "record", "read", "replay", "online", "rerun"}
    items = [r["item"] for r in table["rows"]]
    assert any(i.startswith("exact batch 4") for i in items) and any(i.startswith("learned batch 4") for i in items)
    ref = next(r for r in table["rows"] if r["item"].startswith("per-θ nn.LSTM loop"))
    assert float(ref["note"].rsplit(" ", 1)[1]) < 1e-4  # same posteriors as learned


def test_behaviour_fit_scores_the_drqn_against_the_planner(rescue):
    """benchmarks/behaviour_fit.py on the shipped rescue bank: the planner's own policy gives its actions
    a higher mean log-probability than any other policy can in expectation (a proper score), the
    figures are in range, and a DRQN whose Q is the planner's own would agree on every best action."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from behaviour_fit import SCALES, behaviour_fit
    from inference.bank import load_bank

    bank = load_bank(None, rescue)
    r = behaviour_fit(rescue, bank, episodes=1, seed=5)
    assert r["steps"] > 100 and 0.0 <= r["argmax_agree"] <= 1.0 and r["gap_drqn"] > 0 and r["gap_planner"] > 0
    assert r["log_pi_planner"] > max(r[f"log_pi_eta_x{s:g}"] for s in SCALES)
    assert r["argmax_agree"] > 0.9  # the shipped bank's DRQN is a good fit on rescue (measured 0.990)

    class PlannerQ:  # a "DRQN" that returns Q* at the reading, with the true rescued set it cannot see:
        def __init__(self, q):  # stands in only to check the agreement figure itself
            self.q = q

        def __call__(self, z):
            return self.q, None
    from inference.training.episodes import run_episodes
    from recorder import make_agent
    from recorder.agents import planner_q
    import torch

    ep = run_episodes(rescue, make_agent("planner", rescue), 1, 0, 5)
    q_star = planner_q(rescue)[np.arange(rescue.n_theta)[:, None, None], ep.rescued, ep.z]
    bank_like = type("B", (), {"drqn": PlannerQ(torch.from_numpy(q_star)), "eta": bank.eta})()
    same = behaviour_fit(rescue, bank_like, episodes=1, seed=5)
    assert same["argmax_agree"] == 1.0 and np.isclose(same["gap_drqn"], same["gap_planner"])
    assert same["kl_right"] == pytest.approx(0, abs=1e-9) and same["kl_wrong"] == pytest.approx(0, abs=1e-9)
    assert 0.0 < r["share_wrong"] < 0.5 and r["kl_right"] > 0 and r["kl_wrong"] > 0  # rescue: 1 - p_correct = 0.1
    assert np.isclose(same["log_pi_eta_x1"], same["log_pi_planner"])


def test_behaviour_misses_breaks_the_shipped_banks_misses_down(rescue):
    """benchmarks/behaviour_misses.py on the shipped rescue bank: one row per acted step, the exact
    filter's beliefs in range and never zero on the true cell where the reading is it, the exact model
    missing the planner's own actions rarely, and the learned one less often than a poor fit would."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from behaviour_misses import MISS, misses

    r = misses(rescue, None, episodes=1, seed=5)
    n = len(r["log_pi"])
    assert n > 500 and all(len(v) == n for v in r.values())
    assert (r["m_sure"] > 0).all() and (r["m_sure"] <= 1 + 1e-6).all()
    assert (r["on_reading"] >= 0).all() and (r["on_reading"] <= 1 + 1e-6).all()
    assert (r["on_reading"][r["right"]] > 0).all()  # the true cell is never ruled out by the filter
    assert np.mean(r["log_pi_exact"] < MISS) < 0.05  # the planner's own model (measured 0.023 here, 0.020 at 5 per θ)
    assert np.mean(r["log_pi"] < MISS) < 0.15  # the shipped bank (measured 0.031 here, 0.039 at 5 per θ)
    # the actions alone favour the true θ, the planner's own model more than the learned (0.58 / 0.18 nats)
    assert r["evidence_exact"].mean() > r["evidence"].mean() > 0


def test_behaviour_swap_rebuilds_the_learned_method_and_its_uniform_variant(rescue):
    """benchmarks/behaviour_swap.py on the shipped rescue bank: with no row swapped it is the learned
    method, with π uniform it is trajectory-pi (both from run_batch); the person's own behaviour model in
    every row scores above the learned one, and uniform below it. The exact prediction model with π
    uniform is exact-blind, and with the person's behaviour model (eq. (13) with both halves exact) it is
    within 1 % of the exact filter."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from behaviour_swap import behaviour_swap

    r = behaviour_swap(rescue, None, episodes=1, seed=5)
    assert r["recordings"] == rescue.n_theta
    assert np.isclose(r["learned"], r["learned_run_batch"], rtol=1e-6)
    assert np.isclose(r["uniform"], r["trajectory-pi"], rtol=1e-6)
    assert r["every"] > r["learned"] > r["uniform"]  # measured 0.998 / 0.993 / 0.812 of exact
    assert np.isclose(r["predictor-uniform"], r["exact-blind"], rtol=1e-4)
    assert abs(r["factorised"] / r["exact"] - 1) < 0.01  # eq. (13) with both halves exact: measured 0.999
    assert r["sharp"] > r["learned"]  # the exact rows where they differ from θ*'s help


def test_behaviour_ensemble_averages_q_geometrically_and_pi_as_a_mixture(rescue, rescue_recordings):
    """benchmarks/behaviour_ensemble.py: the geometric average of the shipped bank's π at η 2 and η 6 is its
    π at η 4 (softmax of the averaged η Q), so the posteriors match the learned method at η 4; the mixture of
    one bank with itself is that bank; and the mixture of the two η is another policy (its posteriors differ
    from η 4's and η 2's)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from behaviour_ensemble import Averaged
    from inference import run_batch
    from inference.methods import make_method
    from recorder import read

    blind = [read(p).without_ground_truth() for p in rescue_recordings]

    def posteriors(method):
        return np.concatenate([t.posterior for t in run_batch(method, blind)])

    low, mid, high = (make_method("learned", rescue, eta=e) for e in (2.0, 4.0, 6.0))
    assert np.allclose(posteriors(Averaged([low, high], "geometric")), posteriors(mid), atol=1e-5)
    assert np.allclose(posteriors(Averaged([mid, mid], "mixture")), posteriors(mid), atol=1e-6)
    mixed = posteriors(Averaged([low, high], "mixture"))
    assert not np.allclose(mixed, posteriors(mid), atol=1e-3) and not np.allclose(mixed, posteriors(low), atol=1e-3)


def test_behaviour_cells_scores_each_cells_neighbour_from_the_traces(rescue, rescue_recordings, tiny):
    """benchmarks/behaviour_cells.py: every neighbour differs from its θ in its cell alone (a three-option
    cell has two, each a permutation of Θ); on the shipped rescue bank a recording's evidence is the sum of
    log π_θ*(a) - log π_θ'(a) over its steps, the alive steps a subset, the bands their split; the exact
    filter's evidence for θ* is positive on every cell (its expectation is a KL divergence), and the
    learned model, read on its own traces, scores as the exact one does on its."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from behaviour_cells import neighbours, cell_evidence
    from inference import run_batch
    from inference.methods import make_method
    from recorder import read

    digits = tiny.digits_table
    pairs = neighbours(tiny)
    assert [f for f, _ in pairs] == [f for f, r in enumerate(tiny.radices) for _ in range(r - 1)]
    for f, other in pairs:
        assert sorted(other) == list(range(tiny.n_theta))
        changed = digits[other] != digits
        assert changed[:, f].all() and not np.delete(changed, f, axis=1).any()

    recordings = [read(p) for p in rescue_recordings]
    blind = [r.without_ground_truth() for r in recordings]
    traces = {name: run_batch(make_method(name, rescue), blind) for name in ("learned", "exact")}
    r = cell_evidence(rescue, recordings, traces)
    exact, learned = r["exact"], r["learned"]
    rec, f = recordings[3], 0
    a, th = np.asarray(rec.actions), rec.ground_truth.theta
    p = traces["learned"][3].theta_action_probs[np.arange(len(a)), :, a]
    other = neighbours(rescue)[f][1][th]
    assert np.isclose(learned["evidence"][f, 3], np.sum(np.log(p[:, th] + 1e-12) - np.log(p[:, other] + 1e-12)))
    assert np.allclose(learned["bands"].sum(1), learned["alive"]) and np.allclose(exact["bands"].sum(1), exact["alive"])
    assert (exact["alive"].mean(1) > 0).all()  # measured 9-17 nats a recording on each cell (2 per θ)
    assert (learned["alive"].mean(1) > 0).all()  # the shipped bank reads every cell (0.57-0.98 of exact)
    assert (r["steps"].sum(1) <= sum(len(x.actions) for x in recordings)).all()
    same = cell_evidence(rescue, recordings, {"learned": traces["exact"], "exact": traces["exact"]})
    assert np.array_equal(same["learned"]["alive"], same["exact"]["alive"])


def test_behaviour_ceiling_fits_the_drqn_to_the_person_and_writes_a_bank(rescue, tmp_path):
    """benchmarks/behaviour_ceiling.py fits the shipped rescue bank's DRQN to the planner's π* and writes a copy
    that loads as a bank: the predictors are the source's bit for bit, the DRQN is changed, and on fresh planner
    episodes its π gives the planner's actions a higher mean log-probability than the source's."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import torch

    from behaviour_fit import behaviour_fit
    from inference.bank import load_bank, shipped_bank

    out = tmp_path / "taught"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "behaviour_ceiling.py"), "--bank", str(shipped_bank("rescue")),
                          "--out", str(out), "--steps", "150", "--episodes", "4"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    source, taught = load_bank(None, rescue), load_bank(out, rescue)
    assert taught.meta["metrics"]["behaviour_ceiling"]["loss"] == "pi"
    for a, b in zip(source.predictor.state_dict().values(), taught.predictor.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(source.drqn.state_dict().values(), taught.drqn.state_dict().values()))
    before, after = (behaviour_fit(rescue, bank, episodes=2, seed=11) for bank in (source, taught))
    assert after["log_pi_eta_x1"] > before["log_pi_eta_x1"], (before["log_pi_eta_x1"], after["log_pi_eta_x1"])


def test_distill_teacher_scores_the_teacher_beside_the_bank(tiny, tiny_bank):
    """benchmarks/distill_teacher.py on the tiny bank: the distilled DRQN's row is bank.json's, the teacher's
    rows are per θ, and the teacher acting by argmax Q_emp of a replay that tried every θ's route reaches the
    planner's return (no planner in the table: Q_emp is the replay's own MDP)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from distill_teacher import teacher_ratios

    rows = teacher_ratios(tiny, tiny_bank, episodes=16)
    meta = json.loads((tiny_bank / "bank.json").read_text())
    assert rows["distilled DRQN, greedy (bank.json)"].tolist() == meta["metrics"]["greedy_return_ratio"]
    assert all(v.shape == (tiny.n_theta,) for v in rows.values())
    assert ((rows["tried share"] > 0) & (rows["tried share"] < 1)).all()
    assert rows["teacher, argmax Q_emp"].min() > 0.9, rows
    import polars as pl

    check = rows["distilled DRQN, greedy (the check's episodes)"]  # the distillation's check, repeated
    distilled = pl.read_parquet(tiny_bank / "curves.parquet").filter(pl.col("phase") == "distill")["step"].n_unique()
    assert distilled == meta["train_config"]["drqn"]["distill_steps"]  # the run's check added no round ...
    assert check.min() >= meta["train_config"]["drqn"]["min_return_ratio"], check  # ... as none is short here


def test_sharpness_scores_the_exact_posterior_sharpened(tiny, tiny_bank):
    """benchmarks/sharpness.py on the tiny bank: the sharpening is a power and a renormalisation, power 1
    gives exact's own score, the exact posterior squared scores above exact on the tables' mean P(true θ)
    (not a proper score: the check the README's "above 1" footnote rests on), and the figures are in range."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy as np

    from sharpness import sharpened, sharpness

    post = np.array([[0.5, 0.3, 0.2], [0.9, 0.1, 0.0]])
    np.testing.assert_allclose(sharpened(post, 1.0), post, atol=1e-12)
    np.testing.assert_allclose(sharpened(post, 2.0)[0], np.array([25, 9, 4]) / 38)
    rows = sharpness(tiny, tiny_bank, episodes=4, powers=(1.0, 2.0))
    assert rows["exact"]["of_exact"] == 1.0 and abs(rows["exact^1"]["of_exact"] - 1.0) < 1e-9
    assert 0 < rows["learned"]["mean_p_true"] <= 1 and 0 < rows["exact"]["max_p"] <= 1
    assert rows["exact"]["entropy"] <= np.log(tiny.n_theta) + 1e-9 and rows["learned"]["log_p_true"] < 0
    assert rows["exact^2"]["mean_p_true"] > rows["exact"]["mean_p_true"], rows  # exact's posterior is spread here
