"""Log recordings to rerun without inference: the maze, the observed and (where recorded) true
positions, the actions and the rewards, each recording in its own tab on one ``step`` timeline.
Without ``--rrd`` or ``--connect`` it spawns a viewer."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

HELP = "show recordings (maze, positions, actions, rewards) in rerun"


@dataclass(frozen=True)
class Config:
    recordings: list[str] = field(default_factory=list, metadata={"positional": True})
    """recording files and folders (searched for *.mcap): paths or fsspec URLs"""
    rrd: Path | None = None
    """save to this .rrd file instead of opening a viewer"""
    connect: str | None = None
    """send to a running viewer instead, e.g. rerun+http://127.0.0.1:9876/proxy"""

    strict: bool = False
    """stop at the first unreadable recording (default: report it by name and go on)"""

    def __post_init__(self):
        if not self.recordings:
            raise ValueError("give at least one recording file or folder")


def run(config: Config) -> int:
    import sys

    from tqdm import tqdm

    from analysis.timeline import log_recording, blueprint, close_stream, describe_sources, open_stream
    from recorder import find_recordings

    from .._io import check_output_file
    from ..cli import CommandError
    from inference.replay import read_all

    paths = find_recordings(config.recordings)
    if not paths:
        raise CommandError(f"no .mcap recordings in {', '.join(map(str, config.recordings))}")
    if config.rrd is not None:
        check_output_file(config.rrd, "--rrd", paths)
    skipped: list[str] = []

    def on_skip(path, message):
        skipped.append(message.removeprefix("skipped "))
        print(f"percept view: warning: {message}", file=sys.stderr)

    episodes = read_all(paths, config.strict, quiet=len(paths) < 10, on_skip=on_skip)
    if not episodes:
        raise CommandError(f"none of the {len(paths)} recordings could be read; {skipped[0]}")
    names = _unique_names([ep.path for ep in episodes])
    spawn = config.rrd is None and config.connect is None
    scenarios = ", ".join(dict.fromkeys(e.scenario.name for e in episodes))
    replayed = describe_sources(config.recordings, len(episodes))
    rec = open_stream("percept_view", config.rrd, spawn, config.connect,
                      default_blueprint=blueprint(names, with_posterior=False),
                      name=f"view · {scenarios} · {replayed}", properties={"scenario": scenarios, "replayed": replayed},
                      atomic=True)
    for name, episode in zip(names, tqdm(episodes, desc="rerun", unit="recording", disable=len(paths) < 10)):
        log_recording(rec, name, episode)
    if config.rrd is not None:
        close_stream(rec, config.rrd)
    else:
        rec.flush()
    where = f"to {config.rrd} (open with: rerun {config.rrd})" if config.rrd else "to the viewer"
    print(f"logged {len(episodes)} recording(s) {where}")
    return 0


def _unique_names(paths: list[Path]) -> list[str]:
    """File stems, with the parent folder prefixed where two stems collide."""
    paths = [Path(p) for p in paths]  # a URL too: its last components
    stems = [p.stem for p in paths]
    return [f"{p.parent.name}/{p.stem}" if stems.count(p.stem) > 1 else p.stem for p in paths]
