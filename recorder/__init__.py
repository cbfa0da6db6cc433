"""Sessions in, MCAP out: scenarios, the simulator, simulated humans and the recording format."""

from ._version import __version__
from .agents import Agent, agent_names, make_agent, register_agent
from .recording import Episode, GroundTruth, ImpossibleRecording, RecordingError, RecordingWriter, find_recordings, read
from .scenario import (ACTION_NAMES, Scenario, ScenarioError, ScenarioWarning, World, load_scenario, parse_scenario,
                       shipped_scenarios)
from .rollout import Rollouts, rollout, simulate
from .sessions import record

__all__ = [
    "ACTION_NAMES", "Agent", "Episode", "GroundTruth", "ImpossibleRecording", "RecordingError", "RecordingWriter", "Rollouts",
    "Scenario", "ScenarioError", "ScenarioWarning", "World", "__version__", "agent_names", "find_recordings", "load_scenario",
    "make_agent", "parse_scenario", "read", "record", "register_agent", "rollout", "shipped_scenarios", "simulate",
]
