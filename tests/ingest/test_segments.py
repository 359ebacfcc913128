"""The event planner: control segments of good sequences, and a clear rejection for each broken one."""

from __future__ import annotations

from typing import Any

import pytest

from flowpro_data.ingest.segments import PHASE_CORRECTION, PHASE_ROLLED_BACK, plan_episodes
from flowpro_data.ingest.streams import RawEvent
from flowpro_data.profile import event_problem

S = 1_000_000_000


def ev(t_s: float, **payload: Any) -> RawEvent:
    return RawEvent(int(t_s * S), payload, event_problem(payload))


def start(t: float, name: str = "e") -> RawEvent:
    return ev(t, type="episode_start", episode=name, task="t")


def good_intervention(iid: int, t: float, back: float = 0.7) -> list[RawEvent]:
    return [ev(t, type="intervention", id=iid), ev(t + 0.5, type="rollback", id=iid, to_ns=int((t - back) * S)),
            ev(t + 0.8, type="teleop_start", id=iid), ev(t + 1.8, type="teleop_end", id=iid)]


def plan(events: list[RawEvent]):
    return plan_episodes(events, 0, 100 * S, default_name="log", default_task="default task")


def test_episode_with_two_interventions_has_three_segments() -> None:
    events = [start(0), *good_intervention(0, 2.0), *good_intervention(1, 6.0), ev(10, type="episode_end",
                                                                                  success=True)]
    p = plan(events)
    assert not p.rejected
    (e,) = p.episodes
    assert e.success is True and len(e.interventions) == 2
    segs = e.segments
    assert [(s.start_ns, s.end_ns) for s in segs] == [(0, 2 * S), (int(2.8 * S), 6 * S), (int(6.8 * S), 10 * S)]
    assert segs[0].labels[0].phase == PHASE_ROLLED_BACK and segs[0].labels[0].start_ns == int(1.3 * S)
    assert [lab.phase for lab in segs[1].labels] == [PHASE_CORRECTION, PHASE_ROLLED_BACK]
    assert segs[2].labels[0].phase == PHASE_CORRECTION


def test_no_events_is_one_demonstration_episode() -> None:
    p = plan_episodes([], 5, 9 * S, default_name="log", default_task="pick")
    (e,) = p.episodes
    assert e.task == "pick" and e.success is None and e.segments[0].start_ns == 5


@pytest.mark.parametrize(("events", "message"), [
    ([start(0), ev(1, type="rollback", id=0, to_ns=0), ev(3, type="episode_end", success=False)],
     "rollback 0 at t=1.000 s without intervention 0 before it"),
    ([start(0), ev(1, type="teleop_end", id=0), ev(3, type="episode_end", success=False)],
     "teleop_end 0 at t=1.000 s without teleop_start 0 before it"),
    ([start(0), ev(1, type="intervention", id=0), ev(1.2, type="rollback", id=0, to_ns=int(0.5 * S)),
      ev(1.5, type="teleop_end", id=0), ev(3, type="episode_end", success=False)],
     "teleop_end 0 at t=1.500 s without teleop_start 0 before it"),
    ([start(2), ev(3, type="intervention", id=0), ev(3.2, type="rollback", id=0, to_ns=1 * S),
      ev(5, type="episode_end", success=False)],
     "to_ns (t=1.000 s) is outside the policy's execution in this episode [t=2.000 s, t=3.000 s]"),
    ([start(0), ev(1, type="intervention", id=0), ev(2, type="intervention", id=1),
      ev(5, type="episode_end", success=False)],
     "nested interventions: intervention 1 at t=2.000 s while intervention 0 is still open"),
    ([start(0), ev(1, type="intervention", id=0), ev(1.1, type="teleop_start", id=0),
      ev(5, type="episode_end", success=False)],
     "teleop_start 0 at t=1.100 s without rollback 0 before it"),
    ([start(0), ev(1, type="rollback", id=0), ev(5, type="episode_end", success=False)],
     "rollback event lacks to_ns"),
])
def test_broken_sequences_reject_the_episode_with_a_reason(events: list[RawEvent], message: str) -> None:
    p = plan(events)
    assert not p.episodes
    ((name, why),) = p.rejected
    assert name == "e"
    assert message in why


def test_broken_episode_does_not_reject_the_next_one() -> None:
    events = [start(0, "bad"), ev(1, type="teleop_end", id=0), ev(2, type="episode_end", success=False),
              start(3, "good"), ev(5, type="episode_end", success=True)]
    p = plan(events)
    assert [e.name for e in p.episodes] == ["good"] and p.rejected[0][0] == "bad"


def test_missing_episode_end_keeps_data_with_unknown_success() -> None:
    p = plan([start(0, "a"), start(5, "b"), ev(7, type="episode_end", success=True)])
    assert [(e.name, e.end_ns, e.success) for e in p.episodes] == [("a", 5 * S, None), ("b", 7 * S, True)]
    assert "episode 'a' has no episode_end" in p.warnings[0]
    p = plan([start(0, "a")])
    assert p.episodes[0].end_ns == 100 * S and "the log ends" in p.warnings[0]


def test_unknown_event_type_is_named() -> None:
    p = plan([start(0), ev(1, type="pause"), ev(2, type="episode_end", success=True)])
    assert "unknown event type 'pause'" in p.rejected[0][1]
    assert "valid types: episode_start" in p.rejected[0][1]
