"""Recordings to other tools' formats: a Minari dataset (``percept export minari``).

Each recording becomes one Minari episode in the terms of the gymnasium environment
``percept/Rescue-v0`` (:mod:`recorder.gym_env`): observations z_0..z_T as [row, col], actions
a_0..a_T-1, the rewards of the transitions, ``terminations`` / ``truncations`` (an interrupted or
cut-off recording counts as truncated). The episode's seed and ``options={"theta", "episode"}`` are
what ``env.reset`` needs to replay it; the dataset's env spec carries the scenario, so
``recover_environment()`` builds the same maze.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import topics
from .recording import Episode, RecordingError, find_recordings, read


def _require_minari():
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(
            f"the Minari export needs minari and gymnasium ({e}); install them with: pip install 'percept-lab[gym]'"
        ) from e
    return minari, EpisodeBuffer


# Minari's ``(namespace/)name-vN`` (minari.dataset.minari_dataset.DATASET_ID_RE), in ASCII, without empty, '.'
# or '..' segments: an id is a path under the datasets folder, and minari makes its folders before it checks it
_ID_SEGMENT = r"[A-Za-z0-9_-]+"
DATASET_ID = re.compile(rf"(?:(?P<namespace>{_ID_SEGMENT}(?:/{_ID_SEGMENT})*)/)?{_ID_SEGMENT}-v\d+")


def check_dataset_id(dataset_id: str) -> str:
    """``dataset_id`` if it is a Minari id that stays inside the datasets folder, else a ValueError naming it."""
    match = DATASET_ID.fullmatch(dataset_id)
    if match is None or (match["namespace"] is not None and len(match["namespace"]) < 2):
        raise ValueError(f"--dataset-id {dataset_id!r}: not a Minari dataset id: (namespace/)name-vN, with letters, "
                         f"digits, '_' and '-' in each part, a namespace of two or more characters, e.g. "
                         f"percept/rescue/planner-v0")
    return dataset_id


def default_dataset_id(episodes: Sequence[Episode]) -> str:
    """``percept/<scenario>/<agents>-v0``, e.g. ``percept/rescue/planner-v0`` (a '.' of a scenario's name as
    '_', which a Minari id cannot hold)."""
    agents = "-".join(sorted({e.agent for e in episodes}))
    return f"percept/{episodes[0].scenario.name.replace('.', '_')}/{agents}-v0"


def export_minari(sources: Sequence[str | Path], dataset_id: str | None = None, author: str | None = None,
                  description: str | None = None):
    """Write the recordings in ``sources`` (files and folders) as the Minari dataset ``dataset_id``
    (default :func:`default_dataset_id`) under Minari's datasets folder (``MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``). Every recording must be of one scenario and carry its ground-truth
    rewards; recordings without an action are left out. Returns the :class:`minari.MinariDataset`."""
    if dataset_id is not None:
        check_dataset_id(dataset_id)
    minari, EpisodeBuffer = _require_minari()
    import gymnasium as gym

    from .gym_env import ENV_ID
    from .scenario import load_scenario, shipped_scenarios

    paths = find_recordings(list(sources))
    episodes = [e for e in (read(p) for p in paths) if e.n_steps > 0 and e.actions is not None]
    if not episodes:
        raise RecordingError(f"no recordings with at least one action in {', '.join(map(str, sources))}")
    scenario = episodes[0].scenario
    others = sorted({e.scenario.name for e in episodes if e.scenario.sha256 != scenario.sha256})
    if others:
        raise RecordingError(f"recordings of several scenarios ({scenario.name}, {', '.join(others)}): a Minari "
                             f"dataset has one environment; export each scenario on its own")
    for e in episodes:
        if e.ground_truth is None or e.ground_truth.rewards is None:
            raise RecordingError(f"{e.path}: no {topics.GT_STATE} rewards: a Minari episode needs them")
    shipped = scenario.name in shipped_scenarios() and load_scenario(scenario.name).sha256 == scenario.sha256
    env = gym.make(ENV_ID, scenario=scenario.name if shipped else scenario.source)

    buffers = []
    for i, e in enumerate(episodes):
        t = e.n_steps
        ended = np.zeros(t, dtype=bool)
        ended[-1] = True
        terminated = e.end_reason == topics.TERMINATED
        seed = int(e.metadata["seed"]) if e.metadata.get("seed", "").lstrip("-").isdigit() else None
        episode_index = int(e.metadata.get("episode", 0))
        buffers.append(EpisodeBuffer(
            id=i, seed=seed, options={"theta": e.ground_truth.theta, "episode": episode_index},
            observations=e.observations.astype(np.int64),  # [T+1, 2]
            actions=e.actions.astype(np.int64),  # [T]
            rewards=e.ground_truth.rewards[1:].astype(np.float64).tolist(),  # [T], into steps 1..T
            terminations=(ended & terminated).tolist(), truncations=(ended & ~terminated).tolist(),
        ))
    dataset_id = dataset_id or check_dataset_id(default_dataset_id(episodes))
    with warnings.catch_warnings():
        # author, email and code link are the user's to add; their absence is no error
        warnings.filterwarnings("ignore", message=r".*`(author|author_email|code_permalink)` is set to None.*")
        dataset = minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, eval_env=env, algorithm_name=", ".join(sorted({e.agent for e in episodes})),
            author=author, description=description or f"percept recordings of scenario {scenario.name!r}",
            requirements=["percept-lab[gym]"], data_format="arrow",
        )
    thetas = sorted({e.ground_truth.theta for e in episodes})
    dataset.storage.update_metadata({
        "percept_scenario": scenario.name, "percept_scenario_sha256": scenario.sha256,
        "percept_scenario_toml": scenario.source, "percept_thetas": thetas,
        "percept_theta_cells": {str(t): scenario.theta_cells(t) for t in thetas},
    })
    dataset.storage.update_episode_metadata(
        [{"recording": str(e.path), "theta": e.ground_truth.theta, "agent": e.agent, "end_reason": e.end_reason,
          "eta": e.metadata.get("eta"), "scenario_sha256": scenario.sha256} for e in episodes],
        list(range(len(episodes))))
    return dataset
