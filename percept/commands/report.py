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
    seed: int = 0
    """unused (the report is deterministic); accepted like every command's"""

    def __post_init__(self):
        if not self.results:
            raise ValueError("give at least one results parquet file or folder")


def run(config: Config) -> int:
    from analysis.report import markdown_table, report_from_results
    from analysis.results import provenance_table

    from ..cli import CommandError

    try:
        path = report_from_results(config.results, config.out)
    except FileNotFoundError as e:
        raise CommandError(str(e)) from None
    print("provenance of the results read:")
    print(markdown_table(provenance_table(config.results)))
    print(f"wrote {path} and its figures")
    return 0
