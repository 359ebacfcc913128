"""The scripted agents: the base policy's failure region, the expert's reach, the Policy protocol."""

from __future__ import annotations

import numpy as np
import pytest

from flowpro_data.sim import (
    IN_DISTRIBUTION,
    OUT_OF_DISTRIBUTION,
    BimanualSim,
    BlindSpot,
    Placement,
    Policy,
    ScriptedAgent,
    ScriptedPolicy,
    SimConfig,
    record_session,
    sample_placement,
)
from flowpro_data.sim.physics import Observation


@pytest.fixture(scope="module")
def sim() -> BimanualSim:
    return BimanualSim()


def run(sim: BimanualSim, agent: ScriptedAgent, placement: Placement, limit_s: float = 8.0) -> bool:
    """Closed loop without recording: True once the cube rests in the bin."""
    obs = sim.reset(placement)
    agent.reset()
    while obs.t_s < limit_s:
        obs = sim.step(agent.act(obs))
        if sim.success():
            return True
    return False


def failing_fraction(ood: bool, n: int = 4000) -> float:
    rng = np.random.default_rng(0)
    spot = BlindSpot()
    return float(np.mean([spot.fails(np.array([p.x_m, p.y_m])) for p in (sample_placement(rng, ood)
                                                                           for _ in range(n))]))


def test_failure_region_covers_a_third_to_a_half_in_distribution_and_more_out_of_it() -> None:
    in_dist, out_dist = failing_fraction(False), failing_fraction(True)
    assert 0.30 <= in_dist <= 0.50
    assert out_dist >= in_dist + 0.15


def test_placements_stay_in_their_ranges() -> None:
    rng = np.random.default_rng(1)
    for ood, rng_range in ((False, IN_DISTRIBUTION), (True, OUT_OF_DISTRIBUTION)):
        pts = [sample_placement(rng, ood) for _ in range(500)]
        xs, ays = np.array([p.x_m for p in pts]), np.abs([p.y_m for p in pts])
        assert rng_range.x_m[0] <= xs.min() and xs.max() <= rng_range.x_m[1]
        assert rng_range.abs_y_m[0] <= ays.min() and ays.max() <= rng_range.abs_y_m[1]
        assert {np.sign(p.y_m) for p in pts} == {-1.0, 1.0}  # both arms get work
    assert OUT_OF_DISTRIBUTION.x_m[0] < IN_DISTRIBUTION.x_m[0] and OUT_OF_DISTRIBUTION.x_m[1] > IN_DISTRIBUTION.x_m[1]


def test_base_policy_succeeds_in_its_comfort_box(sim: BimanualSim) -> None:
    placement = Placement(0.20, -0.25, 0.3)
    assert not BlindSpot().fails(np.array([placement.x_m, placement.y_m]))
    assert run(sim, ScriptedPolicy(sim), placement)


def test_base_policy_closes_on_air_in_its_blind_spot(sim: BimanualSim) -> None:
    placement = Placement(0.27, 0.20, 0.0)  # beyond the comfort box's far edge
    assert BlindSpot().fails(np.array([placement.x_m, placement.y_m]))
    policy = ScriptedPolicy(sim)
    obs = sim.reset(placement)
    closed_on_air = False
    while obs.t_s < 3.0:
        obs = sim.step(policy.act(obs))
        closed_on_air |= obs.cube_held_by < 0 and obs.gripper_width[0] < 0.05
    assert closed_on_air and not sim.success()


@pytest.mark.parametrize("corner", [(0.08, 0.085), (0.34, 0.085), (0.08, -0.38), (0.34, -0.38)])
def test_the_operator_reaches_every_corner_of_the_ood_range(sim: BimanualSim, corner: tuple[float, float]) -> None:
    assert run(sim, ScriptedAgent(sim), Placement(corner[0], corner[1], 0.6))


def test_scripted_agents_follow_the_policy_protocol(sim: BimanualSim) -> None:
    assert isinstance(ScriptedPolicy(sim), Policy)
    obs = sim.reset(Placement(0.2, 0.2, 0.0))
    q = ScriptedPolicy(sim).act(obs)
    assert q.shape == (12,) and q.dtype == np.float64


class HoldStill:
    """A trivial policy: keeps the first observed joint positions (never solves the task)."""

    def __init__(self) -> None:
        self.resets = 0
        self.q: np.ndarray | None = None

    def reset(self) -> None:
        self.resets += 1
        self.q = None

    def act(self, observation: Observation) -> np.ndarray:
        if self.q is None:
            self.q = observation.q_rad.copy()
        return self.q


def test_a_custom_policy_can_drive_a_recording(tmp_path) -> None:  # type: ignore[no-untyped-def]
    policy = HoldStill()
    assert isinstance(policy, Policy)
    summary = record_session(tmp_path / "hold.mcap", SimConfig(seed=0, cameras=(), time_limit_s=1.0), policy=policy)
    assert summary.successes == 0 and summary.interventions == 0
    assert summary.durations_s[0] == pytest.approx(1.0, abs=0.03)
    assert policy.resets == 1


def test_proportional_timing_resolves_progress_within_a_stage(sim: BimanualSim) -> None:
    """From states along the expert's own path, the proportionally timed expert's time to finish falls at
    every sample (progress within a stage counts), and its path from the start succeeds; the nominal
    timing, which the agents record with, stays flat through the approach, descent and close."""
    from flowpro_data.sim import motion
    from flowpro_data.sim.replay import SimState, time_to_success

    sim.reset(Placement(0.22, 0.25, 0.3))
    agent = ScriptedAgent(sim)
    dt = 1.0 / sim.params.control_hz
    samples: list[tuple[float, SimState]] = []
    for i in range(400):
        if sim.success():
            break
        if i % 15 == 0:
            samples.append((i * dt, SimState(sim.q_rad.copy(), sim.cube.xyz_m.copy(), sim.cube.yaw_rad,
                                             sim.cube.held_by)))
        sim.step(agent.act(sim.observation()))
    assert sim.success() and len(samples) >= 10
    togo = {name: [time_to_success(sim, s, None, 0, 30, 15.0, timing) for _, s in samples]
            for name, timing in (("nominal", motion.NOMINAL), ("proportional", motion.PROPORTIONAL))}
    assert all(t is not None for ts in togo.values() for t in ts)
    prop = np.array(togo["proportional"], dtype=np.float64)
    assert np.all(np.diff(prop) < 0), prop
    nominal = np.array(togo["nominal"], dtype=np.float64)
    flat = np.isclose(nominal[1:], nominal[0], atol=1e-9)
    elapsed = np.array([t for t, _ in samples])[1:]
    assert flat[elapsed < 1.5].all(), nominal  # approach, descent, close: no credit until the lift
