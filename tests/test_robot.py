"""Gen3 description, Pinocchio kinematics against MuJoCo, IK."""

import numpy as np
import pytest

from shared.robot import description as gen3
from shared.robot.kinematics import Gen3Kinematics

HOME = np.array([0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2])


@pytest.fixture(scope="module")
def kin():
    return Gen3Kinematics(base_to_world=np.eye(4))


def test_committed_urdf_is_the_generated_one():
    assert gen3.URDF_PATH.read_text() == gen3.build_urdf()


def test_zero_pose_matches_kinova_published_height(kin):
    flange = kin.fk(np.zeros(7), frame=gen3.FLANGE_LINK)
    # Sum of the published offsets along the vertical chain at q = 0.
    assert flange[:3, 3] == pytest.approx([0.0, -0.0248501, 1.187385], abs=1e-6)


def test_limits_from_the_description(kin):
    # The Gen3 user guide's limits (ros_kortex: "Fix joint limits pertaining to Gen3 Manuals").
    assert kin.upper[1] == pytest.approx(2.24) and kin.upper[3] == pytest.approx(2.57)
    assert kin.upper[5] == pytest.approx(2.09) and kin.upper[0] >= 50
    np.testing.assert_allclose(kin.lower, -kin.upper)
    np.testing.assert_allclose(kin.velocity_limits, [1.3963] * 4 + [1.2218] * 3)
    # Link masses, shoulder to bracelet (the bracelet body also carries the flange and gripper, fixed to it).
    masses = [kin.model.inertias[i].mass for i in range(1, 8)]
    np.testing.assert_allclose(masses[:6], [1.377, 1.164, 1.164, 0.930, 0.678, 0.678], rtol=1e-6)
    assert masses[6] > 0.5


def test_pinocchio_fk_agrees_with_mujoco_bodies():
    from shared.sim.world import SimConfig, SimWorld

    world = SimWorld(SimConfig())
    kin = Gen3Kinematics(base_to_world=world.base_transform)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = np.clip(rng.uniform(-3, 3, 7), kin.lower, kin.upper)
        world.reset(q)
        frames = kin.all_frames(q)
        for name in gen3.LINK_NAMES[1:] + [gen3.FLANGE_LINK, gen3.TCP_LINK]:
            mj = world.body_pose(name)
            pin_pose = frames[name]
            assert np.abs(mj[:3, 3] - pin_pose[:3, 3]).max() < 1e-6, name
            assert np.abs(mj[:3, :3] - pin_pose[:3, :3]).max() < 1e-6, name


def test_jacobian_matches_finite_differences(kin):
    q = HOME + 0.1
    j = kin.jacobian(q)
    eps = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = eps
        dp = (kin.fk(q + dq)[:3, 3] - kin.fk(q - dq)[:3, 3]) / (2 * eps)
        np.testing.assert_allclose(j[:3, i], dp, atol=1e-6)


def test_ik_reaches_random_reachable_poses(kin):
    rng = np.random.default_rng(7)
    results = []
    for _ in range(60):
        q_true = np.clip(HOME + rng.normal(0, 0.5, 7), kin.lower, kin.upper)
        target = kin.fk(q_true)
        res = kin.ik(target, HOME)
        results.append(res.success)
        if res.success:
            reached = kin.fk(res.q)
            assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-3
            rot_err = np.arccos(np.clip((np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))
            assert rot_err < 0.01
            assert kin.within_limits(res.q)
        else:
            assert res.message and res.position_error_m + res.rotation_error_rad > 1e-4
    assert np.mean(results) >= 0.97


def test_ik_reports_unreachable_targets(kin):
    target = np.eye(4)
    target[:3, 3] = [1.5, 0.0, 0.4]  # beyond the 0.9 m reach
    res = kin.ik(target, HOME)
    assert not res.success and "not reached" in res.message and res.position_error_m > 0.4
    with pytest.raises(ValueError, match="^IK target must be a finite 4×4 transform$"):
        kin.ik(np.full((4, 4), np.nan), HOME)


def test_unwrapping_keeps_the_turns_of_continuous_joints_only():
    from shared.robot.angles import CONTINUOUS, JointUnwrapper, hardware_offsets, nearest_turn

    assert CONTINUOUS.tolist() == [True, False, True, False, True, False, True]
    u = JointUnwrapper()
    deg = np.array([179.0, 340.0, 0.0, 200.0, 359.0, 20.0, 90.0])  # as Kortex reports: 0…360
    q = u.update(np.radians(deg))
    assert q[0] == pytest.approx(np.radians(179)) and q[1] == pytest.approx(np.radians(-20))
    assert q[3] == pytest.approx(np.radians(-160)) and q[4] == pytest.approx(np.radians(-1))
    deg[0], deg[4] = 181.0, 1.0  # joint 1 through ±π, joint 5 through 0/360
    q2 = u.update(np.radians(deg))
    assert q2[0] == pytest.approx(np.radians(181)) and q2[4] == pytest.approx(np.radians(1))
    for _ in range(3):  # a whole turn in small steps is a whole turn
        deg[0] = (deg[0] + 120.0) % 360.0
        q3 = u.update(np.radians(deg))
    assert q3[0] == pytest.approx(np.radians(181 + 360))
    # The same configuration without an extra turn; a trajectory's hardware start in ±π.
    ref = np.array([3.1, 0.3, 0, 0, 0, 0, 0])
    goal = ref + np.array([-2 * np.pi + 0.1, 0, 4 * np.pi, 0, 0, 0, 0])
    assert nearest_turn(goal, ref) == pytest.approx(ref + np.array([0.1, 0, 0, 0, 0, 0, 0]))
    off = hardware_offsets(np.array([3.3, 0.3, -7.0, 0, 0, 0, 0]))
    assert off == pytest.approx([2 * np.pi, 0, -2 * np.pi, 0, 0, 0, 0])


def test_resampling_at_1_ms_keeps_the_checked_path_and_its_limits():
    from shared.robot.trajectory import joint_move, resample

    v = np.array(gen3.VELOCITY_LIMITS_RAD_S)
    traj = joint_move(np.zeros(7), np.array([1.0, 0.5, 0, 0, 0, 0, -0.3]), v, np.full(7, 2.8))
    t, q, dq, ddq = resample(traj, 0.001)
    assert t[0] == 0 and np.allclose(np.diff(t), 0.001) and t[-1] == pytest.approx(traj.duration_s)
    assert q[0] == pytest.approx(traj.q_rad[0]) and q[-1] == pytest.approx(traj.q_rad[-1])
    linear = np.array([traj.sample(x) for x in t])
    assert np.abs(q - linear).max() < 1e-4  # on the path the safety layer checked
    assert (np.abs(dq) <= v * 1.01).all() and (np.abs(ddq) <= 2.8 * 1.1).all()
    assert np.abs(np.diff(q, axis=0) / 0.001 - dq[:-1]).max() < 0.01  # velocities match the positions


def test_a_bent_joint_path_is_timed_within_the_acceleration_limit_the_safety_layer_checks():
    """A TCP line's IK waypoints bend in joint space; the timing must fit what SafetyMonitor samples."""
    from shared.robot.safety import SafetyLimits, SafetyMonitor
    from shared.robot.trajectory import retime_path, sampled_acceleration

    kin = Gen3Kinematics()
    q0 = np.array([0.0, 0.3, 0.0, 1.6, 0.0, 1.0, 0.0])
    # 40 waypoints: 20 mrad steps of joint 5, then a sharp turn into joint 6.
    path = [q0 + np.r_[0, 0, 0, 0, 0.02 * k, 0, 0] for k in range(20)]
    path += [path[-1] + np.r_[0, 0, 0, 0, 0, 0.02 * k, 0] for k in range(1, 21)]
    limits = SafetyLimits()
    traj = retime_path(np.array(path), kin.velocity_limits, np.full(7, limits.acceleration_rad_s2),
                       speed_scale=0.7)
    peak = sampled_acceleration(traj.times_s, traj.q_rad).max(0)
    assert (peak <= 0.7 * limits.acceleration_rad_s2 + 1e-9).all(), peak
    np.testing.assert_allclose(traj.q_rad[-1], path[-1])
    SafetyMonitor(kin, limits).check_trajectory(traj, q0)  # raises on an over-limit tick
