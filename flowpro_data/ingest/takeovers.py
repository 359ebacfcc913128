"""Takeover interventions in a LeRobot recording, and how contract 2 labels and splits them.

lerobot 0.6's DAgger rollout (column ``intervention``) and HIL-SERL (``complementary_info.is_intervention``)
mark every frame the operator drove. There is no rollback in these recordings: the operator takes over
at the state where the policy went wrong. For each maximal run of marked frames a..b of a source episode:

- the correction tau_w (phase 2) is frames a..b;
- the negative segment tau_l (phase 1) is the policy's last ``negative_frames`` frames before a, cut
  short where the episode starts or the previous correction ends (tau_l holds policy frames only);
- a new LeRobot episode starts at frame 0 and at every a, so each episode is one contiguous control
  segment: [... up to the end of tau_l], then [tau_w and the autonomous frames after it].

Both segments start near the takeover state (tau_l ends there, tau_w begins there), not at a common
rollback state as in flowpro-log/1 recordings. Everything here is pure numpy on one episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowpro_data.keys import PHASE_AUTONOMOUS, PHASE_CORRECTION, PHASE_ROLLED_BACK


@dataclass(frozen=True)
class Takeover:
    """One takeover, as frame indices of its source episode (all inclusive)."""

    negative_first: int
    """First frame of tau_l."""
    start: int
    """First operator frame (a): tau_w starts here, tau_l ends at a - 1."""
    last: int
    """Last operator frame (b)."""


@dataclass(frozen=True)
class EpisodeSplit:
    """A source episode's takeovers, its new episodes and its per-frame labels."""

    takeovers: tuple[Takeover, ...]
    segment_starts: np.ndarray
    """(E,) int64: the source frame where each new episode begins; the first is 0."""
    phase: np.ndarray
    """(n,) int64: 0 autonomous, 1 tau_l, 2 tau_w."""
    takeover_of_frame: np.ndarray
    """(n,) int64: the takeover's position in ``takeovers`` for phase 1 and 2 frames, else -1."""

    def segment_of(self, frame: int) -> int:
        """The new episode (0-based within this source episode) that holds source frame ``frame``."""
        return int(np.searchsorted(self.segment_starts, frame, side="right") - 1)


def operator_runs(operator_mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in a (n,) bool mask as inclusive (first, last) frame pairs, in order."""
    mask = np.asarray(operator_mask, dtype=bool)
    edges = np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1) - 1
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def split_episode(operator_mask: np.ndarray, negative_frames: int) -> EpisodeSplit:
    """Label one source episode (see the module docstring).

    A run that starts at frame 0 has no policy frames before it and cannot be a takeover; the caller
    must refuse such an episode first (``operator_runs(mask)[0][0] == 0``).
    """
    if negative_frames < 1:
        raise ValueError(f"negative_frames must be >= 1, got {negative_frames}")
    n = len(operator_mask)
    runs = operator_runs(operator_mask)
    if runs and runs[0][0] == 0:
        raise ValueError("the operator drives from frame 0: there is no policy segment before the takeover")
    phase = np.full(n, PHASE_AUTONOMOUS, dtype=np.int64)
    which = np.full(n, -1, dtype=np.int64)
    takeovers = []
    previous_last = -1
    for k, (a, b) in enumerate(runs):
        first = max(previous_last + 1, a - negative_frames)
        takeovers.append(Takeover(first, a, b))
        phase[first:a] = PHASE_ROLLED_BACK
        phase[a:b + 1] = PHASE_CORRECTION
        which[first:b + 1] = k
        previous_last = b
    starts = np.array([0] + [a for a, _ in runs], dtype=np.int64)
    return EpisodeSplit(tuple(takeovers), starts, phase, which)
