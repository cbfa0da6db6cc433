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


def summary_sections(frame: pl.DataFrame | pl.LazyFrame, steps: Sequence[int] | None = None) -> list[tuple[str, str]]:
    """(title, markdown) sections of the standard tables of a results frame, at ``steps`` (default the paper's
    up to the scenario's horizon, :func:`analysis.metrics.headline_steps`); the paper's comparison
    (:func:`analysis.metrics.comparison`) first where the frame has its four methods."""
    lf = frame.lazy()
    last = M.span(lf)
    steps = M.headline_steps(last) if steps is None else steps
    cells = M.cell_true_by_step(lf, steps)
    wide_cells = (cells.with_columns(pl.format("cell {} @{}", "cell", R.STEP).alias("_c"))
                  .pivot(on="_c", index=R.METHOD, values="mean_p_true_option"))
    methods = set(lf.select(R.METHOD).unique().pipe(R.collect)[R.METHOD].to_list())
    comparison = []
    if all(m in methods for pair in M.COMPARISON_PAIRS for m in pair):
        comparison = [(f"The paper's comparison: each method beside its exact limit (mean P(true θ), steps 1-{last})",
                       markdown_table(M.comparison(lf, last=last)))]
    return [
        *comparison,
        ("Mean P(true θ) (Fig. 4)", markdown_table(M.headline(lf, steps, last=last))),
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


def _file_scan(f: Path) -> pl.LazyFrame:
    """One results file, with the partition columns of its path (``.../human_eta=5.0/part.parquet``), as
    :func:`analysis.results.scan_results` reads a partitioned folder."""
    return pl.scan_parquet(f, hive_partitioning=True)


def scenarios_of(sources) -> dict[str, list[Path]]:
    """{scenario name: the results files of ``sources`` that hold rows of it}, read from each file's
    scenario column (or partition) alone."""
    found: dict[str, list[Path]] = {}
    for f in R.results_files(sources):
        scan = _file_scan(f)
        if R.SCENARIO not in scan.collect_schema().names():
            continue
        for name in scan.select(R.SCENARIO).unique().collect()[R.SCENARIO].drop_nulls().to_list():
            found.setdefault(name, []).append(f)
    return found


def one_scenario(sources, scenario: str | None = None) -> tuple[pl.LazyFrame, list]:
    """The results of ``sources`` as one lazy frame of a single scenario: ``scenario``'s rows, or, where it is
    None, those of the only scenario there is (:func:`analysis.results.scan_results`, as before); and the
    sources it read (``sources`` itself, or the files holding ``scenario``'s rows), for their provenance. A
    ValueError names the scenarios and their files where there are several and none is chosen (their
    posteriors have different widths, and pooled statistics would mix mazes) or where the chosen one is
    absent."""
    lf = R.scan_results(sources)  # a missing path is a FileNotFoundError here
    names = (lf.select(R.SCENARIO).unique().collect()[R.SCENARIO].drop_nulls().to_list()
             if R.SCENARIO in lf.collect_schema().names() else [])
    if scenario is not None and scenario not in names:
        raise ValueError(f"--scenario {scenario}: not in the results (they hold {', '.join(sorted(names)) or 'no scenario column'})")
    if len(names) <= 1:
        return lf, list(sources) if isinstance(sources, list | tuple) else [sources]
    found = scenarios_of(sources)
    if scenario is None:
        listed = "; ".join(f"{name} ({', '.join(map(str, files[:2]))}{', …' if len(files) > 2 else ''})"
                           for name, files in sorted(found.items()))
        raise ValueError(f"the results hold {len(names)} scenarios: {listed}. A report covers one: pass "
                         f"--scenario NAME, or the files of one scenario")
    parts = []
    for f in found[scenario]:  # file by file: the other scenarios' posteriors have other widths
        part = _file_scan(f).filter(pl.col(R.SCENARIO) == scenario)
        if isinstance(part.collect_schema()[R.POSTERIOR], pl.List):  # a file of several scenarios
            width = part.select(pl.col(R.POSTERIOR).first().list.len()).collect().item()
            part = part.with_columns(pl.col(R.POSTERIOR).list.to_array(width))
        parts.append(part)
    return (parts[0] if len(parts) == 1 else pl.concat(parts, how="diagonal_relaxed")), found[scenario]


def report_from_results(sources, out: Path, scenario: str | None = None,
                        selected: tuple[pl.LazyFrame, list] | None = None) -> Path:
    """Figures and tables of any results parquet files (``percept report``), of one scenario (see
    :func:`one_scenario`; ``selected``: its result, where the caller has it already)."""
    lf, read = selected if selected is not None else one_scenario(sources, scenario)  # lazy: streamed
    out = Path(out)
    figures = F.standard_figures(lf, out)
    counts = (lf.group_by(R.METHOD).agg(pl.col(R.RECORDING).n_unique().alias("recordings"), pl.len().alias("rows"))
              .sort(R.METHOD).pipe(R.collect))
    preamble = "Inputs: " + ", ".join(f"`{s}`" for s in ([sources] if isinstance(sources, (str, Path)) else sources))
    if scenario is not None:
        preamble += f" (scenario `{scenario}`)"
    provenance = markdown_table(R.provenance_table(read))
    return write_report(out, "percept report", [("Inputs", markdown_table(counts)), ("Provenance", provenance),
                                                *summary_sections(lf)], figures, preamble)
