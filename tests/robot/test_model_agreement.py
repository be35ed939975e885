"""MuJoCo and Pinocchio load the same URDF and must agree on where the robot's parts are."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from ctm_mcp.robot import model as M

FRAMES = ("left_hand_palm_link", "right_hand_palm_link", "head_link", "d435_link",
          "left_ankle_roll_link", "right_ankle_roll_link")


@pytest.fixture(scope="module")
def models():
    mj = M.robot_spec().compile()
    pm = M.build_pinocchio()
    jmap = M.build_joint_map(mj, pm)
    M.apply_armature(pm, mj, jmap)
    return mj, pm, jmap


def test_every_robot_joint_is_mapped_by_name(models):
    mj, pm, jmap = models
    assert len(jmap.names) == pm.nv == 46
    assert jmap.names[:3] == M.BASE_JOINTS
    for name, qadr in zip(jmap.names, jmap.mj_q):
        assert mj.joint(name).qposadr[0] == qadr
        assert mj.actuator(int(jmap.mj_actuator[list(jmap.names).index(name)])).name == name


def test_forward_kinematics_agree_within_a_micrometre(models):
    mj, pm, jmap = models
    data, pdata = mujoco.MjData(mj), pm.createData()
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(25):
        for j in range(mj.njnt):
            lo, hi = mj.jnt_range[j] if mj.jnt_limited[j] else (-2.0, 2.0)
            data.qpos[mj.jnt_qposadr[j]] = rng.uniform(lo, hi)
        mujoco.mj_kinematics(mj, data)
        q = jmap.mj_to_pin_q(data.qpos, np.zeros(pm.nq))
        pin.framesForwardKinematics(pm, pdata, q)
        for frame in FRAMES:
            p_pin = pdata.oMf[pm.getFrameId(frame)].translation
            p_mj = data.xpos[mj.body(frame).id]
            worst = max(worst, float(np.abs(p_pin - p_mj).max()))
    assert worst < 1e-6


def test_mass_matrix_and_bias_forces_agree(models):
    mj, pm, jmap = models
    data, pdata = mujoco.MjData(mj), pm.createData()
    rng = np.random.default_rng(3)
    data.qpos[:] = rng.uniform(-0.5, 0.5, mj.nq)
    data.qvel[:] = rng.normal(size=mj.nv)
    mujoco.mj_forward(mj, data)
    q = jmap.mj_to_pin_q(data.qpos, np.zeros(pm.nq))
    v = jmap.mj_to_pin_v(data.qvel, np.zeros(pm.nv))
    M_mj = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, data, M_mj)
    M_pin = pin.crba(pm, pdata, q)
    assert np.allclose(M_mj[np.ix_(jmap.mj_v, jmap.mj_v)], M_pin[np.ix_(jmap.pin_v, jmap.pin_v)], atol=1e-10)
    h_pin = pin.nonLinearEffects(pm, pdata, q, v)
    assert np.allclose(data.qfrc_bias[jmap.mj_v], h_pin[jmap.pin_v], atol=1e-9)


def test_motors_carry_the_urdf_effort_limits(models):
    mj, _, _ = models
    assert mj.actuator("right_elbow_joint").gear[0] == pytest.approx(25.0)
    assert mj.actuator("right_wrist_pitch_joint").gear[0] == pytest.approx(5.0)
    assert mj.actuator("right_hand_index_0_joint").gear[0] == pytest.approx(1.4)
    assert all(mj.actuator_ctrlrange[a].tolist() == [-1.0, 1.0] for a in range(mj.nu))
    assert mj.opt.timestep <= 0.002   # control at 500 Hz or faster


def test_touch_sensors_and_head_camera_exist(models):
    mj, _, _ = models
    touch = [mj.sensor(s).name for s in range(mj.nsensor) if mj.sensor_type[s] == mujoco.mjtSensor.mjSENS_TOUCH]
    assert len(touch) == 8 and "right_hand_palm_link_touch" in touch and "left_hand_index_1_link_touch" in touch
    assert mj.camera("head").id >= 0
