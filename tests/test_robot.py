"""The MuJoCo arm and its pinocchio twin: kinematics, dynamics, IK, control and the grasp weld."""
from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from intentd.sim_bridge.robot import HOME_Q, Robot, Workspace, arm_xml_path, trapezoid_time


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.load()


@pytest.fixture()
def fresh(robot: Robot) -> Robot:
    robot.reset()
    robot.gravity_compensation = True
    return robot


def random_configurations(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.q_min, robot.q_max, size=(n, 6))


def test_model_shape_and_limits(robot: Robot) -> None:
    assert robot.arm_joint_names == ["shoulder_pan", "shoulder_lift", "elbow", "wrist_roll", "wrist_pitch", "flange_roll"]
    assert np.all(robot.q_min < robot.q_max) and np.all(np.isfinite(robot.q_min))
    # Physics at 500 Hz under a 100 Hz controller.
    assert robot.model.opt.timestep == pytest.approx(0.002)
    assert robot.control_dt == pytest.approx(0.01)
    # Every moving arm body has explicit, positive inertia (pinocchio needs it for g(q)).
    pm = robot.pin_model
    assert all(pm.inertias[i].mass > 0 for i in range(1, pm.njoints))


def test_forward_kinematics_agree(robot: Robot) -> None:
    """MuJoCo's gripper site and pinocchio's gripper frame, random configurations, to 1e-9."""
    m, d = robot.model, mujoco.MjData(robot.model)
    bare = mujoco.MjModel.from_xml_path(str(arm_xml_path()))
    bd = mujoco.MjData(bare)
    site = mujoco.mj_name2id(bare, mujoco.mjtObj.mjOBJ_SITE, "gripper")
    for q in random_configurations(robot, 50):
        d.qpos[robot._qadr] = q
        mujoco.mj_kinematics(m, d)
        bd.qpos[:] = q
        mujoco.mj_kinematics(bare, bd)
        pos, rot = robot.forward_kinematics(q)
        np.testing.assert_allclose(pos, d.site_xpos[robot._site], atol=1e-9, rtol=0)
        np.testing.assert_allclose(rot, d.site_xmat[robot._site].reshape(3, 3), atol=1e-9, rtol=0)
        np.testing.assert_allclose(pos, bd.site_xpos[site], atol=1e-9, rtol=0)


def test_gravity_and_mass_matrix_agree(robot: Robot) -> None:
    """pinocchio g(q) equals MuJoCo's qfrc_bias at zero velocity; M(q) agrees (armature included)."""
    bare = mujoco.MjModel.from_xml_path(str(arm_xml_path()))
    d = mujoco.MjData(bare)
    pd = robot.pin_model.createData()
    for q in random_configurations(robot, 20, seed=1):
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(bare, d)
        g = robot.gravity_torques(q)
        assert np.max(np.abs(g)) > 0.1  # not trivially zero
        np.testing.assert_allclose(g, d.qfrc_bias, atol=1e-9, rtol=0)
        M_mj = np.zeros((6, 6))
        mujoco.mj_fullM(bare, d, M_mj)
        M_pin = pin.crba(robot.pin_model, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(M_pin, M_mj, atol=1e-9, rtol=0)


def test_jacobian_matches_finite_differences(robot: Robot) -> None:
    eps = 1e-6
    for q in random_configurations(robot, 10, seed=2):
        J = robot.position_jacobian(q)
        J_fd = np.empty((3, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = eps
            J_fd[:, j] = (robot.forward_kinematics(q + dq)[0] - robot.forward_kinematics(q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(J, J_fd, atol=1e-7, rtol=0)


def test_trapezoid_time() -> None:
    v, a = 0.8, 3.0
    d = np.array([0.0, 0.1, v * v / a, 1.0])
    t = trapezoid_time(d, v, a)
    assert t[0] == 0.0
    assert t[1] == pytest.approx(2 * np.sqrt(0.1 / a))
    assert t[2] == pytest.approx(2 * v / a)  # both branches meet at d = v^2 / a
    assert t[3] == pytest.approx(1.0 / v + v / a)
    assert np.all(np.diff(t) > 0)


def test_workspace_clamp() -> None:
    ws = Workspace(centre=np.array([0.0, 1.0, 0.2]), r_min=0.2, r_max=0.9, z_min=0.03)
    inside = np.array([[0.0, 0.5, 0.2], [0.3, 0.9, 0.1]])
    out, clamped = ws.clamp(inside)
    np.testing.assert_array_equal(out, inside)
    assert not clamped.any()
    far = np.array([0.0, -1.0, 0.2])
    p, c = ws.clamp(far)
    assert c and np.linalg.norm(p - ws.centre) == pytest.approx(0.9)
    np.testing.assert_allclose(p, [0.0, 0.1, 0.2])
    below = np.array([0.1, 0.8, -0.5])
    p, c = ws.clamp(below)
    assert c and p[2] == pytest.approx(0.03) and np.linalg.norm(p - ws.centre) <= 0.9 + 1e-12
    near = np.array([0.0, 1.05, 0.2])
    p, c = ws.clamp(near)
    assert c and np.linalg.norm(p - ws.centre) == pytest.approx(0.2)
    assert ws.contains(inside).all() and not ws.contains(far[None])[0]


def test_ik_reaches_fk_targets_within_limits(fresh: Robot) -> None:
    rng = np.random.default_rng(3)
    solved = 0
    for q_true in random_configurations(fresh, 40, seed=4):
        target = fresh.forward_kinematics(q_true)[0]
        if not fresh.workspace.contains(target[None])[0]:
            continue
        q0 = np.clip(q_true + rng.normal(0, 0.3, 6), fresh.q_min, fresh.q_max)
        sol = fresh.ik(target, q0, max_iter=200)
        assert np.all(sol.q >= fresh.q_min) and np.all(sol.q <= fresh.q_max)
        if sol.converged:
            solved += 1
            assert np.linalg.norm(fresh.forward_kinematics(sol.q)[0] - target) < fresh.limits.ik_tol
    assert solved >= 10


def test_step_to_tracks_and_respects_speed(fresh: Robot) -> None:
    target = np.array([0.25, 0.6, 0.15])
    previous = fresh.setpoint.copy()
    dt = fresh.control_dt
    reports = []
    for _ in range(250):
        rep = fresh.step_to(target)
        reports.append(rep)
        assert np.linalg.norm(rep.setpoint - previous) <= fresh.limits.v_max * dt + 1e-12
        previous = rep.setpoint
        q = fresh.q()
        assert np.all(q >= fresh.q_min - 1e-3) and np.all(q <= fresh.q_max + 1e-3)
    assert not reports[-1].clamped
    assert np.linalg.norm(fresh.gripper_position() - target) < 2e-3


def test_unreachable_target_is_clamped_and_reported(fresh: Robot) -> None:
    far = np.array([0.0, -0.5, 0.2])  # behind the user, 1.5 m from the shoulder
    for _ in range(300):
        rep = fresh.step_to(far)
    assert rep.clamped
    np.testing.assert_allclose(rep.target, fresh.workspace.clamp(far)[0])
    assert np.linalg.norm(fresh.gripper_position() - rep.target) < 5e-3
    assert fresh.time_to_reach(far) == np.inf
    with pytest.raises(ValueError, match="3 finite numbers"):
        fresh.step_to(np.array([np.nan, 0.0, 0.0]))


def test_time_to_reach_is_not_optimistic(fresh: Robot) -> None:
    """The robot is within 1 cm of a point by the time time_to_reach promised."""
    for target in (np.array([0.3, 0.7, 0.1]), np.array([-0.2, 0.45, 0.2]), np.array([0.0, 0.75, 0.3])):
        fresh.reset()
        estimate = fresh.time_to_reach(target, check_ik=True)
        assert np.isfinite(estimate) and estimate > 0
        steps = int(np.ceil(estimate / fresh.control_dt))
        for _ in range(steps):
            fresh.step_to(target)
        assert np.linalg.norm(fresh.gripper_position() - target) < 0.01
    many = np.array([[0.3, 0.7, 0.1], [0.0, -0.5, 0.2], [0.0, 0.8, 0.35]])
    t = fresh.time_to_reach(many)
    assert t.shape == (3,) and np.isinf(t[1]) and t[2] < t[0]


def test_gravity_compensation_removes_sag(fresh: Robot) -> None:
    def sag() -> float:
        fresh.reset()
        start = fresh.gripper_position()
        for _ in range(100):
            fresh.hold()
        return float(np.linalg.norm(fresh.gripper_position() - start))

    fresh.gravity_compensation = False
    without = sag()
    fresh.gravity_compensation = True
    with_comp = sag()
    assert with_comp < 1e-3
    assert without > 5 * with_comp


def test_hand_carries_block_then_grasp_and_release(fresh: Robot) -> None:
    hand = np.array([0.1, 0.5, 0.2])
    fresh.reset(hand_xyz=hand)
    for _ in range(150):
        fresh.set_hand(hand)
        fresh.step_to(hand)
    assert np.linalg.norm(fresh.block_position() - hand) < 2e-3  # held by the hand's weld
    fresh.grasp()
    assert fresh.holding
    fresh.set_hand(np.array([0.0, 0.2, 0.1]))  # the hand leaves; the block stays with the gripper
    goal = np.array([0.3, 0.9, 0.1])
    for _ in range(200):
        fresh.step_to(goal)
    offset = fresh.block_position() - fresh.gripper_position()
    assert np.linalg.norm(fresh.block_position() - goal) < 0.06 and np.linalg.norm(offset) < 0.06
    fresh.release()
    for _ in range(100):
        fresh.hold()
    block = fresh.block_position()
    assert block[2] == pytest.approx(fresh.block_half_size, abs=2e-3)  # resting on the table
    assert np.linalg.norm(block[:2] - goal[:2]) < 0.08


def test_geoms_and_body_poses(robot: Robot) -> None:
    geoms = robot.geoms()
    names, pos, quat = robot.body_poses()
    assert {g.type for g in geoms} <= {"box", "capsule", "cylinder", "sphere", "ellipsoid"}
    assert {"pedestal", "upper_arm_link", "forearm_link", "palm", "finger_left"} <= {g.name for g in geoms}
    assert {g.body for g in geoms} <= set(names)
    assert "block" not in names and "human_hand" not in names
    assert pos.shape == (len(names), 3) and quat.shape == (len(names), 4)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0)
    for g in geoms:
        assert g.size.shape == (3,) and g.rgba.shape == (4,) and g.quat.shape == (4,)


def test_home_posture_is_inside_the_workspace(robot: Robot) -> None:
    p = robot.forward_kinematics(HOME_Q)[0]
    assert robot.workspace.contains(p[None])[0]


def test_respawn_block_puts_a_new_block_in_the_hand(fresh: Robot) -> None:
    fresh.grasp()
    for _ in range(50):
        fresh.step_to(np.array([0.2, 0.8, 0.2]))
    hand = np.array([-0.1, 0.3, 0.12])
    fresh.respawn_block(hand)
    assert not fresh.holding
    for _ in range(50):
        fresh.set_hand(hand + [0.0, 0.1, 0.0])
        fresh.hold()
    np.testing.assert_allclose(fresh.block_position(), hand + [0.0, 0.1, 0.0], atol=2e-3)


def test_inverse_3x3() -> None:
    from intentd.sim_bridge.robot import inverse_3x3

    rng = np.random.default_rng(5)
    for _ in range(50):
        M = rng.normal(size=(3, 3))
        np.testing.assert_allclose(inverse_3x3(M) @ M, np.eye(3), atol=1e-9)
    with pytest.raises(np.linalg.LinAlgError):
        inverse_3x3(np.ones((3, 3)))
