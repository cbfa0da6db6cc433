"""Print what a recording holds: scenario, agent, η, seed, steps, channels, and the true θ if known."""

from __future__ import annotations

from dataclasses import dataclass, field

HELP = "summarise a recording"


@dataclass(frozen=True)
class Config:
    file: list[str] = field(default_factory=list, metadata={"positional": True})
    """recording(s) to describe: files or folders (searched for *.mcap), paths or fsspec URLs"""

    def __post_init__(self):
        if not self.file:
            raise ValueError("give at least one recording file")


def describe(episode) -> str:
    """A human-readable summary of an :class:`~recorder.Episode`."""
    from recorder import topics

    m = episode.metadata
    s = episode.scenario
    end = episode.end_reason or "none (file cut off: recovered up to its last complete chunk)"
    if episode.damage is not None:
        end = f"none (file damaged: {episode.damage}; read up to step {episode.n_steps})"
    lines = [
        f"{episode.path}",
        f"  scenario     {s.name}  sha256 {s.sha256[:16]}…  {s.shape[0]}x{s.shape[1]} grid, "
        f"{len(s.cells)} uncertain cell{'' if len(s.cells) == 1 else 's'}, {s.n_theta} configuration"
        f"{'' if s.n_theta == 1 else 's'}",
        f"  agent        {episode.agent}  η {m.get('eta', '?')}  seed {m.get('seed', '?')}"
        + (f"  episode {m['episode']}" if "episode" in m else "")
        + (f"  participant {m['participant']}" if "participant" in m else ""),
        f"  steps        {episode.n_steps} actions, {len(episode.observations)} observations (horizon {m.get('horizon', '?')})",
        f"  ended        {end}",
        f"  created      {m.get('created_at', '?')} by percept {m.get('percept_version', '?')}",
        "  channels",
    ]
    for topic in sorted(episode.channel_counts):
        lines.append(f"    {topic:<24} {episode.channel_counts[topic]:>6} messages")
    if episode.ground_truth is not None:
        gt = episode.ground_truth
        cells = ", ".join(f"{k}={v}" for k, v in sorted(gt.cells.items())) or "no uncertain cell"
        total = f"  return {gt.rewards.sum():.2f}" if gt.rewards is not None else ""
        lines.append(f"  true θ       {gt.theta}  ({cells}){total}")
    else:
        lines.append(f"  true θ       unknown (no {topics.GT_THETA})")
    return "\n".join(lines)


def run(config: Config) -> int:
    """Describe each file; an unreadable file, or observations that ``infer`` would refuse (off the
    grid, inside a wall, a jump no move explains), are an error naming the file and the step (as ``infer`` reports them)."""
    from inference.engine import check_observations
    from recorder import find_recordings, read

    from ..cli import CommandError

    paths = find_recordings(config.file)
    if not paths:
        raise CommandError(f"no .mcap recordings in {', '.join(map(str, config.file))}")
    for path in paths:
        episode = read(path)
        check_observations(episode)
        print(describe(episode))
    return 0
