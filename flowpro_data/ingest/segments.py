"""Events -> session episodes, interventions and contiguous control segments (pure functions).

Contract 1 semantics: for intervention i the negative segment tau_l is the policy's execution from
rollback.to_ns to the intervention; the correction tau_w runs from teleop_start to teleop_end. The
rewind and the scene reset (intervention .. teleop_start) are not control data. So an episode with
k interventions has k + 1 control segments: [start, intervention_1], [teleop_start_1, intervention_2],
..., [teleop_start_k, end]. A broken sequence rejects its session episode with a message naming the
event, its time and what was expected; the other episodes of the log are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from flowpro_data.ingest.streams import RawEvent
from flowpro_data.keys import PHASE_CORRECTION, PHASE_ROLLED_BACK


@dataclass(frozen=True)
class Intervention:
    """One intervention's events, as log times in ns."""

    id: int
    intervention_ns: int
    rollback_to_ns: int
    teleop_start_ns: int
    teleop_end_ns: int


@dataclass(frozen=True)
class Label:
    """Frames with log time in [start_ns, end_ns] get this phase and intervention id."""

    start_ns: int
    end_ns: int
    phase: int
    intervention_id: int


@dataclass(frozen=True)
class ControlSegment:
    """A contiguous stretch of control data: becomes one LeRobot episode (or several after gaps)."""

    start_ns: int
    end_ns: int
    labels: tuple[Label, ...] = ()


@dataclass(frozen=True)
class SessionEpisode:
    """One episode_start..episode_end of a log. ``success`` is None when episode_end is missing."""

    name: str
    task: str | None
    start_ns: int
    end_ns: int
    success: bool | None
    interventions: tuple[Intervention, ...]
    segments: tuple[ControlSegment, ...]


@dataclass(frozen=True)
class EventPlan:
    """The episodes that can be ingested, the ones rejected (name, reason) and warnings."""

    episodes: tuple[SessionEpisode, ...]
    rejected: tuple[tuple[str, str], ...] = ()
    warnings: tuple[str, ...] = ()


class _RejectError(Exception):
    pass


@dataclass
class _Open:
    name: str
    task: str | None
    start_ns: int
    interventions: list[Intervention] = field(default_factory=list)
    policy_since_ns: int = 0  # the policy runs from here (episode start or the last teleop_end)
    active: dict[str, Any] | None = None  # the open intervention: id, stage, times
    error: str | None = None


def _fmt(t_ns: int, origin_ns: int) -> str:
    return f"t={(t_ns - origin_ns) / 1e9:.3f} s"


def plan_episodes(events: list[RawEvent], t_first_ns: int, t_last_ns: int, *, default_name: str,
                  default_task: str | None) -> EventPlan:
    """Parse a log's events into episodes; a log without events is one plain demonstration episode."""
    if not events:
        seg = ControlSegment(t_first_ns, t_last_ns)
        return EventPlan((SessionEpisode(default_name, default_task, t_first_ns, t_last_ns, None, (), (seg,)),))
    episodes: list[SessionEpisode] = []
    rejected: list[tuple[str, str]] = []
    warnings: list[str] = []
    cur: _Open | None = None
    ordered = sorted(enumerate(events), key=lambda ie: (ie[1].t_ns, ie[0]))
    for _, ev in ordered:
        where = _fmt(ev.t_ns, t_first_ns)
        if ev.problem is not None:
            if cur is not None and cur.error is None:
                cur.error = f"invalid event at {where}: {ev.problem}"
            else:
                warnings.append(f"invalid event outside an episode at {where}: {ev.problem}")
            continue
        kind = ev.payload["type"]
        if kind == "episode_start":
            if cur is not None:
                warnings.append(f"episode {cur.name!r} has no episode_end (the next episode_start is at {where}); "
                                "kept up to there with success unknown")
                _close(cur, ev.t_ns, None, episodes, rejected, warnings, t_first_ns)
            cur = _Open(str(ev.payload["episode"]), str(ev.payload["task"]), ev.t_ns,
                        policy_since_ns=ev.t_ns)
            continue
        if cur is None:
            warnings.append(f"{kind} event at {where} outside any episode (no episode_start before it); ignored")
            continue
        if cur.error is not None:
            if kind == "episode_end":
                rejected.append((cur.name, cur.error))
                cur = None
            continue
        try:
            if kind == "episode_end":
                _close(cur, ev.t_ns, bool(ev.payload["success"]), episodes, rejected, warnings, t_first_ns)
                cur = None
            else:
                _step(cur, kind, ev, where, t_first_ns)
        except _RejectError as exc:
            cur.error = str(exc)
    if cur is not None:
        if cur.error is not None:
            rejected.append((cur.name, cur.error))
        else:
            warnings.append(f"episode {cur.name!r} has no episode_end (the log ends at "
                            f"{_fmt(t_last_ns, t_first_ns)}); kept up to the last message with success unknown")
            _close(cur, t_last_ns, None, episodes, rejected, warnings, t_first_ns)
    return EventPlan(tuple(episodes), tuple(rejected), tuple(warnings))


def _step(cur: _Open, kind: str, ev: RawEvent, where: str, origin: int) -> None:
    iid = int(ev.payload["id"])
    act = cur.active
    if kind == "intervention":
        if act is not None:
            raise _RejectError(f"nested interventions: intervention {iid} at {where} while intervention "
                          f"{act['id']} is still open (expected teleop_end {act['id']} first)")
        if any(iv.id == iid for iv in cur.interventions):
            raise _RejectError(f"intervention id {iid} at {where} is used twice in the episode")
        cur.active = {"id": iid, "stage": "stopped", "intervention_ns": ev.t_ns}
        return
    if act is None or act["id"] != iid:
        expected = {"rollback": "intervention", "teleop_start": "rollback", "teleop_end": "teleop_start"}[kind]
        raise _RejectError(f"{kind} {iid} at {where} without {expected} {iid} before it")
    stage = act["stage"]
    if kind == "rollback":
        if stage != "stopped":
            raise _RejectError(f"second rollback for intervention {iid} at {where}")
        to_ns = int(ev.payload["to_ns"])
        if not cur.policy_since_ns <= to_ns <= act["intervention_ns"]:
            raise _RejectError(
                f"rollback {iid} at {where}: to_ns ({_fmt(to_ns, origin)}) is outside the policy's execution in "
                f"this episode [{_fmt(cur.policy_since_ns, origin)}, {_fmt(act['intervention_ns'], origin)}]")
        act.update(stage="rolled_back", to_ns=to_ns)
    elif kind == "teleop_start":
        if stage != "rolled_back":
            raise _RejectError(f"teleop_start {iid} at {where} without rollback {iid} before it")
        act.update(stage="teleop", teleop_start_ns=ev.t_ns)
    elif kind == "teleop_end":
        if stage != "teleop":
            raise _RejectError(f"teleop_end {iid} at {where} without teleop_start {iid} before it")
        _finish_intervention(cur, act, ev.t_ns)


def _finish_intervention(cur: _Open, act: dict[str, Any], teleop_end_ns: int) -> None:
    cur.interventions.append(Intervention(act["id"], act["intervention_ns"], act["to_ns"],
                                          act["teleop_start_ns"], teleop_end_ns))
    cur.policy_since_ns = teleop_end_ns
    cur.active = None


def _close(cur: _Open, end_ns: int, success: bool | None, episodes: list[SessionEpisode],
           rejected: list[tuple[str, str]], warnings: list[str], origin: int) -> None:
    if cur.error is not None:
        rejected.append((cur.name, cur.error))
        return
    act = cur.active
    if act is not None:
        if act["stage"] == "teleop":
            warnings.append(f"episode {cur.name!r}: intervention {act['id']} has no teleop_end; its correction "
                            f"is taken to end at the episode end ({_fmt(end_ns, origin)})")
            _finish_intervention(cur, act, end_ns)
        else:
            warnings.append(f"episode {cur.name!r}: intervention {act['id']} never reached teleop_start; "
                            "the data after it is dropped")
            end_ns = act["intervention_ns"]
            cur.active = None
    episodes.append(SessionEpisode(cur.name, cur.task, cur.start_ns, end_ns, success, tuple(cur.interventions),
                                   control_segments(cur.start_ns, end_ns, cur.interventions)))


def control_segments(start_ns: int, end_ns: int, interventions: list[Intervention] | tuple[Intervention, ...]
                     ) -> tuple[ControlSegment, ...]:
    """The k + 1 control segments of an episode with k interventions, with their phase labels."""
    segments: list[ControlSegment] = []
    seg_start = start_ns
    pending: list[Label] = []
    for iv in interventions:
        labels = (*pending, Label(iv.rollback_to_ns, iv.intervention_ns, PHASE_ROLLED_BACK, iv.id))
        segments.append(ControlSegment(seg_start, iv.intervention_ns, labels))
        seg_start = iv.teleop_start_ns
        pending = [Label(iv.teleop_start_ns, iv.teleop_end_ns, PHASE_CORRECTION, iv.id)]
    segments.append(ControlSegment(seg_start, end_ns, tuple(pending)))
    return tuple(segments)
