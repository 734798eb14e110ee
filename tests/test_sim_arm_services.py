"""Sim and arm services over real Zenoh sessions on loopback: commands in, safety, motion, state out."""

import threading
import time

import numpy as np
import pytest

import mujoco  # noqa: F401  (a required dependency: a broken install fails here, it does not skip)

from services.arm.service import ArmServiceConfig  # noqa: E402
from services.arm.service import run as run_arm  # noqa: E402
from services.sim.service import SimServiceConfig  # noqa: E402
from services.sim.service import run as run_sim  # noqa: E402
from shared import keys  # noqa: E402
from shared.bus import Bus  # noqa: E402
from shared.config import BusConfig  # noqa: E402
from shared.messages import ArmCommand, ArmState, ErrorReport, Goal, RgbdFrame  # noqa: E402
from shared.robot.primitives import top_down_pose  # noqa: E402
from tests.conftest import free_port, wait_for  # noqa: E402

RIG = "simrig"


def test_arm_service_moves_the_simulated_arm_and_refuses_danger():
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    peer = BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    states, errors, frames, goals = [], [], [], []
    hub.subscribe(keys.arm_state(RIG), lambda k, m: states.append(m), expected=ArmState)
    hub.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    hub.subscribe(keys.all_rgbd(RIG), lambda k, m: frames.append(m.camera_id), expected=RgbdFrame)
    hub.subscribe(keys.goal(RIG), lambda k, m: goals.append(m), expected=Goal)
    stop = threading.Event()
    sim = threading.Thread(target=run_sim, args=(SimServiceConfig(rig=RIG, task="push", seed=1, bus=peer), stop),
                           daemon=True)
    sim.start()
    time.sleep(1.0)
    arm = threading.Thread(target=run_arm, args=(ArmServiceConfig(rig=RIG, speed_scale=1.0, bus=peer), stop),
                           daemon=True)
    arm.start()
    try:
        assert wait_for(lambda: len(states) > 5, 30), "no arm state"
        assert wait_for(lambda: set(frames) >= {"0", "1", "2", "3"}, 30), "no camera frames"
        start = states[-1].joint_positions.copy()
        seq = [0]

        def send(**kw):
            seq[0] += 1
            hub.publish(keys.arm_command(RIG), ArmCommand(rig=RIG, seq=seq[0], stamp_ns=time.time_ns(), **kw))

        # Dangerous: a TCP target under the table. Refused with a reason, and the arm stays where it was.
        send(kind="cartesian_pose", pose=top_down_pose([0.1, 0.0, -0.03]))
        assert wait_for(lambda: any("refused" in e.message and "table" in e.message for e in errors), 10), \
            [e.message for e in errors]
        time.sleep(0.5)
        assert np.abs(states[-1].joint_positions - start).max() < 2e-3
        # Safe: a pose above the workspace; the arm gets there.
        target = top_down_pose([0.05, 0.05, 0.25])
        send(kind="cartesian_pose", pose=target)

        def reached():
            s = states[-1]
            from shared.robot.kinematics import Gen3Kinematics

            base = np.eye(4)
            base[:3, 3] = [-0.55, 0, 0]
            tcp = Gen3Kinematics(base_to_world=base).fk(s.joint_positions)
            return np.linalg.norm(tcp[:3, 3] - target[:3, 3]) < 0.01

        assert wait_for(reached, 40), "the arm did not reach the target"
        assert goals and goals[0].image.shape == (480, 640, 3)
    finally:
        stop.set()
        arm.join(10)
        sim.join(10)
        hub.close()
    assert not arm.is_alive() and not sim.is_alive()
