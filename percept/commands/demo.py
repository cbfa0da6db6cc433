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

    from analysis import metrics as M
    from analysis import results as R
    from analysis.report import report_from_results
    from recorder import load_scenario
    from recorder.scenario import check_has_cells
    from . import infer as infer_cmd
    from . import record as record_cmd

    from .._io import check_output_folder

    scenario = load_scenario(config.scenario)
    check_has_cells(scenario)  # before anything is recorded
    check_output_folder(config.out, "--out")
    t0 = time.perf_counter()
    rec_dir = config.out / "recordings"
    record_cmd.run(record_cmd.Config(scenario=config.scenario, agent="planner", theta="all",
                                     episodes=config.episodes, seed=config.seed, out=rec_dir,
                                     overwrite=True))
    infer_cfg = infer_cmd.Config(recordings=[rec_dir], method="exact", out=config.out / "results.parquet",
                                 rrd=config.out / "demo.rrd")
    infer_cmd.run(infer_cfg)
    frame = pl.read_parquet(infer_cfg.out)
    last = M.span(frame)
    steps = M.headline_steps(last)  # the paper's steps (its maze's horizon is 100), up to this horizon
    head = M.headline(frame, steps, last=last).row(0, named=True)
    final = M.map_accuracy(frame, steps=(last,)).row(0, named=True)["map_accuracy"]
    print(f"\nsummary (exact filter, {frame[R.RECORDING].n_unique()} planner recordings; an episode that has "
          f"ended counts with its last posterior)")
    length = frame.group_by(R.RECORDING).agg(pl.col(R.N_STEPS).first())[R.N_STEPS].mean()
    print(f"  mean episode length   {length:.1f} steps")
    print("  mean P(true θ)        " + "  ".join(f"@{k} {head[f'p_true@{k}']:.3f}" for k in steps))
    print(f"  mean over steps 1-{last:<3} {head['mean_p_true_steps']:.3f}")
    print(f"  MAP = true θ @ {last:<6} {final:.1%}")
    report = report_from_results(infer_cfg.out, config.out / "report")
    print(f"  report                {report} (figures beside it)")
    print(f"  done in {time.perf_counter() - t0:.1f} s; review with: rerun {infer_cfg.rrd}")
    return 0
