"""Recordings in, posteriors out: the engine, and the methods that plug into it."""

from .engine import Cells, Method, OnlineFilter, StepPosterior, Trace, observation_indices, run_batch
from .exact import ExactMethod

__all__ = ["Cells", "ExactMethod", "Method", "OnlineFilter", "StepPosterior", "Trace", "observation_indices", "run_batch"]
