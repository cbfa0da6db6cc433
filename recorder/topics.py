"""The recording contract: topic names, JSON Schemas, metadata and attachment names, end reasons.

Every other module refers to these names; none spells a topic literally.
"""

OBSERVATION = "/observation"
ACTION = "/action"
EPISODE_END = "/episode_end"
GT_PREFIX = "/ground_truth/"
GT_STATE = "/ground_truth/state"
GT_THETA = "/ground_truth/theta"

# Foxglove well-known-schema channels (foxglove.SceneUpdate, protobuf) beside the percept.* ones, for
# Foxglove's 3D panel; written by recorder.foxglove_scene, never read back
FOXGLOVE_MAZE = "/foxglove/maze"
FOXGLOVE_OBSERVATION = "/foxglove/observation"
GT_FOXGLOVE_SCENE = "/ground_truth/foxglove/scene"
FOXGLOVE_TOPICS = (FOXGLOVE_MAZE, FOXGLOVE_OBSERVATION, GT_FOXGLOVE_SCENE)

SESSION_METADATA = "percept.session"
SCENARIO_ATTACHMENT = "scenario.toml"
PROFILE = "percept"

TERMINATED, TRUNCATED, INTERRUPTED = "terminated", "truncated", "interrupted"
END_REASONS = (TERMINATED, TRUNCATED, INTERRUPTED)

_INT = {"type": "integer"}


def _schema(title: str, properties: dict, required: list[str] | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": required or list(properties),
    }


SCHEMAS = {
    OBSERVATION: _schema("percept.Observation", {"step": _INT, "row": _INT, "col": _INT}),
    ACTION: _schema(
        "percept.Action",
        {"step": _INT, "action": {"type": "integer", "minimum": 0, "maximum": 3},
         "name": {"type": "string", "enum": ["up", "down", "left", "right"]}},
    ),
    GT_STATE: _schema(
        "percept.GroundTruthState",
        {"step": _INT, "row": _INT, "col": _INT,
         "rescued": {"type": "array", "items": {"type": "array", "items": _INT, "minItems": 2, "maxItems": 2},
                     "description": "(row, col) of every injury rescued so far"},
         "reward": {"type": "number", "description": "reward of the transition into this state (0 at step 0)"}},
    ),
    EPISODE_END: _schema("percept.EpisodeEnd", {"step": _INT, "reason": {"type": "string", "enum": list(END_REASONS)}}),
    GT_THETA: _schema(
        "percept.GroundTruthTheta",
        {"theta": _INT, "cells": {"type": "object", "additionalProperties": {"type": "string"}}},
    ),
}

# CRC-32 (8 lowercase hex digits) of the other percept.session entries as sorted-key JSON: MCAP gives
# metadata records no CRC of their own; readers check it where present
SESSION_CRC = "session_crc32"

# metadata keys every recording carries in its percept.session record
REQUIRED_METADATA = ("scenario", "scenario_sha256", "agent", "eta", "seed", "horizon", "created_at", "percept_version")
