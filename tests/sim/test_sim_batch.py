"""BatchedSim: N episodes as arrays reach bitwise the states of N BimanualSims under the same commands."""

from __future__ import annotations

import numpy as np
import pytest

from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.batch import BatchedSim
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.policy import BlindSpot, ScriptedPolicy

PLACEMENTS = (
    scene.Placement(0.20, 0.25, 0.1),    # inside the base policy's comfort box: grasp, carry, release in the bin
    scene.Placement(0.27, -0.20, -0.3),  # beyond its x border: the grasp aims short and closes on air
    scene.Placement(0.18, -0.335, 0.4),  # far out in y: a clean grasp, released beside the bin (falls to the table)
    scene.Placement(0.15, 0.14, 0.0),    # inside |y| < 0.165: misses, retries
)
STEPS = 450
"""9 s at 50 Hz: long enough for every placement above to grasp (or miss) and release."""


@pytest.fixture(scope="module")
def sim() -> BimanualSim:
    return BimanualSim(load_recipe("sim_bimanual"))


def scripted_runs(sim: BimanualSim) -> tuple[np.ndarray, list[list[dict[str, object]]]]:
    """The base policy on each placement, one simulator at a time: its commands (N, STEPS, 12) and the
    state after every control step."""
    commands = np.empty((len(PLACEMENTS), STEPS, sim.n_joints))
    states: list[list[dict[str, object]]] = []
    for e, placement in enumerate(PLACEMENTS):
        obs = sim.reset(placement)
        policy = ScriptedPolicy(sim, BlindSpot())
        states.append([])
        for k in range(STEPS):
            commands[e, k] = policy.act(obs)
            obs = sim.step(commands[e, k])
            states[e].append({"q": sim.q_rad.copy(), "qd": sim.qd_rad_s.copy(), "T": sim.cube.T_world_cube.copy(),
                              "held": sim.cube.held_by, "vz": sim.cube.vz_m_s, "success": sim.success()})
    return commands, states


def test_the_batch_is_bitwise_the_single_simulator(sim: BimanualSim) -> None:
    commands, states = scripted_runs(sim)
    events = {"grasp": set(), "release": set(), "in_bin": set(), "on_table": set()}
    for e, run in enumerate(states):
        held = [s["held"] for s in run]
        if any(h >= 0 for h in held):
            events["grasp"].add(e)
            if held[-1] < 0:
                events["release"].add(e)
        (events["in_bin"] if run[-1]["success"] else events["on_table"]).add(e)
    assert all(events.values()), events  # the placements cover grasp, carry, release into and beside the bin
    batch = BatchedSim(sim)
    batch.reset(PLACEMENTS)
    rows = list(range(len(PLACEMENTS)))
    for k in range(STEPS):
        if k == STEPS // 2:  # an episode leaves the batch; the others go on unchanged
            batch.keep(np.array([r != 1 for r in rows]))
            rows.remove(1)
        batch.step(commands[rows, k])
        assert batch.t_s == pytest.approx((k + 1) / sim.params.control_hz)
        success = batch.success()
        for r, e in enumerate(rows):
            ref = states[e][k]
            np.testing.assert_array_equal(batch.q_rad[r], ref["q"])
            np.testing.assert_array_equal(batch.qd_rad_s[r], ref["qd"])
            np.testing.assert_array_equal(batch.cube_pose(r), ref["T"])
            assert batch.held_by[r] == ref["held"] and success[r] == ref["success"]
            if ref["held"] < 0:
                assert batch.vz_m_s[r] == ref["vz"]


def test_reset_takes_a_start_configuration(sim: BimanualSim) -> None:
    batch = BatchedSim(sim)
    q0 = sim.q_home_rad + 0.05
    batch.reset(PLACEMENTS[:2], q0)
    ref = sim.reset(PLACEMENTS[1], q0)
    np.testing.assert_array_equal(batch.q_rad[1], ref.q_rad)
    np.testing.assert_array_equal(batch.cube_pose(1), sim.cube.T_world_cube)
    assert batch.n == 2 and batch.t_s == 0.0 and not batch.success().any()
