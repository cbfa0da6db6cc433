"""The main job on the built-in default: record one seeded planner episode per configuration of
``rescue``, replay them through the exact filter, and write the parquet results, a rerun timeline
and a small report (figures and tables) into ``--out``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

HELP = "record, infer and review the default scenario end to end"


@dataclass(frozen=True)
class Config:
    out: Path = Path("percept-demo")
    """folder for the recordings, results.parquet and demo.rrd"""
    scenario: str = "rescue"
    """shipped scenario name or path to a scenario TOML file"""
    seed: int = 0
    """seed of the recorded episodes"""
    episodes: int = 1
    """episodes per configuration"""

    def __post_init__(self):
        if not 1 <= self.episodes <= 100_000:
            raise ValueError(f"--episodes must be 1..100000 per configuration, got {self.episodes}")
        if self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed}")


def run(config: Config) -> int:
    import time

    import polars as pl

    from analysis.report import report_from_results
    from analysis.results import P_TRUE, STEP, THETA_MAP, THETA_TRUE
    from . import infer as infer_cmd
    from . import record as record_cmd

    from .._io import check_output_folder

    check_output_folder(config.out, "--out")
    t0 = time.perf_counter()
    rec_dir = config.out / "recordings"
    record_cmd.run(record_cmd.Config(scenario=config.scenario, agent="planner", theta="all",
                                     episodes=config.episodes, seed=config.seed, out=rec_dir,
                                     overwrite=True))
    infer_cfg = infer_cmd.Config(recordings=[rec_dir], method="exact", out=config.out / "results.parquet",
                                 rrd=config.out / "demo.rrd", seed=config.seed)
    infer_cmd.run(infer_cfg)
    frame = pl.read_parquet(infer_cfg.out)
    last = frame.sort(STEP).group_by("recording").last()
    at = lambda k: frame.filter(pl.col(STEP) == k)[P_TRUE].mean()  # noqa: E731
    print("\nsummary (exact filter, planner episodes)")
    print(f"  recordings            {last.height}")
    print(f"  mean episode length   {last[STEP].mean():.1f} steps")
    for k in (14, 50):
        v = at(k)
        print(f"  mean P(true θ) @ {k:<4} " + ("n/a" if v is None else f"{v:.3f} (episodes still running)"))
    print(f"  mean P(true θ) final  {last[P_TRUE].mean():.3f}")
    print(f"  MAP = true θ          {(last[THETA_MAP] == last[THETA_TRUE]).mean():.1%}")
    report = report_from_results(infer_cfg.out, config.out / "report")
    print(f"  report                {report} (figures beside it)")
    print(f"  done in {time.perf_counter() - t0:.1f} s; review with: rerun {infer_cfg.rrd}")
    return 0
