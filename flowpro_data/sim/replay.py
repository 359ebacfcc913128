"""Replay a pairs table's chunks in the simulator: the chunk-quality audit of preference labels.

For a preference tuple at state M of a simulator dataset, the simulator is put back into M (joints, cube
pose, and which arm holds the cube, inferred from the recorded geometry), a chunk is played open-loop as
``train.rollout.ChunkPolicy`` plays one (commands at the control rate, linearly interpolated between the
chunk's frames) for its first ``n_frames`` frames (both chunks of a tuple for as long, within their valid
lengths), and then the scripted expert (the scripted agent with the true aim, no tremor) takes over;
the time from M until the task test first holds is the chunk's score. A good label has the chosen chunk
finish sooner than the rejected one. The expert alone from M is the baseline (and a check that M was
reconstructed: from a sound state the expert succeeds).

The expert's plans are timed in proportion to what is left of each move (``motion.PROPORTIONAL``), so
the score resolves progress within a stage; with the agents' own fixed stage durations
(``motion.NOMINAL``) a chunk that did not finish a stage scores as if it had not moved, and most tuples
tie.

States at which the task is already solved or decided (the cube rests in or falls into the bin) are not
genuine failures and are reported apart (``StateReplay.solved_at_m``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowpro_data.dataset import read_frame_table, read_info, read_parquet
from flowpro_data.errors import DatasetError
from flowpro_data.keys import FRAME_INDEX, OBS_ENV_STATE, OBS_STATE
from flowpro_data.sim import motion, scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.policy import ScriptedAgent

HELD_GRIPPER_TOL_RAD = 0.02
"""A gripper this close to the cube's contact angle, with its jaws around the cube, is taken to hold it."""
TIE_S = 0.1
"""Completion times closer than this (five control steps) count as a tie."""


@dataclass(frozen=True)
class SimState:
    """A recorded state M as the simulator needs it."""

    q_rad: np.ndarray
    cube_xyz_m: np.ndarray
    cube_yaw_rad: float
    held_by: int


def cube_pose(env: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre (3,) m, yaw rad) from an environment-state vector (scene.CUBE_FEATURE_NAMES); the yaw is
    recovered modulo 90 degrees, where the cube looks the same."""
    return np.asarray(env[:3], dtype=np.float64), float(np.arctan2(env[4], env[3]) / 4)


def state_at(sim: BimanualSim, q_rad: np.ndarray, env: np.ndarray) -> SimState:
    """The simulator state of a recorded frame: joints, cube pose, and the arm holding the cube (or -1): the
    one whose gripper sits at the contact angle with the cube between its jaws."""
    xyz, yaw = cube_pose(env)
    sim.reset_to_state(q_rad, xyz, yaw)
    p_ee, _ = sim.ee_poses()
    prm = sim.params
    held = -1
    for i, gi in enumerate(sim.gripper_index):
        d = p_ee[i] - xyz
        if (abs(float(q_rad[gi]) - prm.gripper_contact_rad) < HELD_GRIPPER_TOL_RAD
                and np.hypot(d[0], d[1]) <= prm.grasp_radius_xy_m and abs(d[2]) <= prm.grasp_radius_z_m):
            held = i
    return SimState(np.asarray(q_rad, dtype=np.float64), xyz, yaw, held)


def solved_or_decided(state: SimState) -> bool:
    """The cube is free and over the bin (resting in it or falling into it): nothing left to correct."""
    return state.held_by < 0 and scene.in_bin_footprint(state.cube_xyz_m[:2])


def time_to_success(sim: BimanualSim, state: SimState, chunk: np.ndarray | None, n_frames: int, fps: int,
                    time_limit_s: float, expert_timing: motion.Timing = motion.PROPORTIONAL) -> float | None:
    """Seconds from M until ``sim.success()`` first holds (None: not within ``time_limit_s``): the chunk's
    first ``n_frames`` frames open-loop (None: no chunk), then the scripted expert, timed by
    ``expert_timing`` (proportional by default: see :class:`~flowpro_data.sim.motion.Timing`)."""
    sim.reset_to_state(state.q_rad, state.cube_xyz_m, state.cube_yaw_rad, state.held_by)
    expert = ScriptedAgent(sim, timing=expert_timing)
    dt = 1.0 / sim.params.control_hz
    play_s = 0.0 if chunk is None else n_frames / fps
    i = 0
    while True:
        t = i * dt
        if sim.success():
            return t
        if t >= time_limit_s:
            return None
        if t < play_s - 1e-9:
            assert chunk is not None
            x = t * fps
            j = min(int(x), len(chunk) - 1)
            k = min(j + 1, len(chunk) - 1)
            frac = min(x - j, 1.0)
            q = (1 - frac) * chunk[j] + frac * chunk[k]
        else:
            q = expert.act(sim.observation())
        sim.step(q)
        i += 1


@dataclass(frozen=True)
class StateReplay:
    """One preference tuple replayed: times from M (s; None = no success within the limit)."""

    episode_index: int
    frame_index: int
    intervention_index: int
    held_by: int
    solved_at_m: bool
    played_frames: int
    expert_s: float | None
    chosen_s: float | None
    rejected_s: float | None

    def verdict(self) -> str:
        """``better``, ``tie`` or ``worse``: the chosen chunk against the rejected one (failure = infinitely late)."""
        c = np.inf if self.chosen_s is None else self.chosen_s
        r = np.inf if self.rejected_s is None else self.rejected_s
        if c == r or abs(c - r) <= TIE_S:
            return "tie"
        return "better" if c < r else "worse"


def _frames(root: Path) -> tuple[int, dict[tuple[int, int], int], np.ndarray, np.ndarray]:
    """fps, (episode, frame) -> row, joint states (N, 12) and environment states (N, 5) of a simulator dataset."""
    if OBS_ENV_STATE not in read_info(root)["features"]:
        raise DatasetError(f"{root} has no {OBS_ENV_STATE} (the cube pose): the replay needs a simulator dataset "
                           "recorded with the cube pose topic")
    ft = read_frame_table(root, [OBS_STATE, OBS_ENV_STATE])
    ep, fr = ft.episode_index.tolist(), ft.table[FRAME_INDEX].to_numpy().tolist()
    index = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(ep, fr, strict=True))}
    return int(ft.info["fps"]), index, ft.matrix(OBS_STATE, np.float64), ft.matrix(OBS_ENV_STATE, np.float64)


def replay_pairs(dataset: Path, pairs: Path, *, n_frames: int, max_states: int | None = None, seed: int = 0,
                 time_limit_s: float = 15.0, use_valid: bool = True, sim: BimanualSim | None = None,
                 expert_timing: motion.Timing = motion.PROPORTIONAL) -> Iterator[StateReplay]:
    """Replay the preference tuples of a pairs table built from ``dataset`` (at most ``max_states`` of them,
    drawn with ``seed``). Both chunks of a tuple play the same number of frames: ``n_frames``, cut to the
    shorter of their valid lengths (the padding past it is no label; ``use_valid=False``, or a table without
    valid lengths, plays ``n_frames`` of each, padding included), so neither is judged over a longer time."""
    sim = sim or BimanualSim()
    fps, index, state, env = _frames(dataset)
    table = read_parquet(pairs)
    names = table.schema.names
    rows = table.filter(table["kind"].to_numpy(zero_copy_only=False) == "preference")
    keys = list(zip(rows["episode_index"].to_pylist(), rows["frame_index"].to_pylist(), strict=True))
    missing = [k for k in keys if k not in index]
    if missing:
        raise DatasetError(f"{pairs}: {len(missing)} tuples point at frames {dataset} lacks (the first: episode "
                           f"{missing[0][0]} frame {missing[0][1]}); was the dataset rebuilt after the pairs?")
    order = np.arange(len(keys))
    if max_states is not None and max_states < len(order):
        # drawn over the dataset's frames, not the table's rows: tables of one dataset share their sample
        rank = np.empty(len(index), dtype=np.int64)
        rank[np.random.default_rng(seed).permutation(len(index))] = np.arange(len(index))
        order = np.sort(np.argsort(rank[[index[k] for k in keys]], kind="stable")[:max_states])
    for i in order.tolist():
        r = rows.slice(i, 1).to_pylist()[0]
        key = (int(r["episode_index"]), int(r["frame_index"]))
        s = state_at(sim, state[index[key]], env[index[key]])
        chunks = {w: np.asarray(r[w], dtype=np.float64) for w in ("chosen", "rejected")}
        play = n_frames
        if use_valid and "chosen_valid" in names:
            play = min(n_frames, int(r["chosen_valid"]), int(r["rejected_valid"]))
        yield StateReplay(
            episode_index=key[0], frame_index=key[1], intervention_index=int(r["intervention_index"]),
            held_by=s.held_by, solved_at_m=solved_or_decided(s),
            expert_s=time_to_success(sim, s, None, 0, fps, time_limit_s, expert_timing),
            played_frames=play,
            chosen_s=time_to_success(sim, s, chunks["chosen"], play, fps, time_limit_s, expert_timing),
            rejected_s=time_to_success(sim, s, chunks["rejected"], play, fps, time_limit_s, expert_timing))
