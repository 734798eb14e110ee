"""The Kortex backend against a strict Kortex test double (tests/fake_kortex: the real module paths and
signatures, messages that reject unknown fields, a simulated Gen3 firmware). Assertions are on the calls the
fake recorded and on what its joints did, not on how fast the test ran: times are the fake's clock, which the
backend under test shares (tests/fake_kortex/fake_gen3.py: FakeClock, blind to the stalls of a loaded
machine), never the wall."""

import concurrent.futures
import importlib
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.robot.backend import TrajectoryRequest
from shared.robot.controller import ArmController
from shared.robot.kinematics import Gen3Kinematics
from shared.robot.safety import SafetyError, SafetyLimits
from shared.robot.trajectory import JointTrajectory, joint_move
from tests.conftest import wait_for

FAKE_DIR = Path(__file__).parent / "fake_kortex"
PASSWORD = "pw-that-must-never-show-up"
USER = "operator"
START_DEG = [10.0, 20.0, 180.0, -120.0, 0.0, -60.0, 90.0]


def _forget_fake_modules():
    for name in list(sys.modules):
        if name in ("fake_gen3", "fakepb") or name == "kortex_api" or name.startswith("kortex_api."):
            del sys.modules[name]


@pytest.fixture
def fake(monkeypatch):
    """The fake kortex_api on sys.path for this test only; yields the fake_gen3 module."""
    monkeypatch.syspath_prepend(str(FAKE_DIR))
    _forget_fake_modules()
    module = importlib.import_module("fake_gen3")
    yield module
    for arm in list(module._REGISTRY.values()):
        arm.shutdown()
    _forget_fake_modules()


@pytest.fixture
def creds(monkeypatch):
    monkeypatch.setenv("D3F_KORTEX_USERNAME", USER)
    monkeypatch.setenv("D3F_KORTEX_PASSWORD", PASSWORD)


@pytest.fixture
def kin():
    return Gen3Kinematics()


class Rig:
    def __init__(self, fake_module):
        self.fake_module = fake_module
        self.backends = []
        self.arms = []

    def arm(self, q_deg=START_DEG, **fake_kw):
        gen3 = self.fake_module.FakeGen3(ip="192.0.2.10", username=USER, password=PASSWORD, q_deg=q_deg, **fake_kw)
        self.arms.append(gen3)
        return gen3

    def backend(self, gen3, **kw):
        from shared.drivers.kortex import KortexArm

        kw.setdefault("limits", SafetyLimits())
        kw.setdefault("clock", gen3.clock)
        # The speeds mode's deadman is the subject of its own test (0.1 s there); elsewhere the longest one
        # allowed, so that a control thread starved by a loaded machine (beside two busy loops it missed
        # 100 ms) does not end a motion before what the test is about.
        kw.setdefault("deadman_s", 0.5)
        b = KortexArm(ip=gen3.ip, **kw)
        self.backends.append(b)
        return b


@pytest.fixture
def rig(fake, creds):
    r = Rig(fake)
    yield r
    for b in r.backends:
        b.close()
    # Whatever the test did: no two frames were ever written at once on a TCP stream (the backend's threads and
    # the SDK's session keep-alive all write on it).
    for gen3 in r.arms:
        assert gen3.interleaved == [], gen3.interleaved


# The controller's own watchdog (a stalled control loop) is the subject of the simulator's tests (test_sim) and
# of the deadman test below; elsewhere here it is long enough that a loaded machine's slow first tick (the
# upload of a long pre-computed trajectory) does not end a motion before what the test is about.
WATCHDOG_S = 1.0


def _controller(b, kin, **limits):
    return ArmController(b, kin, SafetyLimits(**{"watchdog_timeout_s": WATCHDOG_S, **limits}))


def _off(gen3, q_rad) -> float:
    """How far (rad) the fake's joints really are from q (unwrapped; the fake keeps its own turns)."""
    from shared.robot.angles import wrap_to_pi

    return float(np.abs(wrap_to_pi(np.radians(gen3.position()) - q_rad)).max())


def _assert_stopped_after(gen3, t0):
    """After t0 the arm got zero speeds and a Stop, and nothing moves it now."""
    names = [c.method for c in gen3.calls if c.t >= t0]
    assert "Stop" in names, names
    last_motion = max((i for i, c in enumerate(gen3.calls) if c.t >= t0 and (
        c.method == "PlayPreComputedJointTrajectory" or
        (c.method == "SendJointSpeedsCommand" and any(c.detail)))), default=-1)
    after = [c.method for c in gen3.calls[last_motion + 1:]]
    assert "Stop" in after and "SendJointSpeedsCommand" in after, after
    zero = [c for c in gen3.calls[last_motion + 1:] if c.method == "SendJointSpeedsCommand"]
    assert all(not any(c.detail) for c in zero)
    gen3.clock.sleep(0.05)
    assert not gen3.moving


# -- credentials, sessions, start-up ---------------------------------------------------------------------------
def test_missing_credentials_give_a_clear_error_and_nothing_is_opened(fake, monkeypatch, tmp_path):
    from shared.drivers.kortex import KortexArm, KortexCredentialsError

    gen3 = fake.FakeGen3(username=USER, password=PASSWORD)
    monkeypatch.delenv("D3F_KORTEX_USERNAME", raising=False)
    monkeypatch.delenv("D3F_KORTEX_PASSWORD", raising=False)
    with pytest.raises(KortexCredentialsError,
                       match="^no Kortex credentials: D3F_KORTEX_USERNAME and D3F_KORTEX_PASSWORD not set") as err:
        KortexArm(ip=gen3.ip)
    msg = str(err.value)
    assert "D3F_KORTEX_USERNAME" in msg and "D3F_KORTEX_PASSWORD" in msg and "credentials_file" in msg
    assert "no default" in msg.lower()
    # No admin/admin fallback, and the config cannot carry a password (nor can --set on a command line).
    with pytest.raises(KortexCredentialsError, match="not read from the config"):
        KortexArm(ip=gen3.ip, username="admin", password="admin")
    secret = tmp_path / "kortex.secret"
    secret.write_text(f"{USER}:{PASSWORD}\n")
    secret.chmod(0o644)
    with pytest.raises(KortexCredentialsError, match="chmod 600"):
        KortexArm(ip=gen3.ip, credentials_file=str(secret))
    with pytest.raises(KortexCredentialsError, match="cannot be read"):
        KortexArm(ip=gen3.ip, credentials_file=str(tmp_path / "absent"))
    assert gen3.calls == [] and gen3.open_transports == 0
    secret.chmod(0o600)
    arm = KortexArm(ip=gen3.ip, credentials_file=str(secret))
    try:
        assert gen3.sessions_created == {"tcp": 2, "udp": 1}  # commands, the e-stop, feedback
    finally:
        arm.close()


def test_a_failed_session_closes_the_transport(fake, monkeypatch):
    from shared.drivers.kortex import KortexArm, KortexError

    gen3 = fake.FakeGen3(username=USER, password=PASSWORD)
    monkeypatch.setenv("D3F_KORTEX_USERNAME", USER)
    monkeypatch.setenv("D3F_KORTEX_PASSWORD", "wrong-password")
    with pytest.raises(KortexError, match="could not open a Kortex session") as err:
        KortexArm(ip=gen3.ip)
    assert "wrong-password" not in str(err.value)
    assert gen3.open_transports == 0 and gen3.disconnects == 1
    # The command session works but the feedback session fails: both transports are closed again.
    monkeypatch.setenv("D3F_KORTEX_PASSWORD", PASSWORD)
    gen3.fail("CreateSession", lambda: TimeoutError("no answer"), times=None)
    with pytest.raises(KortexError, match=r"^could not open a Kortex session on .*: TimeoutError: no answer$"):
        KortexArm(ip=gen3.ip)
    assert gen3.open_transports == 0
    gen3.failures.clear()
    original = gen3._m_CreateSession

    def udp_fails(router, info):
        if router.transport._kind == "udp":
            raise gen3._server_error("METHOD_FAILED", "udp session refused")
        return original(router, info)

    gen3._m_CreateSession = udp_fails
    with pytest.raises(KortexError, match="feedback"):
        KortexArm(ip=gen3.ip)
    assert gen3.open_transports == 0


def test_startup_sets_single_level_servoing_checks_the_arm_and_logs_the_firmware(rig, caplog):
    from shared.drivers.kortex import KortexError

    caplog.set_level(logging.INFO, logger="d3f.arm.kortex")
    gen3 = rig.arm()  # left in low-level servoing by another program
    b = rig.backend(gen3)
    names = gen3.names("tcp")
    assert names.index("SetServoingMode") < names.index("OnNotificationActionTopic")
    assert {"GetActuatorCount", "GetServoingMode", "GetArmState", "GetFirmwareVersion"} <= set(names)
    assert "Stop" in names  # speeds a previous process left running are stopped before anything else
    assert any("firmware 2.5.2" in r.getMessage() for r in caplog.records)
    assert gen3.servoing_mode == 2  # SINGLE_LEVEL_SERVOING
    # Control calls wait at most 50 ms, set-up calls longer; feedback comes over UDP only.
    assert all(c.timeout_ms <= 50 for c in gen3.calls_of("RefreshFeedback") + gen3.calls_of("Stop"))
    assert all(c.timeout_ms >= 1000 for c in gen3.calls_of("SetServoingMode") + gen3.calls_of("GetArmState"))
    assert {c.channel for c in gen3.calls_of("RefreshFeedback")} == {"udp"}
    b.close()
    gen3.shutdown()
    six = rig.arm(actuators=6)
    with pytest.raises(KortexError, match="6 actuators"):
        rig.backend(six)
    assert six.open_transports == 0


def test_cyclic_feedback_runs_at_100_hz_or_more_and_reports_its_age(rig):
    gen3 = rig.arm()
    b = rig.backend(gen3, feedback_rate_hz=200)
    gen3.clock.sleep(0.5)
    t = np.array([c.t for c in gen3.calls_of("RefreshFeedback")])
    assert len(t) > 20 and np.median(np.diff(t)) <= 0.01
    s = b.read()
    assert s.age_s < 0.05 and s.arm_fault == "" and s.fault == ""
    assert np.allclose(s.q_rad[1], np.radians(20.0)) and np.allclose(s.q_rad[3], np.radians(-120.0))
    gen3.freeze_feedback()
    gen3.clock.sleep(0.3)
    assert b.read().age_s > b.stale_after_s


# -- execution ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("execution", ["trajectory", "speeds"])
def test_every_trajectory_ends_with_the_arm_stopped(rig, kin, execution):
    gen3 = rig.arm()
    b = rig.backend(gen3, execution=execution)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    goals = [q0 + np.array([0.15, 0.05, 0, -0.05, 0, 0.05, 0.1]), q0]
    for goal in goals:
        t0 = gen3.clock()
        rep = ctl.move_joints(goal, speed_scale=0.6)
        assert rep.completed, rep.reason
        _assert_stopped_after(gen3, t0)
        assert _off(gen3, goal) < 0.011  # where the plan ends
    # A stopped motion ends stopped too. The stop comes once the arm is a third of the way (by where the arm is,
    # not by how many control ticks passed: on a loaded host a tick lasts longer and the arm goes further).
    def stop_midway():
        return "stop commanded" if _off(gen3, q0) >= 0.05 else None

    t0 = gen3.clock()
    rep = ctl.move_joints(goals[0], speed_scale=0.6, interrupt=stop_midway)
    assert not rep.completed and rep.reason == "stop commanded"
    _assert_stopped_after(gen3, t0)
    moved = _off(gen3, q0)
    assert 0.05 <= moved < 0.14, moved  # stopped on the way, short of the goal's 0.15


@pytest.mark.parametrize("execution", ["trajectory", "speeds"])
def test_an_exception_mid_trajectory_stops_the_arm(rig, kin, execution):
    gen3 = rig.arm()
    b = rig.backend(gen3, execution=execution)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    goal = q0 + np.array([0.3, 0, 0, 0, 0, 0, 0])
    ticks = [0]

    def explode(state):
        ticks[0] += 1
        if ticks[0] == 20:
            raise RuntimeError("publishing the state failed")

    t0 = gen3.clock()
    with pytest.raises(RuntimeError, match="publishing"):
        ctl.move_joints(goal, speed_scale=0.6, on_tick=explode)
    _assert_stopped_after(gen3, t0)
    assert _off(gen3, q0) < 0.25
    # A Kortex error from the arm itself mid-motion (speeds mode: the next speed command) stops it too.
    if execution == "speeds":
        from kortex_api.Exceptions.KServerException import KServerException

        ticks[0] = 0

        def fail_next(state):
            ticks[0] += 1
            if ticks[0] == 10:
                gen3.fail("SendJointSpeedsCommand", rig.fake_module.server_error("METHOD_FAILED", "injected"))

        t0 = gen3.clock()
        with pytest.raises(KServerException, match="ERROR_DEVICE.* => injected"):
            ctl.move_joints(q0, speed_scale=0.6, on_tick=fail_next)
        _assert_stopped_after(gen3, t0)


def test_a_stalled_control_thread_is_caught_by_the_deadman_within_100_ms(rig, kin):
    gen3 = rig.arm()
    b = rig.backend(gen3, execution="speeds", deadman_s=0.1)
    # The controller's own watchdog is longer, so that the deadman is what catches the stall.
    ctl = _controller(b, kin, watchdog_timeout_s=1.0)
    q0 = b.read().q_rad
    ticks = [0]
    stall = {}

    def stall_at_15(state):
        ticks[0] += 1
        if ticks[0] == 15:
            stall["t"] = gen3.clock()
            gen3.clock.sleep(0.4)  # the control thread stops, with a speed command running on the arm

    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.4, speed_scale=0.8, on_tick=stall_at_15)
    assert not rep.completed and "deadman" in rep.reason
    # On a loaded host the control thread may stall by itself before tick 15: the deadman must catch that
    # stall the same way (judged from the last fresh command, whichever stall it was).
    t_stall = stall.get("t", math.inf)
    fresh = [c for c in gen3.calls_of("SendJointSpeedsCommand") if c.t < t_stall and any(c.detail)]
    last = fresh[-1]
    stop = next(c for c in gen3.calls_of("Stop") if c.t > last.t)
    # Joint speeds persist on the arm until Stop: the deadman stopped it 0.1 s after the last fresh command
    # (with 20 ms for its wake-ups and thread switches), while the control thread was still stalled.
    assert stop.t - last.t <= 0.1 + 0.02, stop.t - last.t
    assert stop.t < t_stall + 0.4
    # The stalled thread woke up to a tripped deadman: no speed command moved the arm again.
    assert not any(any(c.detail) for c in gen3.calls_of("SendJointSpeedsCommand") if c.t > stop.t)
    assert not gen3.moving


def test_a_plan_crossing_pi_on_joint_1_executes_without_a_full_turn(rig, kin):
    for start, delta_rad, execution in ((179.0, 0.1, "trajectory"), (-179.0, -0.1, "trajectory"),
                                        (179.5, 0.05, "speeds"), (359.8, 0.05, "trajectory")):
        q_deg = list(START_DEG)
        q_deg[0] = start
        gen3 = rig.arm(q_deg=q_deg)
        b = rig.backend(gen3, execution=execution)
        ctl = _controller(b, kin)
        q0 = b.read().q_rad
        goal = q0 + np.eye(7)[0] * delta_rad
        n0 = len(gen3.history)
        rep = ctl.move_joints(goal, speed_scale=0.5)
        assert rep.completed, (start, rep.reason)
        path = np.array([q[0] for _, q in gen3.history[n0:]])
        lo, hi = sorted((start, start + np.degrees(delta_rad)))
        assert path.min() > lo - 0.5 and path.max() < hi + 0.5, (start, path.min(), path.max())
        assert abs(gen3.position()[0] - (start + np.degrees(delta_rad))) < 0.6
        assert abs(b.read().q_rad[0] - goal[0]) < 0.011  # the measured, unwrapped angle is the plan's
        b.close()
        gen3.shutdown()


def test_a_trajectory_longer_than_the_arm_plays_is_refused_before_anything_is_sent(rig, kin):
    from shared.drivers.kortex import TrajectoryRejected

    gen3 = rig.arm()
    b = rig.backend(gen3)
    ctl = _controller(b, kin, max_motion_duration_s=60)
    q0 = b.read().q_rad
    with pytest.raises(TrajectoryRejected, match=r"lasts 3\d\.\d+ s: \d+ samples of 1 ms, and the arm plays at most "
                                                 r"30000"):
        ctl.move_joints(q0 + np.eye(7)[0] * 0.5, speed_scale=0.02)  # ~34 s
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == []
    assert not gen3.moving


def test_the_arms_own_rejection_is_reported_with_its_error_report(rig):
    # Joint limits set in the Web App, tighter than the arm's own: the backend does not know them.
    gen3 = rig.arm(web_app_limits_deg=[None, 25.0, None, None, None, None, None])
    b = rig.backend(gen3)
    q0 = b.read().q_rad  # joint 2 at 20°
    traj = joint_move(q0, q0 + np.eye(7)[1] * 0.1, np.full(7, 0.5), np.full(7, 1.0))  # to 25.7°
    out = b.execute_trajectory(TrajectoryRequest(traj, np.full(7, 0.5)), lambda t_s: None)
    assert not out.completed and "rejected" in out.reason and "INVALID_JOINT_POSITION on joint 2" in out.reason
    assert not gen3.moving and _off(gen3, q0) < 1e-3


def test_stale_feedback_stops_the_motion(rig, kin):
    gen3 = rig.arm()
    b = rig.backend(gen3)
    ctl = _controller(b, kin, state_timeout_s=0.1)
    q0 = b.read().q_rad
    ticks = [0]

    def freeze_at_10(state):
        ticks[0] += 1
        if ticks[0] == 10:
            gen3.freeze_feedback()

    t0 = gen3.clock()
    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.4, speed_scale=0.5, on_tick=freeze_at_10)
    assert not rep.completed and "no new arm state" in rep.reason
    _assert_stopped_after(gen3, t0)


def test_the_wrong_servoing_mode_is_refused_by_the_arm_and_leaves_it_stopped(rig, kin):
    from kortex_api.Exceptions.KServerException import KServerException

    gen3 = rig.arm()
    b = rig.backend(gen3)
    ctl = _controller(b, kin)
    gen3.servoing_mode = 3  # someone switched the arm to low-level servoing
    q0 = b.read().q_rad
    with pytest.raises(KServerException, match="WRONG_SERVOING_MODE"):
        ctl.move_joints(q0 + np.eye(7)[0] * 0.1)
    assert not gen3.moving


def test_the_feedback_link_reconnects_with_backoff(rig):
    gen3 = rig.arm()
    b = rig.backend(gen3, reconnect_min_s=0.05, reconnect_max_s=0.4, reconnect_timeout_ms=100)
    frames = b.feedback_frames
    gen3.link_down("udp")
    gen3.clock.sleep(2.5)
    attempts = [c.t for c in gen3.calls_of("CreateSession") if c.channel == "udp"][1:]
    assert len(attempts) >= 3
    gaps = np.diff(attempts)
    assert gaps[-1] > gaps[0]  # backing off
    gen3.link_up("udp")
    assert wait_for(lambda: b.feedback_frames > frames + 5, 10) and gen3.sessions_created["udp"] >= 2
    assert b.read().age_s < 0.1


def test_close_is_bounded_even_when_stop_fails(rig):
    gen3 = rig.arm()
    b = rig.backend(gen3, close_timeout_s=3.0)
    gen3.fail("Stop", rig.fake_module.server_error("METHOD_FAILED", "stop refused"), times=None)
    gen3.delay("CloseSession", 30.0)
    t0 = gen3.clock()
    b.close()
    assert gen3.clock() - t0 < 3.5
    assert "Stop" in [c.method for c in gen3.calls if c.t >= t0]
    assert gen3.open_transports == 0  # both transports closed although the sessions never answered


def test_gripper_opening_is_unknown_without_a_gripper(rig):
    gen3 = rig.arm(gripper=False)
    b = rig.backend(gen3)
    assert np.isnan(b.read().gripper_opening_m)
    with pytest.raises(ValueError, match="no gripper"):
        b.send_gripper(0.02)
    b.close()
    gen3.shutdown()
    with_gripper = rig.arm(gripper=True)
    g = rig.backend(with_gripper)
    assert abs(g.read().gripper_opening_m - 0.085) < 1e-9
    g.send_gripper(0.0425)
    assert abs(with_gripper.gripper_closed - 0.5) < 1e-9
    assert wait_for(lambda: abs(g.read().gripper_opening_m - 0.0425) < 1e-6, 5), g.read().gripper_opening_m


def test_the_password_is_never_logged_or_kept(rig, caplog, monkeypatch):
    caplog.set_level(logging.DEBUG)
    gen3 = rig.arm()
    b = rig.backend(gen3)
    _controller(b, Gen3Kinematics()).move_joints(b.read().q_rad + np.eye(7)[0] * 0.05)
    b.close()
    from shared.drivers.kortex import KortexArm, KortexError

    monkeypatch.setenv("D3F_KORTEX_PASSWORD", PASSWORD + "-wrong")
    with pytest.raises(KortexError, match="could not open a Kortex session .*INVALID_PASSWORD") as err:
        KortexArm(ip=gen3.ip)
    assert PASSWORD not in str(err.value)
    assert not any(PASSWORD in r.getMessage() for r in caplog.records)
    assert all(PASSWORD not in repr(v) for v in (vars(b), vars(b._tcp), vars(b._udp)))
    assert all(c.detail == USER for c in gen3.calls_of("CreateSession"))


# -- e-stop and faults through the arm service ---------------------------------------------------------------
class FakeBus:
    def __init__(self):
        self.errors, self.published, self.subs = [], [], {}

    def subscribe(self, key, cb, expected=None):
        self.subs[key] = cb

    def publish(self, key, msg):
        self.published.append((key, msg))

    def report_error(self, key, message):
        self.errors.append(message)


def _service(rig, tmp_path, **backend):
    from shared.pipeline.arm import ArmService, ArmServiceConfig

    gen3 = rig.arm()
    # A Kortex rig keeps pre-computed trajectories within 50°/s: velocity_scale 0.6 (48°/s on joints 1-4).
    cfg = ArmServiceConfig(rig="kx", backend={"type": "kortex", "ip": gen3.ip, "clock": gen3.clock, **backend},
                           operator_socket=str(tmp_path / "op" / "arm.sock"), speed_scale=1.0,
                           limits={"watchdog_timeout_s": WATCHDOG_S, "velocity_scale": 0.6})
    svc = ArmService(cfg, FakeBus())
    rig.backends.append(svc.backend)
    return svc, gen3


def _estop_command(**kw):
    from shared.messages import ArmCommand

    return ArmCommand(rig="kx", seq=1, stamp_ns=time.time_ns(), kind="estop", source="test", **kw)


def test_the_estop_reaches_apply_emergency_stop_within_one_callback(rig, tmp_path):
    from shared.messages import ArmCommand

    svc, gen3 = _service(rig, tmp_path)
    try:
        q0 = svc.backend.read().q_rad
        move = ArmCommand(rig="kx", seq=2, stamp_ns=time.time_ns(), kind="joint_position",
                          joint_positions=q0 + np.eye(7)[0] * 0.6)
        worker = threading.Thread(target=svc.handle, args=(move,))
        worker.start()
        assert wait_for(lambda: gen3.moving, 10, poll_s=0.002)
        before = len(gen3.calls_of("ApplyEmergencyStop"))
        svc._on_command(svc.command_key, _estop_command())  # the bus callback, in this thread
        # Already there when the callback returns: not queued for the control thread.
        assert len(gen3.calls_of("ApplyEmergencyStop")) == before + 1
        assert not gen3.moving and gen3.estop_applied
        worker.join(5)
        assert not worker.is_alive()
        with pytest.raises(SafetyError, match="e-stop"):
            svc.handle(move)
        # The operator's clear sends ClearFaults; the arm leaves its fault state.
        reply = svc._on_operator("clear-estop", "operator (test)")
        assert reply["ok"], reply
        assert gen3.calls_of("ClearFaults") and not gen3.estop_applied and not svc.ctl.estop.engaged
    finally:
        svc.close()


def test_a_fault_reported_by_the_arm_latches_the_estop_and_goes_to_the_errors_key(rig, tmp_path):
    svc, gen3 = _service(rig, tmp_path)
    try:
        for _ in range(3):
            svc.step()
        assert not svc.ctl.estop.engaged
        gen3.press_hardware_estop()
        gen3.clock.sleep(0.05)
        for _ in range(3):
            svc.step()
        assert svc.ctl.estop.engaged and svc.ctl.estop.source == "arm"
        reports = [m for m in svc.bus.errors if "fault reported by the arm" in m]
        assert "EMERGENCY_LINE_ACTIVATED" in reports[0] and "e-stop latched" in reports[0]
        assert len(reports) == len(set(reports))  # each fault once (our ApplyEmergencyStop adds one more bit)
        assert any(e[1].TYPE == "safety_event" and e[1].source == "arm" for e in svc.bus.published)
        # Clearing while the hardware e-stop is still pressed: refused, still latched.
        reply = svc._on_operator("clear-estop", "operator (test)")
        assert not reply["ok"] and "still reports" in reply["message"] and svc.ctl.estop.engaged
        gen3.release_hardware_estop()
        reply = svc._on_operator("clear-estop", "operator (test)")
        assert reply["ok"], reply
        svc.step()
        assert not svc.ctl.estop.engaged
        # An actuator fault while engaged by someone else is reported too.
        svc._on_command(svc.command_key, _estop_command())
        gen3.inject_fault(actuator=2, bits=0x4)
        gen3.clock.sleep(0.05)
        svc.step()
        assert any("actuator 3 faults 0x4" in m for m in svc.bus.errors)
    finally:
        svc.close()


def test_an_exception_escaping_a_backend_call_in_the_control_loop_stops_the_arm(rig, tmp_path, monkeypatch):
    svc, gen3 = _service(rig, tmp_path)
    try:
        svc.step()
        calls = len(gen3.calls)

        def broken():
            raise ConnectionResetError("link lost")

        monkeypatch.setattr(svc.backend, "read", broken)
        svc.step()  # does not raise
        assert any("failed: ConnectionResetError" in m for m in svc.bus.errors)
        assert "Stop" in [c.method for c in gen3.calls[calls:]]
    finally:
        monkeypatch.undo()
        svc.close()


# -- the fake against the real wheel ---------------------------------------------------------------------------
NAMES = {
    "kortex_api.TCPTransport": ["TCPTransport"], "kortex_api.UDPTransport": ["UDPTransport"],
    "kortex_api.RouterClient": ["RouterClient", "RouterClientSendOptions"],
    "kortex_api.SessionManager": ["SessionManager"],
    "kortex_api.Exceptions.KServerException": ["KServerException"],
    "kortex_api.autogen.client_stubs.BaseClientRpc": ["BaseClient"],
    "kortex_api.autogen.client_stubs.BaseCyclicClientRpc": ["BaseCyclicClient"],
    "kortex_api.autogen.client_stubs.DeviceConfigClientRpc": ["DeviceConfigClient"],
}
ENUMS = {
    "Base_pb2": ["SINGLE_LEVEL_SERVOING", "LOW_LEVEL_SERVOING", "ACTION_END", "ACTION_ABORT", "ACTION_START",
                 "ACTION_PREPROCESS_ABORT", "PLAY_PRE_COMPUTED_TRAJECTORY", "GRIPPER_POSITION",
                 "TRAJECTORY_CONTINUITY_MODE_POSITION", "EMERGENCY_STOP_ACTIVATED", "EMERGENCY_LINE_ACTIVATED",
                 "TRAJECTORY_ERROR_TYPE_JOINT_NO_MOTION", "ACTION_PREPROCESS_START", "ACTION_PREPROCESS_END"],
    "Common_pb2": ["ARMSTATE_IN_FAULT", "ARMSTATE_SERVOING_READY", "ARMSTATE_INITIALIZATION"],
    "Errors_pb2": ["ROBOT_NOT_MOVING", "ROBOT_IN_FAULT", "ROBOT_IN_EMERGENCY_STOP", "WRONG_SERVOING_MODE",
                   "CONTROL_WRONG_STARTING_POINT", "ROBOT_NOT_READY", "UNSUPPORTED_ACTION", "FRAME_DECODING_ERR"],
    "ProductConfiguration_pb2": ["END_EFFECTOR_TYPE_ROBOTIQ_2F_85", "END_EFFECTOR_TYPE_NOT_INSTALLED"],
}
METHODS = ["GetActuatorCount", "SetServoingMode", "GetServoingMode", "GetArmState", "GetProductConfiguration",
           "SendJointSpeedsCommand", "SendGripperCommand", "Stop", "ApplyEmergencyStop", "ClearFaults",
           "PlayPreComputedJointTrajectory", "GetTrajectoryErrorReport", "OnNotificationActionTopic", "Unsubscribe"]
FIELDS = {"Base_pb2.PreComputedJointTrajectoryElement": ["joint_angles", "joint_speeds", "joint_accelerations",
                                                         "time_from_start"],
          "Base_pb2.JointSpeed": ["joint_identifier", "value", "duration"],
          "Session_pb2.CreateSessionInfo": ["username", "password", "session_inactivity_timeout",
                                            "connection_inactivity_timeout"],
          "Frame_pb2.Error": ["error_code", "error_sub_code", "error_sub_string"]}

_PROBE = """
import importlib, inspect, json, sys
names, enums, methods, fields = json.loads(sys.argv[1])
out = {"classes": {}, "enums": {}, "methods": {}, "fields": {}}
for mod, items in names.items():
    m = importlib.import_module(mod)
    out["classes"][mod] = [n for n in items if hasattr(m, n)]
for mod, items in enums.items():
    m = importlib.import_module("kortex_api.autogen.messages." + mod)
    out["enums"][mod] = {n: getattr(m, n, None) for n in items}
from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
for n in methods:
    f = getattr(BaseClient, n, None)
    out["methods"][n] = None if f is None else list(inspect.signature(f).parameters)
for path, items in fields.items():
    mod, cls = path.split(".")
    c = getattr(importlib.import_module("kortex_api.autogen.messages." + mod), cls)
    out["fields"][path] = sorted(f.name for f in c.DESCRIPTOR.fields) if hasattr(c, "DESCRIPTOR") else \\
        sorted(c.FIELDS)
print(json.dumps(out))
"""


def _probe(pythonpath: str | None):
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    arg = json.dumps([NAMES, ENUMS, METHODS, FIELDS])
    return subprocess.run([sys.executable, "-c", _PROBE, arg], env=env, capture_output=True, text=True, timeout=60,
                          cwd="/")


def test_the_fakes_names_match_the_real_wheel():
    real = _probe(None)
    if real.returncode != 0:
        last = (real.stderr.strip().splitlines() or ["?"])[-1]
        pytest.skip(f"Kinova's kortex_api wheel is not installed (or does not import here): {last}")
    fake = _probe(str(FAKE_DIR))
    assert fake.returncode == 0, fake.stderr
    assert json.loads(fake.stdout) == json.loads(real.stdout)


def test_the_kortex_deploy_config_has_no_credentials_and_drives_the_arm(rig):
    from shared.pipeline.arm import ArmServiceConfig
    from shared.drivers.arm import make_backend
    from shared.config import load

    cfg = load(ArmServiceConfig, "deploy/services/arm-kortex.yaml", ["backend.ip=192.0.2.10"])
    import yaml

    raw = yaml.safe_load(Path("deploy/services/arm-kortex.yaml").read_text())
    assert not {"username", "password"} & set(raw["backend"]) and "admin" not in json.dumps(raw)
    assert cfg.backend["type"] == "kortex" and cfg.limits["max_motion_duration_s"] < 30  # ≤ 30 000 samples
    assert cfg.speed_scale * cfg.limits["velocity_scale"] <= 0.25  # a reduced-speed first run
    # What the arm takes in a pre-computed trajectory: 50°/s, and Kinova's hard accelerations × the velocity scale
    # (with room for the up to ~80 % a 1 ms resampling of a sub-millimetre move adds to the planned peak).
    from shared.robot import description as gen3_desc

    vmax = np.asarray(gen3_desc.VELOCITY_LIMITS_RAD_S) * cfg.limits["velocity_scale"]
    assert (vmax <= gen3_desc.PRECOMPUTED_SPEED_LIMIT_RAD_S).all()
    amax = np.asarray(gen3_desc.ACCELERATION_LIMITS_RAD_S2) * cfg.limits["velocity_scale"]
    assert 1.8 * cfg.limits["acceleration_rad_s2"] <= amax.min()
    gen3 = rig.arm()
    backend = make_backend(cfg.backend, None, cfg)
    rig.backends.append(backend)
    assert backend.execution == "trajectory" and gen3.sessions_created == {"tcp": 2, "udp": 1}


def test_the_command_link_reconnects_before_the_next_motion(rig, kin):
    from shared.drivers.kortex import KortexError

    gen3 = rig.arm()
    b = rig.backend(gen3, setup_timeout_ms=300, reconnect_min_s=0.2, reconnect_max_s=1.0)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    gen3.link_down("tcp")
    with pytest.raises(concurrent.futures.TimeoutError):  # as the real API raises it: no answer in time
        ctl.move_joints(q0 + np.eye(7)[0] * 0.1)
    with pytest.raises(KortexError, match="down"):  # while it is down: refused, nothing moves
        ctl.move_joints(q0 + np.eye(7)[0] * 0.1)
    assert not gen3.moving
    gen3.link_up("tcp")
    gen3.clock.sleep(1.1)  # past the back-off
    t0 = gen3.clock()
    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.1)
    assert rep.completed, rep.reason
    assert gen3.sessions_created["tcp"] == 3 and gen3.servoing_mode == 2  # the command link's second
    _assert_stopped_after(gen3, t0)


def test_stale_feedback_is_reported_on_the_errors_key(rig, tmp_path):
    svc, gen3 = _service(rig, tmp_path)
    try:
        svc.step()
        assert not any("feedback is" in m for m in svc.bus.errors)
        gen3.freeze_feedback()
        gen3.clock.sleep(0.2)
        svc.step()
        assert any("arm feedback is" in m and "ms old" in m for m in svc.bus.errors), svc.bus.errors
    finally:
        svc.close()


# -- what the real arm would reject or do differently -----------------------------------------------------------
def _request(q0, dq, v=0.5, a=1.0, cap=None):
    traj = joint_move(q0, q0 + np.asarray(dq, float), np.full(7, v), np.full(7, a))
    return TrajectoryRequest(traj, np.full(7, v if cap is None else cap))


def _no_poll(t_s):
    return None


def test_joint_limits_are_the_gen3_user_guides_in_the_urdf_the_safety_layer_ik_and_the_fake(rig, kin):
    from shared.drivers.kortex import TrajectoryRejected
    from shared.robot import description as gen3_desc
    from shared.robot.safety import SafetyMonitor

    manual = {1: 2.24, 3: 2.57, 5: 2.09}  # joints 2, 4, 6 (Gen3 user guide; ros_kortex gen3_macro.xacro)
    for j, lim in manual.items():
        assert gen3_desc.POSITION_LIMITS_RAD[j] == lim
        assert f'<limit lower="{-lim:.9g}" upper="{lim:.9g}"' in gen3_desc.URDF_PATH.read_text()
        assert kin.lower[j] == pytest.approx(-lim) and kin.upper[j] == pytest.approx(lim)
        assert rig.fake_module.LIMIT_DEG[j] == pytest.approx(np.degrees(lim))
    # IK never proposes a configuration beyond them, even from a start outside.
    q_far = np.array([0.0, 2.35, 0.0, 2.6, 0.0, 2.2, 0.0])
    assert np.all(np.abs(kin.ik(kin.fk(np.array([0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2])), q_far).q[[1, 3, 5]])
                  <= np.array(list(manual.values())) + 1e-9)
    monitor = SafetyMonitor(kin)
    inside = np.array([0.0, 2.2, 0.0, -2.5, 0.0, 2.0, 0.0])
    for j, q in ((1, 2.3), (3, -2.6), (5, 2.15)):  # within the old 2.41 / 2.66 / 2.23, beyond the manual's
        bad = inside.copy()
        bad[j] = q
        with pytest.raises(SafetyError, match=f"joint {j + 1} target"):
            monitor.check_configuration(bad)
    # Through the backend: joint 2 near its limit (125°), a plan to 2.3 rad is refused before anything is sent,
    # by the controller and by the backend itself (a trajectory nobody checked).
    gen3 = rig.arm(q_deg=[10.0, 125.0, 180.0, -120.0, 0.0, -60.0, 90.0])
    b = rig.backend(gen3)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    goal = q0.copy()
    goal[1] = 2.3
    with pytest.raises(SafetyError, match=r"joint 2 target 2\.300 rad outside \[-2\.240, 2\.240\]"):
        ctl.move_joints(goal, speed_scale=0.5)
    with pytest.raises(TrajectoryRejected, match=r"joint 2 would reach 131\.\d\d°, beyond its limit ±128\.34°"):
        b.execute_trajectory(_request(q0, goal - q0), _no_poll)
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == [] and not gen3.moving


def test_what_is_sent_stays_within_kinovas_acceleration_limits_and_the_precomputed_speed_limit(rig, kin):
    from shared.drivers.kortex import TrajectoryRejected

    gen3 = rig.arm()
    b = rig.backend(gen3)  # velocity_scale 1: accelerations up to Kinova's hard 4.94 / 9.5 rad/s²
    q0 = b.read().q_rad
    # Beyond the hard limit itself (a plan at 6 rad/s² that nobody checked): refused, nothing sent.
    with pytest.raises(TrajectoryRejected, match=r"joint 1 would accelerate at [5-7]\.\d\d rad/s², above 4\.94 "):
        b.execute_trajectory(_request(q0, np.eye(7)[0] * 0.05, v=0.5, a=6.0), _no_poll)
    # Up to 75°/s, within the joint speed limit but above the 50°/s of pre-computed trajectories.
    ctl = _controller(b, kin)
    with pytest.raises(TrajectoryRejected, match=r"joint 1 would move at [67]\d\.\d°/s, above the 50°/s"):
        ctl.move_joints(q0 + np.eye(7)[0] * 1.0, speed_scale=1.0)
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == []
    # A 2 mrad move at the default 2.8 rad/s²: resampled at 1 ms it sends ~4 rad/s², within 4.94 at velocity
    # scale 1 (and played), above 4.94 × 0.5 at velocity scale 0.5 (refused).
    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.002, speed_scale=1.0)
    assert rep.completed, rep.reason
    b.close()
    gen3.shutdown()
    gen3 = rig.arm()
    half = SafetyLimits(velocity_scale=0.5, watchdog_timeout_s=WATCHDOG_S)
    b = rig.backend(gen3, limits=half)
    ctl = ArmController(b, kin, half)
    q0 = b.read().q_rad
    with pytest.raises(TrajectoryRejected, match=r"joint 1 would accelerate at 3\.\d\d rad/s², above 2\.47 "
                                                 r"\(Kinova's hard limit 4\.94 × limits\.velocity_scale 0\.50"):
        ctl.move_joints(q0 + np.eye(7)[0] * 0.002, speed_scale=1.0)
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == [] and not gen3.moving
    b.close()
    gen3.shutdown()
    # The shipped first-run limits (velocity_scale 0.25 with acceleration_rad_s2 0.65): small and larger moves
    # at full speed scale are sent and played (the last goal is where the arm already is: nothing to send).
    gen3 = rig.arm()
    shipped = SafetyLimits(velocity_scale=0.25, acceleration_rad_s2=0.65, watchdog_timeout_s=WATCHDOG_S)
    b = rig.backend(gen3, limits=shipped)
    ctl = ArmController(b, kin, shipped)
    q0 = b.read().q_rad
    far = q0 + np.eye(7)[0] * 0.1 + np.eye(7)[5] * 0.1
    # 0.13 mrad is the move whose resampling overshoots its planned acceleration most (~1.8×).
    for goal in (q0 + np.eye(7)[0] * 0.00013, q0 + np.eye(7)[0] * 0.002, far, far):
        rep = ctl.move_joints(goal, speed_scale=1.0)
        assert rep.completed, rep.reason
        assert _off(gen3, goal) < 0.011
    assert len(gen3.calls_of("PlayPreComputedJointTrajectory")) == 3


@pytest.mark.parametrize("why", ["stop", "start timeout"])
def test_a_motion_abandoned_before_action_start_is_stopped_again_when_the_arm_starts_it(rig, why):
    # The arm takes 0.6 s to validate before it starts: well past the start timeout even for a backend
    # thread a loaded host holds up for half a second.
    gen3 = rig.arm(validate_s=0.6)
    b = rig.backend(gen3, start_timeout_s=0.05, late_start_s=1.5)
    q0 = b.read().q_rad
    request = _request(q0, np.eye(7)[0] * 0.3)

    def poll(t_s):
        return "stop commanded" if why == "stop" else None

    out = b.execute_trajectory(request, poll)
    assert not out.completed
    assert out.reason == ("stop commanded" if why == "stop" else "the arm did not start the trajectory within 0.05 s")
    play = gen3.calls_of("PlayPreComputedJointTrajectory")[0]
    started_at = play.t + 0.6
    # The arm started it after it had been stopped, and the backend, still listening, stopped it again.
    assert any(c.t >= started_at for c in gen3.calls_of("Stop")), [c.t - started_at for c in gen3.calls_of("Stop")]
    gen3.clock.sleep(0.3)  # long enough for the trajectory to be well under way, were it playing
    assert not gen3.moving and _off(gen3, q0) < 0.01, _off(gen3, q0)


def test_the_start_timeout_counts_from_the_end_of_the_upload(rig):
    # The upload of this 1 s trajectory takes ~0.3 s on the link, longer than the start timeout.
    gen3 = rig.arm(link_bytes_per_s=380e3)
    b = rig.backend(gen3, start_timeout_s=0.2)
    q0 = b.read().q_rad
    request = _request(q0, np.eye(7)[0] * 0.25)
    t0 = gen3.clock()
    out = b.execute_trajectory(request, _no_poll)
    assert out.completed, out.reason
    assert gen3.calls_of("PlayPreComputedJointTrajectory")[0].t - t0 > 0.2  # the upload did take that long
    assert _off(gen3, request.trajectory.q_rad[-1]) < 0.011


def test_one_writer_at_a_time_on_every_transport_and_the_estop_never_waits_behind_an_upload(rig):
    # A slow link: the upload of this 1.2 s trajectory is on the wire for ~0.9 s, while the session keep-alive
    # thread and the e-stop both want to write.
    gen3 = rig.arm(link_bytes_per_s=150e3, keepalive_s=0.01)
    b = rig.backend(gen3)
    q0 = b.read().q_rad
    request = _request(q0, np.eye(7)[0] * 0.25)
    result = {}

    def motion():
        try:
            result["outcome"] = b.execute_trajectory(request, _no_poll)
        except Exception as exc:  # the arm refuses the trajectory once it is in e-stop
            result["error"] = exc

    worker = threading.Thread(target=motion)
    worker.start()
    assert wait_for(lambda: "PlayPreComputedJointTrajectory" in gen3.on_wire(), 10, poll_s=0.002)
    keepalives = gen3.keepalives
    t_estop = gen3.clock()
    b.emergency_stop("test")
    estop = gen3.calls_of("ApplyEmergencyStop")[-1]
    worker.join(10)
    assert not worker.is_alive()
    play = gen3.calls_of("PlayPreComputedJointTrajectory")[0]
    # The e-stop reached the arm within a control call's time, before the upload had even arrived.
    assert estop.t - t_estop < 0.05 and estop.t < play.t, (estop.t - t_estop, play.t - estop.t)
    assert gen3.estop_applied and not gen3.moving and _off(gen3, q0) < 1e-3
    assert "ROBOT_IN_EMERGENCY_STOP" in str(result.get("error")), result
    # The keep-alive thread kept writing meanwhile, and no frame ever interleaved with another.
    assert gen3.keepalives > keepalives and gen3.interleaved == []


def test_the_number_of_samples_and_their_times_are_what_the_arm_takes(rig):
    from shared.drivers.kortex import PRECOMPUTED_MAX_POINTS, TrajectoryRejected, precomputed_samples

    assert PRECOMPUTED_MAX_POINTS == 30000
    assert precomputed_samples(29.999) == 30000 and precomputed_samples(30.0) == 30001
    gen3 = rig.arm()
    b = rig.backend(gen3)
    q0 = b.read().q_rad
    # Exactly 30 s: 30 001 samples, one more than the arm takes. Refused before anything is sent.
    times = np.arange(3001) * 0.01
    slow = JointTrajectory(times, q0 + np.outer(np.sin(np.pi * times / 60.0) ** 2, np.eye(7)[0] * 0.01))
    with pytest.raises(TrajectoryRejected, match=r"30\.000 s: 30001 samples of 1 ms, and the arm plays at most 30000"):
        b.execute_trajectory(TrajectoryRequest(slow, np.full(7, 0.5)), _no_poll)
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == []
    # time_from_start travels as float32: sample k is exactly the float32 of k ms.
    msg, n = b._build_precomputed(_request(q0, np.eye(7)[0] * 0.05))
    sent = np.array([e.time_from_start for e in msg.trajectory_elements])
    assert len(sent) == n and np.array_equal(sent, (np.arange(n) / 1000.0).astype(np.float32).astype(float))
    assert all(float(np.float32(v)) == v for e in msg.trajectory_elements[:50] for v in e.joint_angles)


def test_a_goal_already_reached_is_done_without_a_trajectory(rig, kin):
    gen3 = rig.arm()
    b = rig.backend(gen3)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    rep = ctl.move_joints(q0, speed_scale=0.5)
    assert rep.completed, rep.reason
    assert gen3.calls_of("PlayPreComputedJointTrajectory") == []
    # A motion the arm still finds too small to move (its JOINT_NO_MOTION): done, the arm being at the goal.
    gen3.no_motion_deg = 0.1
    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.001, speed_scale=0.5)
    assert rep.completed, rep.reason
    assert len(gen3.calls_of("PlayPreComputedJointTrajectory")) == 1 and _off(gen3, q0) < 1e-6


def test_after_clear_faults_nothing_moves_before_the_arm_is_ready(rig, kin):
    gen3 = rig.arm(ready_after_clear_s=0.2)
    b = rig.backend(gen3)
    ctl = _controller(b, kin)
    q0 = b.read().q_rad
    ctl.engage_estop("test", "test")
    assert gen3.estop_applied
    ctl.clear_estop("operator (test)")
    # ClearFaults took effect at once (no fault bit), but the arm was ready only 0.2 s later: the clear waited.
    assert gen3.clock() >= gen3.ready_at and not gen3.estop_applied
    rep = ctl.move_joints(q0 + np.eye(7)[0] * 0.05, speed_scale=0.5)
    assert rep.completed, rep.reason


def test_the_sdk_hint_names_where_kinova_distributes_the_wheel(monkeypatch):
    from shared.drivers import kortex

    hint = kortex.SDK_HINT
    assert "not on PyPI" in hint and "artifactory.kinovaapps.com" in hint
    assert "kortex_api-2.6.0.post3-py3-none-any.whl" in hint and "pip install" in hint
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # not installed
    with pytest.raises(kortex.KortexError, match=r"artifactory\.kinovaapps\.com.*\(ModuleNotFoundError: "):
        kortex._sdk()


def test_the_fake_answers_like_the_arm(rig):
    from kortex_api.autogen.messages import Errors_pb2
    from kortex_api.Exceptions.KServerException import KServerException

    # Errors are built from the answer's frame, with every code the backend may meet.
    exc = rig.fake_module.server_error("UNSUPPORTED_ACTION", "no gripper")
    assert isinstance(exc, KServerException) and exc.get_error_sub_code() == Errors_pb2.UNSUPPORTED_ACTION == 46
    assert "sub name=UNSUPPORTED_ACTION => no gripper" in str(exc)
    gen3 = rig.arm(gripper=False)
    b = rig.backend(gen3, gripper="robotiq_2f_85")  # told a gripper is there: the arm refuses
    with pytest.raises(KServerException, match="UNSUPPORTED_ACTION"):
        b.send_gripper(0.02)
    # Floats are float32, as on the wire.
    from kortex_api.autogen.messages import Base_pb2

    e = Base_pb2.PreComputedJointTrajectoryElement()
    e.time_from_start = 0.1
    assert e.time_from_start == float(np.float32(0.1)) != 0.1
