"""The distillation of the DRQN to its own replay's empirical MDP (inference.training.distill)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from inference.bank import META_FILE, load_bank
from inference.training import networks, preset, train
from inference.training.distill import TableAgent, empirical_q, policy_loss
from inference.training.episodes import EpisodeStore, run_episodes
from recorder import make_agent
from recorder.agents import PlannerAgent, planner_q


def test_empirical_q_of_a_well_covered_replay_is_the_planners(tiny):
    """The value of the empirical MDP of a replay equals the planner's Q* at every (state, action) the replay
    tried, when moves are sure and long random episodes try every reachable pair (and only those are finite);
    fewer episodes try fewer pairs. A store and its state_dict give the same Q, and a subset of its θ rows
    their rows of it."""
    sure = dataclasses.replace(tiny, p_intended=1.0, horizon=80)
    ep = run_episodes(sure, make_agent("random", sure), 200, 0, 1)
    store = EpisodeStore(sure.n_theta, 200, sure.horizon, states=True)
    store.add(ep)
    q, q_star = empirical_q(sure, store), planner_q(sure)
    tried = np.isfinite(q)
    assert 0.2 < tried.mean() < 1.0  # some (rescued set, cell) pairs are unreachable, or walls
    np.testing.assert_allclose(q[tried], q_star[tried], atol=1e-5)
    assert np.isfinite(q[:, 0, sure.world.start]).all()
    np.testing.assert_array_equal(empirical_q(sure, store.state_dict()), q)
    rows = {k: v[2:5] for k, v in store.state_dict().items()}  # a group of θ: the same Q, bit for bit
    np.testing.assert_array_equal(empirical_q(sure, rows), q[2:5])
    one = EpisodeStore(sure.n_theta, 1, sure.horizon, states=True)
    one.add(ep)  # the last episode of each θ
    assert np.isfinite(empirical_q(sure, one)).mean() < tried.mean()


def test_empirical_q_of_noisy_moves_is_near_the_planners(tiny):
    """With the scenario's noisy moves the frequencies converge to the transition model: at the start, tried
    by every episode, the empirical Q is near Q*."""
    ep = run_episodes(tiny, make_agent("random", tiny), 400, 0, 2)
    store = EpisodeStore(tiny.n_theta, 400, tiny.horizon, states=True)
    store.add(ep)
    q, q_star = empirical_q(tiny, store), planner_q(tiny)
    start = q[:, 0, tiny.world.start]
    assert np.isfinite(start).all()
    assert np.abs(start - q_star[:, 0, tiny.world.start]).max() < 0.25 * np.abs(q_star).max()


def test_table_agent_never_takes_an_untried_action(tiny):
    """The agent acts by softmax(η q) over the tried actions, uniformly where none was tried."""
    n, m, f = tiny.n_theta, tiny.world.n_masks, tiny.world.n_free
    q = np.full((n, m, f, 4), -np.inf)
    q[..., 2] = 0.0  # only action 2 tried, except at one reading where nothing was
    q[:, :, 0] = -np.inf
    agent = TableAgent(q, tiny.eta, np.arange(n))
    act = agent.begin(np.repeat(np.arange(n), 500))
    z, rescued = np.ones(n * 500, dtype=np.int64), np.zeros(n * 500, dtype=np.int64)
    u = np.random.default_rng(0).random(n * 500)
    assert (act(z, rescued, u) == 2).all()
    counts = np.bincount(act(np.zeros_like(z), rescued, u), minlength=4)
    assert counts.min() > 0.2 * len(u)  # about a quarter each


def test_policy_loss_is_least_at_the_teachers_policy():
    """The cross-entropy to softmax(η q_teacher) over the steps it tried is least at q = q_teacher (the
    teacher's entropy), and steps past the length or untried by the teacher do not count."""
    g = torch.Generator().manual_seed(0)
    teacher = torch.randn(3, 2, 5, 4, generator=g)
    teacher[0, 0, 1, 3] = -torch.inf
    teacher[1, 1, 2] = -torch.inf  # no action tried: left out
    length = torch.tensor([[4, 2], [4, 4], [1, 3]])
    at_teacher = policy_loss(teacher.nan_to_num(neginf=-30.0), teacher, length, 2.0)
    other = policy_loss(teacher.nan_to_num(neginf=-30.0) + torch.randn(3, 2, 5, 4, generator=g), teacher, length, 2.0)
    assert (at_teacher < other).all()
    q = torch.randn(3, 2, 5, 4, generator=g)
    moved = q.clone()
    moved[:, :, 4] += 7.0  # past every length
    moved[1, 1, 2] += 5.0  # where the teacher tried nothing
    torch.testing.assert_close(policy_loss(moved, teacher, length, 2.0), policy_loss(q, teacher, length, 2.0))
    moved[0, 0, 0, 1] += 1.0  # one action at an acted step (a shift of all four leaves π as it is)
    assert not torch.allclose(policy_loss(moved, teacher, length, 2.0), policy_loss(q, teacher, length, 2.0))


def _planner_ce(scenario, bank_path) -> float:
    """The bank's π's cross-entropy to the planner's π on planner episodes (a fresh seed)."""
    bank = load_bank(bank_path, scenario)
    ep = run_episodes(scenario, PlannerAgent(scenario, bank.eta), 16, 0, 99)
    z, length = torch.from_numpy(ep.z).long(), torch.from_numpy(ep.length).long()
    teacher = torch.tensor(planner_q(scenario), dtype=torch.float32)[torch.arange(scenario.n_theta)[:, None, None],
                                                            torch.from_numpy(ep.rescued).long(), z]
    with torch.no_grad():
        q, _ = bank.drqn(z, steps=length + 1)
    return policy_loss(q, teacher, length, bank.eta).mean().item()


@pytest.mark.parametrize("model", ["members", "shared"])
def test_distillation_brings_the_drqns_policy_nearer_the_person(tiny, tmp_path, model):
    """The quick preset distils (200 steps in 3 rounds): the distillation's loss falls, the bank records it,
    and the DRQN's π is nearer the simulated person's (the planner's, never read in training) than the same
    run's DRQN without it, whose curves have no distillation rows."""
    base = preset("quick", seed=1, **networks(model))
    assert base.drqn.distill_steps == 200 and base.drqn.distill_rounds == 3
    plain = train(tiny, tmp_path / "plain", base.replace(drqn={"distill_steps": 0}), progress=False)
    taught = train(tiny, tmp_path / "taught", base, progress=False)
    meta = json.loads((taught / META_FILE).read_text())
    assert meta["train_config"]["drqn"]["distill_steps"] == 200
    assert 0.0 < meta["metrics"]["distill_tried_share"] < 1.0
    assert "distill_tried_share" not in json.loads((plain / META_FILE).read_text())["metrics"]
    import polars as pl

    assert "distill" not in set(pl.read_parquet(plain / "curves.parquet")["phase"])
    curve = pl.read_parquet(taught / "curves.parquet").filter(pl.col("phase") == "distill")
    loss = curve.group_by("step").agg(pl.col("distill_loss").mean()).sort("step")["distill_loss"].to_numpy()
    assert len(loss) == 200 and loss[-20:].mean() < loss[:20].mean()
    before, after = _planner_ce(tiny, plain), _planner_ce(tiny, taught)
    assert after < before, (before, after)


def test_distill_config_is_checked():
    for change, field in (({"distill_steps": -1}, "distill_steps"), ({"distill_batch": 0}, "distill_batch"),
                          ({"distill_episodes": 0}, "distill_episodes"), ({"distill_lr": 0.0}, "distill_lr"),
                          ({"distill_rounds": 0}, "distill_rounds"), ({"distill_rollout": "eps"}, "distill_rollout"),
                          ({"distill_table_episodes": -1}, "distill_table_episodes"),
                          ({"distill_extra_rounds": -1}, "distill_extra_rounds")):
        with pytest.raises(ValueError, match=f"drqn.{field}"):
            preset("quick", drqn=change)


def _same_weights(a, b, name: str) -> bool:
    return all(torch.equal(x, y) for x, y in zip(getattr(a, name).state_dict().values(),
                                                 getattr(b, name).state_dict().values(), strict=True))


def test_phase_one_is_not_checked_again_once_it_has_ended(tiny_bank, tiny, tmp_path, monkeypatch):
    """A run resumed after phase 1, or fitting only the predictors on another run's DRQN, keeps that DRQN as it
    is: the per-θ check is not run again on the distilled DRQN, even where it would now find every θ short
    (it trained the distilled DRQN further by reinforcement learning before, and the predictors on that)."""
    import shutil

    from inference.training import pipeline

    calls = []

    def short_then_met(self):  # every θ short, then every θ met after a round: the round's DRQN would be kept
        calls.append(1)
        return torch.full((len(self.members),), 0.0 if len(calls) == 1 else 1.0)

    monkeypatch.setattr(pipeline._Run, "_greedy_ratio", short_then_met)
    config = preset("quick", seed=1, **networks("members"))
    base = load_bank(tiny_bank, tiny)
    copy = tmp_path / "resumed"
    shutil.copytree(tiny_bank, copy)
    resumed = load_bank(train(tiny, copy, config, resume=True, progress=False), tiny)
    adopted = load_bank(train(tiny, tmp_path / "adopted", config, progress=False, drqn_from=tiny_bank), tiny)
    for bank in (resumed, adopted):
        assert _same_weights(base, bank, "drqn")
        assert _same_weights(base, bank, "predictor")
    assert not calls


def test_a_run_stopped_inside_the_distillation_resumes_to_the_same_bank(tiny_bank, tiny, tmp_path, monkeypatch):
    """A checkpoint written inside the distillation (as a fit beside writes them) holds phase 1's DRQN and the
    distillation's teacher replay: resumed from it, the run distils again and ends with the uninterrupted
    run's bank, bit for bit."""
    from inference.training import pipeline

    log = pipeline._Run.log

    def stop_inside(self, phase, **row):
        log(self, phase, **row)
        if phase == "distill" and row["step"] == 120:
            self._save_checkpoint()
            raise KeyboardInterrupt

    config = preset("quick", seed=1, **networks("members"))
    monkeypatch.setattr(pipeline._Run, "log", stop_inside)
    with pytest.raises(KeyboardInterrupt):
        train(tiny, tmp_path / "stopped", config, progress=False)
    monkeypatch.setattr(pipeline._Run, "log", log)
    ck = torch.load(tmp_path / "stopped" / pipeline.CHECKPOINT_FILE, weights_only=True)
    assert ck["done"]["distill"] == 0 and ck["checked"]
    again = load_bank(train(tiny, tmp_path / "stopped", config, resume=True, progress=False), tiny)
    base = load_bank(tiny_bank, tiny)
    for name in ("drqn", "predictor", "blind"):
        assert _same_weights(base, again, name), name


@pytest.mark.parametrize("model, targeted", [("members", True), ("shared", True), ("shared", False)])
def test_the_distillations_check_adds_rounds_where_a_theta_falls_short(tiny, tmp_path, monkeypatch, model, targeted):
    """Where the distilled DRQN's greedy return falls below 0.9 of the planner's in some θ, the distillation
    runs more DAgger rounds (one round's steps each, up to ``distill_extra_rounds``) and keeps every θ's best
    version: per-θ members θ by θ (a θ that met the bar keeps that version; one a round made worse keeps its
    earlier one), a shared DRQN the version that brings more θ to the bar. Targeted (the default), a round gives
    the student's own episodes to the θ still short and fresh teacher episodes to the others; untargeted, its
    own to every θ. None short: no round."""
    from inference.training import pipeline
    from inference.training.config import describe_budget

    n, seen = tiny.n_theta, []
    ratios = [np.ones(n), np.r_[0.5, np.ones(n - 1)], np.r_[0.7, 0.2, np.ones(n - 2)], np.r_[0.6, np.ones(n - 1)]]

    def scripted(self):  # phase 1's check first, then the distillation's: after its steps and each extra round
        distilled = len(self.curves["distill"].get("step", []))
        seen.append((distilled, {k: v.clone() for k, v in self.drqn.state_dict().items()}))
        return torch.from_numpy(ratios[len(seen) - 1]).float()

    distill, kept = pipeline._Run.distill_drqn, {}

    def recorded(self):  # the DRQN the distillation ends with, as the run holds it
        distill(self)
        kept.update({k: v.clone() for k, v in self.drqn.state_dict().items()})

    agents, added = {}, []  # the agent of every episode batch the run made; what each pool.add took

    def tagged(scenario, agent, *args, **kwargs):
        episodes = run_episodes(scenario, agent, *args, **kwargs)
        agents[id(episodes)] = agent.name
        return episodes

    def add(self, episodes, instead=None, rows=None):
        added.append((agents[id(episodes)], instead and agents[id(instead)], None if rows is None else rows.tolist()))
        return pool_add(self, episodes, instead, rows)

    pool_add = pipeline.DistillPool.add
    monkeypatch.setattr(pipeline, "run_episodes", tagged)
    monkeypatch.setattr(pipeline.DistillPool, "add", add)
    monkeypatch.setattr(pipeline._Run, "_greedy_ratio", scripted)
    monkeypatch.setattr(pipeline._Run, "distill_drqn", recorded)
    config = preset("quick", seed=1, **networks(model)).replace(drqn={"extra_rounds": 0,
                                                                      "distill_extra_targeted": targeted})
    assert config.drqn.distill_extra_rounds == 2  # the default
    per_round = -(-config.drqn.distill_steps // config.drqn.distill_rounds)
    which = "for θ whose" if targeted else "while a θ's"
    assert f"200 steps, then up to 2 more DAgger rounds {which} greedy return is below 0.9" in describe_budget(
        tiny, config)
    assert "DAgger" not in describe_budget(tiny, config.replace(drqn={"distill_extra_rounds": 0}))
    train(tiny, tmp_path / "bank", config, progress=False)
    assert [d for d, _ in seen] == [0, 200, 200 + per_round, 200 + 2 * per_round]
    short = [True] + [False] * (n - 1)  # θ 0 in both extra rounds (θ 1's 0.2 is not kept: see below)
    extra = ("drqn", "table", short) if targeted else ("drqn", None, None)
    assert added == [("table", None, None)] + [("drqn", None, None)] * (config.drqn.distill_rounds - 1) + [extra] * 2
    import polars as pl

    steps = pl.read_parquet(tmp_path / "bank" / "curves.parquet").filter(pl.col("phase") == "distill")["step"]
    assert steps.n_unique() == 200 + 2 * per_round
    assert steps.max() == 3 * per_round + 2 * per_round - 1  # the extra rounds go on from the fourth round's start
    if model == "members":  # θ 0 from the first extra round (0.7 beats 0.5 and 0.6), θ 1 and the rest from before
        for name, v in kept.items():
            assert torch.equal(v[0], seen[2][1][name][0]) and torch.equal(v[1:], seen[1][1][name][1:]), name
    else:  # the first extra round left two θ short, the second one: the second round's version
        assert all(torch.equal(v, seen[3][1][name]) for name, v in kept.items())

    seen.clear()
    added.clear()
    ratios[1] = np.ones(n)  # none short after the distillation's steps: no round, the bank as distilled
    train(tiny, tmp_path / "met", config, progress=False)
    assert [d for d, _ in seen] == [0, 200]
    assert added == [("table", None, None)] + [("drqn", None, None)] * (config.drqn.distill_rounds - 1)
    assert all(torch.equal(v, seen[1][1][name]) for name, v in kept.items())


def test_the_distillation_pool_gives_each_theta_its_rows_episodes():
    """DistillPool.add with ``instead``: the θ ``rows`` get the first episodes, the others the second; the
    teacher's Q is read at each θ's own (rescued set, reading)."""
    from types import SimpleNamespace

    from inference.training.distill import DistillPool

    r, m, f, a, t = 3, 2, 5, 4, 6
    q = torch.arange(r * m * f * a, dtype=torch.float32).reshape(r, m, f, a)
    rng = np.random.default_rng(0)

    def episodes(length: int):
        return SimpleNamespace(z=rng.integers(f, size=(r, 2, t + 1)), rescued=rng.integers(m, size=(r, 2, t + 1)),
                               length=np.full((r, 2), length))

    own, instead = episodes(4), episodes(5)
    pool = DistillPool(q)
    pool.add(own)
    pool.add(own, instead, torch.tensor([False, True, False]))
    z, teacher, length = pool.joined()
    assert z.shape == (r, 4, t + 1) and length[:, 2:].tolist() == [[5, 5], [4, 4], [5, 5]]
    for row, src in enumerate((instead, own, instead)):
        assert torch.equal(z[row, 2:], torch.from_numpy(src.z[row]))
        assert torch.equal(teacher[row, 2:], q[row, torch.from_numpy(src.rescued[row]), torch.from_numpy(src.z[row])])
    assert torch.equal(z[:, :2], torch.from_numpy(own.z))
