"""Robot model facts (DESIGN.md numbers) and variant construction."""

import jax
import mujoco
import numpy as np
import pytest

from mjx_fable import robot


@pytest.fixture(scope="module")
def model():
    return robot.load_model()


def test_masses_and_geometry_match_design(model):
    assert mujoco.mj_getTotalmass(model) == pytest.approx(1.31, abs=1e-9)
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[torso] == pytest.approx(0.87)
    np.testing.assert_allclose(model.body_inertia[torso], [0.00271, 0.00312, 0.00415])
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    for leg, (sx, sy) in zip(robot.LEGS, [(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        hip = d.xanchor[model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_leg")]]
        foot = d.geom_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")]
        np.testing.assert_allclose(hip, [sx * 0.055, sy * 0.1445, 0.1107 - 0.0457], atol=1e-9)
        np.testing.assert_allclose(foot, [sx * 0.055, sy * 0.1445, robot.FOOT_HALF], atol=1e-9)


def test_hips_are_torque_motors_with_paper_limits(model):
    assert model.nu == 4
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-1.56, 1.56]] * 4)
    idx = robot.robot_index(model)
    np.testing.assert_allclose(model.dof_damping[idx.hip_dof], 0.15)
    np.testing.assert_allclose(model.dof_frictionloss[idx.hip_dof], 0.1)
    np.testing.assert_allclose(idx.joint_high, np.pi / 2)  # radians, not degrees


def test_positive_hip_angle_swings_every_foot_forward(model):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    idx = robot.robot_index(model)
    feet = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f) for f in robot.FEET]
    mujoco.mj_kinematics(model, d)
    x0 = d.geom_xpos[feet, 0].copy()
    d.qpos[idx.hip_qpos] = 0.3
    mujoco.mj_kinematics(model, d)
    assert np.all(d.geom_xpos[feet, 0] - x0 > 0.01)


def test_fixed_joint_angle_option_turns_the_legs_out():
    m = robot.load_model(robot.RobotConfig(fixed_joint_deg=30.0))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    lf = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "lf_foot")]
    rf = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "rf_foot")]
    out = robot.LEG_LENGTH * np.cos(np.radians(30.0))
    assert lf[1] == pytest.approx(0.1445 + out, abs=1e-9) and rf[1] == pytest.approx(-0.1445 - out, abs=1e-9)
    assert lf[2] == pytest.approx(robot.FOOT_HALF, abs=1e-9)  # standing height follows the angle
    with pytest.raises(ValueError, match="robot.fixed_joint_deg"):
        robot.RobotConfig(fixed_joint_deg=120.0)


def test_grid_is_robot_major_and_random_robots_in_paper_ranges():
    damping, noise = robot.random_robots(jax.random.key(0), 15)
    assert damping.shape == noise.shape == (15,)
    assert float(damping.min()) >= 0.08 and float(damping.max()) <= 0.25
    assert float(noise.min()) >= 0.0 and float(noise.max()) <= 0.10
    g = robot.grid(damping, noise, [0.3, 0.5, 0.95])
    assert g.hip_damping.shape == (45,) and g.friction_values.shape == (45, 1)
    np.testing.assert_allclose(g.hip_damping[3:6], damping[1])
    np.testing.assert_allclose(g.friction_values[3:6, 0], [0.3, 0.5, 0.95])
    with pytest.raises(ValueError, match="differ in shape"):
        robot.grid([0.1, 0.2], [0.0], [1.0])


def test_missing_model_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="robot model not found"):
        robot.load_model(path=tmp_path / "nope.xml")
