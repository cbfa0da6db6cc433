"""What determines a trained bank: :class:`TrainConfig`, grouped by concern (the DRQN's reinforcement
learning, the predictors' supervised fits, the schedule of checkpoints and evaluation), and its presets.

The resolved config (η filled in, γ added) is saved into ``bank.json`` and the checkpoint, nested by
group: ``{"drqn": {...}, "predictor": {...}, "blind": {...}, "schedule": {...}, ...}``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field

import numpy as np

from recorder import Scenario

from ..bank import LIKELIHOODS
from ..models import DRQN_HIDDEN, HEAD_HIDDEN, PREDICTOR_HIDDEN
from ..shared import MODELS, shared_architecture, theta_layers, theta_terms
from .explore import exploration_parts

BLIND_AGENTS = ("explorer", "random", "planner")
COLLECT_POLICIES = ("greedy", "boltzmann")
SHARED_DRQN_HIDDEN = 64  # LSTM width of a shared DRQN
SHARED_PREDICTOR_HIDDEN = 128  # LSTM width of shared predictors


@dataclass(frozen=True)
class DRQNConfig:
    """Behaviour model (II): ε-greedy Q-learning of the DRQN ensemble on replayed whole episodes."""

    hidden: int = DRQN_HIDDEN
    """LSTM width"""
    model: str = "shared"
    """shared (one DRQN for every θ, conditioned on θ's cell options: :mod:`inference.shared`) or members
    (one DRQN per θ, an ensemble; needed to train θ groups apart)"""
    shared_hidden: int = SHARED_DRQN_HIDDEN
    """LSTM width of the shared DRQN (``model`` shared; it serves every θ, so it is wider)"""
    theta_weights: str = ""
    """layers of a shared DRQN whose weights θ enters (W_θ = W + Σ_f c_θf W_f, :mod:`inference.shared`),
    +-joined among lstm_input, lstm_recurrent, fc and q; "" none (θ in the biases only)"""
    theta_terms: str = ""
    """terms a shared DRQN adds to θ's features c_θ (:func:`~inference.shared.drqn_features`), +-joined among
    pairs (the products of two cells' options) and own (a one-hot of θ itself); "" none, the one-hot of each
    cell's option only. On ``nine`` (seed 0) learned / exact 0.592 (pairs) and 0.707 (own) against 0.800 and
    0.738 for two draws without: not the default (docs/learned.md, "More of θ in the DRQN")"""
    dueling: bool = False
    """a shared DRQN's head as dueling streams (Wang et al. 2016), Q = V + A - mean_a A, folded into one q
    layer per θ when served: what any action's return teaches moves V, so an action seldom tried keeps a Q
    near its state's value. With ``eps_start`` 0.5 and ``eps_end`` 0.2 it narrowed ``hundred``'s
    best-vs-second Q gap toward the planner's on two seeds, but learned / exact went 0.405 → 0.501 and
    0.473 → 0.439 there and 0.975 → 0.945 on ``rescue``: not the default (docs/learned.md)"""
    observation_skip: bool = True
    """the current observation z_k also enters the head's hidden layer directly, one row per (θ, cell):
    relu(fc(h_k) + S_θ[z_k]), S_θ = S + Σ_f c_θf S_f in a shared DRQN (:class:`~inference.shared.ObservationSkip`;
    zero at the start), so Q_θ can tie an action to the reading and θ's cells without the LSTM's history.
    Learned / exact: ``hundred`` 0.727 → 0.847 and 0.720 → 0.847 (seeds 0 / 1), ``nine`` 0.590 → 0.800 and
    0.585 → 0.732, ``yard`` 0.815 → 0.868 and 0.796 → 0.875, ``rescue`` 0.987; no gain on ``fork`` (0.916 → 0.894)
    and ``corridor`` (0.951 → 0.915) (docs/learned.md, "The reading straight into the heads");
    false gives the banks before"""
    observation_readout: bool = False
    """the head's output also reads its hidden layer x through a matrix per (θ, cell) of the current
    observation: Q_θ(h_k, a) = q(x)_a + x · R_θ[z_k][:, a], R_θ = R + Σ_f c_θf R_f in a shared DRQN (zero at the
    start), so the history's features (what has been rescued) can weigh each action differently at each reading.
    On ``nine`` (seed 0, with the skip) learned / exact 0.743 against the skip alone's 0.800 (a head twice as wide,
    ``head_hidden=128``, gave 0.759): not the default (docs/learned.md, "Where `nine`'s gap is now")"""
    theta_batch: int = 32
    """a shared DRQN's configurations per iteration: each iteration collects and learns on this many θ
    (a fresh share of a per-epoch permutation), so its cost does not grow with Θ (0 or ≥ Θ: every θ;
    per-θ members always train every θ, each its own network)"""
    iterations: int = 0
    """collect-then-learn iterations (0: derived from the scenario, see :func:`resolve`)"""
    iterations_per_state_step: float = 0.08
    """derived iterations per true state (rescued set × cell, M · F) and step of the horizon"""
    min_iterations: int = 200
    """fewest derived iterations"""
    max_iterations: int = 3000
    """most derived iterations"""
    collect_episodes: int = 2
    """episodes per θ collected each iteration (all θ in lockstep)"""
    pretrain_episodes: int = 0
    """planner episodes per θ that seed the replay before the first iteration (0: none)"""
    pretrain_steps: int = 500
    """gradient steps on the seeded replay before exploration starts (short episodes: cheap)"""
    demo_episodes: int = 0
    """planner episodes per θ added to the replay each iteration (0 with ``pretrain_episodes`` 0: from reward
    alone, the default; Q-learning is off-policy, so they only add data)"""
    exploration: str = "count+restarts"
    """exploration aid from reward alone (:mod:`.explore`): none, or a +-joined subset of count (a bonus
    β/√N over the true (rescued set, cell) per θ) and restarts (episodes restarted from a stored
    episode's rarely seen state)"""
    bonus_scale: float = 1.0
    """β of the count bonus at the start"""
    bonus_episodic: bool = False
    """the bonus only for a state's first visit within its episode"""
    bonus_anneal_frac: float = 0.6
    """fraction of the iterations over which β anneals linearly to 0"""
    restart_share: float = 0.5
    """share of the collected episodes restarted from a stored episode's rarely seen state, at the start"""
    restart_anneal_frac: float = 0.8
    """fraction of the iterations over which that share anneals linearly to 0"""
    restart_power: float = 1.0
    """a restart's state is drawn with weight N^(-restart_power) of its visit count"""
    cross_restarts: int = 0
    """episodes per θ per iteration begun from a stored episode of another configuration θ_src, replayed up to
    where the two layouts could first tell them apart (the simulator's true states show where) and explored
    on from there in θ's maze: θ learns what its layout makes of the other configurations' behaviour, the
    histories on which inference reads π_θ (0: none). It crosses θ, so a run of θ groups (``members``)
    draws θ_src within its group"""
    grad_steps: int = 4
    """gradient steps per iteration"""
    batch_episodes: int = 8
    """replayed episodes per θ per gradient step of per-θ members"""
    shared_batch_episodes: int = 4
    """replayed episodes per θ per gradient step of a shared DRQN (what one θ's episodes teach serves every θ)"""
    success_share: float = 0.25
    """share of each replayed batch drawn among the θ's episodes that reached the end (success replay:
    rare successes are learned from often, as in self-imitation)"""
    replay_episodes: int = 1000
    """replay capacity in episodes per θ"""
    lr: float = 3e-3
    """Adam learning rate"""
    lam: float = 0.3
    """λ of the Peng's Q(λ) Double-DQN targets (0: one-step targets). Peng's Q(λ) does not correct for the
    replayed episodes' own actions, so a λ near 1 fits Q to the returns of the ε-greedy policies that
    collected them: at 0.97 (the default before) the learned π_θ gave 12.9 % of the planner's actions on
    ``hundred`` less than e^-3, at 0.3 4.9 %, and learned / exact went 0.619 → 0.681 (docs/learned.md)"""
    tau: float = 0.05
    """Polyak rate of the target network per gradient step"""
    collect_policy: str = "boltzmann"
    """what the collecting policy does where it does not explore (ε): boltzmann (a draw from π_θ =
    softmax(η Q_θ) at the bank's η, the behaviour model itself: an action near a tie is tried about as
    often as the person would try it) or greedy (argmax Q_θ: ε-greedy, the default before). On
    ``hundred`` learned / exact went 0.681 → 0.727 and 0.635 → 0.720 (seeds 0 / 1; docs/learned.md)"""
    trusted_readings: bool = False
    """collect the DRQN's episodes in the scenario with every reading correct (p_correct 1), so Q_θ learns
    the return of acting on the reading as if it were the position (the person model of
    :mod:`recorder.agents` acts by Q*_θ(z_k, m_k)) rather than the POMDP's optimum, which weighs a reading
    against the history; the predictors, the per-θ check and inference keep the scenario's readings. On ``nine``
    (seed 0) learned / exact 0.770 against the defaults' 0.800 / 0.738, and its π fits the person worse at right
    readings too (it never saw a wrong one): not the default (docs/learned.md, "The reading the person trusts")"""
    skip_position: bool = False
    """in the TD loss the observation skip (and readout) read the simulator's true cell p_k instead of the
    reading z_k (the LSTM still reads the readings; collecting and inference read z_k): Q_θ(h_k, p_k, ·)
    learns the return of one who knows where they stand at every step, what the person model of
    :mod:`recorder.agents` assumes of the reading it acts on, Q*_θ(z_k, m_k), where the POMDP's optimum
    weighs a reading against the history. Needs ``observation_skip`` or ``observation_readout``. On ``nine``
    learned / exact 0.772 / 0.729 (seeds 0 / 1) against the defaults' 0.757 mean, its π further from the person's
    at wrong readings than the default's: not the default (docs/learned.md, "The reading the person trusts")"""
    branch_actions: bool = False
    """every replayed step also fits the Q of the actions not taken there, each to a one-step Double-DQN
    target from the simulator reset to that step's true state (one draw of the move and the reading per
    action, :func:`~inference.training.rl.simulate_branches`): the Q of an action the collecting policy seldom
    takes, such as one of two equally short routes, then has a target of its own rather than what the network
    carries over from the actions it takes. Still from reward alone (the simulator is the one the DRQN
    explores, reset to states its own episodes reached). On ``nine`` greedy / planner min 0.907 / 0.933 (seeds
    0 / 1) with no extra round, but learned / exact 0.657 / 0.621 against the defaults' 0.757 mean: a better
    controller, a worse model of the person; not the default (docs/learned.md, "Every action's target")"""
    branch_steps: int = 16
    """steps of each replayed episode branched from (``branch_actions``; drawn uniformly among its steps)"""
    branch_weight: float = 1.0
    """weight of the untaken actions' loss beside the taken ones' (``branch_actions``)"""
    distill_steps: int = 3000
    """after Q-learning (and the per-θ check), fit the DRQN by this many steps of cross-entropy to softmax(η Q_emp),
    Q_emp the value of the empirical MDP of its own replay over the simulator's true states (no planner), on
    episodes of an agent acting by Q_emp at its readings and, from the second of ``distill_rounds``, of the DRQN's
    own greedy episodes labelled by Q_emp (DAgger) (:mod:`.distill`; 0: off)"""
    distill_rounds: int = 3
    """rounds the distillation's steps split into; each after the first adds ``distill_episodes`` of the DRQN's
    greedy episodes per θ to those it fits"""
    distill_rollout: str = "greedy"
    """how the DRQN acts in its DAgger rounds' episodes: ``greedy`` (argmax Q, the controller the per-θ check
    measures) or ``boltzmann`` (softmax(η Q), the person model inference reads)"""
    distill_episodes: int = 16
    """episodes per θ of the agent acting by Q_emp that the distillation fits on first (and of the DRQN's own
    in each DAgger round)"""
    distill_table_episodes: int = 0
    """fresh episodes per θ of the agent acting by Q_emp added in every round too (0: only the first
    ``distill_episodes``)"""
    distill_extra_rounds: int = 2
    """the distillation's per-θ check (0: off): where the distilled DRQN's greedy return falls below
    ``min_return_ratio`` of the planner's in some θ (on the check's episodes; the planner only as the yardstick), up
    to this many more DAgger rounds (one round's steps each; the student's own greedy episodes labelled by Q_emp,
    for the θ below the bar only where ``distill_extra_targeted``), every θ keeping its best version as phase 1's
    check does. The teacher's greedy policy met the bar in the θ the distillation left short (``ward`` / ``yard``
    seed 1: θ 10 / 17 at 0.856 / 0.876, their teachers ≥ 1.0). Targeted rounds lift them to 0.942 / 0.918 with
    learned / exact 0.955 → 0.973 and 0.993 → 1.021 (docs/learned.md, "Targeted rounds")"""
    distill_extra_targeted: bool = True
    """the check's rounds give the student's own greedy episodes to the θ below the bar only and fresh episodes
    of the teacher to the others, whose data so stays the teacher's. Rounds with every θ's own greedy episodes
    (False) lifted the same θ (0.967 / 0.920) but cost the person model: learned / exact 0.955 → 0.932 and
    0.993 → 0.944"""
    distill_batch: int = 8
    """episodes per θ per distillation step (a shared DRQN: of ``theta_batch`` θ per step)"""
    distill_lr: float = 1e-3
    """Adam learning rate of the distillation"""
    eps_start: float = 0.3
    """ε, the collecting policy's share of uniform actions, at the start"""
    eps_end: float = 0.05
    """ε after the decay"""
    eps_decay_frac: float = 0.5
    """fraction of the iterations over which ε decays linearly"""

    min_return_ratio: float = 0.9
    """the per-θ check: θ whose greedy return is below this share of the planner's get more training"""
    extra_rounds: int = 2
    """most rounds of more training for θ that fall short (0: no check)"""
    extra_frac: float = 0.25
    """iterations of one such round, as a share of ``iterations``"""

    @property
    def extra_round_iterations(self) -> int:
        """Iterations of one round of the per-θ check: ``extra_frac · iterations``, at least 1."""
        return max(1, round(self.extra_frac * self.iterations))

    @property
    def replay_batch(self) -> int:
        """Replayed episodes per θ per gradient step of this kind of DRQN."""
        return self.shared_batch_episodes if self.model == "shared" else self.batch_episodes

    def epsilon(self, iteration: int, length: int | None = None) -> float:
        """ε at ``iteration`` of a schedule of ``length`` iterations (default ``iterations``): linear
        from ``eps_start`` to ``eps_end`` over the decay, then flat."""
        frac = min(1.0, iteration / max(1.0, self.eps_decay_frac * (length or self.iterations)))
        return self.eps_start + frac * (self.eps_end - self.eps_start)


@dataclass(frozen=True)
class PredictorConfig:
    """Prediction model (I), trained on trajectories of π_θ = softmax(η Q_θ) (eq. 8)."""

    hidden: int = PREDICTOR_HIDDEN
    """LSTM width (the blind predictor's too)"""
    model: str = "auto"
    """members (one predictor per θ), shared (one for every θ, conditioned on θ's cell options), or auto:
    members up to ``max_members`` configurations, shared beyond (:func:`resolve`); the blind predictor's too"""
    max_members: int = 64
    """most configurations for which ``auto`` trains per-θ predictors (their cost grows with Θ)"""
    shared_hidden: int = SHARED_PREDICTOR_HIDDEN
    """LSTM width of the shared predictors (``model`` shared)"""
    theta_weights: str = "fc+categorical+mean+end_fc+end"
    """layers of shared predictors whose weights θ enters (as ``drqn.theta_weights``), +-joined among
    lstm_input, lstm_recurrent, fc, categorical, mean, end_fc and end; "" none (θ in the biases only, the
    banks written before). The default, every head layer, took ``hundred``'s learned/exact from 0.29 to
    0.45 (predictors retrained on one DRQN); θ in the LSTM's weights too gave no more (0.43)"""
    observation_skip: bool = False
    """each summary's last observation z_k also enters the heads' hidden layers (fc and end_fc) directly, one
    row per (θ, cell) as ``drqn.observation_skip`` (the blind predictor's too). Refitted on one DRQN with the
    skip: ``hundred`` 0.847 → 0.860, ``nine`` 0.800 → 0.783 (one draw each): no gain, not the default"""
    theta_batch: int = 32
    """shared predictors' configurations per gradient step (as ``drqn.theta_batch``)"""
    data_thetas: int = 128
    """shared predictors' datasets hold ``episodes · data_thetas / Θ`` episodes per θ (at least ``min_episodes``, at
    most ``episodes``), so the data and its cost stay those of ``data_thetas`` configurations. 32 (the step's θ,
    the rule before) left `hundred`'s shared predictors 200 episodes per θ: 128 took learned / exact on its seed 1
    from 0.941 to 0.968 on the same DRQN (docs/learned.md)"""
    min_episodes: int = 16
    """fewest trajectories per θ of shared predictors"""
    episodes: int = 800
    """trajectories of π_θ per θ"""
    steps: int = 0
    """gradient steps; 0: derived by :func:`resolve`. Shared predictors take ``max_steps``; per-θ ones
    ``budget / (Θ · (horizon + 1) · batch)`` within [``min_steps``, ``max_steps``], so that their fit costs what
    ``rescue``'s always did and smaller scenarios fit longer (``rescue`` 600, ``yard`` 1138, ``ward`` 1995,
    ``cellar`` 800, ``corridor`` 2400). 600 everywhere (the rule before) left the fit short where moves and readings
    are noisy: refitted on the same DRQNs, 2400 took learned / exact on ``ward`` from 0.909 to 0.958, ``hundred``
    0.927 → 0.961, ``yard`` 0.933 → 0.959, ``nine`` 0.915 → 0.918 (docs/learned.md). Steps, not a smaller batch:
    2400 steps of 4 episodes on ``rescue`` (its cost in episodes) took its whole run from 12:54 to 17:08 on 2
    cores, a small batch's fixed cost per step and its threads' contention"""
    min_steps: int = 600
    """fewest derived steps of per-θ predictors"""
    max_steps: int = 2400
    """most derived steps (shared predictors': these)"""
    budget: int = 31_027_200
    """padded episode-steps (Θ · batch · (horizon + 1) · steps) of a per-θ fit whose steps are derived:
    ``rescue``'s 600 steps of 16 episodes (32 θ, horizon 100)"""
    batch: int = 16
    """episodes per θ per step of per-θ predictors (the blind predictor's too)"""
    shared_batch: int = 4
    """episodes per θ per step of shared predictors"""

    @property
    def step_batch(self) -> int:
        """Episodes per θ per gradient step of this kind of predictor."""
        return self.shared_batch if self.model == "shared" else self.batch
    lr: float = 3e-3
    """Adam learning rate, decayed by a cosine (the blind predictor's too)"""
    paper_weight: float = 0.05
    """weight of the eq. (11) MSE term in the loss"""


@dataclass(frozen=True)
class BlindConfig:
    """The behaviour-blind predictor of the ``trajectory`` baseline, trained on a θ-blind agent."""

    episodes: int = 800
    """trajectories per θ"""
    steps: int = 0
    """gradient steps; 0: twice the predictor's (the explorer's episodes are longer, and its end head learns
    slowly)"""
    agent: str = "explorer"
    """agent whose trajectories train it: explorer or random (θ-blind), or planner (an ablation that
    lets θ-specific behaviour leak into the trajectory baseline)"""
    explorer_epsilon: float = 0.3
    """share of uniform actions of the explorer"""


@dataclass(frozen=True)
class Schedule:
    """When to checkpoint, and how much to evaluate at the end."""

    eval_episodes: int = 64
    """episodes per θ of the final greedy evaluation"""
    checkpoint_every_s: float = 60.0
    """seconds between checkpoints"""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a trained bank (saved, resolved, into ``bank.json``)."""

    preset: str = "full"
    """name of the preset these values came from"""
    seed: int = 0
    """seed of initialisation, exploration, replay sampling and the predictors' data"""
    eta: float | None = None
    """Boltzmann η of π_θ (eq. 8) for the predictor's trajectories (None: the scenario's human.eta)"""
    xi: float = 4.0
    """ξ of the ``paper`` likelihood, eq. (12)"""
    likelihood: str = "categorical"
    """default likelihood of the bank: categorical or paper"""
    head_hidden: int = HEAD_HIDDEN
    """width of every head's hidden layer (DRQN and predictors)"""
    drqn: DRQNConfig = field(default_factory=DRQNConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    blind: BlindConfig = field(default_factory=BlindConfig)
    schedule: Schedule = field(default_factory=Schedule)

    def __post_init__(self):
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {', '.join(LIKELIHOODS)}, got {self.likelihood!r}")
        positive = {"drqn": ("collect_episodes", "grad_steps", "batch_episodes", "shared_batch_episodes",
                             "replay_episodes", "shared_hidden"),
                    "predictor": ("episodes", "min_episodes", "batch", "shared_batch", "shared_hidden", "budget",
                                  "min_steps", "data_thetas"),
                    "blind": ("episodes",),
                    "schedule": ("eval_episodes",)}
        for group, names in positive.items():
            for name in names:
                if getattr(getattr(self, group), name) < 1:
                    raise ValueError(f"{group}.{name} must be at least 1")
        for group in ("predictor", "blind"):
            if getattr(self, group).steps < 0:
                raise ValueError(f"{group}.steps must be non-negative (0: derived), got {getattr(self, group).steps}")
        if self.predictor.max_steps < self.predictor.min_steps:
            raise ValueError(f"predictor.max_steps ({self.predictor.max_steps}) must be at least predictor.min_steps "
                             f"({self.predictor.min_steps})")
        for name in ("iterations", "pretrain_episodes", "pretrain_steps", "demo_episodes", "extra_rounds",
                     "distill_steps", "distill_table_episodes", "distill_extra_rounds"):
            if getattr(self.drqn, name) < 0:
                raise ValueError(f"drqn.{name} must be non-negative, got {getattr(self.drqn, name)}")
        exploration_parts(self.drqn.exploration)
        theta_terms(self.drqn.theta_terms)
        if self.drqn.model == "members":  # what only a shared DRQN has: refused, not silently ignored
            for name, value in (("theta_weights", self.drqn.theta_weights), ("theta_terms", self.drqn.theta_terms),
                                ("dueling", self.drqn.dueling)):
                if value:
                    raise ValueError(f"drqn.{name} is a shared DRQN's (drqn.model=shared); per-θ members "
                                     f"(drqn.model=members) have no θ input to condition, got drqn.{name}={value!r}")
        if self.drqn.skip_position and not (self.drqn.observation_skip or self.drqn.observation_readout):
            raise ValueError("drqn.skip_position needs a head that reads the observation (drqn.observation_skip or "
                             "drqn.observation_readout), got neither")
        for group in ("drqn", "predictor"):
            theta_layers(group, getattr(self, group).theta_weights)
            if getattr(self, group).theta_batch < 0:
                raise ValueError(f"{group}.theta_batch must be non-negative")
            kinds = MODELS + (("auto",) if group == "predictor" else ())
            if getattr(self, group).model not in kinds:
                raise ValueError(f"{group}.model must be one of {', '.join(kinds)}, got {getattr(self, group).model!r}")
        if self.drqn.collect_policy not in COLLECT_POLICIES:
            raise ValueError(f"drqn.collect_policy must be {' or '.join(COLLECT_POLICIES)}, "
                             f"got {self.drqn.collect_policy!r}")
        if self.drqn.branch_steps < 1:
            raise ValueError(f"drqn.branch_steps must be at least 1, got {self.drqn.branch_steps}")
        if self.drqn.branch_weight < 0:
            raise ValueError(f"drqn.branch_weight must be non-negative, got {self.drqn.branch_weight}")
        for name in ("distill_episodes", "distill_batch", "distill_rounds"):
            if getattr(self.drqn, name) < 1:
                raise ValueError(f"drqn.{name} must be at least 1, got {getattr(self.drqn, name)}")
        if self.drqn.distill_rollout not in COLLECT_POLICIES:  # how the DRQN acts, as in collecting
            raise ValueError(f"drqn.distill_rollout must be {' or '.join(COLLECT_POLICIES)}, "
                             f"got {self.drqn.distill_rollout!r}")
        if not self.drqn.distill_lr > 0:
            raise ValueError(f"drqn.distill_lr must be positive, got {self.drqn.distill_lr}")
        if not 0.0 <= self.drqn.lam <= 1.0:
            raise ValueError(f"drqn.lam must be in [0, 1], got {self.drqn.lam}")
        if self.eta is not None and self.eta < 0:
            raise ValueError("eta must be non-negative")
        if self.blind.agent not in BLIND_AGENTS:
            raise ValueError(f"blind.agent must be one of {', '.join(BLIND_AGENTS)}, got {self.blind.agent!r}")

    def replace(self, **overrides) -> TrainConfig:
        """A copy with ``overrides``: top-level fields by name, a group's fields as a dict
        (``replace(seed=1, drqn={"iterations": 5})``)."""
        changes = {}
        for name, value in overrides.items():
            current = getattr(self, name, None)
            if dataclasses.is_dataclass(current) and isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            changes[name] = value
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, TrainConfig] = {
    "quick": TrainConfig(preset="quick",
                         drqn=DRQNConfig(pretrain_steps=60, min_iterations=100, max_iterations=150, replay_episodes=200,
                                         distill_steps=200),
                         predictor=PredictorConfig(episodes=32, steps=60, batch=8),
                         blind=BlindConfig(episodes=32, steps=60),
                         schedule=Schedule(eval_episodes=8, checkpoint_every_s=20.0)),
    "full": TrainConfig(preset="full"),
}


ADDED_DRQN_FIELDS = {"observation_readout": False, "theta_terms": "", "trusted_readings": False, "skip_position": False,
                     "branch_actions": False, "branch_steps": 16, "branch_weight": 1.0,
                     "distill_steps": 0, "distill_rounds": 1, "distill_rollout": "greedy", "distill_episodes": 16,
                     "distill_batch": 8, "distill_lr": 1e-3, "distill_table_episodes": 0,
                     "distill_extra_rounds": 0, "distill_extra_targeted": False}
"""DRQN fields added after checkpoints were written, with the value their absence means (what such a run
trained): ``--drqn-from`` compares a checkpoint's DRQN config with them filled in"""

TOP_LEVEL_FLAGS = ("preset", "seed")
"""top-level fields that ``--set`` leaves to their own flags (``--preset``, ``--seed``)"""


def parse_overrides(items: list[str], into: dict | None = None) -> dict:
    """``GROUP.FIELD=VALUE`` strings (``percept train --set``), or ``FIELD=VALUE`` for a top-level field
    (``head_hidden=128``), as :meth:`TrainConfig.replace` overrides, merged into ``into`` (a new dict by
    default) and returned; each is checked against the config's fields and their types; VALUE is JSON or a
    bare string (``drqn.theta_weights=fc+q``). Raises ValueError naming the item."""
    out = {} if into is None else into
    hints = typing.get_type_hints(TrainConfig)
    groups = {n: c for n, c in hints.items() if dataclasses.is_dataclass(c)}
    top = {n: k for n, k in hints.items() if n not in groups and n not in TOP_LEVEL_FLAGS}
    for item in items:
        key, eq, text = item.partition("=")
        group, dot, name = key.partition(".")
        if not eq or not dot and key not in top:
            raise ValueError(f"--set {item!r}: expected GROUP.FIELD=VALUE (e.g. drqn.cross_restarts=1) or one of "
                             f"the top-level fields {', '.join(f'{n}=VALUE' for n in top)}")
        if not dot:
            group, name, kinds = None, key, top
        elif group not in groups:
            raise ValueError(f"--set {item!r}: unknown group {group!r} (one of {', '.join(groups)})")
        else:
            kinds = typing.get_type_hints(groups[group])
        if name not in kinds:
            raise ValueError(f"--set {item!r}: {group} has no field {name!r} (its fields: {', '.join(kinds)})")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        kind = kinds[name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # eta: float | None
            kind = next(k for k in typing.get_args(kind) if k is not type(None))
        want = {int: int, float: (int, float), bool: bool, str: str}.get(kind)
        where = name if group is None else f"{group}.{name}"
        if want is not None and (not isinstance(value, want) or (kind is not bool and isinstance(value, bool))):
            raise ValueError(f"--set {item!r}: {where} must be of type {kind.__name__}, got {text!r}")
        value = float(value) if kind is float else value
        if group is None:
            out[name] = value
        else:
            out.setdefault(group, {})[name] = value
    return out


def demonstrations(n: int) -> dict:
    """DRQN overrides for ``n`` planner demonstrations per θ per iteration (0: none, reward alone): the
    replay is also seeded with 16·n planner episodes per θ, learned from before exploring."""
    return {"demo_episodes": n, "pretrain_episodes": 16 * n}


NETWORKS = ("auto", "members", "shared", "shared-drqn")


def networks(kind: str) -> dict:
    """Overrides for the networks ``kind``: ``auto`` (the presets' default: the DRQN shared, the
    predictors per θ up to ``predictor.max_members`` configurations and shared beyond), ``members`` (one
    DRQN and predictor pair per θ; θ groups can be trained apart), ``shared`` (one DRQN and one predictor
    pair for every θ, conditioned on θ's cells: :mod:`inference.shared`) or ``shared-drqn`` (the DRQN
    shared, the predictors per θ). A shared network replays fewer episodes per θ per gradient step
    (``shared_batch_episodes``, ``shared_batch``): what one θ's episodes teach serves every θ."""
    if kind not in NETWORKS:
        raise ValueError(f"networks must be one of {', '.join(NETWORKS)}, got {kind!r}")
    drqn = "members" if kind == "members" else "shared"
    predictor = {"auto": "auto", "shared": "shared"}.get(kind, "members")
    return {"drqn": {"model": drqn}, "predictor": {"model": predictor}}


def preset(name: str, **overrides) -> TrainConfig:
    """The preset ``name`` (quick or full) with ``overrides`` applied (see :meth:`TrainConfig.replace`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides)


def architecture(scenario: Scenario, config: TrainConfig) -> dict[str, int]:
    """The bank's architecture record (see :func:`inference.bank.build_models`; with a shared network,
    :func:`inference.shared.build_bank_models`, and the widths are the shared ones)."""
    d, p = config.drqn, resolve(scenario, config).predictor
    return {"n_theta": scenario.n_theta, "n_cells": scenario.world.n_free,
            "hidden": d.shared_hidden if d.model == "shared" else d.hidden,
            "head_hidden": config.head_hidden,
            "predictor_hidden": p.shared_hidden if p.model == "shared" else p.hidden,
            **shared_architecture(scenario, d.model, p.model, d.theta_weights, p.theta_weights, d.theta_terms),
            **({"drqn_dueling": True} if d.dueling and d.model == "shared" else {}),
            **({"drqn_observation_skip": True} if d.observation_skip else {}),
            **({"drqn_observation_readout": True} if d.observation_readout else {}),
            **({"predictor_observation_skip": True} if p.observation_skip else {})}


def theta_epoch(n_theta: int, theta_batch: int) -> int:
    """Steps of a shared network between two visits of one θ: ⌈Θ / theta_batch⌉ where ``theta_batch``
    samples θ (0 < theta_batch < Θ), else 1 (every θ at every step)."""
    return -(-n_theta // theta_batch) if 0 < theta_batch < n_theta else 1


def theta_rows(n_theta: int, theta_batch: int, seed: int, key: tuple[int, ...], step: int) -> np.ndarray | None:
    """The θ (sorted positions) a shared network trains on at ``step`` of a phase (``key``): with a
    ``theta_batch`` below ``n_theta``, the step's share of a permutation of every θ drawn per epoch of
    :func:`theta_epoch` steps (each θ once per epoch, the shares as even as can be, none above
    ``theta_batch``); None: every θ."""
    per_epoch = theta_epoch(n_theta, theta_batch)
    if per_epoch == 1:
        return None
    epoch, at = divmod(step, per_epoch)
    order = np.random.default_rng([int(seed), *key, epoch]).permutation(n_theta)
    return np.sort(np.array_split(order, per_epoch)[at])


def data_episodes(n_theta: int, config: PredictorConfig, episodes: int) -> int:
    """Trajectories per θ of a predictor's dataset: ``episodes``, or for shared predictors of more than
    ``data_thetas`` θ, ``episodes · data_thetas / Θ`` (at least ``min_episodes``)."""
    if config.model != "shared" or n_theta <= config.data_thetas:
        return episodes
    return max(config.min_episodes, -(-episodes * config.data_thetas // n_theta))


def resolve(scenario: Scenario, config: TrainConfig) -> TrainConfig:
    """``config`` with its budget derived from ``scenario`` where it is left at 0: the DRQN's
    iterations grow with what there is to explore, ``iterations_per_state_step · M · F · T`` (rescued
    sets M, cells F, horizon T; the sparser and longer the task, the more), within
    [``min_iterations``, ``max_iterations``]. Every θ explores in parallel, so that count does not grow
    with the number of configurations, except where a shared DRQN collects for ``theta_batch`` < Θ
    configurations per iteration: there it is multiplied by the iterations between two visits of one θ,
    :func:`theta_epoch` = ⌈Θ / ``theta_batch``⌉ (before the bounds), so each θ still gets the derived number
    of collect-and-learn rounds (``hundred``, 128 θ: 691 → 2765; on seed 1
    2100 iterations took learned / exact from 0.405 to 0.514, docs/learned.md). Predictors of model
    ``auto`` become per-θ members up to ``predictor.max_members`` configurations, shared beyond."""
    if config.predictor.model == "auto":
        kind = "members" if scenario.n_theta <= config.predictor.max_members else "shared"
        config = config.replace(predictor={"model": kind})
    if config.predictor.steps == 0:
        config = config.replace(predictor={"steps": derived_steps(scenario, config.predictor)})
    if config.blind.steps == 0:
        config = config.replace(blind={"steps": 2 * config.predictor.steps})
    d = config.drqn
    if d.iterations > 0:
        return config
    return config.replace(drqn={"iterations": int(min(max(_derived_iterations(scenario, d), d.min_iterations),
                                                      d.max_iterations))})


def derived_steps(scenario: Scenario, p: PredictorConfig) -> int:
    """Gradient steps of predictors whose ``steps`` is 0: ``max_steps`` for shared ones (a step's cost does not grow
    with Θ), else ``budget / (Θ · (horizon + 1) · batch)``, rounded, within [``min_steps``, ``max_steps``]. Θ is
    the scenario's, so θ groups trained apart get the same steps."""
    if p.model == "shared":
        return p.max_steps
    per_step = scenario.n_theta * (scenario.horizon + 1) * p.batch
    return int(min(max(round(p.budget / per_step), p.min_steps), p.max_steps))


def _visit_every(scenario: Scenario, d: DRQNConfig) -> int:
    """Iterations between two visits of one θ: :func:`theta_epoch` for a shared DRQN (each iteration serves
    ``theta_batch`` of the Θ configurations), 1 for per-θ members (every θ every iteration)."""
    return theta_epoch(scenario.n_theta, d.theta_batch) if d.model == "shared" else 1


def _derived_iterations(scenario: Scenario, d: DRQNConfig) -> int:
    """The DRQN's iterations of :func:`resolve` before the bounds."""
    world = scenario.world
    return round(d.iterations_per_state_step * world.n_masks * world.n_free * scenario.horizon * _visit_every(scenario, d))


def describe_budget(scenario: Scenario, config: TrainConfig) -> str:
    """One line on what ``config`` will train for ``scenario`` and where its DRQN budget comes from (printed
    before a run, so that a long one says why it is long)."""
    resolved = resolve(scenario, config)
    d, p = resolved.drqn, resolved.predictor
    if config.drqn.iterations > 0:
        why = "as set"
    else:
        world, epoch, n = scenario.world, _visit_every(scenario, d), _derived_iterations(scenario, d)
        why = (f"{d.iterations_per_state_step:g} · {world.n_masks} rescued sets · {world.n_free} cells · horizon "
               f"{scenario.horizon}" + (f" · {epoch} (⌈Θ / {d.theta_batch}⌉)" if epoch > 1 else "") + f" = {n}")
        if n > d.max_iterations:
            why += f", at the cap of {d.max_iterations}"
        elif n < d.min_iterations:
            why += f", raised to the floor of {d.min_iterations}"
    rounds = "round" if d.extra_rounds == 1 else "rounds"
    extra = (f", then up to {d.extra_rounds} more {rounds} of {d.extra_round_iterations} for θ whose "
             f"greedy return is below {d.min_return_ratio:g} of the planner's" if d.extra_rounds else "")
    kind = {"shared": "shared", "members": "per-θ"}
    distill = (f", distilled to its replay's empirical MDP in {d.distill_steps} steps" if d.distill_steps else "")
    if d.distill_steps and d.distill_extra_rounds:
        rounds = "round" if d.distill_extra_rounds == 1 else "rounds"
        which = "for θ whose" if d.distill_extra_targeted else "while a θ's"
        distill += (f", then up to {d.distill_extra_rounds} more DAgger {rounds} {which} greedy return is below "
                    f"{d.min_return_ratio:g} of the planner's")
    return (f"{scenario.name} ({scenario.n_theta} configurations): {kind.get(d.model, d.model)} DRQN, {d.iterations} iterations "
            f"({why}){extra}{distill}; {kind.get(p.model, p.model)} predictors, {p.steps} steps")


def resolved_config(scenario: Scenario, config: TrainConfig) -> dict:
    """The config with derived values filled in (η, γ, the budget of :func:`resolve`), as saved into the bank."""
    d = dataclasses.asdict(resolve(scenario, config))
    d["eta"] = scenario.eta if config.eta is None else float(config.eta)
    d["gamma"] = scenario.gamma
    return d
