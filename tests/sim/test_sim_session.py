"""Recorded sessions against contract 1: determinism, topics, rates, events, encodings."""

from __future__ import annotations

import base64
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from sim_log_reader import Log, field_of, header_stamp_ns, read_log

from flowpro_data import profile
from flowpro_data.errors import UsageError
from flowpro_data.recipe import load_recipe
from flowpro_data.sim import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, SessionSummary, SimConfig, scene

Record = Callable[..., tuple[Path, SessionSummary]]
TASK = "pick up the cube and place it in the bin"


def episodes_of(log: Log) -> list[list[tuple[int, dict]]]:
    """Events split into episodes (episode_start ... episode_end)."""
    out: list[list[tuple[int, dict]]] = []
    for t, e in log.events():
        if e["type"] == "episode_start":
            out.append([])
        out[-1].append((t, e))
    return out


def joint_state_at(log: Log, t_ns: int) -> np.ndarray:
    """Positions of the last /joint_states message logged at or before t_ns."""
    js = log.topics["/joint_states"]
    logs = np.array([m.log_ns for m in js])
    i = int(np.searchsorted(logs, t_ns, side="right")) - 1
    return np.array(field_of(js[i].msg, "position"))


# -------------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_other_seed_other_bytes(record: Record) -> None:
    a, _ = record("det-a", seed=11, mode="expert")
    b, _ = record("det-b", seed=11, mode="expert")
    c, _ = record("det-c", seed=12, mode="expert")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_the_clock_starts_at_a_realistic_epoch(record: Record) -> None:
    path, summary = record("det-a", seed=11, mode="expert")
    t0 = summary.episode_results[0].start_ns
    assert 1_750_000_000 * 10**9 <= t0 <= 1_766_000_000 * 10**9  # mid 2025 to early 2026
    assert not path.with_name(path.name + ".partial").exists()


# -------------------------------------------------------------------------------- topics, rates
def test_topics_schemas_and_metadata(rollouts: list) -> None:
    _, _, log = rollouts[0]
    assert log.profile == profile.PROFILE
    assert set(log.topics) == {"/joint_states", "/action", "/camera/top/compressed", "/flowpro/events",
                               "/sim/cube_pose"}
    assert log.encodings == {"/joint_states": "cdr", "/action": "cdr", "/camera/top/compressed": "cdr",
                             "/flowpro/events": "json", "/sim/cube_pose": "cdr"}
    assert log.metadata["flowpro"]["task"] == TASK == load_recipe().task
    names = tuple(field_of(log.topics["/joint_states"][0].msg, "name"))
    assert names == load_recipe().joint_names
    assert tuple(field_of(log.topics["/action"][0].msg, "name")) == names
    cube = log.topics["/sim/cube_pose"]
    assert tuple(field_of(cube[0].msg, "name")) == scene.CUBE_FEATURE_NAMES
    assert len(cube) == pytest.approx(len(log.topics["/action"]), abs=2)  # one per control step
    image = log.topics["/camera/top/compressed"][0].msg
    assert image.format == "jpeg" and image.header.frame_id == "top"
    assert cv2.imdecode(np.frombuffer(bytes(image.data), np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)


def test_stream_rates_and_timing(rollouts: list) -> None:
    for _, summary, log in rollouts:
        for topic, period_ms in (("/joint_states", 5.0), ("/action", 20.0), ("/camera/top/compressed", 1000 / 30)):
            msgs = log.topics[topic]
            stamps = np.array([header_stamp_ns(m.msg) for m in msgs])
            logs = np.array([m.log_ns for m in msgs])
            assert np.all(np.diff(logs) >= 0), topic  # log time never goes back
            assert np.all(logs >= stamps), topic  # received after it was stamped
            gaps = np.diff(stamps) / 1e6
            within = gaps[gaps < 500]  # drop the unlogged gaps between episodes
            assert np.mean(within) == pytest.approx(period_ms, rel=0.02), topic
            assert len(msgs) == summary.frames_per_topic[topic]
        js_gaps = np.diff([header_stamp_ns(m.msg) for m in log.topics["/joint_states"]]) / 1e6
        assert 0 < np.std(js_gaps[js_gaps < 500]) < 0.5  # jittered, but only a little
        total_s = sum(summary.durations_s)
        assert len(log.topics["/joint_states"]) == pytest.approx(200 * total_s, rel=0.01)


# -------------------------------------------------------------------------------- events
def test_rollout_events_are_well_formed(rollouts: list) -> None:
    n_interventions, most_in_one_episode = 0, 0
    for _, summary, log in rollouts:
        ids_seen: set[int] = set()
        for episode in episodes_of(log):
            times = [t for t, _ in episode]
            assert times == sorted(times)
            kinds = [e["type"] for _, e in episode]
            assert kinds[0] == "episode_start" and kinds[-1] == "episode_end"
            assert episode[0][1]["task"] == TASK
            body = episode[1:-1]
            assert len(body) % 4 == 0
            segment_start = episode[0][0]
            for k in range(0, len(body), 4):
                group = body[k: k + 4]
                assert [e["type"] for _, e in group] == ["intervention", "rollback", "teleop_start", "teleop_end"]
                iid = group[0][1]["id"]
                assert all(e["id"] == iid for _, e in group) and iid not in ids_seen
                ids_seen.add(iid)
                t_int, to_ns = group[0][0], group[1][1]["to_ns"]
                assert segment_start < to_ns < t_int  # inside the current control segment
                assert t_int - to_ns <= 2.0e9 + 2e7  # Delta <= 2 s (+ transport delay)
                segment_start = group[3][0]
            for _, e in episode:
                assert profile.event_problem(e) is None
            n_interventions += len(body) // 4
            most_in_one_episode = max(most_in_one_episode, len(body) // 4)
        assert summary.interventions == len(ids_seen)
    assert n_interventions >= 1
    assert most_in_one_episode >= 2  # an episode can hold several interventions


def test_teleop_starts_from_the_rollback_state(rollouts: list) -> None:
    checked = 0
    for _, _, log in rollouts:
        events = log.events()
        js_logs = {m.log_ns for m in log.topics["/joint_states"]}
        for t, e in events:
            if e["type"] != "rollback":
                continue
            assert e["to_ns"] in js_logs  # to_ns is the log time of a joint state
            t_start = next(tt for tt, ee in events if ee["type"] == "teleop_start" and ee["id"] == e["id"])
            q_rollback = joint_state_at(log, e["to_ns"])
            np.testing.assert_allclose(joint_state_at(log, t_start), q_rollback, atol=2e-3)
            np.testing.assert_allclose(joint_state_at(log, t), q_rollback, atol=2e-3)  # rewound by then
            checked += 1
    assert checked >= 1


def test_the_rewind_is_logged_as_motion(rollouts: list) -> None:
    for _, _, log in rollouts:
        events = log.events()
        for t, e in events:
            if e["type"] == "intervention":
                t_rb = next(tt for tt, ee in events if ee["type"] == "rollback" and ee["id"] == e["id"])
                moving = [m for m in log.topics["/action"] if t <= m.log_ns <= t_rb]
                assert len(moving) >= 20  # actions keep flowing during the rewind (>= 0.4 s at 50 Hz)
                return
    pytest.fail("no intervention in the rollout fixtures")


def test_summary_matches_the_file(rollouts: list) -> None:
    for path, summary, log in rollouts:
        assert summary.path == path and summary.episodes == 2 == len(episodes_of(log))
        ends = [e for _, e in log.events() if e["type"] == "episode_end"]
        assert summary.successes == sum(e["success"] for e in ends)
        assert summary.frames_per_topic == {t: len(m) for t, m in log.topics.items()}


def test_expert_mode_has_no_interventions(record: Record) -> None:
    path, summary = record("expert", seed=5, episodes=2, mode="expert")
    kinds = [e["type"] for _, e in read_log(path).events()]
    assert kinds == ["episode_start", "episode_end"] * 2
    assert summary.interventions == 0 and summary.successes == 2


def test_ood_flag_widens_the_placements(record: Record) -> None:
    _, in_dist = record("ood-off", seed=8, mode="expert", cameras=())
    path, out_dist = record("ood-on", seed=8, mode="expert", cameras=(), ood=True)
    p_in, p_out = in_dist.episode_results[0].placement, out_dist.episode_results[0].placement
    assert p_in != p_out
    assert IN_DISTRIBUTION.x_m[0] <= p_in.x_m <= IN_DISTRIBUTION.x_m[1]
    assert OUT_OF_DISTRIBUTION.x_m[0] <= p_out.x_m <= OUT_OF_DISTRIBUTION.x_m[1]
    log = read_log(path)
    assert log.metadata["flowpro"]["ood"] == "true"
    assert not any(t.startswith("/camera/") for t in log.topics)  # cameras=() records none


def test_json_encoding_is_readable(record: Record) -> None:
    path, summary = record("json", seed=4, mode="expert", encoding="json")
    log = read_log(path)
    assert set(log.encodings.values()) == {"json"}
    js = log.topics["/joint_states"][0].msg
    assert js["name"] == list(load_recipe().joint_names) and len(js["position"]) == 12
    assert header_stamp_ns(js) > 0
    image = log.topics["/camera/top/compressed"][0].msg
    jpeg = base64.b64decode(image["data"])
    assert image["format"] == "jpeg" and jpeg[:2] == b"\xff\xd8"
    assert summary.frames_per_topic["/joint_states"] == len(log.topics["/joint_states"])


def test_invalid_settings_are_reported_together() -> None:
    with pytest.raises(UsageError) as err:
        SimConfig(mode="replay", resolution=(480, 800), cameras=("top", "top"), episodes=0)  # type: ignore[arg-type]
    msg = str(err.value)
    for part in ("mode 'replay' (valid: rollout, expert)", "resolution 480x800 (height 16..480, width 16..640)",
                 "cameras top, top", "episodes 0 (at least 1)"):
        assert part in msg
