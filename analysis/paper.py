"""The paper's section V reproduced on this platform (``percept experiment paper``): records, replays
through every method, tabulates and draws the figures.

1. A fixed ground truth (cells 1 and 3 empty, 2 and 4 walls, 5 an injury) and one 14-step
   trajectory: per-cell posteriors over time (Fig. 1) and its rerun timeline.
2. Every configuration × N trajectories through every method over 100 steps (Figs. 3 and 4), and
   the paper's comparison: each method beside its exact limit (``learned`` / ``exact`` with the
   behaviour modelled, ``trajectory`` / ``exact-blind`` with it ignored).
3. The behaviour model's η at inference swept over the same trajectories (Fig. 5), and the grid of the
   simulated human's η against the model's η.

Everything lands in one folder: recordings, results parquet, PNG figures, ``report.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import polars as pl

PAPER_CELLS = {"1": "empty", "2": "wall", "3": "empty", "4": "wall", "5": "injury"}
ETAS = (0.001, 0.01, 0.1, 1.0, 10.0, 100.0)
FIG1_STEPS = 14


@dataclass(frozen=True)
class PaperExperiment:
    """Resolved settings of one run (saved in the report)."""

    out: Path
    agent: str
    seed: int
    methods: tuple[str, ...]
    episodes: int
    etas: tuple[float, ...]
    eta_methods: tuple[str, ...]
    grid_methods: tuple[str, ...]
    grid_episodes: int
    bank: str | None = None
    executor: str = "local"
    address: str | None = None


BLOCK = 64  # recordings per task when the stages run on an executor other than local


class _Stages:
    """The record and infer stages, in this process or as shards on an executor (the same results)."""

    def __init__(self, executor, config: dict, options: dict, marks: Path | None = None):
        self.executor, self.config, self.options, self.marks = executor, config, options, marks
        self._calls = 0

    def _attempts(self) -> Path | None:
        """A fresh folder for one map's attempt markers (the executor counts retries from them)."""
        if self.marks is None:
            return None
        self._calls += 1
        return self.marks / f"map{self._calls:04d}"

    def record(self, scenario, agent_name: str, eta: float | None, thetas, episodes: int, seed: int, out: Path):
        import inference.learned  # noqa: F401  registers the drqn agent
        from cluster.jobs import record_sharded
        from recorder import make_agent, read, record

        if self.executor.name == "local":
            agent = make_agent(agent_name, scenario, eta)
            paths = record(scenario, agent, list(thetas), episodes, seed, out, self.config, overwrite=True)
        else:
            pairs = [(t, e) for t in thetas for e in range(episodes)]
            paths = record_sharded(self.executor, scenario, agent_name, eta, pairs, seed=seed, out=out,
                                   config=self.config, attempts_dir=self._attempts())
        return [read(p) for p in paths]

    def infer(self, episodes, method: str, eta: float | None = None) -> pl.DataFrame:
        from cluster.jobs import infer_sharded
        from inference.replay import infer_episodes

        if self.executor.name == "local":
            return infer_episodes(episodes, method, eta=eta, quiet=True, **self.options)[0]
        done = infer_sharded(self.executor, [ep.path for ep in episodes], BLOCK, method=method,
                             attempts_dir=self._attempts(), eta=eta, use_actions=False, prior=None,
                             options=self.options, strict=True, out_dir=None, config=None)
        return pl.concat([r["frame"] for r in done if r["frame"] is not None], how="diagonal_relaxed")


def headline_sentence(row: dict, last: int = 100) -> str:
    """One line of the paper's comparison from a row of :func:`analysis.metrics.comparison` (over steps 1..``last``)."""
    def ratio(name: str) -> str:  # with its interval over the recordings
        return f"ratio {row[name]:.3f}, 95 % interval {row[name + '_lo']:.3f}-{row[name + '_hi']:.3f}"

    return (f"headline (mean P(true θ), steps 1-{last}): learned {row['learned']:.3f} vs exact {row['exact']:.3f} "
            f"({ratio('learned/exact')}); trajectory {row['trajectory']:.3f} vs exact-blind "
            f"{row['exact-blind']:.3f} ({ratio('trajectory/exact-blind')}); modelling behaviour adds "
            f"{row['gap_methods']:+.3f} (learned − trajectory) of an attainable {row['gap_limits']:+.3f} "
            f"(exact − exact-blind)")


def run_paper(exp: PaperExperiment, progress=print) -> Path:
    """Run the experiment (its record and infer stages on ``exp.executor``); returns the report's path."""
    from cluster import make_executor
    from recorder.provenance import resolved
    from recorder.storage import absolute

    import tempfile

    config = resolved(exp)
    bank = None if exp.bank is None else absolute(exp.bank)
    executor = make_executor(exp.executor, exp.address, quiet=True)
    Path(exp.out).mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(prefix=".percept-attempts-", dir=exp.out) as marks:
            report = _run(exp, config, _Stages(executor, config, {"bank": bank}, Path(marks)), progress)
        if executor.name != "local":
            progress(f"{executor.name}: {executor.retries} shards retried")
        return report
    finally:
        executor.close()


def _run(exp: PaperExperiment, config: dict, stages: _Stages, progress) -> Path:
    from inference.replay import infer_episodes
    from recorder import load_scenario

    from . import figures as F
    from . import metrics as M
    from . import results as R
    from .report import markdown_table, summary_sections, write_report
    from .timeline import blueprint, close_stream, log_trace, open_stream

    t0 = time.perf_counter()
    out = Path(exp.out)
    scenario = load_scenario("rescue")
    options = stages.options
    timings: dict[str, float] = {}
    figures: dict[str, Path] = {}
    sections: list[tuple[str, str]] = []

    # 1. one 14-step trajectory under the paper's ground truth (Fig. 1)
    t = time.perf_counter()
    theta_star = scenario.theta_of_cells(PAPER_CELLS)
    progress(f"[1/3] Fig. 1: θ = {theta_star} ({PAPER_CELLS}), one {FIG1_STEPS}-step {exp.agent} trajectory")
    (full,) = stages.record(scenario, exp.agent, None, [theta_star], 1, exp.seed, out / "recordings" / "fig1")
    k = min(FIG1_STEPS, full.n_steps)
    gt = full.ground_truth
    short = replace(full, observations=full.observations[: k + 1],
                    actions=None if full.actions is None else full.actions[:k], end_reason=None,
                    ground_truth=replace(gt, positions=gt.positions[: k + 1],
                                         rewards=gt.rewards[: k + 1]))
    fig1_frames, fig1_traces = [], []
    for method in exp.methods:
        frame, traces = infer_episodes([short], method, quiet=True, **options)
        fig1_frames.append(frame)
        fig1_traces.extend(traces)
        figures[f"fig1_{method}"] = F.fig_trajectory(frame, scenario, short.observations, out / f"fig1_trajectory_{method}.png",
                                                     truth=gt.positions[: k + 1])
    fig1 = pl.concat(fig1_frames, how="diagonal_relaxed")
    R.write_results(fig1, out / "results_fig1.parquet")
    names = [f"fig1_{trace.method}" for trace in fig1_traces]
    rec = open_stream("percept_experiment_fig1", out / "fig1.rrd", default_blueprint=blueprint(names), atomic=True)
    for name, trace in zip(names, fig1_traces):
        log_trace(rec, trace, name)
    close_stream(rec, out / "fig1.rrd")
    cells_cols = [f"cell{label}_{o}" for label, opts in scenario.cells for o in opts[1:]]
    sections.append((f"Fig. 1: per-cell posteriors on one {k}-step trajectory (θ = {theta_star})",
                     markdown_table(fig1.filter(pl.col(R.STEP).is_in([0, k // 2, k]))
                                    .select(R.METHOD, R.STEP, *cells_cols, R.P_TRUE).sort(R.METHOD, R.STEP))))
    timings["fig1"] = time.perf_counter() - t

    # 2. every configuration × N trajectories through every method (Figs. 3, 4)
    t = time.perf_counter()
    progress(f"[2/3] Figs. 3-4: {scenario.n_theta} configurations × {exp.episodes} {exp.agent} trajectories, "
             f"methods {', '.join(exp.methods)}")
    episodes = stages.record(scenario, exp.agent, None, range(scenario.n_theta), exp.episodes, exp.seed,
                             out / "recordings" / "main")
    main = pl.concat([stages.infer(episodes, m) for m in exp.methods], how="diagonal_relaxed")
    R.write_results(main, out / "results.parquet")
    figures["fig4"] = F.fig_p_true(M.p_true_by_step(main), out / "fig4_p_true.png")
    figures["fig3"] = F.fig_cells(M.cell_true_by_step(main), out / "fig3_cells.png")
    for title, body in summary_sections(main):
        sections.append((f"{title}: {len(episodes)} trajectories", body))
    last = M.span(main)
    per_theta = (M.mean_p_true_over_steps(main, by=(R.METHOD, R.THETA_TRUE), last=last)
                 .pivot(on=R.METHOD, index=R.THETA_TRUE, values="mean_p_true_steps")
                 .select(R.THETA_TRUE, *exp.methods).sort(R.THETA_TRUE))
    sections.append((f"Mean P(true θ) over steps 1-{last}, per configuration", markdown_table(per_theta)))
    timings["main"] = time.perf_counter() - t
    if all(m in exp.methods for pair in M.COMPARISON_PAIRS for m in pair):
        progress(headline_sentence(M.comparison(main, last=last).row(0, named=True), last))

    # 3. η at inference (Fig. 5), and the simulated human's η against the model's η
    t = time.perf_counter()
    progress(f"[3/3] Fig. 5: η ∈ {list(exp.etas)} at inference ({', '.join(exp.eta_methods)}); "
             f"grid of human η × model η ({', '.join(exp.grid_methods)})")
    eta_frames = [stages.infer(episodes, m, eta) for m in exp.eta_methods for eta in exp.etas]
    ablation = pl.concat(eta_frames, how="diagonal_relaxed")
    R.write_results(ablation, out / "results_eta.parquet")
    blind = main.filter(pl.col(R.METHOD) == "exact-blind")
    reference = M.p_true_by_step(blind) if blind.height else None
    for m in exp.eta_methods:
        by = M.p_true_by_step(ablation.filter(pl.col(R.METHOD) == m), by=(R.METHOD, R.ETA))
        figures[f"fig5_{m}"] = F.fig_eta(by, out / f"fig5_eta_{m}.png", title=f"Ablation of the Boltzmann η: {m}",
                                         reference=reference, reference_label="exact-blind (behaviour ignored)")
    sections.append(("Fig. 5: η at inference", markdown_table(M.headline(ablation, by=(R.METHOD, R.ETA)))))

    grid_frames = []
    for i, human_eta in enumerate(exp.etas):
        eps = stages.record(scenario, exp.agent, human_eta, range(scenario.n_theta), exp.grid_episodes, exp.seed + 1 + i,
                            out / "recordings" / f"human_eta_{human_eta:g}")
        for m in exp.grid_methods:
            for eta in exp.etas:
                grid_frames.append(stages.infer(eps, m, eta).with_columns(pl.lit(human_eta).alias("human_eta")))
    grid_results = pl.concat(grid_frames, how="diagonal_relaxed")
    R.write_results(grid_results, out / "results_eta_grid.parquet")
    grid_last = M.span(grid_results)
    grid = M.headline(grid_results, by=(R.METHOD, "human_eta", R.ETA), last=grid_last)
    for m in exp.grid_methods:
        figures[f"grid_{m}"] = F.fig_eta_grid(grid.filter(pl.col(R.METHOD) == m), out / f"fig5_eta_grid_{m}.png",
                                              title=f"{m}: mean P(true θ), steps 1-{grid_last}")
    sections.append(("Simulated human's η × model's η", markdown_table(grid)))
    timings["eta"] = time.perf_counter() - t

    total = time.perf_counter() - t0
    preamble = "\n".join([
        f"Agent generating the trajectories: `{exp.agent}`; seeds: Fig. 1 and Figs. 3-5 `{exp.seed}`, "
        f"human-η grid `{exp.seed + 1}`..`{exp.seed + len(exp.etas)}` (one per η).",
        f"Methods: {', '.join(f'`{m}`' for m in exp.methods)}; bank: `{exp.bank or 'shipped'}`.",
        f"Runtime: {total:.0f} s (Fig. 1 {timings['fig1']:.0f} s, Figs. 3-4 {timings['main']:.0f} s, "
        f"Fig. 5 and the grid {timings['eta']:.0f} s).",
        "",
        "Config: `" + str({k: v for k, v in config.items()}) + "`",
    ])
    return write_report(out, "The paper's experiments (section V)", sections, figures, preamble)
