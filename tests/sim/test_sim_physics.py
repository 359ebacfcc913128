"""The step-level simulator: servo model, limits, grasp, carry, release, fall, success."""

from __future__ import annotations

import numpy as np
import pytest

from flowpro_data.errors import RecipeError
from flowpro_data.kinematics import gripper_q_from_width
from flowpro_data.recipe import load_recipe
from flowpro_data.sim import BimanualSim, Placement, scene
from flowpro_data.sim.motion import track
from flowpro_data.sim.physics import down_rotation

RIGHT = 1


@pytest.fixture(scope="module")
def sim() -> BimanualSim:
    return BimanualSim()


def over_point(sim: BimanualSim, arm: int, p_world: np.ndarray, grip: float) -> np.ndarray:
    """A full joint vector with ``arm``'s EE at p_world pointing down, the gripper at opening ``grip``."""
    q = sim.q_home_rad.copy()
    sl, gi = sim.arm_slices[arm], sim.gripper_index[arm]
    for _ in range(3):  # from home, in a few hops, like the tracking controller
        q[sl] = track(sim.arms[arm], p_world, 0.0, q[sl])
    q[gi] = float(gripper_q_from_width(sim.arms[arm], grip))
    return q


def test_joint_names_and_home(sim: BimanualSim) -> None:
    assert sim.joint_names == load_recipe().joint_names
    assert sim.n_joints == 12 and sim.gripper_index == (5, 11)
    obs = sim.reset(Placement(0.2, 0.2, 0.0))
    np.testing.assert_allclose(obs.q_rad, sim.q_home_rad)
    assert obs.t_s == 0 and obs.cube_held_by == -1 and obs.cube_resting
    np.testing.assert_allclose(obs.cube_xyz_m, [0.2, 0.2, scene.CUBE_SIZE_M / 2])


def test_servo_is_a_first_order_lag(sim: BimanualSim) -> None:
    sim.reset(Placement(0.2, 0.2, 0.0))
    target = sim.q_home_rad.copy()
    target[0] += 0.1  # small enough to stay below the velocity cap
    tau = sim.params.time_constant_s
    ticks = round(tau * sim.params.physics_hz)
    for _ in range(ticks):
        sim.tick(target)
    moved = (sim.q_rad[0] - sim.q_home_rad[0]) / 0.1
    assert moved == pytest.approx(1 - np.exp(-ticks * sim.params.dt_s / tau), abs=1e-9)
    assert 0.6 < moved < 0.66


def test_velocity_and_position_limits(sim: BimanualSim) -> None:
    sim.reset(Placement(0.2, 0.2, 0.0))
    target = sim.upper_rad + 1.0
    peak = 0.0
    for _ in range(400):
        sim.tick(target)
        peak = max(peak, float(np.abs(sim.qd_rad_s).max()))
        assert np.all(sim.q_rad <= sim.upper_rad) and np.all(sim.q_rad >= sim.lower_rad)
    assert peak <= sim.params.max_velocity_rad_s + 1e-9
    np.testing.assert_allclose(sim.q_rad, sim.upper_rad)


def test_grasp_carry_release_into_the_bin(sim: BimanualSim) -> None:
    cube_xy = np.array([0.20, -0.24])
    q_open = over_point(sim, RIGHT, np.array([*cube_xy, scene.CUBE_SIZE_M / 2]), grip=1.0)
    sim.reset(Placement(float(cube_xy[0]), float(cube_xy[1]), 0.3), q_open)
    q_closed = q_open.copy()
    q_closed[sim.gripper_index[RIGHT]] = sim.lower_rad[sim.gripper_index[RIGHT]]
    obs = sim.observation()
    for _ in range(40):
        obs = sim.step(q_closed)
    assert obs.cube_held_by == RIGHT and not obs.cube_resting
    # the cube blocks the jaws at contact instead of the commanded full close
    assert obs.q_rad[sim.gripper_index[RIGHT]] == pytest.approx(sim.params.gripper_contact_rad)
    over_bin = over_point(sim, RIGHT, np.array([*scene.BIN_CENTER_XY_M, 0.10]), grip=0.0)
    for _ in range(100):
        obs = sim.step(over_bin)
    np.testing.assert_allclose(obs.cube_xyz_m, obs.p_world_ee[RIGHT], atol=0.01)  # carried with the EE
    release = over_bin.copy()
    release[sim.gripper_index[RIGHT]] = sim.upper_rad[sim.gripper_index[RIGHT]]
    for _ in range(40):
        obs = sim.step(release)
    assert obs.cube_held_by == -1 and obs.cube_resting
    assert obs.cube_xyz_m[2] == pytest.approx(scene.BIN_FLOOR_Z_M + scene.CUBE_SIZE_M / 2)
    assert sim.success()


def test_released_outside_the_bin_falls_to_the_table(sim: BimanualSim) -> None:
    cube_xy = np.array([0.20, -0.24])
    q_open = over_point(sim, RIGHT, np.array([*cube_xy, scene.CUBE_SIZE_M / 2]), grip=1.0)
    sim.reset(Placement(float(cube_xy[0]), float(cube_xy[1]), 0.0), q_open)
    q = q_open.copy()
    q[sim.gripper_index[RIGHT]] = sim.lower_rad[sim.gripper_index[RIGHT]]
    for _ in range(40):
        sim.step(q)
    lifted = over_point(sim, RIGHT, np.array([0.22, -0.20, 0.12]), grip=0.0)
    for _ in range(60):
        sim.step(lifted)
    lifted[sim.gripper_index[RIGHT]] = sim.upper_rad[sim.gripper_index[RIGHT]]
    obs = sim.step(lifted)
    for _ in range(10):
        if obs.cube_held_by < 0:
            break
        obs = sim.step(lifted)
    assert obs.cube_held_by == -1 and not obs.cube_resting  # let go, falling
    assert obs.cube_xyz_m[2] > 0.08
    for _ in range(40):
        obs = sim.step(lifted)
    assert obs.cube_resting and obs.cube_xyz_m[2] == pytest.approx(scene.CUBE_SIZE_M / 2)
    assert not sim.success()


def test_closing_beside_the_cube_grasps_nothing(sim: BimanualSim) -> None:
    q_open = over_point(sim, RIGHT, np.array([0.20, -0.24, scene.CUBE_SIZE_M / 2]), grip=1.0)
    sim.reset(Placement(0.20, -0.20, 0.0), q_open)  # 4 cm beside the jaws
    q = q_open.copy()
    q[sim.gripper_index[RIGHT]] = sim.lower_rad[sim.gripper_index[RIGHT]]
    for _ in range(40):
        obs = sim.step(q)
    assert obs.cube_held_by == -1
    assert obs.q_rad[sim.gripper_index[RIGHT]] < sim.params.gripper_contact_rad - 0.3  # closed on air


def test_no_grasp_while_interaction_is_off_and_snapshot_restore(sim: BimanualSim) -> None:
    q_open = over_point(sim, RIGHT, np.array([0.20, -0.24, scene.CUBE_SIZE_M / 2]), grip=1.0)
    sim.reset(Placement(0.20, -0.24, 0.0), q_open)
    snap = sim.snapshot()
    sim.interaction_enabled = False
    q = q_open.copy()
    q[sim.gripper_index[RIGHT]] = sim.lower_rad[sim.gripper_index[RIGHT]]
    for _ in range(40):
        sim.step(q)
    assert sim.cube.held_by == -1
    sim.restore(snap)
    np.testing.assert_allclose(sim.q_rad, q_open)
    assert sim.tick_count == 160  # time does not go back


def test_down_rotation_points_the_gripper_down() -> None:
    R = down_rotation(0.7)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1])
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_recipe_needs_two_arms_with_grippers() -> None:
    recipe = load_recipe()
    one_arm = type(recipe)(name="one", arms=recipe.arms[:1])
    with pytest.raises(RecipeError, match=r"exactly 2 arms with a gripper joint; found: left \(gripper gripper\)"):
        BimanualSim(one_arm)


def test_reset_to_a_recorded_state_with_the_cube_in_hand(sim: BimanualSim) -> None:
    """reset_to_state puts back joints, cube pose and grasp: the same state as grasping there, carried alike."""
    cube_xy = np.array([0.20, -0.24])
    q_open = over_point(sim, RIGHT, np.array([*cube_xy, scene.CUBE_SIZE_M / 2]), grip=1.0)
    sim.reset(Placement(float(cube_xy[0]), float(cube_xy[1]), 0.3), q_open)
    q_closed = q_open.copy()
    q_closed[sim.gripper_index[RIGHT]] = sim.lower_rad[sim.gripper_index[RIGHT]]
    for _ in range(40):
        obs = sim.step(q_closed)
    assert obs.cube_held_by == RIGHT
    over_bin = over_point(sim, RIGHT, np.array([*scene.BIN_CENTER_XY_M, 0.10]), grip=0.0)
    for _ in range(40):
        obs = sim.step(over_bin)
    carried = [sim.step(over_bin) for _ in range(20)]
    state = sim.reset_to_state(obs.q_rad, obs.cube_xyz_m, obs.cube_yaw_rad, held_by=RIGHT)
    assert state.t_s == 0.0 and state.cube_held_by == RIGHT and not state.cube_resting
    np.testing.assert_array_equal(state.q_rad, obs.q_rad)
    replayed = [sim.step(over_bin) for _ in range(20)]
    for a, b in zip(carried, replayed, strict=True):
        np.testing.assert_allclose(b.q_rad, a.q_rad, atol=1e-12)
        np.testing.assert_allclose(b.cube_xyz_m, a.cube_xyz_m, atol=1e-9)
    free = sim.reset_to_state(obs.q_rad, obs.cube_xyz_m, 0.0)  # the same pose, not held: it falls
    assert free.cube_held_by == -1 and free.cube_xyz_m[2] > 0.05
    for _ in range(40):
        landed = sim.step(over_bin)
    assert landed.cube_resting
    np.testing.assert_allclose(landed.cube_xyz_m, [*obs.cube_xyz_m[:2], scene.support_height_m(obs.cube_xyz_m)])
    with pytest.raises(ValueError, match="held_by"):
        sim.reset_to_state(obs.q_rad, obs.cube_xyz_m, 0.0, held_by=2)
