"""Record simulated sessions: one MCAP file per episode, ``--episodes`` per configuration θ."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .._io import ExecutorOptions

HELP = "record simulated sessions to MCAP files"
INTERRUPTED = ("every episode begun is kept in --out up to its last step; those cut short end with end_reason "
               "'interrupted' (`percept inspect FILE` shows it)")
"""what :mod:`percept.cli` adds to "interrupted" (Ctrl-C, SIGTERM, a closed terminal)"""


@dataclass(frozen=True)
class Config(ExecutorOptions):
    scenario: str = "rescue"
    """shipped scenario name or path to a scenario TOML file"""
    agent: str = "planner"
    """simulated human: planner, random, explorer, or drqn (the DRQN of --bank, or of the bank shipped for the
    scenario)"""
    theta: str = "all"
    """configurations to record: 'all', an index, or a comma-separated list like 0,7,21"""
    episodes: int = 10
    """episodes per configuration"""
    seed: int = 0
    """seed; each episode draws from its own generator keyed by (seed, θ, episode)"""
    out: Path = Path("recordings/new")
    """folder to write the .mcap files into"""
    eta: float | None = None
    """Boltzmann η of the simulated human (default: the scenario's human.eta)"""
    flush_every_steps: int = 4
    """flush a chunk to disk every N steps: a killed recorder loses at most the last N steps"""
    overwrite: bool = False
    """replace existing recordings of the same name in --out (otherwise they are refused)"""
    bank: str | None = None
    """model bank folder (or fsspec URL) of agent drqn, from `percept train` (default: the one shipped for the
    scenario)"""
    foxglove: bool = True
    """also write Foxglove scene channels (maze, observed and true positions, trail) for Foxglove's 3D panel"""

    def __post_init__(self):
        from .._io import check_number

        if not 1 <= self.episodes <= 100_000:
            raise ValueError(f"--episodes must be 1..100000 per configuration, got {self.episodes}")
        if self.flush_every_steps < 1:
            raise ValueError("--flush-every-steps must be at least 1")
        if self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed}")
        if self.eta is not None and self.eta < 0:
            raise ValueError("--eta must be non-negative")
        check_number("--eta", self.eta, 0.0, 1e4)
        if self.bank is not None and self.agent != "drqn":
            raise ValueError(f"--bank serves --agent drqn only; agent {self.agent!r} does not read a bank")


def run(config: Config) -> int:
    from tqdm import tqdm

    from recorder import load_scenario, make_agent, record
    from recorder.scenario import parse_theta_list
    from recorder.sessions import recording_paths

    from .._io import check_output_folder
    from ..cli import CommandError

    scenario = load_scenario(config.scenario)
    check_output_folder(config.out, "--out")
    try:
        import inference.learned  # noqa: F401  registers the drqn agent; its bank loads only if asked for
    except ImportError:
        pass
    try:
        thetas = parse_theta_list(config.theta, scenario)
        agent = make_agent(config.agent, scenario, config.eta, **_bank(config))
    except ValueError as e:
        raise CommandError(str(e)) from None
    try:
        recording_paths(scenario, agent.name, thetas, config.episodes, config.seed, config.out, config.overwrite)
    except FileExistsError as e:
        raise CommandError(str(e)) from None
    total = len(thetas) * config.episodes
    if config.executor != "local":
        from cluster.jobs import SHARD_EPISODES

        paths, retries = _record_sharded(config, scenario, thetas)
        print(f"{config.executor}: {len(paths)} episodes in shards of {SHARD_EPISODES}, {retries} retried")
    else:
        with tqdm(total=total, unit="episode", desc=f"record {scenario.name}/{agent.name}") as bar:
            try:
                paths = record(scenario, agent, thetas, config.episodes, config.seed, config.out, recorded_config(config),
                               flush_every_steps=config.flush_every_steps, overwrite=config.overwrite,
                               foxglove=config.foxglove, progress=_step_counter(bar))
            except FileExistsError as e:
                raise CommandError(str(e)) from None
    print(f"wrote {len(paths)} recordings of {scenario.name!r} ({agent.name}, θ {config.theta}, seed {config.seed}) "
          f"to {config.out}/")
    return 0


def _record_sharded(config: Config, scenario, thetas) -> tuple[list[Path], int]:
    """The episodes as shards of (θ, episode) pairs on the configured executor: the same files as a
    local run (each episode is seeded by (seed, θ, episode) alone; all shards share the creation time)."""
    import tempfile

    from cluster.jobs import record_sharded

    pairs = [(t, e) for t in thetas for e in range(config.episodes)]
    executor = config.make_executor()
    config.out.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(prefix=".percept-attempts-", dir=config.out) as marks:
            paths = record_sharded(executor, scenario, config.agent, config.eta, pairs, seed=config.seed, out=config.out,
                                   config=recorded_config(config), attempts_dir=Path(marks),
                                   flush_every_steps=config.flush_every_steps, foxglove=config.foxglove,
                                   **_bank(config, resolve=True))
    finally:
        executor.close()
    return paths, executor.retries


def _bank(config: Config, resolve: bool = False) -> dict:
    """make_agent's ``bank`` option (``resolve``: as an absolute path or URL, for workers elsewhere)."""
    if config.bank is None:
        return {}
    from recorder.storage import absolute

    return {"bank": absolute(config.bank) if resolve else config.bank}


def recorded_config(config: Config) -> dict:
    """The resolved config written into every recording, less where it ran (``executor``, ``address``):
    those change nothing in a recording, so a sharded run writes the bytes a local one writes."""
    from recorder.provenance import resolved

    return {k: v for k, v in resolved(config).items() if k not in ("executor", "address")}


def _step_counter(bar, every_s: float = 0.5):
    """The recorder's ``progress(finished, active)`` callback for ``bar``: finished episodes advance it,
    and its postfix counts the steps written, so a long horizon's episodes show they are running."""
    import time

    written, shown = 0, 0.0

    def progress(finished: int, active: int) -> None:
        nonlocal written, shown
        written += active
        if finished or time.monotonic() - shown >= every_s:  # an episode's end shows the count it ends at
            shown = time.monotonic()
            bar.set_postfix_str(f"{written} steps", refresh=False)
        bar.update(finished)

    return progress
