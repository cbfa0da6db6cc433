"""`percept export minari`: recordings to a Minari dataset that minari loads back, with an environment
that replays its episodes."""

import numpy as np
import pytest

pytest.importorskip("minari", reason="install the gym extra: pip install -e '.[gym]'")

import minari  # noqa: E402

from percept.cli import main  # noqa: E402
from recorder import make_agent, read, record  # noqa: E402


def test_export_minari_loads_back_and_recovers_the_environment(tmp_path, monkeypatch, tiny, capsys):
    """Every recording is an episode with its observations (T+1), actions, rewards, terminations and
    truncations; the scenario and θ are in the metadata; recover_environment() replays an episode."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    paths = record(tiny, make_agent("planner", tiny), list(range(tiny.n_theta)), 2, 5, tmp_path / "rec", {})
    assert main(["export", "minari", str(tmp_path / "rec"), "--dataset-id", "percept/tiny/planner-v0"]) == 0
    assert "12 episodes" in capsys.readouterr().out

    dataset = minari.load_dataset("percept/tiny/planner-v0")
    assert dataset.total_episodes == len(paths)
    meta = dataset.storage.metadata
    assert meta["percept_scenario"] == "tiny" and meta["percept_scenario_sha256"] == tiny.sha256
    assert meta["percept_thetas"] == list(range(tiny.n_theta))
    episode_meta = list(dataset.storage.get_episode_metadata(range(len(paths))))
    env = dataset.recover_environment()
    assert env.unwrapped.scenario.sha256 == tiny.sha256
    for episode, em in zip(dataset.iterate_episodes(), episode_meta):
        ep = read(em["recording"])
        assert em["theta"] == ep.ground_truth.theta
        np.testing.assert_array_equal(episode.observations, ep.observations)
        np.testing.assert_array_equal(episode.actions, ep.actions)
        np.testing.assert_allclose(episode.rewards, ep.ground_truth.rewards[1:])
        assert episode.terminations[-1] == (ep.end_reason == "terminated") and not episode.terminations[:-1].any()
        assert episode.truncations[-1] == (ep.end_reason == "truncated")
        obs, _ = env.reset(seed=em["seed"], options=em["options"])
        replayed = [obs] + [env.step(int(a))[0] for a in episode.actions]
        np.testing.assert_array_equal(np.array(replayed), episode.observations)


def test_export_refuses_an_existing_dataset(tmp_path, monkeypatch, rescue_recordings, capsys):
    """Exporting twice to the same id is a one-line error, not an overwrite."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    files = list(map(str, rescue_recordings[:2]))
    assert main(["export", "minari", *files]) == 0
    assert minari.load_dataset("percept/rescue/planner-v0").total_episodes == 2
    assert main(["export", "minari", *files]) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("dataset_id", ["../../escape-v0", "/abs/x-v0", "sp ace/x-v0", "a//b-v0", "noversion",
                                        "x-v-1", "t/x-v0", ""])
def test_export_refuses_a_bad_dataset_id_before_touching_disk(tmp_path, monkeypatch, rescue_recordings, capsys,
                                                                dataset_id):
    """A dataset id that is not Minari's (namespace/)name-vN, or would leave the datasets folder, is refused
    naming the flag before any folder is made (minari made ID/data first, even outside the datasets folder)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    monkeypatch.chdir(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(["export", "minari", str(rescue_recordings[0]), "--dataset-id", dataset_id]) == 2
    assert "--dataset-id" in capsys.readouterr().err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
