"""Simulated clocks: a realistic epoch and the stamps and delays of each stream.

Only simulated time is used (never the wall clock), so a seed fixes every byte of a recording.
A message's header stamp is the true sample time plus sensor jitter; its log (receive) time is the
stamp plus a transport delay, never earlier than the stream's previous log time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

BASE_EPOCH_NS: Final = 1_750_000_000 * 1_000_000_000
"""2025-06-15 15:06:40 UTC: sessions start within 180 days after it."""
EPOCH_SPREAD_S: Final = 180 * 24 * 3600


def session_epoch_ns(rng: np.random.Generator) -> int:
    """The session's start time (ns since the Unix epoch), drawn from the seed's generator."""
    return BASE_EPOCH_NS + int(rng.integers(0, EPOCH_SPREAD_S)) * 1_000_000_000 + int(rng.integers(0, 10**9))


@dataclass(frozen=True)
class StreamTiming:
    """Jitter (std, ns) of the header stamp and range (ns) of the uniform transport delay."""

    stamp_jitter_sd_ns: float
    delay_ns: tuple[int, int]


JOINT_STATE_TIMING: Final = StreamTiming(stamp_jitter_sd_ns=150_000.0, delay_ns=(300_000, 1_500_000))
ACTION_TIMING: Final = StreamTiming(stamp_jitter_sd_ns=0.0, delay_ns=(50_000, 300_000))
CAMERA_TIMING: Final = StreamTiming(stamp_jitter_sd_ns=300_000.0, delay_ns=(6_000_000, 14_000_000))


class StreamClock:
    """Stamps and log times for one stream; log times never decrease."""

    def __init__(self, timing: StreamTiming, rng: np.random.Generator) -> None:
        self.timing = timing
        self.rng = rng
        self._last_log_ns = 0

    def times(self, t_true_ns: int) -> tuple[int, int]:
        """(stamp_ns, log_ns) of a sample taken at true time ``t_true_ns``."""
        jitter = self.timing.stamp_jitter_sd_ns
        stamp = t_true_ns + (round(self.rng.normal(0.0, jitter)) if jitter > 0 else 0)
        lo, hi = self.timing.delay_ns
        log = max(stamp + int(self.rng.integers(lo, hi + 1)), self._last_log_ns)
        self._last_log_ns = log
        return stamp, log
