"""The safety layer's refusals, one reason at a time: a link or the fingertips below the table plane while the
workspace box and the base keep-out would let them pass, every reason `check_pose` has, and measured joint
readings that are not finite (NaN, ±inf) reaching the controller: faulted, the e-stop latched, and nothing but
an already checked configuration ever sent to the joints."""

from __future__ import annotations

import numpy as np
import pytest

from shared.robot import description as gen3
from shared.robot.backend import ArmBackend, MeasuredState
from shared.robot.controller import ArmController
from shared.robot.kinematics import Gen3Kinematics
from shared.robot.mount import ArmMount
from shared.robot.primitives import top_down_pose
from shared.robot.safety import TOOL_FRAMES, SafetyError, SafetyLimits, SafetyMonitor, StateFault, StateMonitor
from shared.robot.trajectory import JointTrajectory, joint_move

HOME = np.array([0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2])
# The arm reaching forward and down: the second wrist link 4 mm under the table top, 0.4 m from the base axis,
# every other frame (the tool frames included) above the table; the workspace floor is 1 cm under the table.
# Joint 6 within the Gen3's ±2.09 rad (the wrist link's height does not depend on it).
WRIST_UNDER_TABLE = np.array([0.35, 1.515, 3.07, -1.65, -0.39, -2.08, 2.24])
WRIST_ON_TABLE = WRIST_UNDER_TABLE - np.eye(7)[1] * 0.03  # joint 2 a little less: the same wrist 8 mm above
NOT_FINITE = [np.nan, np.inf, -np.inf]


@pytest.fixture(scope="module")
def kin():
    return Gen3Kinematics(mount=ArmMount())


@pytest.fixture(scope="module")
def monitor(kin):
    return SafetyMonitor(kin)


def _reach() -> float:
    return gen3.GRIPPER_BASE_LENGTH_M + gen3.FINGER_LENGTH_M - gen3.TCP_OFFSET_M


# -- configurations: a link frame, then the fingertips, below the table ----------------------------------------
def test_a_link_below_the_table_inside_the_workspace_and_away_from_the_base_is_refused(kin, monitor):
    lim = monitor.limits
    frames = kin.all_frames(WRIST_UNDER_TABLE)
    p = frames["spherical_wrist_2_link"][:3, 3]
    # What makes this the table check's refusal and no other's: inside the box, below the table, off the base.
    assert np.all(p >= np.asarray(lim.workspace_min_m)) and np.all(p <= np.asarray(lim.workspace_max_m)), p
    assert lim.table_z_m - 0.01 < p[2] < lim.table_z_m, p
    assert np.hypot(*(p[:2] - np.asarray(kin.mount.xyz_m[:2]))) > 2 * lim.base_keepout_radius_m, p
    assert all(frames[t][2, 3] > lim.table_z_m + lim.table_clearance_m for t in TOOL_FRAMES)
    refusal = r"^spherical_wrist_2_link would go below the table plane \(z = -0\.00\d m\)$"
    with pytest.raises(SafetyError, match=refusal):
        monitor.check_configuration(WRIST_UNDER_TABLE)
    # The control: 3 cm less on joint 2 lifts the wrist just above the table, and the same arm is accepted.
    assert 0 < kin.all_frames(WRIST_ON_TABLE)["spherical_wrist_2_link"][2, 3] < 0.01
    monitor.check_configuration(WRIST_ON_TABLE)


def test_links_near_the_base_may_sit_below_the_table_plane_others_may_not(kin):
    """A table 5 cm above the mount: the base and shoulder frames are under it inside the keep-out (allowed);
    without the keep-out the base frame itself is refused, by the table check (the workspace box allows it)."""
    raised = SafetyMonitor(kin, SafetyLimits(table_z_m=0.05))
    assert kin.all_frames(HOME)["base_link"][2, 3] < 0.05
    raised.check_configuration(HOME)
    no_keepout = SafetyMonitor(kin, SafetyLimits(table_z_m=0.05, base_keepout_radius_m=0.0))
    with pytest.raises(SafetyError, match=r"^base_link would go below the table plane \(z = 0\.000 m\)$"):
        no_keepout.check_configuration(HOME)


def test_fingertips_below_the_table_are_refused_while_every_frame_is_above_it(kin, monitor):
    lim = monitor.limits
    tcp_z = lim.table_z_m + lim.table_clearance_m + 0.005  # the TCP above its clearance, the tips 2 cm below it
    res = kin.ik(top_down_pose([-0.1, 0.0, tcp_z]), HOME)
    assert res.success, res.message
    frames = kin.all_frames(res.q)
    floor = {n: lim.table_z_m + (lim.table_clearance_m if n in TOOL_FRAMES else 0.0) for n in frames}
    assert all(pose[2, 3] >= floor[n] for n, pose in frames.items()), {n: p[2, 3] for n, p in frames.items()}
    assert tcp_z - _reach() < lim.table_z_m
    with pytest.raises(SafetyError, match=r"^the fingertips would go below the table plane \(z = -0\.010 m\)$"):
        monitor.check_configuration(res.q)
    # The control: 2 cm higher the tips are on the table top, and the configuration passes.
    ok = kin.ik(top_down_pose([-0.1, 0.0, tcp_z + 0.02]), res.q)
    assert ok.success
    monitor.check_configuration(ok.q)


# -- check_pose: every refusal it has ---------------------------------------------------------------------
GOOD_POSE = top_down_pose([0.0, 0.0, 0.2])


def _with(pose, **changes) -> np.ndarray:
    out = np.array(pose, dtype=float, copy=True)
    for where, value in changes.items():
        out[tuple(int(c) for c in where[1:])] = value
    return out


@pytest.mark.parametrize("bad", NOT_FINITE)
def test_check_pose_refuses_non_finite_values(monitor, bad):
    with pytest.raises(SafetyError, match=r"^pose contains NaN or inf$"):
        monitor.check_pose(_with(GOOD_POSE, e03=bad))


@pytest.mark.parametrize("shape", [(3, 4), (4, 3), (16,), (1, 4, 4)])
def test_check_pose_refuses_a_pose_that_is_not_4x4(monitor, shape):
    with pytest.raises(SafetyError, match=r"^pose must be 4×4$"):
        monitor.check_pose(np.zeros(shape))


@pytest.mark.parametrize("what", ["bottom row", "scaled", "sheared", "mirrored"])
def test_check_pose_refuses_a_pose_that_is_not_rigid(monitor, what):
    pose = np.array(GOOD_POSE, copy=True)
    if what == "bottom row":
        pose[3] = [0, 0, 0.1, 1]
    elif what == "scaled":
        pose[:3, :3] *= 1.01
    elif what == "sheared":
        pose[0, 1] += 0.01
    else:  # orthonormal, determinant −1: a reflection no arm can take
        pose[:3, 2] *= -1
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3))
    with pytest.raises(SafetyError, match=r"^pose is not a rigid transform$"):
        monitor.check_pose(pose)


def test_check_pose_refuses_a_target_below_the_table_clearance(monitor):
    lim = monitor.limits
    just_below = lim.table_z_m + lim.table_clearance_m - 1e-4
    with pytest.raises(SafetyError, match=r"^target z = 0\.005 m is below the table plane$"):
        monitor.check_pose(top_down_pose([0.0, 0.0, just_below]))
    with pytest.raises(SafetyError, match=r"^target z = -0\.200 m is below the table plane$"):
        monitor.check_pose(top_down_pose([0.0, 0.0, -0.2]))  # under the workspace floor too: the table says so
    monitor.check_pose(top_down_pose([0.0, 0.0, lim.table_z_m + lim.table_clearance_m + 1e-4]))


@pytest.mark.parametrize("xyz", [(0.71, 0.0, 0.2), (-0.96, 0.0, 0.2), (0.0, 0.76, 0.2), (0.0, -0.76, 0.2),
                                 (0.0, 0.0, 1.31)])
def test_check_pose_refuses_a_target_outside_the_workspace_box(monitor, xyz):
    with pytest.raises(SafetyError, match=r"^target \[.*\] outside the workspace box$"):
        monitor.check_pose(top_down_pose(list(xyz)))


def test_check_pose_accepts_a_rigid_target_inside_the_box(monitor):
    monitor.check_pose(GOOD_POSE)
    turned = np.array(GOOD_POSE, copy=True)
    c, s = np.cos(0.7), np.sin(0.7)
    turned[:3, :3] = turned[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    monitor.check_pose(turned)


# -- measured state that is not finite ------------------------------------------------------------------
class ScriptedArm(ArmBackend):
    """A position-controlled arm that reaches each target at once; its clock advances with `advance`.
    `corrupt(value, from_read=k)` makes joint 3 read `value` from the k-th read on. Everything sent is kept
    (joint targets in `sent`, gripper openings in `gripper`)."""

    def __init__(self, q0):
        self.q = np.array(q0, dtype=float)
        self.t = 0.0
        self.reads = 0
        self.sent: list[np.ndarray] = []
        self.gripper: list[float] = []
        self.bad_from: int | None = None
        self.bad_value = np.nan

    def corrupt(self, value: float, from_read: int) -> None:
        self.bad_value, self.bad_from = value, from_read

    def read(self) -> MeasuredState:
        self.reads += 1
        q = self.q.copy()
        if self.bad_from is not None and self.reads >= self.bad_from:
            q[2] = self.bad_value
        return MeasuredState(q, np.zeros(7), 0.0, self.t)

    def send_joint_target(self, q_rad) -> None:
        q = np.array(q_rad, dtype=float)
        self.sent.append(q)
        self.q = q

    def send_gripper(self, opening_m: float) -> None:
        self.gripper.append(float(opening_m))

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


def _controller(kin, q0=HOME):
    arm = ScriptedArm(q0)
    # The controller's clock is the arm's: the watchdog and the state timeout see simulated time only.
    return arm, ArmController(arm, kin, clock=lambda: arm.t)


@pytest.mark.parametrize("bad", NOT_FINITE)
def test_the_state_monitor_faults_a_non_finite_reading_and_never_takes_it_as_reference(bad):
    sm = StateMonitor(np.array(gen3.VELOCITY_LIMITS_RAD_S), SafetyLimits())
    sm.check(HOME, 0.0)
    q = HOME.copy()
    q[4] = bad
    with pytest.raises(StateFault, match=r"^measured joint positions are not 7 finite values"):
        sm.check(q, 0.01)
    # The reference is still the believed reading: a jump from it is measured from HOME, not from the fault.
    with pytest.raises(StateFault, match=r"^measured joint 1 jumped 0\.500 rad in 20 ms"):
        sm.check(HOME + np.eye(7)[0] * 0.5, 0.02)
    sm.check(HOME + np.eye(7)[0] * 0.01, 0.02)


@pytest.mark.parametrize("bad", NOT_FINITE)
def test_safety_checks_refuse_non_finite_targets_positions_and_times(kin, monitor, bad):
    q = HOME.copy()
    q[6] = bad
    with pytest.raises(SafetyError, match=r"^joint target contains NaN or inf$"):
        monitor.check_configuration(q)
    traj = joint_move(HOME, HOME + np.eye(7)[0] * 0.05, monitor.velocity_limits, np.full(7, 2.8))
    with pytest.raises(SafetyError, match=r"^current position contains NaN or inf$"):
        monitor.check_trajectory(traj, q)
    broken = JointTrajectory(traj.times_s.copy(), traj.q_rad.copy())
    broken.q_rad[len(broken.q_rad) // 2, 1] = bad
    with pytest.raises(SafetyError, match=r"^trajectory contains NaN or inf$"):
        monitor.check_trajectory(broken, HOME)
    late = JointTrajectory(traj.times_s.copy(), traj.q_rad.copy())
    late.times_s[-1] = bad
    with pytest.raises(SafetyError, match=r"^trajectory times contains NaN or inf$"):
        monitor.check_trajectory(late, HOME)
    monitor.check_trajectory(traj, HOME)  # the control: the same trajectory, finite, passes


@pytest.mark.parametrize("bad", NOT_FINITE)
def test_a_non_finite_reading_at_rest_latches_the_estop_and_no_motion_starts(kin, bad):
    arm, ctl = _controller(kin)
    ctl.tick()  # a good first reading
    arm.corrupt(bad, from_read=arm.reads + 1)
    ctl.tick()
    assert ctl.estop.engaged and ctl.estop.source == "state monitor"
    assert not ctl.trusted and "not 7 finite values" in ctl.fault
    goal = HOME + np.eye(7)[0] * 0.2
    with pytest.raises(SafetyError, match=r"^e-stop engaged \(state fault: measured joint positions are not 7 finite"):
        ctl.move_joints(goal)
    # The operator re-arms, the reading is still not finite: the next motion faults again before any target.
    ctl.clear_estop("operator (test)")
    with pytest.raises(SafetyError, match=r"^measured state is not trusted \(measured joint positions are not 7"):
        ctl.move_joints(goal)
    assert ctl.estop.engaged
    ctl.tick()
    # What reached the joints: at most holds at the last believed configuration, never the goal, never NaN.
    assert all(np.isfinite(q).all() for q in arm.sent), arm.sent
    assert all(np.allclose(q, HOME) for q in arm.sent), arm.sent


@pytest.mark.parametrize("bad", NOT_FINITE)
def test_a_non_finite_reading_during_a_motion_stops_it_at_the_last_checked_target(kin, bad):
    arm, ctl = _controller(kin)
    goal = HOME + np.eye(7)[0] * 0.3
    monitor = ctl.safety
    arm.corrupt(bad, from_read=12)
    rep = ctl.move_joints(goal)
    assert not rep.completed and rep.reason.startswith("e-stop: state fault: measured joint positions are not 7")
    assert ctl.estop.engaged and not ctl.trusted
    sent = np.array(arm.sent)
    assert 3 < len(sent) < 20, len(sent)  # it moved, then stopped within a tick of the bad reading
    assert np.isfinite(sent).all()
    for q in sent:
        monitor.check_configuration(q)  # every target had passed the safety layer
    np.testing.assert_array_equal(sent[-1], sent[-2])  # the stop: a hold at the last target sent, nothing new
    assert np.abs(sent[-1] - goal).max() > 0.1  # nowhere near the goal: the motion did not go on
    n = len(arm.sent)
    for _ in range(5):
        arm.advance(0.01)
        ctl.tick()
    assert len(arm.sent) == n  # held once; idle ticks with the bad reading send nothing more


# -- a failure while stopping ---------------------------------------------------------------------------------
class _BrokenLink(ScriptedArm):
    """Joint targets raise from the `fail_from`-th on (the link died mid-motion), so the checked hold after the
    failure raises too; `halt`, the backend's own stop without a target, still works and is counted."""

    def __init__(self, q0, fail_from: int):
        super().__init__(q0)
        self.fail_from, self.halts = fail_from, 0

    def send_joint_target(self, q_rad) -> None:
        if len(self.sent) + 1 >= self.fail_from:
            raise ConnectionError("link lost")
        super().send_joint_target(q_rad)

    def halt(self) -> None:
        self.halts += 1


def test_a_motion_whose_stop_fails_too_ends_in_the_backends_halt_and_the_error_is_raised(kin):
    arm = _BrokenLink(HOME, fail_from=6)
    ctl = ArmController(arm, kin, clock=lambda: arm.t)
    with pytest.raises(ConnectionError, match="link lost"):
        ctl.move_joints(HOME + np.eye(7)[0] * 0.3)
    assert len(arm.sent) == 5 and arm.halts == 1  # the hold at the last target raised: halted instead
    assert not ctl.moving


def test_the_arm_service_stops_through_the_same_path_and_keeps_serving(kin, tmp_path):
    """A backend failure outside a motion (the service's stop command) takes the controller's one path: a
    checked hold, else the backend's halt; the failure is reported and the next step runs."""
    from shared.pipeline.arm import ArmService, ArmServiceConfig

    class Bus:
        def __init__(self):
            self.errors = []

        def subscribe(self, *a, **k):
            pass

        def publish(self, key, msg):
            pass

        def report_error(self, key, message):
            self.errors.append(message)

    arm = _BrokenLink(HOME, fail_from=1)
    bus = Bus()
    service = ArmService(ArmServiceConfig(rig="r", operator_socket=str(tmp_path / "op" / "arm.sock")), bus,
                         backend=arm)
    try:
        service.urgent.set()  # a stop command arrived
        service.step()
        assert arm.halts == 1 and any(e.startswith("stop failed: ConnectionError: link lost") for e in bus.errors), \
            bus.errors
        service.step()  # still serving
    finally:
        service.close()  # the link is still dead: closing halts the arm instead of raising
    assert arm.halts >= 2


# -- a motion ends where it was sent, not where the arm lags behind it ------------------------------------------
class LaggingArm(ScriptedArm):
    """Each joint follows its target as a first-order lag of `tau_s`, as a position-controlled arm trails its
    stream: when the last sample goes out, the arm is still behind it."""

    def __init__(self, q0, tau_s=0.08):
        super().__init__(q0)
        self.target, self.tau_s, self.dq = self.q.copy(), tau_s, np.zeros(7)

    def send_joint_target(self, q_rad) -> None:
        self.sent.append(np.array(q_rad, dtype=float))
        self.target = self.sent[-1]

    def read(self) -> MeasuredState:
        self.reads += 1
        return MeasuredState(self.q.copy(), self.dq.copy(), 0.0, self.t)

    def advance(self, dt_s: float) -> None:
        n = max(1, int(round(dt_s / 0.001)))
        for _ in range(n):
            self.dq = (self.target - self.q) / self.tau_s
            self.q = self.q + self.dq * dt_s / n
        self.t += dt_s


def _lagging(kin, **limits):
    arm = LaggingArm(HOME)
    return arm, ArmController(arm, kin, SafetyLimits(**limits), clock=lambda: arm.t)


def test_a_streamed_motion_is_done_when_the_arm_has_arrived_not_when_the_last_sample_went_out(kin):
    goal = HOME + np.array([0.3, -0.1, 0.2, 0.15, 0.0, 0.1, -0.2])
    arm, ctl = _lagging(kin)
    rep = ctl.move_joints(goal, 0.5)
    assert rep.completed, rep.reason
    assert np.abs(arm.q - goal).max() <= ctl.limits.settle_tolerance_rad
    # Without the settling the same motion ends with the arm still trailing its last target by far more.
    arm, ctl = _lagging(kin, settle_timeout_s=0.0)
    assert ctl.move_joints(goal, 0.5).completed
    assert np.abs(arm.q - goal).max() > 3 * ctl.limits.settle_tolerance_rad


def test_settling_keeps_every_tick_check_and_ends_on_its_timeout(kin):
    goal = HOME + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    # An e-stop while the arm settles ends the motion as a stop, not as done.
    arm, ctl = _lagging(kin)
    n_stream = len(joint_move(HOME, goal, ctl.safety.velocity_limits, np.full(7, ctl.limits.acceleration_rad_s2),
                              speed_scale=0.5).q_rad)
    ticks = [0]

    def on_tick(_state):
        ticks[0] += 1
        if ticks[0] == n_stream + 2:
            ctl.engage_estop("operator", "test")

    rep = ctl.move_joints(goal, 0.5, on_tick=on_tick)
    assert not rep.completed and rep.reason.startswith("e-stop")
    assert ticks[0] > n_stream  # it was the settling that heard it
    # An arm that never gets there (a lag far slower than the timeout) does not hold the motion up for ever.
    arm, ctl = _lagging(kin, settle_timeout_s=0.3)
    arm.tau_s = 50.0
    t0 = arm.t
    rep = ctl.move_joints(goal, 0.5)
    assert rep.completed
    streamed = arm.t - t0
    arm2, ctl2 = _lagging(kin, settle_timeout_s=0.0)
    arm2.tau_s = 50.0
    ctl2.move_joints(goal, 0.5)
    assert 0.25 <= streamed - arm2.t <= 0.35
