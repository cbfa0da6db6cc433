"""Export recordings to another tool's format: ``percept export minari RECORDINGS`` writes a Minari
dataset (episodes in the terms of the gymnasium environment percept/Rescue-v0) under Minari's datasets
folder (MINARI_DATASETS_PATH, else ~/.minari/datasets); load it with minari.load_dataset(ID)."""

from __future__ import annotations

from dataclasses import dataclass, field

HELP = "export recordings (to a Minari dataset)"
FORMATS = ("minari",)


@dataclass(frozen=True)
class Config:
    format: str | None = field(default=None, metadata={"positional": True, "choices": FORMATS})
    """what to export to: minari"""
    recordings: list[str] = field(default_factory=list, metadata={"positional": True})
    """recording files and folders (searched for *.mcap)"""
    dataset_id: str | None = None
    """Minari dataset id (default: percept/<scenario>/<agents>-v0)"""
    author: str | None = None
    """author written into the dataset's metadata"""

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ValueError(f"format {self.format!r}: choose one of {', '.join(FORMATS)}")
        if not self.recordings:
            raise ValueError("give at least one recording file or folder")


def run(config: Config) -> int:
    from recorder.export import export_minari

    from ..cli import CommandError

    try:
        dataset = export_minari(config.recordings, config.dataset_id, author=config.author)
    except ModuleNotFoundError as e:
        raise CommandError(str(e)) from None
    except ValueError as e:  # minari refuses an existing or malformed dataset id
        raise CommandError(str(e)) from None
    print(f"wrote Minari dataset {dataset.id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps, "
          f"in {dataset.storage.data_path.parent} (load with minari.load_dataset({dataset.id!r}))")
    return 0
