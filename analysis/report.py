"""A markdown report with the numbers behind every figure."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import polars as pl

from . import figures as F
from . import metrics as M
from . import results as R


def markdown_table(frame: pl.DataFrame, digits: int = 3) -> str:
    """A GitHub-flavoured markdown table of ``frame``; floats rounded to ``digits``."""
    def cell(v):
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        return "" if v is None else str(v)

    head = "| " + " | ".join(frame.columns) + " |"
    rule = "|" + "|".join("---:" if frame[c].dtype.is_numeric() else "---" for c in frame.columns) + "|"
    rows = ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.iter_rows()]
    return "\n".join([head, rule, *rows])


def summary_sections(frame: pl.DataFrame | pl.LazyFrame, steps: Sequence[int] = (14, 50, 100)) -> list[tuple[str, str]]:
    """(title, markdown) sections of the standard tables of a results frame."""
    lf = frame.lazy()
    cells = M.cell_true_by_step(lf, steps)
    wide_cells = (cells.with_columns(pl.format("cell {} @{}", "cell", R.STEP).alias("_c"))
                  .pivot(on="_c", index=R.METHOD, values="mean_p_true_option"))
    return [
        ("Mean P(true θ) (Fig. 4)", markdown_table(M.headline(lf, steps))),
        ("Mean probability of each cell's true option (Fig. 3)", markdown_table(wide_cells)),
        ("MAP accuracy", markdown_table(M.map_accuracy(lf, steps))),
        ("Calibration", markdown_table(M.calibration(lf, steps))),
        ("Next-action prediction against the recorded actions", markdown_table(M.action_prediction(lf))),
    ]


def write_report(out: Path, title: str, sections: list[tuple[str, str]], figures: dict[str, Path],
                 preamble: str = "") -> Path:
    """Write ``out/report.md``: the preamble, each figure, each section."""
    out = Path(out)
    lines = [f"# {title}", ""]
    if preamble:
        lines += [preamble, ""]
    for name, path in figures.items():
        lines += [f"![{name}]({Path(path).relative_to(out) if Path(path).is_relative_to(out) else path})", ""]
    for heading, body in sections:
        lines += [f"## {heading}", "", body, ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def report_from_results(sources, out: Path) -> Path:
    """Figures and tables of any results parquet files (``percept report``)."""
    lf = R.scan_results(sources)  # lazy: the statistics stream over the files
    out = Path(out)
    figures = F.standard_figures(lf, out)
    counts = (lf.group_by(R.METHOD).agg(pl.col(R.RECORDING).n_unique().alias("recordings"), pl.len().alias("rows"))
              .sort(R.METHOD).pipe(R.collect))
    preamble = "Inputs: " + ", ".join(f"`{s}`" for s in ([sources] if isinstance(sources, (str, Path)) else sources))
    provenance = markdown_table(R.provenance_table(sources))
    return write_report(out, "percept report", [("Inputs", markdown_table(counts)), ("Provenance", provenance),
                                                *summary_sections(lf)], figures, preamble)
