"""The gymnasium environment `percept/Rescue-v0`: gymnasium's own checker, and the same episodes as
`percept record` for the same seed and actions."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="install the gym extra: pip install -e '.[gym]'")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from conftest import TINY  # noqa: E402
from recorder import make_agent, read, record, topics  # noqa: E402
from recorder.gym_env import ENV_ID, RescueEnv  # noqa: E402


def test_check_env_passes_for_the_shipped_and_a_custom_scenario(tiny):
    """gymnasium's env_checker finds nothing wrong, on `rescue` via gymnasium.make and on a scenario
    given as TOML text."""
    env = gym.make(ENV_ID)
    assert env.unwrapped.scenario.name == "rescue"
    check_env(env.unwrapped)
    custom = gym.make(ENV_ID, scenario=TINY, render_mode="ansi")
    check_env(custom.unwrapped)
    assert custom.unwrapped.scenario.sha256 == tiny.sha256


@pytest.mark.parametrize("scenario_name", ["rescue", "tiny"])
def test_rollout_equals_the_recorded_episode(scenario_name, rescue, tiny, tmp_path):
    """Replaying a recording's actions in the env, reset with its seed, θ and episode index, gives its
    observations, rewards, true positions and end reason, step for step."""
    scenario = {"rescue": rescue, "tiny": tiny}[scenario_name]
    thetas = [0, scenario.n_theta - 1]
    paths = record(scenario, make_agent("planner", scenario), thetas, 2, 11, tmp_path, {})
    env = RescueEnv(scenario)
    for path in paths:
        ep = read(path)
        obs, info = env.reset(seed=11, options={"theta": ep.ground_truth.theta, "episode": int(ep.metadata["episode"])})
        observations, rewards, positions = [obs], [0.0], [info["position"]]
        for a in ep.actions:
            obs, reward, terminated, truncated, info = env.step(int(a))
            observations.append(obs)
            rewards.append(reward)
            positions.append(info["position"])
        np.testing.assert_array_equal(np.array(observations), ep.observations)
        np.testing.assert_allclose(rewards, ep.ground_truth.rewards)
        np.testing.assert_array_equal(np.array(positions), ep.ground_truth.positions)
        assert (topics.TERMINATED if terminated else topics.TRUNCATED) == ep.end_reason
        assert terminated or truncated


def test_reset_without_seed_continues_with_the_next_episode(rescue):
    """reset(seed=s) is episode 0 of seed s; the next reset() is episode 1, reproducibly."""
    env = RescueEnv(rescue)
    first = [env.reset(seed=5, options={"theta": 3})[1]["episode"], env.reset(options={"theta": 3})[1]["episode"]]
    assert first == [0, 1]
    a = [env.reset(seed=5)[0], *(env.step(1)[0] for _ in range(5)), env.reset()[1]["theta"]]
    b = [env.reset(seed=5)[0], *(env.step(1)[0] for _ in range(5)), env.reset()[1]["theta"]]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="configurations 0..31"):
        env.reset(options={"theta": 32})


def test_stepping_past_the_end_asks_for_reset():
    """After the horizon (or termination) step() is a clear error, not an index error."""
    env = RescueEnv("rescue")
    env.reset(seed=0, options={"theta": 3})
    ended = False
    for _ in range(env.scenario.horizon):
        *_, terminated, truncated, _ = env.step(0)
        if terminated or truncated:
            ended = True
            break
    assert ended
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(0)
