"""Speed and scale on this machine, one table (issue 13): every ratio is measured in this run.

    python -m benchmarks [--quick] [--busy] [--threads N] [--out bench.json]

- record: recorder steps/s (simulation, MCAP writing, the crash-safe flushes) against writing the same
  messages with the plain ``mcap`` writer (default chunking);
- read: ``recorder.read`` against the plain ``mcap`` stream reader decoding the same JSON messages;
- replay: ``exact`` and ``learned`` at batch 1, 32, 256, 1024 recordings (recording-steps/s; for
  ``learned`` the achieved GFLOP/s against a 1024² fp32 matmul measured here), against exact's
  per-recording loop (batch 1) and the paper's direct reading of ``learned``: a loop over recordings
  and θ of separate ``nn.LSTM`` modules (:mod:`benchmarks._reference`);
- online: the median latency of ``OnlineFilter.update`` for both methods;
- rerun: recordings/s logged to an ``.rrd`` by ``analysis.timeline.log_traces``;
- busy (``--busy``): the largest replay again with one CPU-bound competitor per available CPU, and a
  short training run idle and beside the same competitors.

Figures are medians over repeats. ``--quick`` (< 1 min) uses fewer recordings and repeats.
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import tempfile
import time
from pathlib import Path

from percept import heap as _heap
from percept import threads as _threads

TARGETS = {  # issue 13; checked in the table, never in tests
    "exact_rate": 50_000, "exact_vs_loop": 20.0, "learned_ceiling": 0.35, "learned_vs_reference": 50.0,
    "update_ms": 1.0, "busy_fraction": 0.40, "record_rate": 20_000, "read_vs_plain": 0.8, "rerun_rate": 300,
}


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes and one repeat (< 1 min)")
    p.add_argument("--busy", action="store_true", help="also replay beside one CPU-bound process per CPU")
    p.add_argument("--threads", type=int, default=None, help="torch/OpenMP threads (default: percept.threads)")
    p.add_argument("--scenario", default="rescue")
    p.add_argument("--batches", default=None, help="comma-separated replay batch sizes (default 1,32,256,1024)")
    p.add_argument("--repeats", type=int, default=None, help="repeats per figure (default 3, quick 1)")
    p.add_argument("--recordings", type=int, default=None,
                   help="planner recordings replayed (default 1024, quick 128; at least the largest batch)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    return p.parse_args()


class Table:
    """Rows of (section, item, value, unit, target) printed as they come and kept for the JSON."""

    def __init__(self):
        self.rows: list[dict] = []

    def add(self, section: str, item: str, value: float, unit: str, target: float | None = None, note: str = ""):
        ok = None if target is None else bool(value >= target if unit != "ms" else value <= target)
        row = {"section": section, "item": item, "value": value, "unit": unit, "target": target, "meets": ok,
               "note": note}
        self.rows.append(row)
        tgt = "" if target is None else f"{'<=' if unit == 'ms' else '>='} {target:,.4g}  {'yes' if ok else 'NO'}"
        print(f"{section:8s} {item:44s} {value:>14,.4g} {unit:18s} {tgt:18s} {note}", flush=True)


def _recordings(scenario, n: int, seed: int, folder: Path) -> list[Path]:
    from recorder import make_agent, record

    per_theta = -(-n // scenario.n_theta)
    return record(scenario, make_agent("planner", scenario), list(range(scenario.n_theta)), per_theta, seed, folder, {})


def bench_record(table: Table, scenario, n: int, repeats: int) -> None:
    """Recorder steps/s against the plain mcap writer writing the very messages the recorder wrote."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from recorder import make_agent, read, record

    agent = make_agent("planner", scenario)  # value iteration outside the timed part
    per_theta = max(1, n // scenario.n_theta)
    with tempfile.TemporaryDirectory() as tmp:
        runs = iter(range(1000))
        dt_plain_channels = _median(lambda: record(scenario, agent, list(range(scenario.n_theta)), per_theta, 1,
                                                   Path(tmp) / str(next(runs)), {}, foxglove=False), repeats)
        dt = _median(lambda: record(scenario, agent, list(range(scenario.n_theta)), per_theta, 1,
                                    Path(tmp) / str(next(runs)), {}), repeats)
        paths = sorted((Path(tmp) / str(repeats)).glob("*.mcap"))
        steps = sum(read(p).n_steps + 1 for p in paths)
        files = []
        for p in paths:
            with open(p, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                files.append((summary, list(reader.iter_messages(log_time_order=False))))

    def plain() -> None:
        for summary, msgs in files:
            w = Writer(io.BytesIO())
            w.start(profile="percept", library="plain")
            ids = {}
            for sid, s in summary.schemas.items():
                ids[sid] = w.register_schema(s.name, s.encoding, s.data)
            chans = {cid: w.register_channel(c.topic, c.message_encoding, ids.get(c.schema_id, 0))
                     for cid, c in summary.channels.items()}
            for _, ch, m in msgs:
                w.add_message(chans[ch.id], m.log_time, m.data, m.publish_time)
            w.finish()

    dt_plain = _median(plain, repeats)
    table.add("record", f"recorder, percept channels ({len(paths)} episodes)", steps / dt_plain_channels, "steps/s",
              TARGETS["record_rate"], "planner, flush every 4 steps, --no-foxglove")
    table.add("record", f"recorder, with Foxglove channels ({steps} steps)", steps / dt, "steps/s",
              note="the recorder's default")
    table.add("record", "plain mcap writer, same messages", steps / dt_plain, "steps/s")
    table.add("record", "recorder / plain writer", dt_plain / dt, "x")


def bench_read(table: Table, paths: list[Path], repeats: int) -> None:
    """``recorder.read`` against the plain mcap stream reader decoding the same JSON messages."""
    import orjson
    from mcap.reader import NonSeekingReader

    from recorder import read, topics

    def plain() -> None:
        for p in paths:
            with open(p, "rb") as fh:
                for _, ch, m in NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                    if ch.topic in topics.SCHEMAS:
                        orjson.loads(m.data)

    steps = sum(read(p).n_steps + 1 for p in paths)
    dt = _median(lambda: [read(p) for p in paths], repeats)
    dt_plain = _median(plain, repeats)
    table.add("read", f"recorder.read ({len(paths)} files)", steps / dt, "steps/s")
    table.add("read", "plain mcap stream reader + JSON decode", steps / dt_plain, "steps/s")
    table.add("read", "read / plain reader", dt_plain / dt, "x", TARGETS["read_vs_plain"])


def _median(fn, repeats: int) -> float:
    from benchmarks._harness import median_time

    return median_time(fn, repeats)


def learned_flops_per_step(method) -> float:
    """Model FLOPs of one recording-step of ``learned``: the matmuls of both LSTM steps, the heads'
    first layers and end head, the categorical head for the 4 action slots and the DRQN's heads."""
    pred, drqn = method._pred, method._drqn
    h = pred.lstm.hidden
    d = pred.fc.weight.shape[-1]
    f = pred.categorical.weight.shape[-1]
    flops = 2 * h * 4 * h + 2 * h * 2 * d + 2 * d + 2 * 4 * d * f
    if drqn is not None:
        hq, dq = drqn.lstm.hidden, drqn.fc.weight.shape[-1]
        flops += 2 * hq * 4 * hq + 2 * hq * dq + 2 * dq * 4
    return float(flops * pred.fc.weight.shape[0])


def bench_replay(table: Table, methods: dict, episodes: list, batches: list[int], repeats: int, ceiling: float,
                 reference_episodes: int) -> dict:
    """Replay at each batch size; exact against its batch-1 loop, learned against the per-θ reference."""
    from benchmarks._reference import PerThetaLSTM
    from inference import run_batch

    best = {}
    for name, method in methods.items():
        rates = {}
        for b in batches:
            eps = episodes[: max(b, min(len(episodes), 32 if b == 1 else 256))]
            steps = sum(e.n_steps + 1 for e in eps)
            rates[b] = steps / _median(lambda: run_batch(method, eps, block_size=b), repeats)
            if name == "learned":
                gflops = rates[b] * learned_flops_per_step(method) / 1e9
                table.add("replay", f"learned batch {b} ({len(eps)} recordings)", rates[b], "rec-steps/s")
                inner = min(b, getattr(method, "max_block", b))
                table.add("replay", f"learned batch {b}: GFLOP/s / matmul ceiling", gflops / ceiling, "fraction",
                          TARGETS["learned_ceiling"] if b >= 256 else None,
                          f"{gflops:.1f} GFLOP/s" + (f"; replayed {inner} at a time (max_block)" if inner < b else ""))
            else:
                table.add("replay", f"{name} batch {b} ({len(eps)} recordings)", rates[b], "rec-steps/s",
                          TARGETS["exact_rate"] if b >= 256 else None)
        top = max(rates, key=rates.get)
        best[name] = (top, rates[top])
        if name == "exact" and 1 in rates:
            table.add("replay", f"exact batch {top} / per-recording loop", rates[top] / rates[1], "x",
                      TARGETS["exact_vs_loop"])
        if name == "learned":
            ref = PerThetaLSTM(method)
            eps = episodes[:reference_episodes]
            steps = sum(e.n_steps + 1 for e in eps)
            t0 = time.perf_counter()
            slow = run_batch(ref, eps, block_size=1)
            ref_rate = steps / (time.perf_counter() - t0)
            fast = run_batch(method, eps)
            diff = max(float(abs(a.posterior - b.posterior).max()) for a, b in zip(slow, fast))
            table.add("replay", f"per-θ nn.LSTM loop ({len(eps)} recordings)", ref_rate, "rec-steps/s",
                      note=f"max |Δ posterior| vs learned {diff:.1e}")
            table.add("replay", f"learned batch {top} / per-θ nn.LSTM loop", rates[top] / ref_rate, "x",
                      TARGETS["learned_vs_reference"])
    return best


def bench_online(table: Table, methods: dict, episodes: list, max_steps: int) -> None:
    """Median latency of one ``OnlineFilter.update`` (engine only) over the steps of a few recordings."""
    import numpy as np

    from inference import OnlineFilter

    for name, method in methods.items():
        lat = []
        for ep in episodes:
            live = OnlineFilter(method)
            for rc in ep.without_ground_truth().observations:
                t0 = time.perf_counter()
                live.update(tuple(rc))
                lat.append(time.perf_counter() - t0)
            if len(lat) >= max_steps:
                break
        table.add("online", f"{name} update, median of {len(lat)}", float(np.median(lat)) * 1e3, "ms",
                  TARGETS["update_ms"], f"p95 {np.percentile(lat, 95) * 1e3:.2f} ms")


def bench_rerun(table: Table, method, episodes: list, repeats: int) -> None:
    """Recordings/s logged to an .rrd file by ``analysis.timeline.log_traces`` (exact's traces)."""
    from analysis.timeline import close_stream, log_traces, open_stream
    from inference import run_batch

    traces = run_batch(method, episodes)
    with tempfile.TemporaryDirectory() as tmp:
        runs = iter(range(1000))

        def log() -> None:
            rrd = Path(tmp) / f"{next(runs)}.rrd"
            rec = open_stream("percept_bench", rrd)
            log_traces(rec, traces)
            close_stream(rec, rrd)

        dt = _median(log, repeats)
    table.add("rerun", f"log_traces to an .rrd ({len(traces)} recordings)", len(traces) / dt, "recordings/s",
              TARGETS["rerun_rate"], "trail, belief image, bar chart, series as columns")


def _idle_and_busy(fn, repeats: int, n_busy: int) -> tuple[float, float]:
    """Median wall times of ``fn()`` alone and beside ``n_busy`` CPU-bound processes, the two
    interleaved repeat by repeat so that other work on the machine drifts into both alike."""
    from benchmarks._harness import competitors, median_time

    idle, busy = [], []
    for _ in range(max(1, repeats)):
        idle.append(median_time(fn, 1))
        with competitors(n_busy):
            busy.append(median_time(fn, 1))
    return statistics.median(idle), statistics.median(busy)


def bench_busy(table: Table, methods: dict, episodes: list, best: dict, repeats: int, n_busy: int) -> None:
    """The best batch of each method alone and beside ``n_busy`` CPU-bound processes; fraction of idle.
    First the same for a plain CPU loop: what the scheduler leaves a one-thread process."""
    from benchmarks._harness import cpu_loop
    from inference import run_batch

    idle, busy = _idle_and_busy(cpu_loop, max(3, repeats), n_busy)
    table.add("busy", f"one-thread CPU loop: busy / idle, {n_busy} competing processes", idle / busy, "fraction",
              note="what the scheduler leaves one thread: the bound for one-thread rows below")
    for name, method in methods.items():
        b, _ = best[name]
        eps = episodes[: max(b, min(len(episodes), 256))]
        steps = sum(e.n_steps + 1 for e in eps)
        idle, busy = _idle_and_busy(lambda: run_batch(method, eps, block_size=b), repeats, n_busy)
        table.add("busy", f"{name} batch {b}, {n_busy} competing processes", steps / busy, "rec-steps/s",
                  note=f"alone {steps / idle:,.0f}")
        table.add("busy", f"{name}: busy / idle", idle / busy, "fraction", TARGETS["busy_fraction"])


def bench_train_busy(table: Table, scenario, repeats: int, n_busy: int) -> None:
    """A short training run (every phase, a few steps each) alone and beside ``n_busy`` CPU-bound
    processes: training keeps its speed only with the thread count percept picks."""
    from inference.training import preset, train

    config = preset("quick", drqn={"iterations": 12, "pretrain_steps": 10},
                    predictor={"episodes": 16, "steps": 10}, blind={"episodes": 16, "steps": 10},
                    schedule={"eval_episodes": 4})
    with tempfile.TemporaryDirectory() as tmp:
        runs = iter(range(1000))
        run = lambda: train(scenario, Path(tmp) / str(next(runs)), config, progress=False)  # noqa: E731
        idle, busy = _idle_and_busy(run, repeats, n_busy)
    table.add("busy", "train, 12 DRQN iterations + short fits, idle", idle, "s")
    table.add("busy", f"train, {n_busy} competing processes", busy, "s")
    table.add("busy", "train: busy / idle speed", idle / busy, "fraction", TARGETS["busy_fraction"])


def main() -> None:
    args = _args()
    n_threads = _threads.configure(args.threads)  # before torch loads
    _heap.keep_freed_memory()
    import os

    from benchmarks._harness import machine, matmul_ceiling_gflops
    from inference.methods import make_method
    from recorder import load_scenario, read

    repeats = args.repeats or (1 if args.quick else 3)
    batches = [int(b) for b in (args.batches or ("1,32,128" if args.quick else "1,32,256,1024")).split(",")]
    n_rec = max(max(batches), args.recordings or (128 if args.quick else 1024))
    n_io = min(n_rec, 64 if args.quick else 256)  # recordings written and read by the record and read figures
    scenario = load_scenario(args.scenario)
    info = machine(n_threads)
    print(f"machine: {info['cpu']}, {info['cpus_affinity']} CPUs in affinity, cgroup quota "
          f"{info['cgroup_quota_cpus'] or 'none'}, {n_threads} thread(s); load average {info['load_average_1min_start']:.2f} "
          f"at start (other work on the machine slows every figure; ratios are within this run)")
    table = Table()
    t_start = time.perf_counter()
    ceiling = matmul_ceiling_gflops(max(3, repeats))
    table.add("machine", f"1024² fp32 matmul, {n_threads} thread(s)", ceiling, "GFLOP/s")
    bench_record(table, scenario, n_io, repeats)
    with tempfile.TemporaryDirectory() as tmp:
        paths = _recordings(scenario, n_rec, args.seed, Path(tmp))
        episodes = [read(p) for p in paths]
        bench_read(table, paths[:n_io], repeats)
    methods = {"exact": make_method("exact", scenario), "learned": make_method("learned", scenario)}
    best = bench_replay(table, methods, episodes, batches, repeats, ceiling, 2 if args.quick else 6)
    bench_online(table, methods, episodes, 200 if args.quick else 1000)
    bench_rerun(table, methods["exact"], episodes[: 32 if args.quick else 128], repeats)
    if args.busy:
        bench_busy(table, methods, episodes, best, repeats, info["cpus_available"])
        bench_train_busy(table, scenario, repeats, info["cpus_available"])
    info["load_average_1min_end"] = os.getloadavg()[0]
    info["wall_s"] = time.perf_counter() - t_start
    print(f"load average {info['load_average_1min_end']:.2f} at the end; {info['wall_s']:.0f} s")
    if args.out is not None:
        args.out.write_text(json.dumps({"machine": info, "quick": args.quick, "repeats": repeats, "rows": table.rows},
                                       indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
