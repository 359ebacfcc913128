"""Assemble what flowpro-view shows (:func:`build_view`) and log it to an .rrd file or a viewer (:func:`write_view`).

The selection rules: the pair is row --pair of round --round's table (default: the latest round, its first
preference row); the episode is --episode, else the episode of the pair's state (in the SFT dataset for
SFT rows). Without --pair, --round and --episode, a dataset that has no pairs tables yet shows episode 0.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from flowpro_data.dataset import Frames, list_rounds, read_frames, read_info
from flowpro_data.errors import UsageError
from flowpro_data.pairs.robot import RobotKinematics
from flowpro_data.recipe import DEFAULT_RECIPE, Recipe, load_recipe
from flowpro_data.view import scene as sc
from flowpro_data.view import source
from flowpro_data.view.blueprint import APPLICATION_ID, make_blueprint
from flowpro_data.view.video import decode_frames


@dataclass(frozen=True)
class ViewConfig:
    """Arguments of flowpro-view."""

    dataset: Path
    """A dataset written by flowpro-ingest."""
    episode: int | None = None
    """The episode to show (default: the episode of the pair's state)."""
    pair: int | None = None
    """The row of the pairs table to show (default: its first preference row)."""
    round: int | None = None
    """The pairs table's round (default: the latest)."""
    recipe: str = DEFAULT_RECIPE
    """The recipe with the robot's kinematics (FK of the states and of the chunks)."""
    save: Path | None = None
    """Write an .rrd file instead of spawning a viewer."""
    video: bool = True
    """Decode and log the camera frames (the shown episode's, and the frame at the state M)."""

    def __post_init__(self) -> None:
        for name, low in (("episode", 0), ("pair", 0), ("round", 1)):
            value = getattr(self, name)
            if value is not None and value < low:
                raise UsageError(f"--{name} must be >= {low}, got {value}")
        if self.save is not None and self.save.suffix != ".rrd":
            raise UsageError(f"--save expects a FILE.rrd, got {self.save}")


@dataclass
class ViewResult:
    """What one run shows: the scene, its layout, and the summary lines printed at the end."""

    scene: sc.Scene
    blueprint: rrb.Blueprint
    summary: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class _Context:
    root: Path
    recipe: Recipe
    frames: Frames
    robot: RobotKinematics
    arms: sc.ArmLayout
    video: bool


def build_view(cfg: ViewConfig) -> ViewResult:
    """Read the dataset and build the scene and the blueprint; writes nothing."""
    root = cfg.dataset
    read_info(root)
    recipe = load_recipe(cfg.recipe)
    frames = read_frames(root, require_interventions=False)
    robot = RobotKinematics.from_recipe(recipe, frames.state_names, str(root))
    ctx = _Context(root, recipe, frames, robot, sc.ArmLayout.from_robot(robot, frames.state_names), cfg.video)
    scene = sc.Scene(fps=frames.fps)
    sc.world_scene(scene, ctx.arms, sim_table=recipe.name == DEFAULT_RECIPE)
    summary: list[str] = []
    info: list[str] = [f"**dataset** `{root}`"]

    pair = None
    if cfg.pair is not None or cfg.round is not None or cfg.episode is None:
        if cfg.pair is None and cfg.round is None and not list_rounds(root):
            summary.append(f"{root} has no pairs tables yet (build them with: flowpro-build-pairs {root} --round 1)")
        else:
            pair = source.load_pair(root, cfg.round, cfg.pair)
    if cfg.episode is not None:
        source.check_episode(frames, cfg.episode)

    state_frames = frames
    if pair is not None and pair.state_root != root:
        state_frames = read_frames(pair.state_root, require_interventions=False)
    if cfg.episode is not None:
        ep_frames, episode = frames, cfg.episode
    elif pair is not None:
        ep_frames, episode = state_frames, pair.episode_index
        source.check_episode(ep_frames, episode)
    else:
        ep_frames, episode = frames, min(frames.episode_length)
    cams = _episode_into(scene, ctx, ep_frames, episode, summary, info)

    chunk_frames = None
    if pair is not None:
        same = ep_frames.root == state_frames.root and episode == pair.episode_index
        _pair_into(scene, ctx, pair, state_frames, summary, info, cams if same else None)
        chunk_frames = (pair.frame_index, pair.frame_index + pair.horizon - 1)
    sc.info_scene(scene, "\n\n".join(info))
    bp = make_blueprint([c for c, _, _ in cams], pair=pair is not None, chunk_frames=chunk_frames)
    return ViewResult(scene, bp, summary)


def _robot_for(ctx: _Context, frames: Frames) -> RobotKinematics:
    if frames.state_names == ctx.frames.state_names:
        return ctx.robot
    return RobotKinematics.from_recipe(ctx.recipe, frames.state_names, str(frames.root))


CameraShots = list[tuple[str, np.ndarray, list[bytes]]]
"""Per camera: its name, the episode frames decoded (N,) and their JPEGs."""


def _episode_into(scene: sc.Scene, ctx: _Context, frames: Frames, episode: int, summary: list[str],
                  info: list[str]) -> CameraShots:
    """The shown episode's entities; returns the camera frames that were logged."""
    n = frames.episode_length[episode]
    rows = frames.rows(episode, 0, n - 1)
    phase = frames.phase[rows] if frames.phase is not None else np.zeros(n, dtype=np.int64)
    ep = sc.EpisodeData(episode, frames.frame_index[rows], frames.state[rows], phase)
    cams: CameraShots = []
    if ctx.video:
        for v in source.episode_videos(frames.root, episode):
            shot = decode_frames(v, 0, n - 1, frames.fps)
            cams.append((v.camera, shot.frame_index, shot.jpegs))
    sc.episode_scene(scene, ep, _robot_for(ctx, frames).poses(ep.state), ctx.arms, cams)
    runs = ", ".join(f"{e - s} x phase {p}" for s, e, p in sc.phase_runs(phase))
    name = f"episode {episode}" + ("" if frames.root == ctx.root else f" of {frames.root}")
    summary.append(f"{name}: {n} frames ({runs}); camera frames: {', '.join(c for c, _, _ in cams) or 'none'}")
    info.append(f"**{name}**: {n} frames; phases: {runs}")
    return cams


def _pair_into(scene: sc.Scene, ctx: _Context, pair: source.PairRow, state_frames: Frames, summary: list[str],
               info: list[str], episode_shots: CameraShots | None) -> None:
    """The pair's entities (scene.pair_scene), the camera frames at M, and its summary and info lines.

    ``episode_shots`` are the shown episode's decoded frames when that episode is M's (no second decode).
    """
    s_row = source.state_row(state_frames, pair.episode_index, pair.frame_index, f"the state of pair {pair.row}")
    robot = _robot_for(ctx, state_frames)
    chunk_robot = None
    if pair.action_names is not None and pair.action_names != state_frames.state_names:
        chunk_robot = RobotKinematics.from_recipe(ctx.recipe, pair.action_names, f"{ctx.root} pairs table actions")
    iv = None
    q_l = q_w = None
    j = None
    if pair.intervention_index >= 0 and pair.source != "sft":
        iv = source.load_intervention(ctx.root, pair.intervention_index)
        source.check_segment(ctx.frames, iv.negative, f"tau_l of intervention {iv.index}")
        source.check_segment(ctx.frames, iv.correction, f"tau_w of intervention {iv.index}")
        q_l = ctx.frames.state[ctx.frames.rows(iv.negative.episode, iv.negative.first, iv.negative.last)]
        q_w = ctx.frames.state[ctx.frames.rows(iv.correction.episode, iv.correction.first, iv.correction.last)]
        if pair.transition_frame_index >= 0:
            j = pair.transition_frame_index - iv.correction.first
    geom = sc.pair_geometry(robot, pair.chosen, pair.rejected, state_frames.state[s_row], ctx.recipe.alignment,
                            q_l, q_w, j, chunk_robot=chunk_robot)
    tau_l_frames = None if iv is None else np.arange(iv.negative.first, iv.negative.last + 1)
    sc.pair_scene(scene, geom, ctx.arms, tau_l_frames=tau_l_frames)

    line = (f"pair {pair.row} of {pair.n_rows} in round {pair.round} ({pair.kind}, {pair.source}): "
            f"M = episode {pair.episode_index} frame {pair.frame_index}, H = {pair.horizon}")
    info.append(f"**pair** {pair.row} of {pair.n_rows}, round {pair.round}: {pair.kind}, source {pair.source}")
    info.append(f"**M** = episode {pair.episode_index}, frame {pair.frame_index}; chunk H = {pair.horizon} frames")
    if iv is not None and geom.m_prime is not None:
        mp = iv.correction.first + geom.m_prime
        stored = "none" if pair.align_distance is None else f"{pair.align_distance:.4f}"
        line += (f"; intervention {iv.index}, M' = episode {iv.correction.episode} frame {mp}, "
                 f"d(M, M') = {geom.m_prime_distance:.4f} (table: {stored})")
        info.append(f"**intervention** {iv.index}: tau_l = episode {iv.negative.episode} frames "
                    f"{iv.negative.first}..{iv.negative.last}; tau_w = episode {iv.correction.episode} frames "
                    f"{iv.correction.first}..{iv.correction.last}")
        info.append(f"**M'** = episode {iv.correction.episode}, frame {mp}; d(M, M') = "
                    f"{geom.m_prime_distance:.4f} (table: {stored})")
        if geom.j is not None:
            line += f", J = frame {pair.transition_frame_index}"
            info.append(f"**J** = episode {iv.correction.episode}, frame {pair.transition_frame_index}")
    summary.append(line)
    if episode_shots is not None:
        sc.state_image_scene(scene, [(cam, jpegs[int(np.searchsorted(fi, pair.frame_index))])
                                     for cam, fi, jpegs in episode_shots])
    elif ctx.video:
        shots = []
        for v in source.episode_videos(state_frames.root, pair.episode_index):
            one = decode_frames(v, pair.frame_index, pair.frame_index, state_frames.fps)
            shots.append((v.camera, one.jpegs[0]))
        sc.state_image_scene(scene, shots)


def write_view(result: ViewResult, save: Path | None) -> None:
    """Log the scene to ``save`` (via a temporary sibling renamed when complete), or to a spawned viewer."""
    rec = rr.RecordingStream(APPLICATION_ID)
    if save is None:
        rec.spawn()
        rec.send_blueprint(result.blueprint, make_active=True, make_default=True)
        sc.log_scene(rec, result.scene)
        rec.flush()
        rec.disconnect()
        return
    save.parent.mkdir(parents=True, exist_ok=True)
    tmp = save.with_name(save.name + ".tmp")
    try:
        rec.save(tmp, default_blueprint=result.blueprint)
        sc.log_scene(rec, result.scene)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, save)
    finally:
        tmp.unlink(missing_ok=True)
