"""The learned method: batched ensembles against a per-θ reference, model banks, training, inference."""

import dataclasses
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from inference import run_batch
from inference.bank import META_FILE, WEIGHTS_FILE, BankError, load_bank
from inference.methods import make_method
from inference.models import DRQN, NO_ACTION, Predictor, take_members
from inference.training import demonstrations, networks, preset, train
from recorder import make_agent, parse_scenario, read, record, topics
from recorder.agents import boltzmann

from conftest import TINY, assert_matches_reference

MEMBERS = networks("members")  # per-θ members: what θ groups trained apart must equal


class ReferenceLSTM(nn.Module):
    """One member of an ensemble LSTM as a plain nn.LSTM over one-hot inputs."""

    def __init__(self, lstm, member: int):
        super().__init__()
        n_in, four_h = lstm.w_x.shape[1:]
        self.n_in = n_in
        self.lstm = nn.LSTM(n_in, four_h // 4, batch_first=True)
        with torch.no_grad():
            self.lstm.weight_ih_l0.copy_(lstm.w_x[member].T)
            self.lstm.weight_hh_l0.copy_(lstm.w_h[member].T)
            self.lstm.bias_ih_l0.copy_(lstm.bias[member, 0])
            self.lstm.bias_hh_l0.zero_()

    def forward(self, z):
        out, _ = self.lstm(nn.functional.one_hot(z, self.n_in).float())
        return out


def linear(ens, member, x):
    return x @ ens.weight[member] + ens.bias[member, 0]


def test_ensemble_matches_per_theta_reference():
    """DRQN and predictor ensembles equal a plain per-θ loop of nn.LSTM + linear layers with the same weights."""
    n_theta, n_cells, b, t = 3, 7, 2, 5
    drqn, pred = DRQN(n_theta, n_cells, hidden=8, head_hidden=6, seed=3), Predictor(n_theta, n_cells, 8, 6, seed=3)
    z = torch.randint(0, n_cells, (n_theta, b, t))
    actions = torch.randint(0, 4, (n_theta, b, t))
    q = assert_matches_reference(drqn, pred, z, actions, lambda lstm, m, x: ReferenceLSTM(lstm, m)(x), linear,
                                 lambda m: pred.action_embedding[m], NO_ACTION)
    with torch.no_grad():
        q_half, state = drqn(z[:, :, :2])  # explicit state: two calls equal one
        q_rest, _ = drqn(z[:, :, 2:], state)
        assert torch.allclose(torch.cat([q_half, q_rest], dim=2), q, atol=1e-6)
        picked = take_members(drqn, torch.tensor([2, 0, 2]))
        q_picked, _ = picked(z[[2, 0, 2]])
        assert torch.allclose(q_picked, q[[2, 0, 2]], atol=1e-6)


def test_quick_preset_trains_a_complete_bank(tiny_bank, tiny):
    """The quick preset on a 3×3 scenario with a three-option cell writes weights, metadata and curves."""
    meta = json.loads((tiny_bank / META_FILE).read_text())
    assert meta["scenario_sha256"] == tiny.sha256 and len(meta["thetas"]) == tiny.n_theta == 6
    assert meta["train_config"]["preset"] == "quick" and meta["seed"] == 1 and meta["eta"] == tiny.eta
    assert len(meta["metrics"]["greedy_return_ratio"]) == 6
    import polars as pl

    curves = pl.read_parquet(tiny_bank / "curves.parquet")
    assert set(curves["phase"]) == {"drqn", "distill", "predictor", "blind"} and set(curves["theta"]) == set(range(6))


# the tiny maze with time to come back: its planner ends 86-98 % of episodes (tiny's 12 steps: under 13 %)
TINY_EXIT = TINY.replace('name = "tiny"', 'name = "tiny_exit"').replace("horizon = 12", "horizon = 30").replace(
    "p_intended = 0.8", "p_intended = 0.9").replace("exit = 3.0", "exit = 5.0")


def test_quick_preset_learns_from_reward_alone(tmp_path):
    """The quick preset with no planner episodes at all, given 300 DRQN iterations, trains a DRQN whose
    greedy policy reaches the exit (every injury rescued, back at the start) in most episodes of every θ
    of a tiny maze; bank.json says no demonstrations were used and lists the θ below 0.9 of the
    planner's return. (The quick preset's own 150 iterations sit at the edge: over seeds 0-6 the
    smallest per-θ share of exits ranged from 0 to 0.875; at 300 it was 0.94 for each of seeds 0-3.)"""
    scenario = parse_scenario(TINY_EXIT, origin="tiny_exit.toml")
    config = preset("quick", seed=2, drqn=demonstrations(0) | {"model": "members", "min_iterations": 300,
                                                              "max_iterations": 300},
                    schedule={"eval_episodes": 16})
    train(scenario, tmp_path / "bank", config, progress=False)
    meta = json.loads((tmp_path / "bank" / META_FILE).read_text())
    assert meta["train_config"]["drqn"]["demo_episodes"] == 0 and meta["train_config"]["drqn"]["pretrain_episodes"] == 0
    assert meta["train_config"]["drqn"]["exploration"] == "count+restarts"
    terminated = np.array(meta["metrics"]["greedy_terminated_per_theta"])
    assert terminated.shape == (scenario.n_theta,) and (terminated > 0.5).all(), terminated
    assert meta["metrics"]["short_thetas"] == [t for t, r in enumerate(meta["metrics"]["greedy_return_ratio"]) if r < 0.9]


def test_return_ratio_where_the_planner_loses():
    """The per-θ check's greedy / planner ratio is g / p for a positive planner return and, for a negative
    one, 1 less the share of |p| the greedy policy loses: worse than the planner is below 1 either way."""
    from inference.training.pipeline import return_ratio

    greedy, planner = np.array([8.0, 10.0, -7.0, -1.0, -2.0]), np.array([10.0, 10.0, -2.0, -2.0, -2.0])
    assert np.allclose(return_ratio(greedy, planner), [0.8, 1.0, -1.5, 1.5, 1.0])
    assert (return_ratio(greedy, planner)[:2] == greedy[:2] / planner[:2]).all()
    # a planner that earns about nothing: the ratio is measured against the floor, not against ~0
    assert np.allclose(return_ratio(np.array([0.0013, -0.05]), np.array([-0.0, 0.0]), floor=0.1), [1.013, 0.5])
    assert return_ratio(np.array([0.0013]), np.array([-0.0]))[0] > 1e5  # without a floor it explodes


def test_shortfall_gets_more_training(tiny, tmp_path):
    """θ whose greedy DRQN falls below 0.9 of the planner's return after the main iterations get an
    extra round (its iterations follow the main ones in the curves), and the bank lists those still short."""
    config = preset("quick", seed=4, drqn={"iterations": 4, "extra_rounds": 1, "extra_frac": 0.5},
                    predictor={"steps": 2}, blind={"steps": 2})
    train(tiny, tmp_path / "bank", config, progress=False)
    meta = json.loads((tmp_path / "bank" / META_FILE).read_text())
    import polars as pl

    steps = sorted(set(pl.read_parquet(tmp_path / "bank" / "curves.parquet").filter(pl.col("phase") == "drqn")["step"]))
    assert steps == list(range(6))  # 4 iterations cannot satisfy every θ: one round of 2 more
    ratio = np.array(meta["metrics"]["greedy_return_ratio"])
    assert meta["metrics"]["short_thetas"] == np.flatnonzero(ratio < 0.9).tolist()


def test_member_draws_and_initial_values_depend_on_theta_alone():
    """A member's random numbers and initial weights are the same in any group of θ: a subset's
    draws and ensembles equal the whole's rows."""
    from inference.bank import build_models
    from inference.training.draws import MemberDraws

    whole, part = MemberDraws(3, (1, 7), np.arange(6)), MemberDraws(3, (1, 7), np.array([1, 4]))
    for _ in range(2):  # successive calls too
        assert np.array_equal(whole.random(5)[[1, 4]], part.random(5))
    assert np.array_equal(whole.integers(9, 50)[[1, 4]], part.integers(9, 50))
    assert not np.array_equal(whole.random(5)[1], whole.random(5)[1])  # each call draws anew
    u = MemberDraws(0, (2,), np.arange(4)).random(20000)
    assert abs(u.mean() - 0.5) < 0.01 and abs(np.corrcoef(u)[0, 1]) < 0.03
    arch = {"n_theta": 6, "n_cells": 7, "hidden": 8, "head_hidden": 6, "predictor_hidden": 8}
    for a, b in zip(build_models(arch, seed=2), build_models(arch, seed=2, members=[1, 4]), strict=True):
        for name, v in b.state_dict().items():
            assert torch.equal(a.state_dict()[name][[1, 4]], v), name


def test_groups_train_the_members_of_one_run(tiny, tiny_bank, tmp_path):
    """θ trained as two groups apart and merged make the very bank of one run with the same seed: every
    weight bit-identical, the same metrics, and every curve row of a group equal to the one run's (a
    group whose θ all pass skips extra rounds the whole run makes); the merged bank loads."""
    import polars as pl

    from cluster import LocalExecutor
    from cluster.jobs import train_sharded

    out, = train_sharded(LocalExecutor(quiet=True), [(tiny, tmp_path / "grouped", preset("quick", seed=1, **MEMBERS))], 2)
    one, grouped = load_bank(tiny_bank, tiny), load_bank(out, tiny)
    for name in ("drqn", "predictor", "blind"):
        a, b = getattr(one, name).state_dict(), getattr(grouped, name).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    timing = ("train_time_s", "groups", "group_train_time_s")
    assert {k: v for k, v in one.meta["metrics"].items() if k not in timing} == \
        {k: v for k, v in grouped.meta["metrics"].items() if k not in timing}
    assert grouped.meta["metrics"]["groups"] == 2 and grouped.meta["train_config"] == one.meta["train_config"]
    keys = ["phase", "step", "theta"]
    c1, c2 = pl.read_parquet(tiny_bank / "curves.parquet"), pl.read_parquet(out / "curves.parquet")
    assert c2.select(keys).join(c1.select(keys), on=keys, how="anti").height == 0  # no row one run lacks
    both = c2.join(c1, on=keys, suffix="_one")
    assert both.height == c2.height
    for col in (c for c in c2.columns if c not in keys):
        assert both[col].equals(both[f"{col}_one"]), col
    # resumed: the recorded grouping and the finished parts are kept (nothing trains again)
    again, = train_sharded(LocalExecutor(quiet=True), [(tiny, out, preset("quick", seed=1, **MEMBERS))], resume=True)
    assert load_bank(again, tiny).meta["metrics"]["groups"] == 2
    with pytest.raises(BankError, match="trained 2 groups, not the 3 of --groups 3"):
        train_sharded(LocalExecutor(quiet=True), [(tiny, out, preset("quick", seed=1, **MEMBERS))], 3, resume=True)


def test_merging_parts_checks_them(tiny, tmp_path):
    """Parts that miss a θ, or come from another config, are refused by name."""
    from inference.training.groups import merge_parts, part_folder

    config = preset("quick", seed=0, drqn={"model": "members", "iterations": 1, "pretrain_steps": 1, "extra_rounds": 0},
                    predictor={"steps": 1, "episodes": 4}, blind={"steps": 1, "episodes": 4},
                    schedule={"eval_episodes": 2})
    part = train(tiny, part_folder(tmp_path, 0), config, progress=False, members=[0, 1, 2])
    with pytest.raises(BankError, match="every θ"):
        merge_parts(tiny, tmp_path, [part], config, 0.0)
    with pytest.raises(BankError, match="train_config"):
        merge_parts(tiny, tmp_path, [part], preset("quick", seed=5, **MEMBERS), 0.0)
    # a part whose per-θ figures another percept version wrote: the error names the part to train anew
    import json
    import re

    from inference.training.pipeline import PART_FILE

    rest = train(tiny, part_folder(tmp_path, 1), config, progress=False, members=list(range(3, tiny.n_theta)))
    meta = json.loads((rest / PART_FILE).read_text())
    dropped = sorted(meta["per_theta"])[-1]
    del meta["per_theta"][dropped]
    (rest / PART_FILE).write_text(json.dumps(meta))
    with pytest.raises(BankError, match=rf"lacks {dropped}\): .*remove {re.escape(str(rest))} and run again with --resume"):
        merge_parts(tiny, tmp_path, [part, rest], config, 0.0)
    with pytest.raises(ValueError, match="increasing θ indices"):
        train(tiny, tmp_path / "x", config, progress=False, members=[2, 1])
    import torch as _torch

    from inference.training import CHECKPOINT_FILE

    ck = _torch.load(part / CHECKPOINT_FILE, weights_only=True)
    _torch.save({**ck, "format": 1}, part / CHECKPOINT_FILE)  # a checkpoint of the draws before per-θ ones
    with pytest.raises(BankError, match="'format'.*cannot continue exactly"):
        train(tiny, part, config, resume=True, progress=False, members=[0, 1, 2])


def test_grouping_rules():
    """Groups hold two θ at least (a lone member is multiplied by another kernel), LSTM widths off the
    vector alignment and shared networks are refused for groups, and a resumed run keeps its recorded grouping."""
    from inference.training.groups import check_groupable, theta_groups

    assert theta_groups(6, 6) == [[0, 1], [2, 3], [4, 5]] and theta_groups(5, 9) == [[0, 1, 2], [3, 4]]
    assert theta_groups(1, 4) == [[0]] and theta_groups(7, 1) == [list(range(7))]
    check_groupable(preset("quick", **MEMBERS))
    with pytest.raises(ValueError, match="per-θ members: drqn.model is 'shared'"):
        check_groupable(preset("quick"))
    with pytest.raises(ValueError, match="drqn.hidden to be a multiple of 32"):
        check_groupable(preset("quick", drqn={"model": "members", "hidden": 12}, predictor={"model": "members"}))


def test_restart_replays_its_prefix():
    """A restarted episode repeats its stored episode's first k steps (observations, actions, rewards,
    true states) and then goes on by the simulator; its visit counts skip the replayed steps."""
    from inference.training.episodes import COLLECT, EpisodeStore, run_episodes
    from inference.training.draws import MemberDraws
    from inference.training.explore import Archive, VisitCounts
    from recorder.agents import PlannerAgent

    scenario = parse_scenario(TINY_EXIT, origin="tiny_exit.toml")
    agent = PlannerAgent(scenario, scenario.eta)
    first = run_episodes(scenario, agent, 2, 0, seed=1)
    store = EpisodeStore(scenario.n_theta, 4, scenario.horizon, states=True)
    store.add(first)
    cut = np.tile([0, 3], (scenario.n_theta, 1))
    stored = store.take(np.tile([0, 1], (scenario.n_theta, 1)))
    again = run_episodes(scenario, agent, 2, COLLECT, seed=1, restart=(stored, cut))
    for name in ("z", "pos", "rescued"):
        assert (getattr(again, name)[:, 1, :4] == getattr(first, name)[:, 1, :4]).all(), name
    for name in ("actions", "rewards"):
        assert (getattr(again, name)[:, 1, :3] == getattr(first, name)[:, 1, :3]).all(), name
    assert not (again.z[:, 1] == first.z[:, 1]).all()  # it went on by itself
    counts = VisitCounts(scenario.n_theta, scenario.world.n_masks, scenario.world.n_free)
    counts.add(again.pos, again.rescued, again.length, cut + 1)
    assert int(counts.counts.sum()) == int((again.length - cut).sum())
    archive = Archive(scenario.n_theta, scenario.world.n_masks, scenario.world.n_free, scenario.horizon)
    archive.add(first, max_cut=scenario.horizon)
    rows, k = archive.draw(counts, 3, MemberDraws(0, (1,), np.arange(scenario.n_theta)))
    pos, rescued = rows[3].long(), rows[4].long()
    reached = pos.gather(2, k[..., None])[..., 0], rescued.gather(2, k[..., None])[..., 0]
    assert (k > 0).all() and (archive.cut.gather(1, reached[1] * scenario.world.n_free + reached[0]) == k).all()


RELABEL = TINY_EXIT.replace('name = "tiny_exit"', 'name = "relabel"').replace(
    "S1.\n.#2\n..H", "S....H\n.####.\n..1..2").replace('["wall", "empty"]', '["empty", "injury"]')


def test_relabelled_copies_are_episodes_of_the_other_configuration():
    """θ relabelling keeps the prefix of each episode that is equally likely under θ' step by step (moves
    and readings), with θ''s rewards and end (recomputed here from the world's tables); it cuts a copy
    only where θ and θ' differ beside the robot, or at an end; some copies keep a whole episode, some
    are cut (a cross restart replays such a prefix in θ''s maze, ``drqn.cross_restarts``)."""
    from inference.training.episodes import run_episodes
    from inference.training.explore import relabel
    from recorder.agents import PlannerAgent

    scenario = parse_scenario(RELABEL, origin="relabel.toml")
    world, n, b = scenario.world, scenario.n_theta, 8
    ep = run_episodes(scenario, PlannerAgent(scenario, scenario.eta), b, 0, seed=3)
    others = np.array([[t for t in range(n) if t != s] for s in range(n)])
    targets = np.broadcast_to(others[:, None, :], (n, b, n - 1))
    copies, dst = relabel(world, scenario.reward_exit, ep, np.arange(n), targets)
    assert (dst == targets.reshape(-1)).all()
    src, orig = np.repeat(np.arange(n), b * (n - 1)), np.repeat(np.arange(n * b), n - 1)
    flat = lambda x: x.reshape(n * b, *x.shape[2:])  # noqa: E731

    def beside(f: int) -> set[int]:
        return {f} | {int(world.index_of[r, c]) for r, c in world.cells_rc[f] + np.array([[0, 1], [1, 0], [0, -1], [-1, 0]])
                      if 0 <= r < world.index_of.shape[0] and 0 <= c < world.index_of.shape[1] and world.index_of[r, c] >= 0}

    whole = cut = 0
    for i in range(len(dst)):
        s, d, o = int(src[i]), int(dst[i]), int(orig[i])
        pos, z, act, length = flat(ep.pos)[o], flat(ep.z)[o], flat(ep.actions)[o], int(flat(ep.length)[o])
        n_kept = int(copies.length[i])
        assert (copies.z[i, :n_kept + 1] == z[:n_kept + 1]).all() and (copies.actions[i, :n_kept] == act[:n_kept]).all()
        if n_kept == 0:
            continue
        assert world.obs_probs[s, pos[0], z[0]] == world.obs_probs[d, pos[0], z[0]]
        rescued = 0
        for k in range(n_kept):
            p_move = [sum(world.move_probs[act[k], m] for m in range(4) if world.next_pos[t, pos[k], m] == pos[k + 1])
                      for t in (s, d)]
            p_obs = [world.obs_probs[t, pos[k + 1], z[k + 1]] for t in (s, d)]
            assert p_move[0] == p_move[1] and p_obs[0] == p_obs[1], (s, d, k)
            new = world.site_bit[d, pos[k + 1]] & ~rescued
            rescued |= int(world.site_bit[d, pos[k + 1]])
            end = pos[k + 1] == world.start and rescued == world.full_mask[d]
            want = scenario.reward_step + scenario.reward_injury * (new != 0) + scenario.reward_exit * end
            assert abs(copies.rewards[i, k] - want) < 1e-5, (s, d, k)
            assert not end or k == n_kept - 1, (s, d, k)
        assert bool(copies.terminated[i]) == bool(end)
        if n_kept == length:
            whole += 1
        elif not end and n_kept < length - 1:  # cut where the layouts differ beside the robot
            differ = {f for f in range(world.n_free) if world.wall[s, f] != world.wall[d, f]
                      or world.site_bit[s, f] != world.site_bit[d, f]}
            near = set().union(*(beside(int(pos[k])) for k in (n_kept, n_kept + 1)))
            assert differ & near, (s, d, n_kept)
            cut += 1
    assert whole > 0 and cut > 0



def test_cross_restarts_replay_another_thetas_episode_where_it_is_one_of_theirs(tmp_path):
    """A cross restart of θ begins with the first steps of an episode stored under another θ_src, no more
    than relabelling keeps (the prefix equally an episode of θ), and then goes on by the simulator in θ's maze."""
    from inference.training.episodes import run_episodes
    from inference.training.explore import relabel
    from inference.training.pipeline import _Run
    from recorder.agents import PlannerAgent

    scenario = parse_scenario(RELABEL, origin="relabel.toml")
    config = preset("quick", seed=1, drqn={"model": "members", "cross_restarts": 3, "iterations": 2})
    run = _Run(scenario, tmp_path / "bank", config, progress=False)
    planner = PlannerAgent(scenario, scenario.eta)
    run.replay.add(run_episodes(scenario, planner, 4, 0, seed=5))
    episodes, cut = run._cross_restarts(planner, it=0, rows=None)
    n = scenario.n_theta
    stored = run.replay.take(np.tile(np.arange(4), (n, 1)))
    assert (cut > 0).any() and episodes.z.shape[:2] == (n, 3)
    for t in range(n):
        for j in range(3):
            c = int(cut[t, j])
            same = [(s, b) for s in range(n) for b in range(4) if s != t
                    and (stored.z[s, b, :c + 1] == episodes.z[t, j, :c + 1]).all()
                    and (stored.actions[s, b, :c] == episodes.actions[t, j, :c]).all()
                    and (stored.pos[s, b, :c + 1] == episodes.pos[t, j, :c + 1]).all()]
            assert same, (t, j, c)
            kept = [int(relabel(scenario.world, scenario.reward_exit,
                                type(stored)(*(getattr(stored, f)[s:s + 1, b:b + 1] for f in
                                               ("z", "actions", "rewards", "length", "terminated", "pos", "rescued"))),
                                np.array([s]), np.array([[[t]]]))[0].length[0]) for s, b in same]
            assert c <= max(kept), (t, j, c, kept)
            assert episodes.length[t, j] > c or episodes.terminated[t, j]  # it went on in θ's maze


@pytest.mark.parametrize("trusted", [False, True])
def test_trusted_readings_collect_the_drqns_episodes_with_every_reading_right(tiny, tmp_path, trusted):
    """With ``drqn.trusted_readings`` the DRQN explores a copy of the scenario whose readings are its positions
    (the person model's view, recorder.agents), and only the DRQN: the run's scenario, which the per-θ check,
    the predictors' data and the bank use, keeps its reading noise."""
    from inference.training.pipeline import _Run
    from recorder.agents import PlannerAgent

    config = preset("quick", seed=3, drqn={"trusted_readings": trusted, "iterations": 2, "collect_episodes": 8})
    run = _Run(tiny, tmp_path / "bank", config, progress=False)
    run._iteration(0, at=0, length=2, rows=None, planner=PlannerAgent(tiny, tiny.eta))
    stored = run.replay.take(np.tile(np.arange(8), (tiny.n_theta, 1)))
    steps = np.arange(stored.z.shape[-1]) <= stored.length[..., None]
    wrong = int(((stored.z != stored.pos) & steps).sum())
    assert run.scenario is tiny and tiny.p_correct < 1
    assert (wrong == 0) if trusted else (wrong > 0), wrong
    assert run.explored.p_correct == (1.0 if trusted else tiny.p_correct)


@pytest.mark.parametrize("model", ["shared", "members"])
def test_skip_position_trains_the_skip_on_the_true_cells(tiny, tmp_path, model):
    """With ``drqn.skip_position`` a learner step's TD loss is the one whose skips read the replayed episodes'
    true cells, not their readings (which differ at some steps, so the two losses differ); a head that reads
    no observation has nothing to move, and the option is refused there."""
    from inference.training.pipeline import _Run
    from inference.training.draws import MemberDraws
    from inference.training.rl import td_loss
    from recorder.agents import PlannerAgent

    config = preset("quick", seed=3, drqn={"model": model, "skip_position": True, "iterations": 2,
                                           "collect_episodes": 8, "success_share": 0.0})
    run = _Run(tiny, tmp_path / "bank", config, progress=False)
    run.replay.add(run.episodes(PlannerAgent(tiny, tiny.eta), 8, 0))
    skip = run.drqn.skip if model == "members" else run.drqn.skip.weight
    with torch.no_grad():
        skip.normal_(generator=torch.Generator().manual_seed(0))
    n = config.drqn.replay_batch
    z, actions, rewards, length, terminated, pos, _ = run.replay.sample(n, MemberDraws(7, (1,), run.members), True)
    assert ((z != pos) & (torch.arange(z.shape[-1]) <= length[..., None])).any()
    batch = (z, actions, rewards, length, terminated)
    on_pos, on_z = (td_loss(run.drqn, run.target, batch, tiny.gamma, config.drqn.lam, at).detach().numpy()
                    for at in (pos, None))
    assert not np.allclose(on_pos, on_z)
    stepped = run.learner.step(run.replay, MemberDraws(7, (1,), run.members))
    np.testing.assert_allclose(stepped, on_pos, rtol=1e-5)
    with pytest.raises(ValueError, match="drqn.skip_position needs"):
        preset("quick", drqn={"model": model, "skip_position": True, "observation_skip": False})


@pytest.mark.parametrize("model", ["shared", "members"])
def test_branch_actions_fit_the_untaken_actions_to_the_simulators_step(tiny, tmp_path, model):
    """With ``drqn.branch_actions`` each branched step's untaken actions are fitted to r + γ Q_target(z_0..z_k,
    z'), at the online argmax: the same loss as running both networks anew on every explicit history with
    the branch's reading appended. In a maze with sure moves and readings the branches are the maze's own
    next cells, and a learner step takes exactly that loss."""
    from inference.training.draws import MemberDraws
    from inference.training.pipeline import _Run
    from inference.training.rl import branch_steps, simulate_branches, td_loss
    from recorder.agents import PlannerAgent

    sure = dataclasses.replace(tiny, p_intended=1.0, p_correct=1.0)
    config = preset("quick", seed=3, drqn={"model": model, "branch_actions": True, "branch_steps": 3, "batch_episodes": 2,
                                           "shared_batch_episodes": 2, "collect_episodes": 8, "success_share": 0.0,
                                           "exploration": "none"})
    run = _Run(sure, tmp_path / "bank", config, progress=False)
    run.replay.add(run.episodes(PlannerAgent(sure, sure.eta), 8, 0))
    n, k, gamma = config.drqn.replay_batch, 3, sure.gamma
    draws = MemberDraws(7, (1,), run.members)
    z, actions, rewards, length, terminated, pos, rescued = run.replay.sample(n, draws, True)
    where = branch_steps(length, k, draws.random(n * k))
    branches = simulate_branches(sure, run.members, where, pos, rescued, draws.random(n * k * 4 * 2))
    world, theta = sure.world, torch.from_numpy(run.members)[:, None, None, None]
    from_pos = pos.gather(2, where)[..., None]
    assert (where < length[..., None]).all() and (where >= 0).all()
    assert torch.equal(branches.at, torch.from_numpy(world.next_pos)[theta, from_pos, torch.arange(4)])
    assert torch.equal(branches.z, branches.at)  # sure readings
    moved = branches.at != from_pos
    assert moved.any() and (~moved).any()  # some actions walk into a wall
    batch = (z, actions, rewards, length, terminated)
    with torch.no_grad():
        got = td_loss(run.drqn, run.target, batch, gamma, config.drqn.lam, None, branches, 1.0)
        plain = td_loss(run.drqn, run.target, batch, gamma, config.drqn.lam)
        ref = torch.zeros(len(run.members))
        count = torch.zeros(len(run.members))
        for b in range(n):
            for j in range(k):
                for r in range(len(run.members)):
                    step = int(where[r, b, j])
                    for a in range(4):
                        if a == int(actions[r, b, step]):
                            continue
                        seq = torch.cat([z[:, b, :step + 1], branches.z[:, b, j, a, None]], 1)[:, None]  # every θ
                        q_on, _ = run.drqn(seq)
                        q_tg, _ = run.target(seq)
                        v = q_tg[r, 0, -1, q_on[r, 0, -1].argmax()]
                        y = branches.rewards[r, b, j, a] + gamma * (0.0 if branches.terminated[r, b, j, a] else v)
                        ref[r] += torch.nn.functional.smooth_l1_loss(q_on[r, 0, -2, a], y)
                        count[r] += 1
    torch.testing.assert_close(got, plain + ref / count, rtol=1e-4, atol=1e-6)
    stepped = run.learner.step(run.replay, MemberDraws(7, (1,), run.members))
    np.testing.assert_allclose(stepped, got.numpy(), rtol=1e-5)
    with pytest.raises(ValueError, match="drqn.branch_steps"):
        preset("quick", drqn={"branch_actions": True, "branch_steps": 0})


def test_episodic_bonus_matches_a_loop():
    """The count bonus β N^(-1/2) of arriving in each state, and its episodic form (first visit in the
    episode only), equal a plain loop over the steps."""
    from inference.training.explore import VisitCounts

    rng = np.random.default_rng(0)
    counts = VisitCounts(2, 2, 3)
    counts.counts[:] = torch.from_numpy(rng.integers(0, 9, (2, 6)).astype(np.float32))
    pos, rescued = torch.from_numpy(rng.integers(0, 3, (2, 3, 7))), torch.from_numpy(rng.integers(0, 2, (2, 3, 7)))
    for episodic in (False, True):
        got = counts.bonus(pos, rescued, 0.5, episodic)
        for t in range(2):
            for b in range(3):
                seen = {(int(rescued[t, b, 0]), int(pos[t, b, 0]))}
                for k in range(6):
                    s = (int(rescued[t, b, k + 1]), int(pos[t, b, k + 1]))
                    want = 0.5 / max(float(counts.counts[t, s[0] * 3 + s[1]]), 1.0) ** 0.5
                    want *= 1.0 if not episodic or s not in seen else 0.0
                    seen.add(s)
                    assert abs(float(got[t, b, k]) - want) < 1e-6


def test_pure_rl_without_demonstrations(tiny, tmp_path):
    """With no planner episodes in the replay (pretrain and demos 0) the DRQN learns from ε-greedy data
    alone; the choice is recorded in the bank, and negative counts are refused."""
    config = preset("quick", seed=4, drqn={"pretrain_episodes": 0, "pretrain_steps": 0, "demo_episodes": 0,
                                           "iterations": 6, "extra_rounds": 0}, predictor={"steps": 4})
    train(tiny, tmp_path / "bank", config, progress=False)
    meta = json.loads((tmp_path / "bank" / META_FILE).read_text())
    assert meta["train_config"]["drqn"]["demo_episodes"] == 0 and meta["train_config"]["drqn"]["pretrain_steps"] == 0
    import polars as pl

    drqn_steps = pl.read_parquet(tmp_path / "bank" / "curves.parquet").filter(pl.col("phase") == "drqn")["step"]
    assert sorted(set(drqn_steps)) == list(range(6))
    with pytest.raises(ValueError, match="demo_episodes"):
        preset("quick", drqn={"demo_episodes": -1})


def test_bank_round_trip(tiny_bank, tiny, tmp_path):
    """Loading a saved bank restores every tensor and the metadata; resuming a finished run changes nothing."""
    bank = load_bank(tiny_bank, tiny)
    copy = tmp_path / "copy"
    shutil.copytree(tiny_bank, copy)
    train(tiny, copy, preset("quick", seed=1, **MEMBERS), resume=True, progress=False)
    again = load_bank(copy, tiny)
    for a, b in zip(bank.drqn.state_dict().values(), again.drqn.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(bank.predictor.state_dict().values(), again.predictor.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert bank.meta["thetas"] == again.meta["thetas"]
    meta_mode = (tiny_bank / META_FILE).stat().st_mode & 0o777
    assert (tiny_bank / WEIGHTS_FILE).stat().st_mode & 0o777 == meta_mode  # the umask's, not safetensors' 0600


def test_predictors_refit_on_another_runs_drqn(tiny_bank, tiny, tmp_path):
    """``drqn_from`` takes a finished run's DRQN and fits only the predictors: with the same config the bank
    is that run's, bit for bit; with other predictor settings only the predictors differ; a DRQN config that
    differs, or a folder with no checkpoint, is refused naming the file and the field."""
    config = preset("quick", seed=1, **MEMBERS)
    base = load_bank(tiny_bank, tiny)
    same = load_bank(train(tiny, tmp_path / "same", config, progress=False, drqn_from=tiny_bank), tiny)
    for name in ("drqn", "predictor", "blind"):
        for a, b in zip(getattr(base, name).state_dict().values(), getattr(same, name).state_dict().values(), strict=True):
            assert torch.equal(a, b), name
    assert same.meta["metrics"]["drqn_from"]["seed"] == 1
    other = load_bank(train(tiny, tmp_path / "other", config.replace(predictor={"steps": 7}), progress=False,
                            drqn_from=tiny_bank), tiny)
    for a, b in zip(base.drqn.state_dict().values(), other.drqn.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert not all(torch.equal(a, b) for a, b in zip(base.predictor.state_dict().values(),
                                                     other.predictor.state_dict().values(), strict=True))
    with pytest.raises(BankError, match="checkpoint.pt: field 'config.drqn'"):
        train(tiny, tmp_path / "x", config.replace(drqn={"lr": 1e-4}), progress=False, drqn_from=tiny_bank)
    with pytest.raises(BankError, match="checkpoint.pt: field 'config.head_hidden'"):
        train(tiny, tmp_path / "z", config.replace(head_hidden=8), progress=False, drqn_from=tiny_bank)
    with pytest.raises(BankError, match="no checkpoint"):
        train(tiny, tmp_path / "y", config, progress=False, drqn_from=tmp_path / "nothing")
    # a checkpoint written before drqn.observation_readout and drqn.theta_terms existed: their absence means
    # off, as it trained
    import shutil

    from inference.training.config import ADDED_DRQN_FIELDS
    from inference.training.pipeline import CHECKPOINT_FILE

    older = tmp_path / "older"
    shutil.copytree(tiny_bank, older)
    ck = torch.load(older / CHECKPOINT_FILE, weights_only=True)
    for name, absent in ADDED_DRQN_FIELDS.items():
        if ck["config"]["drqn"][name] == absent:  # the fields at the value their absence means (distill_steps is not)
            del ck["config"]["drqn"][name]
    assert "observation_readout" not in ck["config"]["drqn"] and ck["config"]["drqn"]["distill_steps"] == 200
    torch.save(ck, older / CHECKPOINT_FILE)
    adopted = load_bank(train(tiny, tmp_path / "adopted", config, progress=False, drqn_from=older), tiny)
    for a, b in zip(base.drqn.state_dict().values(), adopted.drqn.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(BankError, match="checkpoint.pt: field 'config.drqn'"):
        train(tiny, tmp_path / "w", config.replace(drqn={"observation_readout": True}), progress=False, drqn_from=older)
    with pytest.raises(ValueError, match="drqn.theta_terms is a shared DRQN's"):  # members: no θ terms to differ in
        config.replace(drqn={"theta_terms": "pairs"})


def test_bank_for_another_scenario_is_an_error(tiny_bank):
    """A bank trained on one scenario refuses another, naming bank.json, the scenario_sha256 field and the
    other scenario's file, and saying so where the two share a name (a user's file named like a shipped one)."""
    other = parse_scenario(TINY.replace("injury = 5.0", "injury = 6.0"), origin="other.toml")
    with pytest.raises(BankError, match=r"bank\.json: field 'scenario_sha256'.* 'tiny' from other\.toml, .*same name"):
        load_bank(tiny_bank, other)
    with pytest.raises(BankError, match="scenario_sha256"):
        make_method("learned", other, bank=tiny_bank)


def test_corrupted_bank_is_an_error(tiny_bank, tiny, tmp_path):
    """A truncated weights file or a corrupted bank.json is a BankError that names the file."""
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bank, broken)
    weights = broken / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-100])
    with pytest.raises(BankError, match=r"weights\.safetensors.*truncated or corrupted"):
        load_bank(broken, tiny)
    shutil.copy(tiny_bank / WEIGHTS_FILE, weights)
    meta = broken / META_FILE
    text = meta.read_text()
    meta.write_text(text[: len(text) // 2])
    with pytest.raises(BankError, match=r"bank\.json: not valid JSON"):
        load_bank(broken, tiny)
    d = json.loads(text)
    del d["xi"]
    meta.write_text(json.dumps(d))
    with pytest.raises(BankError, match=r"bank\.json: field 'xi' is missing"):
        load_bank(broken, tiny)


@pytest.mark.parametrize("likelihood", ["categorical", "paper"])
@pytest.mark.parametrize("use_actions", [False, True])
def test_learned_posterior_is_normalised(tiny_bank, tiny, tiny_recordings, likelihood, use_actions):
    """The learned posterior is a distribution over θ at every step, with and without recorded actions."""
    method = make_method("learned", tiny, bank=tiny_bank, likelihood=likelihood)
    episodes = [read(p).without_ground_truth() for p in tiny_recordings]
    traces = run_batch(method, episodes, use_actions=use_actions)
    for tr, ep in zip(traces, episodes, strict=True):
        assert tr.posterior.shape == (ep.n_steps + 1, tiny.n_theta)
        assert np.allclose(tr.posterior.sum(axis=1), 1.0) and (tr.posterior >= 0).all()
        assert np.allclose(tr.action_probs.sum(axis=1), 1.0)


def test_unknown_likelihood_is_an_error(tiny_bank, tiny):
    """--likelihood accepts only categorical and paper."""
    with pytest.raises(ValueError, match="likelihood"):
        make_method("learned", tiny, bank=tiny_bank, likelihood="gaussian")


def test_drqn_agent_records(tiny_bank, tiny, tmp_path):
    """The drqn agent records readable episodes under every θ."""
    agent = make_agent("drqn", tiny, bank=tiny_bank)
    paths = record(tiny, agent, list(range(tiny.n_theta)), 2, 5, tmp_path, {"test": True})
    assert len(paths) == 12
    ep = read(paths[0])
    assert ep.agent == "drqn" and ep.n_steps >= 1 and ep.actions is not None


def test_train_command_smoke(tmp_path, capsys, monkeypatch):
    """`percept train --preset quick` on a scenario file writes a loadable bank with its supervised
    baseline, and the training curves to rerun on request; ``--set`` overrides reach bank.json, and a bad
    one is an error naming it."""
    from percept.cli import main

    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    out, rrd = tmp_path / "bank", tmp_path / "curves.rrd"
    for bad, why in (("drqn.lam=x", "drqn.lam must be of type float"), ("drqn.nope=1", "drqn has no field 'nope'"),
                     ("drqn.model=members", "--networks"), ("drqn.lam=2", "drqn.lam must be in [0, 1], got 2.0"),
                     ("drqn.collect_policy=soft", "drqn.collect_policy must be greedy or boltzmann"),
                     ("head_hidden=wide", "head_hidden must be of type int"),
                     ("seed=3", "or one of the top-level fields eta=VALUE")):
        assert main(["train", "--scenario", str(scenario_file), "--out", str(out), "--set", bad]) == 2
        assert why in capsys.readouterr().err
    # two threads: the supervised classifier is fitted beside the predictor's fit, in the run (not afterwards)
    def afterwards(*args, **kwargs):
        raise AssertionError("the command fitted the classifier after the run")

    monkeypatch.setattr("inference.supervised.train_supervised_bank", afterwards)
    assert main(["--threads", "2", "train", "--scenario", str(scenario_file), "--out", str(out), "--preset", "quick",
                 "--seed", "2", "--rrd", str(rrd), "--demos", "1", "--set", "drqn.cross_restarts=1",
                 "predictor.steps=40", "head_hidden=16"]) == 0
    monkeypatch.undo()
    assert "training tiny (6 configurations): shared DRQN, " in capsys.readouterr().out  # the budget, before the run
    meta = load_bank(out, parse_scenario(TINY)).meta
    assert meta["seed"] == 2 and meta["train_config"]["drqn"]["demo_episodes"] == 1
    assert meta["train_config"]["drqn"]["pretrain_episodes"] == 16
    assert meta["train_config"]["drqn"]["cross_restarts"] == 1 and meta["train_config"]["predictor"]["steps"] == 40
    assert meta["train_config"]["head_hidden"] == 16 and meta["architecture"]["head_hidden"] == 16  # a top-level field
    import rerun as rr

    paths = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream().to_chunks()}
    for series in ("drqn/episode_return/theta00", "drqn/td_loss/theta05", "distill/distill_loss/theta01",
                   "predictor/predictor_ce/theta03"):
        assert f"/training/{series}" in paths, series
    assert make_method("supervised", parse_scenario(TINY), bank=out).name == "supervised"
    # ... and it is the classifier that fitting it afterwards on the saved bank gives, bit for bit
    from inference.supervised import META_FILE as SUPERVISED_META
    from inference.supervised import WEIGHTS_FILE as SUPERVISED_WEIGHTS
    from inference.supervised import train_supervised_bank

    again = tmp_path / "again"
    again.mkdir()
    for name in ("bank.json", "weights.safetensors"):
        shutil.copy(out / name, again / name)
    train_supervised_bank(again, parse_scenario(TINY))
    assert (again / SUPERVISED_WEIGHTS).read_bytes() == (out / SUPERVISED_WEIGHTS).read_bytes()
    assert json.loads((again / SUPERVISED_META).read_text()) == json.loads((out / SUPERVISED_META).read_text())


class ReferenceLearned:
    """Eq. (13) read off the bank's modules: at every step the whole history goes through
    ``Predictor.forward``/``heads``/``end_logit`` and ``DRQN.forward`` again (the filter's reference)."""

    def __init__(self, fast):
        self.fast, self.scenario, self.name = fast, fast.scenario, fast.name

    def _ll(self, hist, z_next, action):
        pred, drqn, eta = self.fast._pred, self.fast._drqn, self.fast.eta
        zt = torch.as_tensor(np.asarray(hist), dtype=torch.long).T[None].expand(self.scenario.n_theta, -1, -1)
        h, _ = pred(zt)  # [Θ, R, T, H]
        logits, mean = pred.heads(h[:, :, -1:], z=zt[:, :, -1:])  # [Θ, R, 1, A+1, F]
        if self.fast.likelihood == "categorical":
            logp = torch.log_softmax(logits[:, :, 0, :4], dim=-1)  # [Θ, R, A, F]
            log_pred = logp[:, torch.arange(len(z_next)), :, torch.as_tensor(z_next)].transpose(0, 1)
        else:
            target = self.fast._rc[torch.as_tensor(z_next)][None, :, None]
            log_pred = torch.log_softmax(-self.fast.xi * (mean[:, :, 0, :4] - target).norm(dim=-1), dim=-1)
        log_pi = torch.log_softmax(eta * drqn(zt)[0][:, :, -1].double(), -1).float() if drqn else -np.log(4.0)
        joint = log_pred + log_pi
        ll = torch.logsumexp(joint, -1) if action is None else joint[:, torch.arange(len(action)), action]
        return (ll + torch.nn.functional.logsigmoid(-pred.end_logit(h[:, :, -1:], zt[:, :, -1:])[..., 0])).T.double().numpy()

    def start(self, z0):
        before = torch.full((self.scenario.n_theta, len(z0), 1), self.scenario.world.n_free)
        logits, _ = self.fast._pred.heads(self.fast._pred.initial_summary(len(z0)), z=before)
        ll = torch.log_softmax(logits[:, :, 0, NO_ACTION], -1)[:, torch.arange(len(z0)), torch.as_tensor(z0)]
        ll = ll.T.double().numpy() if self.fast.likelihood == "categorical" else np.zeros((len(z0), self.scenario.n_theta))
        return [list(z0)], ll

    def step(self, state, z_next, action):
        with torch.no_grad():
            return state + [list(z_next)], self._ll(state, z_next, None if action is None else torch.as_tensor(action))

    def action_probs(self, state):
        if self.fast._drqn is None:
            return np.full((len(state[0]), self.scenario.n_theta, 4), 0.25)
        with torch.no_grad():
            zt = torch.as_tensor(np.asarray(state), dtype=torch.long).T[None].expand(self.scenario.n_theta, -1, -1)
            q = self.fast._drqn(zt)[0][:, :, -1].double().numpy()  # [Θ, R, A]
        return boltzmann(q.transpose(1, 0, 2), self.fast.eta)

    def end(self, state, terminated):
        with torch.no_grad():
            zt = torch.as_tensor(np.asarray(state), dtype=torch.long).T[None].expand(self.scenario.n_theta, -1, -1)
            logit = self.fast._pred.end_logit(self.fast._pred(zt)[0][:, :, -1:], zt[:, :, -1:])[..., 0].double()
            ll = torch.where(torch.as_tensor(terminated)[None], torch.nn.functional.logsigmoid(logit),
                             torch.nn.functional.logsigmoid(-logit))
        return ll.T.numpy()

    def select(self, state, rows):
        return [list(np.asarray(z)[rows]) for z in state]


@pytest.mark.parametrize("options", [{}, {"likelihood": "paper"}, {"behaviour": "uniform"}])
@pytest.mark.parametrize("use_actions", [False, True])
def test_filter_equals_module_reference(tiny_bank, tiny, tiny_recordings, options, use_actions):
    """The step-by-step filter gives the posteriors of the bank's modules run over each whole history, to
    float32 tolerance, in batches of any size."""
    episodes = [read(p) for p in tiny_recordings[:8]]
    fast = make_method("learned", tiny, bank=tiny_bank, **options)
    ref = run_batch(ReferenceLearned(fast), episodes, use_actions=use_actions, block_size=1)
    for block in (1, 3, 8):
        for a, b in zip(run_batch(fast, episodes, use_actions=use_actions, block_size=block), ref, strict=True):
            assert np.allclose(a.posterior, b.posterior, atol=1e-4)
            assert np.allclose(a.log_evidence, b.log_evidence, atol=1e-4, rtol=1e-5)
            assert np.allclose(a.theta_action_probs, b.theta_action_probs, atol=1e-4)


def test_two_threads_train_the_bank_of_one(tiny, tmp_path):
    """With two torch threads the blind predictor is fitted on a thread of its own beside the DRQN and
    the predictor (each on one thread), and the per-θ predictor in two θ halves, one per thread, with a
    checkpoint between steps: weights and curves are bit-identical to a one-thread run."""
    import polars as pl

    from inference.training.pipeline import _Run, _Split

    config = preset("quick", seed=4, drqn={"iterations": 6, "extra_rounds": 0}, predictor={"steps": 6},
                    blind={"steps": 40}, schedule={"checkpoint_every_s": 0.0})
    threads, fit, split_step, where, halves = torch.get_num_threads(), _Run.fit, _Split.step, {}, []

    def recording_fit(self, phase, *args, **kwargs):  # which thread fits which predictor
        where[(torch_threads, phase)] = threading.current_thread() is threading.main_thread()
        return fit(self, phase, *args, **kwargs)

    def recording_step(self, *args, **kwargs):
        halves.append([part.tolist() for part in self.parts])
        return split_step(self, *args, **kwargs)

    try:
        _Run.fit, _Split.step = recording_fit, recording_step
        for torch_threads in (1, 2):  # the 2-thread run joins its halves only at the end (no checkpoint between)
            torch.set_num_threads(torch_threads)
            train(tiny, tmp_path / str(torch_threads),
                  config if torch_threads == 1 else config.replace(schedule={"checkpoint_every_s": 1e9}), progress=False)
            assert torch.get_num_threads() == torch_threads
    finally:
        _Run.fit, _Split.step = fit, split_step
        torch.set_num_threads(threads)
    assert where == {(1, "blind"): True, (1, "predictor"): True, (2, "blind"): False, (2, "predictor"): True}
    assert halves == [[[0, 1, 2], [3, 4, 5]]] * 6  # the 2-thread run's predictor steps, in θ halves

    checkpoint = _Run.checkpoint

    def stop_in_the_predictor_phase(self, force=False):  # Ctrl-C just after the checkpoint of predictor step 3
        checkpoint(self, force)
        if self.done["predictor"] == 3 and not force:
            raise KeyboardInterrupt

    try:  # the split fit resumed from a checkpoint: its halves start from their share of Adam's state
        torch.set_num_threads(2)
        _Run.checkpoint = stop_in_the_predictor_phase
        with pytest.raises(KeyboardInterrupt):
            train(tiny, tmp_path / "resumed", config, progress=False)
        _Run.checkpoint, _Split.step, halves = checkpoint, recording_step, []
        train(tiny, tmp_path / "resumed", config, resume=True, progress=False)
        assert halves == [[[0, 1, 2], [3, 4, 5]]] * 3  # steps 3-5, split again
    finally:
        _Split.step = split_step
        _Run.checkpoint = checkpoint
        torch.set_num_threads(threads)
    one, two, resumed = (load_bank(tmp_path / str(n), tiny) for n in (1, 2, "resumed"))
    for other in (two, resumed):
        for a, b in ((one.drqn, other.drqn), (one.predictor, other.predictor), (one.blind, other.blind)):
            sa, sb = a.state_dict(), b.state_dict()
            assert all(torch.equal(sa[k], sb[k]) for k in sa)
    curves = [pl.read_parquet(tmp_path / str(n) / "curves.parquet").sort("phase", "step", "theta")
              for n in (1, 2, "resumed")]
    assert curves[0].equals(curves[1]) and curves[0].equals(curves[2])
    assert curves[0].filter(pl.col("phase") == "blind").height == 40 * tiny.n_theta


def test_lstm_recurrence_matches_autograd_of_the_plain_loop():
    """The hand-written backward pass of the LSTM recurrence gives autograd's gradients of the plain
    per-step loop (float64, for every input: gate inputs, recurrent weights, initial state), and its
    outputs are the loop's; gradcheck agrees."""
    from inference.models import lstm_recurrence

    def plain(gx, w_h, h, c):  # the recurrence as written before, step by step under autograd
        hd, outs = w_h.shape[1], []
        for gx_k in gx.unbind(1):
            g = torch.baddbmm(gx_k, h, w_h)
            s = torch.sigmoid(g)
            c = s[..., hd: 2 * hd] * c + s[..., :hd] * torch.tanh(g[..., 2 * hd: 3 * hd])
            h = s[..., 3 * hd:] * torch.tanh(c)
            outs.append(h)
        return torch.stack(outs, dim=2), (h, c)

    gen = torch.Generator().manual_seed(0)
    g_, t, n, hd = 3, 6, 4, 5

    def randn(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    inputs = [x.requires_grad_() for x in (randn(g_, t, n, 4 * hd), 0.5 * randn(g_, hd, 4 * hd), randn(g_, n, hd),
                                           randn(g_, n, hd))]
    weights = [randn(g_, n, t, hd), randn(g_, n, hd), randn(g_, n, hd)]
    got = []
    for f in (plain, lstm_recurrence):
        out, (h, c) = f(*inputs)
        loss = (out * weights[0]).sum() + (h * weights[1]).sum() + (c * weights[2]).sum()
        got.append([out.detach(), h.detach(), c.detach(), *torch.autograd.grad(loss, inputs)])
    for a, b in zip(*got, strict=True):
        assert torch.allclose(a, b, atol=1e-12, rtol=1e-10)
    assert torch.autograd.gradcheck(lambda *x: lstm_recurrence(*x)[0], inputs)
    with torch.no_grad():  # without gradients: the same outputs, nothing kept for a backward pass
        out, (h, c) = lstm_recurrence(*inputs)
    assert torch.allclose(out, got[0][0], atol=1e-12) and torch.allclose(c, got[0][2], atol=1e-12)


def test_recurrence_skips_the_steps_past_each_sequences_end():
    """With ``steps`` a shared LSTM runs each (θ, episode) row only up to its own length (rows sorted
    by length, step k on the rows that reach it): at those steps the outputs and every parameter's
    gradient are the full recurrence's (float64), the outputs past them are zero, no final state is
    returned, and gradcheck agrees with the packed backward pass."""
    from inference.models import lstm_recurrence, sorted_rows
    from inference.shared import SharedLSTM

    gen = torch.Generator().manual_seed(3)
    lstm = SharedLSTM(6, 10, 8, gen).double()
    features = torch.rand(3, 6, generator=gen, dtype=torch.float64)
    z = torch.randint(0, 10, (3, 5, 12), generator=gen)
    steps = torch.randint(0, 13, (3, 5), generator=gen)
    steps[0, 0], steps[1, 1], steps[2, 2] = 12, 0, 1  # a whole row, an empty one, one step
    kept = (torch.arange(12) < steps[..., None]).double()[..., None]
    weights = torch.randn(3, 5, 12, 8, generator=gen, dtype=torch.float64)
    got = []
    for s in (None, steps):
        lstm.zero_grad()
        out, state = lstm(z, features, None, s)
        (out * weights * kept).sum().backward()
        got.append((out, state, [p.grad.clone() for p in lstm.parameters()]))
    (full, full_state, full_grads), (packed, packed_state, packed_grads) = got
    assert full_state is not None and packed_state is None
    assert torch.allclose(full * kept, packed * kept, atol=1e-13) and not (packed * (1 - kept)).any()
    assert all(torch.allclose(a, b, atol=1e-13) for a, b in zip(full_grads, packed_grads, strict=True))
    order, active = sorted_rows(torch.tensor([2, 0, 3, 3, 1]), 4)
    assert order.tolist() == [2, 3, 0, 4, 1] and active == [4, 3, 2, 0]
    inputs = [torch.randn(*shape, generator=gen, dtype=torch.float64).requires_grad_()
              for shape in ((1, 6, 5, 16), (1, 4, 16), (1, 5, 4), (1, 5, 4))]
    assert torch.autograd.gradcheck(lambda *x: lstm_recurrence(*x, active=[5, 4, 4, 2, 1, 0])[0], inputs)
    with pytest.raises(ValueError, match="non-increasing"):
        lstm_recurrence(*inputs, active=[3, 4, 4, 2, 1, 0])


@pytest.mark.parametrize("name, options", [("learned", {}), ("learned", {"likelihood": "paper"}), ("trajectory", {})])
@pytest.mark.parametrize("use_actions", [False, True])
def test_online_step_equals_batched_replay(rescue, rescue_recordings, name, options, use_actions):
    """The one-recording step a live session takes (products as rows, numpy) gives, at every step, the
    posterior, log evidence and per-θ action predictions of the batched replay of the same recording
    (replayed beside a copy of itself, so the batched step runs throughout) to float32 rounding
    (measured: posteriors 2.5e-6, log evidence 3.4e-7 relative, action predictions 1.2e-5)."""
    from inference import OnlineFilter

    method = make_method(name, rescue, eta=rescue.eta, **options)
    for path in rescue_recordings[:6]:
        ep = read(path)
        batched = run_batch(method, [ep, ep], use_actions=use_actions)[0]
        online = OnlineFilter(method)
        for k, z in enumerate(ep.observations):
            action = int(ep.actions[k - 1]) if use_actions and k else None
            post = online.update(tuple(z), action)
            if k == ep.n_steps:  # the replay conditions its last step on how the episode ended
                post = online.finish(ep.end_reason == topics.TERMINATED)
            assert np.allclose(post.posterior, batched.posterior[k], rtol=0, atol=5e-5), (path.name, k)
            assert np.allclose(online._belief.log_evidence(), batched.log_evidence[k], rtol=1e-5, atol=0)
            assert np.allclose(online._belief.action_probs()[0], batched.theta_action_probs[k], rtol=0, atol=1e-4)
        assert online.k == ep.n_steps


def test_train_command_refuses_to_replace_a_bank_or_a_run(tmp_path, capsys):
    """`percept train` into a folder that holds a bank, or an unfinished run's checkpoint, is refused before any
    training (a repeated command would lose it); --overwrite replaces, --resume continues, not both."""
    from percept.cli import main

    scenario_file = tmp_path / "tiny.toml"
    scenario_file.write_text(TINY)
    out = tmp_path / "bank"
    out.mkdir()
    (out / META_FILE).write_text("{}")
    base = ["train", "--scenario", str(scenario_file), "--out", str(out), "--preset", "quick"]
    assert main(base) == 2
    assert "holds a model bank" in capsys.readouterr().err and (out / META_FILE).read_text() == "{}"
    (out / META_FILE).unlink()
    (out / "checkpoint.pt").write_bytes(b"x")
    assert main(base) == 2
    assert "--resume continues it" in capsys.readouterr().err and (out / "checkpoint.pt").read_bytes() == b"x"
    (out / "checkpoint.pt").unlink()
    (out / "groups").mkdir()  # a run in θ groups keeps its parts there
    assert main(base) == 2
    assert "holds the θ groups of an unfinished run" in capsys.readouterr().err
    assert main([*base, "--resume", "--overwrite"]) == 2
    assert "choose one" in capsys.readouterr().err


def test_train_command_names_the_configurations_the_planner_cannot_finish(tmp_path, capsys):
    """Where the start is walled in (θ 1 of this maze), the planner never reaches the exit either, so the ratio
    of greedy to planner return says nothing there: `percept train` names those θ, and bank.json records every
    θ's planner share of finished episodes."""
    from percept.cli import main

    scenario_file = tmp_path / "sealed.toml"
    scenario_file.write_text('name = "sealed"\ngrid = """\n#####\n#S1H#\n#####\n"""\n[cells.1]\n'
                             'options = ["empty", "wall"]\n[episode]\nhorizon = 8\n')
    out = tmp_path / "bank"
    assert main(["train", "--scenario", str(scenario_file), "--out", str(out), "--preset", "quick",
                 "--set", "predictor.steps=5", "blind.steps=5"]) == 0
    text = capsys.readouterr().out
    assert "1 configuration(s) in which the planner itself never finished (every injury rescued and back at S)" in text
    assert "θ 1" in text and "η 10" in text
    done = json.loads((out / META_FILE).read_text())["metrics"]["planner_terminated_per_theta"]
    assert done[1] == 0 and done[0] > 0.5


def test_train_summary_names_twenty_configurations_then_points_to_the_bank(rescue, tmp_path, capsys):
    """Where more than 20 θ fall short (or never finish under the planner), the summary names the first 20
    and points to bank.json for the rest, instead of one line of every θ's cells (56,540 characters at 1152 θ)."""
    from inference.training import preset
    from percept.commands.train import Job, _summary

    meta = json.loads((Path(__file__).parents[1] / "inference" / "banks" / "rescue" / META_FILE).read_text())
    meta["metrics"] |= {"short_thetas": list(range(25)), "planner_terminated_per_theta": [0.0] * 30 + [1.0] * 2}
    (tmp_path / META_FILE).write_text(json.dumps(meta))
    _summary(Job(rescue, tmp_path, preset("full")), tmp_path, "full")
    stuck, short = capsys.readouterr().out.splitlines()[1:]
    assert stuck.startswith("30 configuration(s)") and "θ 19 … (all in" in stuck and "θ 20" not in stuck
    assert short.startswith("25 configuration(s)") and "θ 19 (" in short and "θ 20 (" not in short
    assert short.endswith("metrics.short_thetas)") and len(short) < 2000


@pytest.mark.parametrize("lam", [0.0, 0.3, 1.0])
def test_peng_targets_follow_the_backward_recursion(lam):
    """Peng's Q(λ) returns of the TD loss against the recursion written out per episode in plain Python,
    for episodes that end by termination (bootstrap 0) or by the horizon, of every length from 1 to T."""
    from inference.training.rl import peng_targets

    g = torch.Generator().manual_seed(4)
    n, b, t, gamma = 3, 5, 9, 0.9
    v, rewards = torch.randn(n, b, t + 1, generator=g), torch.randn(n, b, t, generator=g)
    length = torch.randint(1, t + 1, (n, b), generator=g)
    length[0, 0], length[0, 1] = 1, t
    terminated = torch.rand(n, b, generator=g) < 0.5
    y = peng_targets(v, rewards, length, terminated, gamma, lam)
    for i in range(n):
        for j in range(b):
            L = int(length[i, j])
            ref = [0.0] * L
            ref[L - 1] = float(rewards[i, j, L - 1]) + gamma * (0.0 if terminated[i, j] else float(v[i, j, L]))
            for k in range(L - 2, -1, -1):
                ref[k] = float(rewards[i, j, k]) + gamma * ((1 - lam) * float(v[i, j, k + 1]) + lam * ref[k + 1])
            assert np.allclose(y[i, j, :L].numpy(), ref, atol=1e-5), (i, j)
            assert torch.all(y[i, j, L:] == 0)


@pytest.mark.parametrize("kind", ["members", "shared", "shared-recurrent"])
def test_states_and_head_give_forwards_q_and_go_on_from_any_step(kind):
    """DRQN.states + DRQN.head equal forward's Q on the steps that matter (and its gradients), the cell states
    carry no gradient, and the recurrence continued one step from the state after step k gives forward's Q at k + 1."""
    from inference.shared import SharedDRQN

    torch.manual_seed(0)
    z, steps = torch.randint(0, 10, (3, 5, 7)), torch.randint(1, 8, (3, 5))
    net = {"members": lambda: DRQN(3, 10, 16, 8, observation_skip=True),
           "shared": lambda: SharedDRQN(torch.randn(3, 4), 10, 16, 8, observation_skip=True),
           "shared-recurrent": lambda: SharedDRQN(torch.randn(3, 4), 10, 16, 8, theta_weights="lstm_recurrent")}[kind]()
    q, _ = net(z, steps=steps)
    h, c = net.states(z, steps)
    mask = (torch.arange(7) < steps[..., None])[..., None]
    assert h.requires_grad and not c.requires_grad
    torch.testing.assert_close(net.head(h, z) * mask, q * mask, rtol=0, atol=0)
    grads = [torch.autograd.grad((x * mask).sum(), list(net.parameters()), allow_unused=True) for x in (q, net.head(h, z))]
    for a, b in zip(*grads, strict=True):
        assert (a is None) == (b is None) and (a is None or torch.equal(a, b))
    with torch.no_grad():
        full, _ = net(z)
        h, c = net.states(z)
        on, _ = net(z[:, :, 4:5], state=(h[:, :, 3].contiguous(), c[:, :, 3].contiguous()))
    torch.testing.assert_close(on[:, :, 0], full[:, :, 4], rtol=0, atol=1e-6)
