"""Random numbers of training, per member θ: every draw that member θ's training uses is a function of
(seed, the draw's key, θ, a counter) alone, never of which other members train beside it. So a bank
trained as groups of θ on separate workers (:func:`cluster.jobs.train_sharded`) has the very members
of one trained in one process, and any θ can be retrained alone.

A counter-based generator (SplitMix64's finaliser over a per-(key, θ) stream) gives that without a
Python loop over θ: one draw of [Θ, n] numbers is a few vectorised integer operations.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser, elementwise on uint64 (wrapping arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


class MemberDraws:
    """The draws of one training step (key: seed and the step's own numbers) for members ``members``
    (global θ indices). Each call takes a fresh block of the members' streams, so the n-th call of a
    step returns the same numbers for θ in any group."""

    def __init__(self, seed: int, key: tuple[int, ...], members: np.ndarray):
        base = np.random.SeedSequence([int(seed), *(int(k) for k in key)]).generate_state(1, np.uint64)
        self.streams = _mix(base ^ _mix(np.asarray(members, dtype=np.uint64) * _GOLDEN + np.uint64(1)))  # [Θ]
        self.calls = 0

    def bits(self, n: int) -> np.ndarray:
        """[Θ, n] uniform uint64."""
        counter = (np.uint64(self.calls) << np.uint64(40)) + np.arange(n, dtype=np.uint64) + np.uint64(1)
        self.calls += 1
        with np.errstate(over="ignore"):
            return _mix(self.streams[:, None] + counter[None, :] * _GOLDEN)

    def random(self, n: int) -> np.ndarray:
        """[Θ, n] uniform floats in [0, 1) (53 bits)."""
        return (self.bits(n) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))

    def integers(self, high: int | np.ndarray, n: int) -> np.ndarray:
        """[Θ, n] uniform integers in [0, ``high``) (``high``: one bound, or one per member [Θ])."""
        high = np.asarray(high, dtype=np.uint64)
        return (self.bits(n) % (high[:, None] if high.ndim else high)).astype(np.int64)
