"""Build figures (PNG) and a markdown report of tables from any results parquet files: the output of
`percept infer` or of an experiment, a folder of them, or a glob."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

HELP = "figures and tables from results parquet files"


@dataclass(frozen=True)
class Config:
    results: list[Path] = field(default_factory=list, metadata={"positional": True})
    """results parquet files or folders"""
    out: Path = Path("report")
    """folder for the PNG figures and report.md"""
    scenario: str | None = None
    """the scenario to report where the results hold several (a report covers one)"""

    def __post_init__(self):
        if not self.results:
            raise ValueError("give at least one results parquet file or folder")


def run(config: Config) -> int:
    import polars as pl

    from analysis.report import markdown_table, one_scenario, report_from_results
    from analysis.results import provenance_table

    from .._io import check_output_folder
    from ..cli import CommandError

    for source in config.results:
        if source.is_file():
            with open(source, "rb") as fh:
                if fh.read(4) != b"PAR1":
                    raise CommandError(f"{source}: not a parquet file (percept report reads the results of "
                                       f"`percept infer` or `percept experiment`)")
    try:
        selected = one_scenario(config.results, config.scenario)  # before anything is written
    except FileNotFoundError as e:
        raise CommandError(str(e)) from None
    except ValueError as e:
        raise CommandError(f"{', '.join(map(str, config.results))}: {e}") from None
    except (pl.exceptions.PolarsError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CommandError(f"{', '.join(map(str, config.results))}: cannot read as results ({first})") from None
    check_output_folder(config.out, "--out")
    try:
        path = report_from_results(config.results, config.out, config.scenario, selected)
    except FileNotFoundError as e:
        raise CommandError(str(e)) from None
    except (pl.exceptions.PolarsError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CommandError(f"{', '.join(map(str, config.results))}: cannot read as results ({first})") from None
    print("provenance of the results read:")
    print(markdown_table(provenance_table(config.results)))
    print(f"wrote {path} and its figures")
    return 0
