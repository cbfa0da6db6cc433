"""Reproduce the paper's section V: Fig. 1 (one trajectory's per-cell posteriors), Figs. 3-4 (all
configurations × trajectories, every method), Fig. 5 (η at inference, and the simulated human's η
against the model's). Writes results parquet, PNG figures and report.md into --out."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .._io import ExecutorOptions

HELP = "reproduce the paper's experiments (figures and report)"
ALL_METHODS = ("exact", "exact-blind", "learned", "trajectory", "trajectory-pi", "supervised")


@dataclass(frozen=True)
class Config(ExecutorOptions):
    name: str = field(default="paper", metadata={"positional": True, "choices": ["paper"]})
    """which experiment: paper"""
    out: Path = Path("experiment")
    """folder for recordings, results, figures and report.md"""
    quick: bool = False
    """a small version for tests: 1 trajectory per configuration, the η grid for exact only"""
    agent: str = "planner"
    """who generates the trajectories: planner or drqn"""
    methods: str = ",".join(ALL_METHODS)
    """comma-separated methods to compare"""
    episodes: int | None = None
    """trajectories per configuration (default: 10, or 1 with --quick)"""
    seed: int = 0
    """seed of the recorded trajectories"""
    bank: str | None = None
    """model bank for the learned methods, a path or an fsspec URL (default: the shipped one)"""

    def __post_init__(self):
        if self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed}")
        if self.agent not in ("planner", "drqn"):
            raise ValueError("--agent must be planner or drqn")
        if self.episodes is not None and not 1 <= self.episodes <= 100_000:
            raise ValueError(f"--episodes must be 1..100000 per configuration, got {self.episodes}")
        methods = [m.strip() for m in self.methods.split(",") if m.strip()]
        if not methods:
            raise ValueError(f"--methods: name at least one of {', '.join(ALL_METHODS)}")
        unknown = [m for m in methods if m not in ALL_METHODS]
        if unknown:  # before Fig. 1 records anything
            raise ValueError(f"--methods: unknown method {unknown[0]!r}; choose from {', '.join(ALL_METHODS)}")
        if len(set(methods)) != len(methods):
            raise ValueError(f"--methods names {next(m for m in methods if methods.count(m) > 1)!r} twice")


def run(config: Config) -> int:
    from analysis.paper import ETAS, PaperExperiment, run_paper

    from .._io import check_output_folder

    check_output_folder(config.out, "--out")
    methods = tuple(m.strip() for m in config.methods.split(",") if m.strip())
    eta_methods = tuple(m for m in methods if m in ("learned", "exact"))
    exp = PaperExperiment(
        out=config.out, agent=config.agent, seed=config.seed, methods=methods,
        episodes=config.episodes or (1 if config.quick else 10), etas=ETAS, eta_methods=eta_methods,
        grid_methods=tuple(m for m in eta_methods if not config.quick or m == "exact") or eta_methods[:1],
        grid_episodes=1 if config.quick else 2, bank=config.bank, executor=config.executor, address=config.address,
    )
    from cluster import ExecutorError

    from ..cli import CommandError

    try:
        path = run_paper(exp)
    except ExecutorError as e:
        raise CommandError(str(e)) from None
    print(f"wrote {path}")
    return 0
