"""Sim and arm services over real Zenoh sessions on loopback, attacked the way a script on the same network
would: every path a target can take to the joints is tried, and the simulated joints are watched."""

import os
import re
import stat
import threading
import time
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest

from shared.pipeline.arm import ArmServiceConfig
from services.arm.service import run as run_arm
from shared.sim.service_config import SimServiceConfig
from services.sim.service import run as run_sim
from shared import keys
from shared.bus import Bus
from shared.codec import encode
from shared.config import BusConfig
from shared.messages import ArmCommand, ArmState, ErrorReport, SafetyEvent
from shared.robot import description as gen3
from shared.robot.kinematics import Gen3Kinematics
from shared.robot.mount import ArmMount
from shared.robot.operator import operator_request
from shared.robot.primitives import top_down_pose
from tests.conftest import free_port, sim_rig_arm_limits, wait_for

RIG = "simrig"
VMAX = np.array(gen3.VELOCITY_LIMITS_RAD_S)
FORGED_SEQ = 10**12  # forged hardware states carry huge seqs so that the test can tell them apart


@dataclass
class Deployment:
    hub: Bus
    socket: str
    mount: ArmMount
    states: list = field(default_factory=list)  # ArmState from the arm service
    hardware: list = field(default_factory=list)  # (arrival s, ArmState) really published by the sim
    errors: list = field(default_factory=list)
    events: list = field(default_factory=list)
    seq: int = 0

    def send(self, stamp_ns=None, **kw) -> None:
        self.seq += 1
        self.hub.publish(keys.arm_command(RIG), ArmCommand(rig=RIG, seq=self.seq, source="test",
                                                           stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
                                                           **kw))

    def real_q(self) -> np.ndarray:
        return self.hardware[-1][1].joint_positions.copy()

    def messages(self) -> list[str]:
        return [e.message for e in self.errors]

    def hardware_since(self, t0: float) -> list:
        return [m for t, m in list(self.hardware) if t >= t0]


def _start(tmp_path, arm: bool = True, mount: ArmMount | None = None, **arm_kw):
    mount = mount or ArmMount()
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    peer = BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    dep = Deployment(hub, str(tmp_path / "op" / "arm.sock"), mount)

    def on_hw(k, m):
        if m.seq < FORGED_SEQ:
            dep.hardware.append((time.monotonic(), m))

    hub.subscribe(keys.arm_state(RIG), lambda k, m: dep.states.append(m), expected=ArmState)
    hub.subscribe(keys.hardware_state(RIG), on_hw, expected=ArmState)
    hub.subscribe(keys.all_errors(RIG), lambda k, m: dep.errors.append(m), expected=ErrorReport)
    hub.subscribe(keys.arm_safety(RIG), lambda k, m: dep.events.append(m), expected=SafetyEvent)
    stop = threading.Event()
    sim_cfg = SimServiceConfig(rig=RIG, task="push", seed=1, camera_rate_hz=0, bus=peer,
                               arm_base_xyz_m=list(mount.xyz_m), arm_base_rpy_rad=list(mount.rpy_rad))
    threads = [threading.Thread(target=run_sim, args=(sim_cfg, stop), daemon=True)]
    if arm:
        arm_cfg = ArmServiceConfig(rig=RIG, speed_scale=1.0, bus=peer, operator_socket=dep.socket,
                                   base_xyz_m=list(mount.xyz_m), base_rpy_rad=list(mount.rpy_rad), **arm_kw)
        threads.append(threading.Thread(target=run_arm, args=(arm_cfg, stop), daemon=True))
    for t in threads:
        t.start()
    ok = wait_for(lambda: len(dep.hardware) > 5 and (not arm or len(dep.states) > 5), 30)
    return dep, stop, threads, ok


@pytest.fixture
def deployment(tmp_path):
    dep, stop, threads, ok = _start(tmp_path)
    yield dep if ok else pytest.fail("sim or arm service did not start")
    _stop(dep, stop, threads)


@pytest.fixture
def moving_deployment(tmp_path):
    dep, stop, threads, ok = _start(tmp_path, limits=sim_rig_arm_limits())
    yield dep if ok else pytest.fail("sim or arm service did not start")
    _stop(dep, stop, threads)


def _stop(dep, stop, threads):
    stop.set()
    for t in threads:
        t.join(10)
    dep.hub.close()
    assert not any(t.is_alive() for t in threads), "a service did not stop"


def _fingertip_z(kin, q) -> float:
    tcp = kin.fk(q)
    reach = gen3.GRIPPER_BASE_LENGTH_M + gen3.FINGER_LENGTH_M - gen3.TCP_OFFSET_M
    return float((tcp[:3, 3] + tcp[:3, 2] * reach)[2])


def _peak_velocity_ratio(states, window_s: float = 0.5) -> float:
    """Largest |joint velocity| / limit over the states: as the simulator reports it (exact, at most 1.05 of
    the limit when the firmware limits it), and by finite differences of the positions over `window_s` of
    publishing stamps, scaled by 1.05 / 1.15. The stamps are wall-clock times taken after each physics step,
    so on a loaded machine they jitter by a few steps (over 0.3 s beside two busy loops, or next to a full
    suite on three workers, the differences read up to 1.09 of the limit); a target reached by a jump
    instead of within the limit still reads far beyond (a 1 rad jump: ≥ 1.4 over 0.5 s)."""
    dq = np.array([s.joint_velocities for s in states])
    q = np.array([s.joint_positions for s in states])
    t = np.array([s.stamp_ns for s in states]) * 1e-9
    fd = []
    j = 0
    for i in range(len(t)):
        while j < len(t) and t[j] - t[i] < window_s:
            j += 1
        if j == len(t):
            break
        fd.append(np.abs(q[j] - q[i]) / (t[j] - t[i]))
    fd_ratio = (np.array(fd) / VMAX).max() * (1.05 / 1.15) if fd else 0.0
    return float(max((np.abs(dq) / VMAX).max(), fd_ratio))


def test_tcp_pose_is_in_the_base_frame_with_a_rotated_mount(tmp_path):
    mount = ArmMount((-0.5, 0.1, 0.0), (0.0, 0.0, np.pi / 2))
    dep, stop, threads, ok = _start(tmp_path, mount=mount, limits=sim_rig_arm_limits())
    try:
        assert ok, "services did not start"
        kin = Gen3Kinematics(mount=mount)
        # Dangerous: a TCP target under the table (world z −3 cm), sent in the base frame. Refused.
        start = dep.real_q()
        dep.send(kind="cartesian_pose", pose=mount.to_base(top_down_pose([0.1, 0.0, -0.03])))
        assert wait_for(lambda: any("refused" in m and "table" in m for m in dep.messages()), 10), dep.messages()
        time.sleep(0.3)
        assert np.abs(dep.real_q() - start).max() < 2e-3
        target_world = top_down_pose([0.05, 0.05, 0.25])
        pose_base = mount.to_base(target_world)
        assert np.abs(pose_base[:3, 3] - target_world[:3, 3]).max() > 0.3  # the frames really differ

        def reached():
            s = dep.states[-1]
            return s.mode == "ready" and np.linalg.norm(s.tcp_pose[:3, 3] - pose_base[:3, 3]) < 0.005

        # On a loaded host the control loop may stall past the watchdog, which stops the motion (as it must):
        # the command is then sent again, as a sender would, at most three times.
        for attempt in range(3):
            seen = len(dep.messages())
            dep.send(kind="cartesian_pose", pose=pose_base)
            if wait_for(lambda: reached() or any("watchdog" in m for m in dep.messages()[seen:]), 30) and reached():
                break
        assert reached(), (dep.states[-1].tcp_pose, pose_base, dep.messages()[-3:])
        time.sleep(0.5)
        q = dep.real_q()
        # FK of the measured joints lands on the command, in the base frame and (through the mount) the world.
        assert np.linalg.norm(kin.fk_base(q)[:3, 3] - pose_base[:3, 3]) < 0.005
        assert np.linalg.norm(kin.fk(q)[:3, 3] - target_world[:3, 3]) < 0.005
        # The simulator's own TCP (MuJoCo bodies, converted once by the mount) reports the same.
        hw = dep.hardware[-1][1].tcp_pose
        assert np.linalg.norm(hw[:3, 3] - pose_base[:3, 3]) < 0.005
        assert np.abs(hw[:3, :3] - pose_base[:3, :3]).max() < 0.02
        assert np.abs(dep.states[-1].tcp_pose[:3, :3] - pose_base[:3, :3]).max() < 0.02
    finally:
        _stop(dep, stop, threads)


def test_a_joint_jump_after_a_pause_is_executed_within_the_velocity_limits(moving_deployment):
    dep = moving_deployment
    time.sleep(1.5)  # the attack: a long pause, then a big step
    q0 = dep.real_q()
    target = q0.copy()
    target[0] += 1.0
    t0 = time.monotonic()
    dep.send(kind="joint_position", joint_positions=target)
    assert wait_for(lambda: np.abs(dep.real_q() - target).max() < 0.01, 15), dep.messages()
    time.sleep(0.3)
    ratio = _peak_velocity_ratio(dep.hardware_since(t0))
    assert 0.5 < ratio <= 1.05, ratio  # it moved fast, but never beyond the limit
    assert wait_for(lambda: dep.states[-1].commands_executed == 1, 5), dep.states[-1]


def _forged_state(q, seq) -> ArmState:
    return ArmState(rig=RIG, seq=FORGED_SEQ + seq, stamp_ns=time.time_ns(), arm_id="gen3", mode="sim",
                    gripper_opening_m=0.0, joint_positions=np.asarray(q, float), joint_velocities=np.zeros(7),
                    tcp_pose=np.eye(4))


def test_forged_hardware_state_latches_the_estop_and_is_never_held(deployment):
    dep = deployment
    kin = Gen3Kinematics(mount=dep.mount)
    q0 = dep.real_q()
    res = kin.ik(top_down_pose([0.1, 0.0, -0.04]), q0)  # fingertips 4 cm into the table
    assert res.success and _fingertip_z(kin, res.q) < -0.03
    stop_forging = threading.Event()

    def forge():
        k = 0
        while not stop_forging.is_set() and k < 3000:
            k += 1
            dep.hub.publish(keys.hardware_state(RIG), _forged_state(res.q, k))
            time.sleep(0.001)

    t0 = time.monotonic()
    forger = threading.Thread(target=forge, daemon=True)
    forger.start()
    dep.send(kind="stop")  # a hold while the forged state is the newest one
    try:
        def faulted():
            return next((s for s in reversed(list(dep.states)) if s.mode == "fault"), None)

        assert wait_for(faulted, 10), [s.mode for s in dep.states[-3:]]
        s = faulted()
        assert s.estop and not s.trusted
        # The error report and the safety event travel on keys of their own: each is waited for.
        assert wait_for(lambda: any("not trusted" in m for m in dep.messages()), 5), dep.messages()
        assert wait_for(lambda: any(e.event == "estop_engaged" and e.source == "state monitor" for e in dep.events),
                        5), [(e.event, e.source) for e in dep.events]
        time.sleep(1.0)
    finally:
        stop_forging.set()
        forger.join(5)
    real = dep.hardware_since(t0)
    assert len(real) > 20
    assert max(np.abs(m.joint_positions - q0).max() for m in real) < 0.02  # the arm never went there
    assert min(_fingertip_z(kin, m.joint_positions) for m in real) > 0.0
    # Still latched after the forger stops: only the operator re-arms it.
    time.sleep(0.3)
    assert dep.states[-1].estop


def _direct_target(dep, q, seq):
    dep.hub.publish(keys.joint_target(RIG), ArmCommand(rig=RIG, seq=seq, stamp_ns=time.time_ns(),
                                                       kind="joint_position", joint_positions=np.asarray(q, float)))


def test_direct_joint_targets_are_limited_by_the_simulated_firmware(tmp_path):
    dep, stop, threads, ok = _start(tmp_path, arm=False)
    try:
        assert ok, "sim did not start"
        kin = Gen3Kinematics(mount=dep.mount)
        q0 = dep.real_q()
        # A jump of 1 rad, bypassing the arm service: approached at most at the velocity limit.
        jump = q0.copy()
        jump[0] += 1.0
        t0 = time.monotonic()
        _direct_target(dep, jump, 1)
        assert wait_for(lambda: np.abs(dep.real_q() - jump).max() < 0.01, 10)
        ratio = _peak_velocity_ratio(dep.hardware_since(t0))
        assert 0.5 < ratio <= 1.05, ratio
        # Beyond joint 2's limit: refused, reported, not moved.
        beyond = dep.real_q()
        beyond[1] = 2.6
        t1 = time.monotonic()
        _direct_target(dep, beyond, 2)
        assert wait_for(lambda: any("outside its limits" in m for m in dep.messages()), 5), dep.messages()
        # Into the table, within every joint limit: the protection zone halts the arm at the table.
        res = kin.ik(top_down_pose([0.1, 0.0, -0.04]), dep.real_q())
        assert res.success and kin.within_limits(res.q)
        _direct_target(dep, res.q, 3)
        assert wait_for(lambda: any("protection zone" in m for m in dep.messages()), 10), dep.messages()
        time.sleep(0.5)
        seen = dep.hardware_since(t1)
        q = np.array([m.joint_positions for m in seen])
        assert (q >= kin.lower - 1e-6).all() and (q <= kin.upper + 1e-6).all()
        assert min(_fingertip_z(kin, qq) for qq in q) > -0.005  # halted at the table, not 4 cm into it
        assert _peak_velocity_ratio(seen) <= 1.05
    finally:
        _stop(dep, stop, threads)


def _raw_command(kind: str, seq: int) -> bytes:
    """An ArmCommand whose kind is rewritten in the encoded header, as a hand-made client would send it."""
    payload = encode(ArmCommand(rig=RIG, seq=seq, stamp_ns=time.time_ns(), kind="stop", source="attacker"))
    n = int.from_bytes(payload[4:8], "little")
    header = msgpack.unpackb(payload[8:8 + n], raw=False)
    header["f"]["kind"] = kind
    new = msgpack.packb(header, use_bin_type=True)
    return payload[:4] + len(new).to_bytes(4, "little") + new + payload[8 + n:]


def test_only_the_operator_on_the_robot_host_clears_the_estop(deployment):
    from shared.cli import main as cli_main

    dep = deployment
    dep.send(kind="estop")  # engaging is open to every client
    assert wait_for(lambda: dep.states[-1].estop, 5)
    assert wait_for(lambda: any(e.event == "estop_engaged" and "test" in e.source for e in dep.events), 5)
    q0 = dep.real_q()
    dep.hub.session.put(keys.arm_command(RIG), _raw_command("clear_estop", 99))
    assert wait_for(lambda: any("clear_estop is not accepted over the network" in m for m in dep.messages()), 5)
    jump = q0.copy()
    jump[0] += 1.0
    dep.send(kind="joint_position", joint_positions=jump)
    assert wait_for(lambda: any("joint_position refused" in m and "e-stop" in m for m in dep.messages()), 5)
    time.sleep(0.5)
    assert dep.states[-1].estop and np.abs(dep.real_q() - q0).max() < 2e-3
    # The local channel: a private directory and socket.
    sock = dep.socket
    assert stat.S_IMODE(os.stat(sock).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(os.path.dirname(sock)).st_mode) == 0o700
    assert operator_request(sock, "status")["estop"] is True
    assert cli_main(["arm", "clear-estop", "--socket", sock]) == 0
    assert wait_for(lambda: not dep.states[-1].estop, 5)
    assert wait_for(lambda: any(e.event == "estop_cleared" for e in dep.events), 5), [e.event for e in dep.events]
    cleared = [e for e in dep.events if e.event == "estop_cleared"]
    assert cleared[-1].source.startswith("operator (uid")
    time.sleep(0.5)
    assert np.abs(dep.real_q() - q0).max() < 2e-3  # clearing moved nothing, and no old command resumed
    assert dep.states[-1].commands_executed == 0
    t0 = time.monotonic()
    # A fresh command moves it again. On a loaded host one can arrive older than max_command_age_s and be
    # dropped (reported, never executed late): sent again then, as its sender would.
    for _ in range(3):
        dep.send(kind="joint_position", joint_positions=jump)
        if wait_for(lambda: np.abs(dep.real_q() - jump).max() < 0.01, 15):
            break
    assert np.abs(dep.real_q() - jump).max() < 0.01, dep.messages()[-5:]
    assert _peak_velocity_ratio(dep.hardware_since(t0)) <= 1.05
    assert operator_request(sock, "clear-estop")["ok"] is False  # nothing to clear


def _reported_drops(messages: list[str], reason: str) -> int:
    """Sum of one drop reason over every drop report on the errors key."""
    return sum(int(n) for m in messages for n in re.findall(rf"{reason}: (\d+)", m) if m.startswith("dropped"))


def test_stale_future_and_flooded_commands_are_dropped_never_replayed(deployment):
    dep = deployment
    q0 = dep.real_q()
    away = q0.copy()
    away[0] += 0.5
    dep.send(kind="joint_position", joint_positions=away, stamp_ns=time.time_ns() - 1_000_000_000)  # 1 s old
    dep.send(kind="joint_position", joint_positions=away, stamp_ns=time.time_ns() + 5_000_000_000)  # from the future
    # Drops are reported at most once a second, so the two may arrive in one report or in two.
    assert wait_for(lambda: _reported_drops(dep.messages(), "stale") == 1
                    and _reported_drops(dep.messages(), "future-stamped") == 1, 5), dep.messages()
    time.sleep(0.3)
    assert np.abs(dep.real_q() - q0).max() < 2e-3 and dep.states[-1].commands_executed == 0
    # A flood of 6000 commands, alternating between two targets.
    lo, hi = q0.copy(), q0.copy()
    lo[0] -= 0.3
    hi[0] += 0.3
    for k in range(6000):
        dep.send(kind="joint_position", joint_positions=lo if k % 2 else hi)
    flood_end = time.monotonic()
    # Once the motions that started from commands still fresh (younger than max_command_age_s, 0.2 s) are done,
    # nothing else runs. The arm may be "ready" for an instant between two of them, so it must stay ready with
    # the same count for longer than a command stays fresh.
    settled_at = []

    def settled_now() -> bool:
        s0 = dep.states[-1]
        if s0.mode != "ready" or s0.commands_dropped <= 5000:
            return False
        time.sleep(0.5)
        s1 = dep.states[-1]
        settled_at.append(time.monotonic())
        return s1.mode == "ready" and s1.commands_executed == s0.commands_executed

    assert wait_for(settled_now, 10), dep.states[-1]
    settled = dep.states[-1].commands_executed
    time.sleep(1.0)
    last = dep.states[-1]
    assert last.commands_executed == settled and last.mode == "ready"
    assert last.commands_executed < 60 and last.commands_dropped + last.commands_executed >= 6000 - 8
    # Nothing moves once the arm was seen settled (on a loaded host the fresh motions may end later than 2 s
    # after the flood): a command kept and run later would.
    moving_after = [m for m in dep.hardware_since(max(flood_end + 2.0, settled_at[-1]))
                    if np.abs(m.joint_velocities).max() > 0.02]
    assert not moving_after, [(m.seq, np.abs(m.joint_velocities).max()) for m in moving_after][:5]
    # Drop reports go out at most once a second, on the errors key: waited for, not read at once.
    assert wait_for(lambda: any("dropped" in m and "queue full" in m for m in dep.messages()), 5), dep.messages()


def test_a_forged_sample_between_two_reads_is_still_caught():
    from shared.drivers.arm import BusSimArm

    class FakeBus:
        def subscribe(self, key, cb, expected=None):
            self.cb = cb

    bus = FakeBus()
    q = np.array([0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2])
    real = _forged_state(q, 0)
    threading.Timer(0.05, lambda: bus.cb("k", real)).start()
    arm = BusSimArm(bus, RIG, "gen3", wait_s=5)
    assert arm.read().fault == ""
    time.sleep(0.01)
    forged = _forged_state(q + 0.5, 1)
    bus.cb("k", forged)  # the forger's sample...
    time.sleep(0.01)
    bus.cb("k", real)  # ...is already overwritten by a real one when the control loop reads
    s = arm.read()
    assert "jumped" in s.fault and np.allclose(s.q_rad, q)
    assert arm.read().fault == ""  # reported once; the reference stayed the plausible sample
