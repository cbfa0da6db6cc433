"""Training of a model bank for a scenario: :func:`train` with a :class:`TrainConfig` (presets
``quick`` and ``full``).

- :mod:`.config`: the config, grouped by concern, and the presets.
- :mod:`.episodes`: episodes of every θ from the one simulator, and the ring buffer that stores them.
- :mod:`.rl`: the DRQN's TD loss (Peng's Q(λ), Double DQN) and optimiser step.
- :mod:`.explore`: exploration from reward alone (count bonus, restarts from an archive of states).
- :mod:`.prediction`: the predictors' losses and fit.
- :mod:`.pipeline`: the phases in order, checkpoints, curves, the final evaluation, the bank.
- :mod:`.draws`: the random numbers of every step, per member θ.
- :mod:`.groups`: θ trained in groups apart (on Ray workers) and merged into one bank.
"""

from .config import (PRESETS, BlindConfig, DRQNConfig, PredictorConfig, Schedule, TrainConfig, demonstrations, networks,
                     preset)
from .pipeline import CHECKPOINT_FILE, CURVES_FILE, evaluate, train

__all__ = ["PRESETS", "BlindConfig", "DRQNConfig", "PredictorConfig", "Schedule", "TrainConfig", "demonstrations",
           "networks", "preset",
           "CHECKPOINT_FILE", "CURVES_FILE", "evaluate", "train"]
