"""Replay recordings through a posterior method; write a parquet table of every step and, on
request, a rerun timeline (``--rrd`` file, ``--spawn`` a viewer, or ``--connect`` to one)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

HELP = "infer the posterior over configurations from recordings"


@dataclass(frozen=True)
class Config:
    recordings: list[Path] = field(default_factory=list, metadata={"positional": True})
    """recording files and folders (searched for *.mcap)"""
    method: str = "exact"
    """posterior method: exact or exact-blind (the exact filter with behaviour modelled or ignored), or with a
    model bank learned, trajectory (behaviour-blind baseline), trajectory-pi (ablation), supervised"""
    out: Path = Path("results.parquet")
    """parquet file of one row per (recording, method, step)"""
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
    bank: Path | None = None
    """model bank folder for learned methods (default: the bank shipped for the scenario)"""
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
    seed: int = 0
    """seed for any method that samples (the exact filter does not)"""
    strict: bool = False
    """stop at the first unreadable or damaged recording (default: report it by name and go on)"""

    def __post_init__(self):
        from .._io import check_number

        if not self.recordings:
            raise ValueError("give at least one recording file or folder")
        if self.batch_size < 1:
            raise ValueError("--batch-size must be at least 1")
        if self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed}")
        check_number("--eta", self.eta, 0.0, 1e4)
        if self.prior is not None:
            parse_prior(self.prior, None)


def parse_prior(spec: str | None, n_theta: int | None):
    """The ``--prior`` weights [Θ] (comma-separated, or a JSON list in a file); a ValueError naming
    the flag (and file) unless they are finite, non-negative, with a positive sum and, when
    ``n_theta`` is given, one per configuration."""
    import json

    import numpy as np

    if spec is None:
        return None
    path = Path(spec)
    where = f"--prior {spec}"
    try:
        if path.is_file():
            values = json.loads(path.read_bytes().decode("utf-8"))
        else:
            values = [float(v) for v in spec.split(",")]
        prior = np.asarray(values, dtype=np.float64)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError, TypeError) as e:
        raise ValueError(f"{where}: expected comma-separated weights or a JSON list of numbers ({e})") from None
    if prior.ndim != 1 or not np.isfinite(prior).all() or (prior < 0).any() or prior.sum() <= 0:
        raise ValueError(f"{where}: weights must be finite, non-negative numbers with a positive sum")
    if n_theta is not None and prior.shape != (n_theta,):
        raise ValueError(f"--prior has {prior.size} values, the scenario has {n_theta} configurations")
    return prior


def _check_replay_size(episodes, block_size: int = 32) -> None:
    """Refuse, before allocating, a replay whose traces ([T+1, Θ] posterior and [T+1, Θ, 4] action
    probabilities per recording, kept for every recording) and working arrays (a block of the longest
    recordings) would not fit the scenario memory limit."""
    from recorder.scenario import MODEL_BYTES_LIMIT

    from ..cli import CommandError

    if not episodes:
        return
    rows = sum((ep.n_steps + 1) * ep.scenario.n_theta for ep in episodes)
    longest = max(episodes, key=lambda ep: (ep.n_steps + 1) * ep.scenario.n_theta)
    block = block_size * (longest.n_steps + 1) * longest.scenario.n_theta
    needed = 8 * 6 * (rows + block)
    if needed > MODEL_BYTES_LIMIT:
        raise CommandError(f"replaying {len(episodes)} recordings ({rows // longest.scenario.n_theta} steps; the "
                           f"longest, {longest.path}, has {longest.n_steps}) needs about {needed / 2**30:.1f} GiB, over "
                           f"the limit of {MODEL_BYTES_LIMIT / 2**30:.0f} GiB: infer fewer or shorter recordings at once")


def infer_episodes(episodes, method: str, eta: float | None = None, use_actions: bool = False,
                   prior: str | None = None, batch_size: int = 512, quiet: bool = False, **method_options):
    """Replay read episodes through ``method``, grouped by scenario and η (``eta`` overrides each
    recording's own). Methods see the episodes without ground truth; the traces come back with the
    full episodes, for scoring. Returns (results frame, traces)."""
    import polars as pl
    from tqdm import tqdm

    from analysis.results import traces_to_frame
    from inference import run_batch
    from inference.methods import make_method, method_provenance

    from ..cli import CommandError

    groups: dict[tuple, list] = {}
    by_name: dict[str, object] = {}
    for ep in episodes:
        first = by_name.setdefault(ep.scenario.name, ep)
        if first.scenario.sha256 != ep.scenario.sha256:
            raise CommandError(f"{ep.path}: scenario {ep.scenario.name!r} ({ep.scenario.sha256[:12]}…) differs from the "
                               f"scenario of the same name in {first.path} ({first.scenario.sha256[:12]}…); "
                               f"infer them separately")
        ep_eta = eta if eta is not None else (ep.metadata_float("eta") or ep.scenario.eta)
        groups.setdefault((ep.scenario.sha256, ep_eta), []).append(ep)
    _check_replay_size(episodes)
    frames, traces = [], []
    with tqdm(total=sum(ep.n_steps + 1 for ep in episodes), desc=f"infer {method}", unit="step",
              disable=quiet) as bar:
        for (_, group_eta), eps in groups.items():
            scenario = eps[0].scenario
            try:
                m = make_method(method, scenario, eta=group_eta, **method_options)
                weights = parse_prior(prior, scenario.n_theta)
            except ValueError as e:
                raise CommandError(str(e)) from None
            provenance = method_provenance(m)
            for lo in range(0, len(eps), batch_size):
                chunk = eps[lo: lo + batch_size]
                blind = run_batch(m, [ep.without_ground_truth() for ep in chunk], prior=weights, use_actions=use_actions)
                out = [replace(tr, episode=ep) for tr, ep in zip(blind, chunk)]  # ground truth back, for scoring only
                traces.extend(out)
                frames.append(traces_to_frame(out, eta=group_eta, use_actions=use_actions, provenance=provenance))
                bar.update(sum(ep.n_steps + 1 for ep in chunk))
    return pl.concat(frames, how="diagonal_relaxed"), traces


def read_all(paths, strict: bool = False, quiet: bool = False, on_skip=None):
    """Read ``paths`` and check their observations (:func:`inference.engine.check_observations`);
    an unreadable file (or, with ``strict``, a damaged one) is a RecordingError
    when ``strict``, else it is passed to ``on_skip(path, message)`` and left out. A damaged file read
    up to its damage is kept and also reported. Returns the episodes read."""
    from tqdm import tqdm

    from inference.engine import check_observations
    from recorder import RecordingError, read

    episodes = []
    for p in tqdm(paths, desc="read", unit="file", disable=quiet):
        try:
            ep = read(p)
            check_observations(ep)
        except RecordingError as e:
            if strict:
                raise
            if on_skip is not None:
                on_skip(p, f"skipped {e}")
            continue
        if ep.damage is not None:
            message = f"{p}: {ep.damage}; replaying the {ep.n_steps} steps before it"
            if strict:
                raise RecordingError(message)
            if on_skip is not None:
                on_skip(p, message)
        episodes.append(ep)
    return episodes


def infer(config: Config, quiet: bool = False, on_skip=None):
    """Run the configured inference on the configured files; returns (results frame, traces).
    Unreadable files go to ``on_skip(path, message)`` unless ``config.strict``."""
    from recorder import find_recordings

    from ..cli import CommandError

    paths = find_recordings(config.recordings)
    if not paths:
        raise CommandError(f"no .mcap recordings in {', '.join(map(str, config.recordings))}")
    first: list[str] = []

    def note(path, message):
        first.append(message.removeprefix("skipped "))
        if on_skip is not None:
            on_skip(path, message)

    episodes = read_all(paths, config.strict, quiet, note)
    if not episodes:
        raise CommandError(f"none of the {len(paths)} recordings could be read; {first[0]}")
    options = {"bank": config.bank, "seed": config.seed, "behaviour": config.behaviour}
    if config.likelihood is not None:
        options["likelihood"] = config.likelihood
    return infer_episodes(episodes, config.method, config.eta, config.use_actions, config.prior, config.batch_size,
                          quiet, **options)


def run(config: Config) -> int:
    import sys

    import polars as pl
    from tqdm import tqdm

    from analysis.results import P_TRUE, RECORDING, STEP, fill_to_horizon, write_results
    from analysis.timeline import blueprint, close_stream, describe_sources, log_traces, open_stream
    from recorder import find_recordings

    from .._args import resolved
    from .._io import check_output_file
    from ..cli import CommandError

    inputs = find_recordings(config.recordings)
    if config.out.suffix == ".mcap":
        raise CommandError(f"--out {config.out}: a results file named .mcap would be read as a recording; "
                           f"name it .parquet")
    check_output_file(config.out, "--out", inputs)
    if config.rrd is not None:
        check_output_file(config.rrd, "--rrd", [*inputs, config.out])
    skipped: list[str] = []

    def on_skip(path, message):
        if message.startswith("skipped"):
            skipped.append(str(path))
        print(f"percept infer: warning: {message}", file=sys.stderr)

    frame, traces = infer(config, on_skip=on_skip)
    if config.fill_to_horizon:
        frame = fill_to_horizon(frame, max(t.episode.scenario.horizon for t in traces))
    write_results(frame, config.out, config=resolved(config))
    mean_p = frame.sort(STEP).group_by(RECORDING).agg(pl.col(P_TRUE).last())[P_TRUE].mean()
    summary = f"wrote {frame.height} rows for {len(traces)} recordings to {config.out}"
    if skipped:
        summary += f" ({len(skipped)} unreadable skipped)"
    if mean_p is not None:
        summary += f"; mean P(true θ) at the last step: {mean_p:.3f}"
    print(summary)
    names = [Path(t.episode.path).stem for t in traces]
    scenarios = ", ".join(dict.fromkeys(t.episode.scenario.name for t in traces))
    replayed = describe_sources(config.recordings, len(traces))
    rec = open_stream("percept_infer", config.rrd, config.spawn, config.connect, default_blueprint=blueprint(names),
                      name=f"infer {config.method} · {scenarios} · {replayed}",
                      properties={"method": config.method, "scenario": scenarios, "replayed": replayed,
                                  "eta": config.eta, "likelihood": config.likelihood, "bank": config.bank,
                                  "use_actions": config.use_actions}, atomic=True)
    if rec is not None:
        with tqdm(total=len(traces), desc="rerun", unit="recording") as bar:
            log_traces(rec, traces, progress=bar.update)
        close_stream(rec, config.rrd)
        if config.rrd is not None:
            print(f"wrote rerun timeline to {config.rrd} (open with: rerun {config.rrd})")
    return 0
