"""The control pieces on their own: trajectories, the QP, the filter, the torque mapper, IK, the path planner."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from ctm_mcp.robot import model as M
from ctm_mcp.robot.catalog import LOCATIONS
from ctm_mcp.robot.control.arm_qp import ArmInverseDynamicsQP
from ctm_mcp.robot.control.compliance import ComplianceFilter
from ctm_mcp.robot.control.ik import ArmIK
from ctm_mcp.robot.control.torque_map import TorqueMapper
from ctm_mcp.robot.control.trajectory import JointTrajectory, PlanarPath, PoseTrajectory, min_jerk_scaling
from ctm_mcp.robot.planner import FloorMap


def test_min_jerk_starts_and_ends_at_rest():
    for t, expect in ((0.0, (0.0, 0.0, 0.0)), (2.0, (1.0, 0.0, 0.0)), (1.0, (0.5, 30 * 0.25 * 0.25 / 2.0, 0.0))):
        assert np.allclose(min_jerk_scaling(t, 2.0), expect)
    # Velocity is the derivative of position.
    eps = 1e-6
    s0, ds, _ = min_jerk_scaling(0.7, 2.0)
    assert (min_jerk_scaling(0.7 + eps, 2.0)[0] - s0) / eps == pytest.approx(ds, rel=1e-4)


def test_joint_and_pose_trajectories_hit_their_ends():
    traj = JointTrajectory(np.zeros(3), np.ones(3), 1.0, 2.0)
    assert np.allclose(traj.sample(0.0)[0], 0) and np.allclose(traj.sample(5.0)[0], 1)
    start = pin.SE3(np.eye(3), np.zeros(3))
    goal = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, 0.5), np.array([0.1, 0.0, 0.2]))
    pose = PoseTrajectory(start, goal, 0.0, 1.0)
    R, p, v, a = pose.sample(1.0)
    assert np.allclose(R, goal.rotation) and np.allclose(p, goal.translation) and np.allclose(v, 0)
    R_mid, p_mid, v_mid, _ = pose.sample(0.5)
    assert np.allclose(p_mid, goal.translation / 2) and v_mid[5] > 0


def test_planar_path_stops_at_each_waypoint():
    path = PlanarPath.through(np.array([[0, 0, 0], [1, 0, 0], [1, 1, np.pi / 2]]), 0.0, 0.5, 1.0)
    assert np.allclose(path.sample(path.times_s[1])[0], [1, 0, 0])
    assert np.allclose(path.sample(path.times_s[1])[1], 0)
    assert np.allclose(path.sample(path.t_end_s + 1)[0], [1, 1, np.pi / 2])


def test_compliance_filter_is_moving_average_plus_lead():
    f = ComplianceFilter(1, window=4, lead_gain=0.5)
    outputs = [float(f(np.array([x]))[0]) for x in (0.0, 0.0, 0.0, 0.0, 4.0, 4.0)]
    # After the step to 4: average of the last four (0,0,0,4) = 1, plus 0.5 × (4 − 0) = 3.
    assert outputs[4] == pytest.approx(1.0 + 2.0)
    assert outputs[5] == pytest.approx(2.0 + 0.0)
    state = f.state()
    g = ComplianceFilter(1, window=4, lead_gain=0.5)
    g.set_state(state)
    assert float(g(np.array([4.0]))[0]) == float(f(np.array([4.0]))[0])


def test_torque_mapper_is_piecewise_linear_and_saturates():
    m = TorqueMapper(np.array([10.0, 2.0]))
    assert np.allclose(m(np.array([5.0, -1.0])), [0.5, -0.5])
    assert np.allclose(m(np.array([50.0, -9.0])), [1.0, -1.0])
    dead = TorqueMapper(np.array([10.0]), ((-1, -1), (-0.01, -0.1), (0.01, 0.1), (1, 1)))
    assert dead(np.array([0.5]))[0] == pytest.approx(0.1 + (0.05 - 0.01) / 0.99 * 0.9)
    assert dead.torque_of(dead(np.array([3.0])))[0] == pytest.approx(3.0)
    with pytest.raises(ValueError):
        TorqueMapper(np.array([1.0]), ((-1, 1), (1, -1)))


@pytest.mark.parametrize("solver", ["daqp", "proxqp", "daqp-direct"])
def test_arm_qp_satisfies_the_dynamics_and_the_torque_bounds(solver):
    rng = np.random.default_rng(0)
    n = 7
    J = rng.normal(size=(6, n)) * 0.3
    A = rng.normal(size=(n, n))
    M_aa = A @ A.T * 0.05 + 0.1 * np.eye(n)
    h = rng.normal(size=n)
    limits = np.full(n, 5.0)
    qp = ArmInverseDynamicsQP(limits, solver=solver)
    res = qp.solve(J, np.zeros(6), np.array([0.5, 0, 0, 0, 0, 0]), np.zeros(n), M_aa, h,
                   np.full(n, -100.0), np.full(n, 100.0))
    assert res.success
    tol = 1e-4   # proxqp's default accuracy; daqp is exact to round-off
    assert np.allclose(M_aa @ res.qdd + h, res.tau, atol=tol)        # M q̈ + h = τ
    assert np.all(np.abs(res.tau) <= limits + tol)
    # A task that needs more torque than allowed: the bound holds and the task gives way.
    big = qp.solve(J, np.zeros(6), np.array([500.0, 0, 0, 0, 0, 0]), np.zeros(n), M_aa, h,
                   np.full(n, -400.0), np.full(n, 400.0))
    assert np.all(np.abs(big.tau) <= limits + tol)


def test_direct_daqp_and_qpsolvers_agree():
    rng = np.random.default_rng(1)
    n = 7
    args = (rng.normal(size=(6, n)) * 0.3, rng.normal(size=6), rng.normal(size=6), rng.normal(size=n),
            np.eye(n) * 0.2, rng.normal(size=n), np.full(n, -50.0), np.full(n, 50.0))
    a = ArmInverseDynamicsQP(np.full(n, 25.0), solver="daqp-direct").solve(*args)
    b = ArmInverseDynamicsQP(np.full(n, 25.0), solver="daqp").solve(*args)
    assert np.allclose(a.tau, b.tau, atol=1e-8) and np.allclose(a.qdd, b.qdd, atol=1e-8)


def test_unknown_qp_solver_is_refused():
    with pytest.raises(ValueError, match="not installed"):
        ArmInverseDynamicsQP(np.ones(7), solver="no-such-solver")


def test_ik_reaches_a_pose_in_front_of_the_robot():
    pm = M.build_pinocchio()
    q = pin.neutral(pm)
    arm = np.array([pm.joints[pm.getJointId(n)].idx_q for n in M.ARM_JOINTS["right"]])
    ik = ArmIK(pm, M.PALM_BODY["right"], arm, arm)
    data = pm.createData()
    pin.framesForwardKinematics(pm, data, q)
    start = data.oMf[pm.getFrameId(M.PALM_BODY["right"])]
    target = pin.SE3(start.rotation, start.translation + np.array([0.03, -0.02, 0.05]))
    result = ik.solve(q, target)
    assert result.converged and result.position_error_m < 0.004
    far = pin.SE3(start.rotation, start.translation + np.array([1.0, 0.0, 0.0]))
    assert not ik.solve(q, far).converged


def test_planner_goes_around_the_table():
    floor = FloorMap()
    table = LOCATIONS["table"]
    start = np.array([table.center_xy_m[0] - 1.0, 0.0])
    goal = np.array([table.center_xy_m[0] + 1.0, 0.0])
    path = floor.plan(start, goal)
    assert path is not None and len(path) > 2
    for a, b in zip(path[:-1], path[1:]):
        assert floor.segment_free(a, b)
    assert not floor.is_free(np.array(table.center_xy_m))
