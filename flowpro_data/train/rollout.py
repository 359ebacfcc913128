"""A trained chunk policy in the simulator, and the evaluation of success rate and completion time.

Frames and rates: the dataset (and so every chunk) is on the recipe's frame grid (30 fps, chunk H frames,
chunk[j] is the command in force at t0 + j / fps); the simulator is commanded at its control rate (50 Hz).
``ChunkPolicy`` samples a chunk from the current observation, plays it back at the control rate by linear
interpolation between frames, and re-plans after ``n_execute`` frames (receding horizon).

The policy's input is what the dataset's frames hold: ``observation.state`` (the 12 measured joint
positions, recipe order) followed by ``observation.environment_state`` (the cube pose,
``sim.scene.CUBE_FEATURE_NAMES``) when the policy was trained with it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from flowpro_data.sim import scene
from flowpro_data.sim.episode import END_AFTER_SUCCESS_S
from flowpro_data.sim.physics import BimanualSim, Observation
from flowpro_data.train.policy import FlowPolicy
from flowpro_data.train.vision import resize_rgb


def policy_input(obs: Observation, with_environment: bool) -> np.ndarray:
    """The policy's input vector for one simulator observation (see module docstring)."""
    if not with_environment:
        return obs.q_rad.astype(np.float32)
    env = scene.cube_features(obs.cube_xyz_m, obs.cube_yaw_rad)
    return np.concatenate([obs.q_rad, env]).astype(np.float32)


class ChunkPolicy:
    """A FlowPolicy as a simulator ``Policy``: sample a chunk, execute n_execute frames of it, re-plan.

    Args:
        policy: the trained head; its state_dim says whether it takes the environment state.
        fps: the dataset's frame rate (the chunk's time step).
        control_hz: the simulator's command rate.
        seed: the noise of the Euler sampler (each chunk draws fresh noise from this generator).
        zero_noise: start every Euler integration at a_0 = 0 (deterministic evaluation, as FPO++ does).
    """

    def __init__(self, policy: FlowPolicy, fps: int, control_hz: int, seed: int = 0, zero_noise: bool = False,
                 joint_dim: int = 12, render: Callable[[], np.ndarray] | None = None) -> None:
        if policy.cfg.camera and render is None:
            raise ValueError(f"the policy looks at camera {policy.cfg.camera!r}: pass render (ChunkPolicy.for_sim)")
        self.render = render
        self.policy = policy.eval()
        self.fps = fps
        self.control_hz = control_hz
        self.with_environment = policy.cfg.state_dim > joint_dim
        self.zero_noise = zero_noise
        self.generator = torch.Generator().manual_seed(seed)
        self.chunks_sampled = 0
        self.reset()

    @classmethod
    def for_sim(cls, policy: FlowPolicy, sim: BimanualSim, fps: int, resolution: tuple[int, int] = (96, 128),
                **kwargs: Any) -> ChunkPolicy:
        """The adapter for one simulator; a camera policy renders its camera at ``resolution`` (as recorded)."""
        render = None
        if policy.cfg.camera:
            from flowpro_data.sim.render import SceneRenderer

            renderer = SceneRenderer(sim, (policy.cfg.camera,), resolution)
            camera = policy.cfg.camera

            def render() -> np.ndarray:
                return renderer.render(camera)[:, :, ::-1]  # BGR -> RGB, as decoded from the videos

        return cls(policy, fps, sim.params.control_hz, render=render, **kwargs)

    def reset(self) -> None:
        self._chunk: np.ndarray | None = None
        self._t0_s = 0.0

    def act(self, observation: Observation) -> np.ndarray:
        cfg = self.policy.cfg
        elapsed = observation.t_s - self._t0_s
        if self._chunk is None or elapsed >= cfg.n_execute / self.fps - 1e-9 or elapsed < 0:
            state = torch.from_numpy(policy_input(observation, self.with_environment))[None]
            shape = (1, cfg.horizon, cfg.action_dim)
            noise = torch.zeros(shape) if self.zero_noise else torch.randn(shape, generator=self.generator)
            images = None
            if self.render is not None:
                images = torch.from_numpy(resize_rgb(np.ascontiguousarray(self.render()), cfg.image_size))[None]
            self._chunk = self.policy.sample(state, noise=noise, images=images)[0].numpy().astype(np.float64)
            self._t0_s = observation.t_s
            self.chunks_sampled += 1
            elapsed = 0.0
        x = elapsed * self.fps
        j = min(int(x), cfg.horizon - 1)
        k = min(j + 1, cfg.horizon - 1)
        frac = min(x - j, 1.0)
        return (1 - frac) * self._chunk[j] + frac * self._chunk[k]


@dataclass(frozen=True)
class EpisodeOutcome:
    success: bool
    completion_s: float | None
    """Time from the start to the moment the cube came to rest in the bin (None when it never did)."""


def run_episode(sim: BimanualSim, policy: ChunkPolicy, placement: scene.Placement, time_limit_s: float
                ) -> EpisodeOutcome:
    """One unrecorded, unassisted episode (no operator): the success test of the recorded episodes."""
    sim.reset(placement)
    policy.reset()
    success_since: float | None = None
    while True:
        obs = sim.observation()
        if sim.success():
            success_since = obs.t_s if success_since is None else success_since
            if obs.t_s - success_since >= END_AFTER_SUCCESS_S:
                return EpisodeOutcome(True, success_since)
        else:
            success_since = None
        if obs.t_s >= time_limit_s:
            return EpisodeOutcome(False, None)
        sim.step(policy.act(obs))


@dataclass(frozen=True)
class EvalResult:
    """Success over n episodes from one placement distribution."""

    split: str
    n: int
    successes: int
    mean_completion_s: float | None

    @property
    def success_rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")

    def as_dict(self) -> dict[str, object]:
        return {"split": self.split, "n": self.n, "successes": self.successes, "success_rate": self.success_rate,
                "mean_completion_s": self.mean_completion_s}


def evaluate(sim: BimanualSim, policy: ChunkPolicy, n: int, *, ood: bool, seed: int, time_limit_s: float = 25.0
             ) -> EvalResult:
    """Success rate and mean completion time over ``n`` placements drawn with ``seed`` (the same placements for
    every policy evaluated with the same seed, so methods are compared on identical scenes)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, int(ood)]))
    outcomes = [run_episode(sim, policy, scene.sample_placement(rng, ood), time_limit_s) for _ in range(n)]
    times = [o.completion_s for o in outcomes if o.completion_s is not None]
    return EvalResult("ood" if ood else "id", n, sum(o.success for o in outcomes),
                      float(np.mean(times)) if times else None)
