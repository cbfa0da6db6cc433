"""Replay recordings through a posterior method; write a parquet table of every step and, on
request, a rerun timeline (``--rrd`` file, ``--spawn`` a viewer, or ``--connect`` to one)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .._io import ExecutorOptions

HELP = "infer the posterior over configurations from recordings"


@dataclass(frozen=True)
class Config(ExecutorOptions):
    recordings: list[str] = field(default_factory=list, metadata={"positional": True})
    """recording files and folders (searched for *.mcap): paths, or fsspec URLs such as s3://bucket/runs"""
    method: str = "exact"
    """posterior method: exact or exact-blind (the exact filter with behaviour modelled or ignored), or with a
    model bank learned, trajectory (behaviour-blind baseline), trajectory-pi (ablation), supervised"""
    out: Path = Path("results.parquet")
    """parquet file of one row per (recording, method, step); with --executor ray a folder (no .parquet suffix)
    keeps one part per block instead of one file"""
    rrd: Path | None = None
    """save the rerun timeline to this .rrd file"""
    spawn: bool = False
    """spawn a rerun viewer and stream the timeline to it"""
    connect: str | None = None
    """stream the timeline to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy"""
    eta: float | None = None
    """behaviour model's Boltzmann η (default: each recording's own η, else the scenario's)"""
    use_actions: bool = False
    """condition on the recorded actions instead of marginalising the unobserved action"""
    prior: str | None = None
    """prior over θ: comma-separated weights, or a path to a JSON list (default: uniform)"""
    bank: str | None = None
    """model bank folder for learned methods, a path or an fsspec URL (default: the bank shipped for the scenario)"""
    likelihood: str | None = None
    """prediction-model likelihood of learned methods: categorical or paper (default: the bank's)"""
    fill_to_horizon: bool = False
    """carry each finished episode's last row forward to the scenario's horizon (column ``ended`` marks
    the copies), so a plain group_by over steps counts every recording at every step"""
    behaviour: str = field(default="boltzmann", metadata={"choices": ("boltzmann", "uniform")})
    """behaviour model (II) of exact and learned: boltzmann (softmax(η Q_θ)) or uniform (actions ignored:
    exact becomes exact-blind, learned becomes trajectory-pi)"""
    batch_size: int = 512
    """recordings replayed together in one vectorised batch"""
    strict: bool = False
    """stop at the first unreadable or damaged recording (default: report it by name and go on)"""
    block_size: int = 64
    """recordings per block (one task, one results part) with --executor ray"""

    def __post_init__(self):
        from inference.replay import parse_prior

        from .._io import check_number

        if not self.recordings:
            raise ValueError("give at least one recording file or folder")
        if self.batch_size < 1:
            raise ValueError("--batch-size must be at least 1")
        if self.block_size < 1:
            raise ValueError("--block-size must be at least 1")
        check_number("--eta", self.eta, 0.0, 1e4)
        if self.prior is not None:
            parse_prior(self.prior, None)
        given = {"--eta": self.eta is not None, "--bank": self.bank is not None,
                 "--likelihood": self.likelihood is not None, "--behaviour": self.behaviour != "boltzmann",
                 "--use-actions": self.use_actions}
        reads = METHOD_FLAGS.get(self.method)
        if reads is not None and self.behaviour == "uniform":  # η is the Boltzmann behaviour model's alone
            reads = reads - {"--eta"}
        if reads is not None:  # a method registered by a plugin reads what it reads
            for flag in (f for f, on in given.items() if on and f not in reads):
                raise ValueError(f"{flag} plays no part in method {self.method!r}, which reads {', '.join(sorted(reads))}"
                                 f" (results would record a setting that was not used)")


# the method flags each built-in method reads: η is the behaviour model's, so the behaviour-blind methods
# (exact-blind, trajectory, trajectory-pi) and the supervised classifier have none; the exact filter has no bank
METHOD_FLAGS = {
    "exact": {"--eta", "--behaviour", "--use-actions"},
    "exact-blind": {"--use-actions"},
    "learned": {"--eta", "--bank", "--likelihood", "--behaviour", "--use-actions"},
    "trajectory": {"--bank", "--likelihood", "--use-actions"},
    "trajectory-pi": {"--bank", "--likelihood", "--use-actions"},
    "supervised": {"--bank"},
}


def _filled(frame, traces):
    """``frame`` with each recording carried forward to its scenario's horizon."""
    import polars as pl

    from analysis.results import SCENARIO, fill_to_horizon

    horizons = {t.episode.scenario.name: t.episode.scenario.horizon for t in traces}
    return pl.concat([fill_to_horizon(frame.filter(pl.col(SCENARIO) == name), h) for name, h in horizons.items()],
                     how="diagonal_relaxed")


def run(config: Config) -> int:
    """Replay, write and log block by block (``--batch-size`` recordings at a time), so memory stays
    bounded whatever the number of recordings."""
    import sys

    from analysis.timeline import check_connect, describe_sources, discard_stream
    from recorder import find_recordings

    from .._io import check_output_file
    from ..cli import CommandError

    inputs = find_recordings(config.recordings)
    if not inputs:
        raise CommandError(f"no .mcap recordings in {', '.join(map(str, config.recordings))}")
    if config.out.suffix == ".mcap":
        raise CommandError(f"--out {config.out}: a results file named .mcap would be read as a recording; "
                           f"name it .parquet")
    if config.executor != "local":
        return _run_sharded(config, inputs)
    check_output_file(config.out, "--out", inputs)
    if config.rrd is not None:
        check_output_file(config.rrd, "--rrd", [*inputs, config.out])
    if config.connect is not None:
        check_connect(config.connect)  # before the replay, which an absent viewer would otherwise waste
    skipped: list[str] = []
    first: list[str] = []

    def on_skip(path, message):
        if message.startswith("skipped"):
            skipped.append(str(path))
        first.append(message.removeprefix("skipped "))
        print(f"percept infer: warning: {message}", file=sys.stderr)

    options = {"bank": config.bank, "behaviour": config.behaviour}
    if config.likelihood is not None:
        options["likelihood"] = config.likelihood
    names = [Path(p).stem for p in inputs]
    replayed = describe_sources(config.recordings, len(inputs))
    try:
        return _write(config, inputs, options, names, replayed, on_skip, skipped, first)
    except BaseException:
        discard_stream(config.rrd)  # an error or Ctrl-C: no half-written timeline left beside the results
        raise


def _write(config, inputs, options, names, replayed, on_skip, skipped, first) -> int:
    """:func:`run`'s replay, results file and timeline."""
    import polars as pl

    from analysis.results import P_TRUE, RECORDING, STEP, ResultsWriter
    from analysis.timeline import blueprint, close_stream, log_traces, open_stream
    from inference.replay import ReplayError, iter_replay
    from recorder.provenance import resolved

    from ..cli import CommandError

    rec = None
    n_traces, last_p = 0, []
    with ResultsWriter(config.out) as writer:
        try:
            for frame, traces in iter_replay(inputs, config.method, config.eta, config.use_actions, config.prior,
                                             config.batch_size, config.strict, on_skip=on_skip, **options):
                if config.fill_to_horizon:
                    frame = _filled(frame, traces)
                writer.write(frame)
                n_traces += len(traces)
                last_p.extend(frame.sort(STEP).group_by(RECORDING).agg(pl.col(P_TRUE).last())[P_TRUE].drop_nulls())
                if rec is None and (config.rrd is not None or config.spawn or config.connect is not None):
                    scenarios = ", ".join(dict.fromkeys(t.episode.scenario.name for t in traces))
                    rec = open_stream("percept_infer", config.rrd, config.spawn, config.connect,
                                      default_blueprint=blueprint(names), name=f"infer {config.method} · {scenarios} · {replayed}",
                                      properties={"method": config.method, "scenario": scenarios, "replayed": replayed,
                                                  "eta": config.eta, "likelihood": config.likelihood,
                                                  "bank": config.bank, "use_actions": config.use_actions}, atomic=True)
                if rec is not None:
                    log_traces(rec, traces)
        except ReplayError as e:
            raise CommandError(str(e)) from None
        if n_traces == 0:
            raise CommandError(f"none of the {len(inputs)} recordings could be read; {first[0]}")
        writer.finish(config=resolved(config))
    summary = f"wrote {writer.rows} rows for {n_traces} recordings to {config.out}"
    if skipped:
        summary += f" ({len(skipped)} skipped)"
    if last_p:
        summary += f"; mean P(true θ) at the last step: {sum(last_p) / len(last_p):.3f}"
    print(summary)
    if rec is not None:
        close_stream(rec, config.rrd)
        if config.rrd is not None:
            print(f"wrote rerun timeline to {config.rrd} (open with: rerun {config.rrd})")
    return 0


def _run_sharded(config: Config, inputs: list[Path]) -> int:
    """Recordings in blocks of ``--block-size`` on the executor, one results part per block (written
    whole, then renamed, so a retried block never leaves half a part); parts merged into ``--out``
    when it names a .parquet file, else kept as a partitioned folder that ``percept report`` and
    ``analysis.results.scan_results`` read lazily."""
    import sys
    import tempfile

    from analysis.results import ResultsWriter, missing_folders, remove_empty
    from cluster.jobs import infer_sharded
    from recorder.provenance import resolved
    from recorder.storage import absolute

    from .._io import check_not_an_input, check_output_file, check_output_folder
    from ..cli import CommandError

    if config.rrd is not None or config.spawn or config.connect is not None:
        raise CommandError(f"--rrd, --spawn and --connect log traces from this process: they need --executor local "
                           f"(log a subset locally; --executor {config.executor} writes results only)")
    if config.fill_to_horizon:
        raise CommandError("--fill-to-horizon needs --executor local (apply analysis.results.fill_to_horizon to "
                           "the results afterwards)")
    if not inputs:
        raise CommandError(f"no .mcap recordings in {', '.join(map(str, config.recordings))}")
    merge = config.out.suffix == ".parquet"
    if merge:
        check_output_file(config.out, "--out", inputs)
    else:
        check_output_folder(config.out, "--out")
        check_not_an_input(config.out, "--out", inputs)
        if any(config.out.glob("part-*.parquet")):
            raise CommandError(f"--out {config.out}: already holds results parts; choose an empty folder")
    # workers may run in another directory (a cluster's nodes): every path goes out resolved
    options = {"bank": None if config.bank is None else absolute(config.bank), "behaviour": config.behaviour}
    if config.likelihood is not None:
        options["likelihood"] = config.likelihood
    out = config.out.resolve()
    executor = config.make_executor()

    def replay(parts_dir: Path) -> list[dict]:
        with tempfile.TemporaryDirectory(prefix=".percept-attempts-", dir=parts_dir) as marks:
            results = infer_sharded(executor, inputs, config.block_size, method=config.method, attempts_dir=Path(marks),
                                    eta=config.eta, use_actions=config.use_actions, prior=config.prior,
                                    options=options, strict=config.strict, out_dir=str(parts_dir),
                                    config=resolved(config))
        for _, message in (s for r in results for s in r["skipped"]):
            print(f"percept infer: warning: {message}", file=sys.stderr)
        if sum(r["recordings"] for r in results) == 0:
            raise CommandError(f"none of the {len(inputs)} recordings could be read")
        return results

    if merge:
        with ResultsWriter(out) as writer:
            try:
                results = replay(writer.parts_dir)
            finally:
                executor.close()  # no shard writes once the writer cleans up
            writer.finish(config=resolved(config))
    else:
        made = missing_folders(out)
        out.mkdir(parents=True, exist_ok=True)
        try:
            results = replay(out)
        except BaseException:
            executor.close()
            for part in out.glob("part-*.parquet"):  # the folder held none before this run
                part.unlink(missing_ok=True)
            remove_empty(made)
            raise
        executor.close()
    rows, recordings = sum(r["rows"] for r in results), sum(r["recordings"] for r in results)
    last = [p for r in results for p in r["last_p_true"]]
    parts = sum(1 for r in results if r["part"] is not None)
    where = config.out if merge else f"{config.out}/ ({parts} parts)"
    summary = f"wrote {rows} rows for {recordings} recordings to {where}"
    skipped = sum(1 for r in results for _, m in r["skipped"] if m.startswith("skipped"))
    if skipped:
        summary += f" ({skipped} skipped)"
    if last:
        summary += f"; mean P(true θ) at the last step: {sum(last) / len(last):.3f}"
    print(summary + f"; {config.executor}: {len(results)} blocks of up to {config.block_size}, {executor.retries} retried")
    return 0
