"""Commands addressed to another rig or another arm reach this arm's command key (a misconfigured or hostile
sender): the arm service refuses each, reports it on its errors key and moves nothing; an e-stop, whatever its
address, is engaged all the same. A joint reading that is not finite is a fault the stage publishes as such
(its state says fault, not trusted), reports once and holds once for. The arm stage runs over a real Zenoh
session on loopback, its control loop stepped by the test, the arm a scripted backend that keeps every target
it is sent."""

from __future__ import annotations

import time

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.messages import ArmCommand, ArmState, SafetyEvent
from shared.pipeline.arm import ArmService, ArmServiceConfig
from shared.robot.primitives import top_down_pose
from tests.conftest import wait_for
from tests.test_loop import Hub
from tests.test_safety_refusals import HOME, ScriptedArm

RIG, ARM = "addr", "gen3"
GOAL = HOME + np.eye(7)[0] * 0.1
PROBE_M = 0.02  # the opening of the gripper commands that show the stage takes commands


class Stage:
    def __init__(self, tmp_path):
        self.hub = Hub(RIG)
        self.states = self.hub.record(keys.arm_state(RIG, ARM), ArmState)
        self.events = self.hub.record(keys.arm_safety(RIG, ARM), SafetyEvent)
        self.arm = ScriptedArm(HOME)
        cfg = ArmServiceConfig(rig=RIG, arm_id=ARM, speed_scale=1.0, max_command_age_s=5.0,
                               operator_socket=str(tmp_path / "op" / "arm.sock"), bus=self.hub.peer())
        self.bus = Bus(cfg.bus, RIG, "arm")
        self.svc = ArmService(cfg, self.bus, backend=self.arm)
        self.seq = 0

    def send(self, key=None, **kw) -> ArmCommand:
        self.seq += 1
        cmd = ArmCommand(**{"rig": RIG, "arm_id": ARM, "seq": self.seq, "stamp_ns": time.time_ns(),
                            "source": "test", **kw})
        self.hub.bus.publish(key or keys.arm_command(RIG, ARM), cmd)
        return cmd

    def step_until(self, pred, timeout_s: float = 10.0) -> bool:
        def stepped():
            self.svc.step()
            return pred()

        return wait_for(stepped, timeout_s, poll_s=0.0)

    def arm_errors(self) -> list[str]:
        return self.hub.errors_from("arm")

    def connect(self) -> None:
        """Both ways live: the hub hears the stage's states, the stage takes the hub's (gripper) probes."""
        assert self.step_until(lambda: len(self.states) > 0), "no arm state reached the hub"

        def probe():
            self.send(kind="gripper", gripper_opening_m=PROBE_M)
            for _ in range(5):
                self.svc.step()
            return bool(self.arm.gripper)

        assert wait_for(probe, 10, poll_s=0.0), "no command reached the arm stage"

    def close(self) -> None:
        self.svc.close()
        self.bus.close()
        self.hub.bus.close()


@pytest.fixture
def stage(tmp_path):
    s = Stage(tmp_path)
    try:
        s.connect()
        yield s
    finally:
        s.close()


def _misaddressed(rig, arm):
    return [dict(rig=rig, arm_id=arm, kind="joint_position", joint_positions=GOAL),
            dict(rig=rig, arm_id=arm, kind="cartesian_pose", pose=top_down_pose([0.0, -0.55, 0.3])),
            dict(rig=rig, arm_id=arm, kind="gripper", gripper_opening_m=0.05)]


@pytest.mark.parametrize("rig,arm", [("elsewhere", ARM), (RIG, "gen3-left"), ("elsewhere", "gen3-left")])
def test_commands_for_another_rig_or_arm_are_refused_reported_and_never_executed(stage, rig, arm):
    for kw in _misaddressed(rig, arm):
        stage.send(**kw)
    # The control, sent last on the same key: once it has run, the misaddressed ones have been taken.
    stage.send(kind="joint_position", joint_positions=GOAL)
    assert stage.step_until(lambda: stage.svc.executed == 1), stage.arm_errors()
    expected = [f"{kind} refused: addressed to rig {rig!r} arm {arm!r}, this is rig {RIG!r} arm {ARM!r}"
                for kind in ("joint_position", "cartesian_pose", "gripper")]
    assert wait_for(lambda: all(e in stage.arm_errors() for e in expected), 10), stage.arm_errors()
    # What moved: the addressed goal only, reached; the fingers got the probes' opening, never the refused one.
    assert stage.svc.executed == 1 and np.allclose(stage.arm.q, GOAL)
    assert set(stage.arm.gripper) == {PROBE_M}
    reports = [e for e in stage.hub.errors if e.source == "arm" and "addressed to" in e.message]
    assert {e.key for e in reports} == {keys.arm_command(RIG, ARM)}
    assert not stage.svc.ctl.estop.engaged


def test_misaddressed_commands_alone_never_reach_the_joints(stage):
    for kw in _misaddressed("elsewhere", ARM):
        stage.send(**kw)
    assert stage.step_until(lambda: sum("addressed to" in m for m in stage.arm_errors()) >= 3), stage.arm_errors()
    for _ in range(20):
        stage.svc.step()  # had any been queued, these steps would have run it
    assert stage.arm.sent == [] and stage.svc.executed == 0 and set(stage.arm.gripper) == {PROBE_M}


@pytest.mark.parametrize("key", ["command", "estop"])
def test_an_estop_for_another_rig_or_arm_is_engaged_all_the_same_and_reported(stage, key):
    where = keys.arm_command(RIG, ARM) if key == "command" else keys.arm_estop(RIG, ARM)
    stage.send(key=where, rig="elsewhere", arm_id="gen3-left", kind="estop")
    assert stage.step_until(lambda: stage.svc.ctl.estop.engaged)
    assert wait_for(lambda: f"estop addressed to rig 'elsewhere' arm 'gen3-left' arrived on {where}: engaged anyway"
                    in stage.arm_errors(), 10), stage.arm_errors()
    assert wait_for(lambda: any(e.event == "estop_engaged" for e in stage.events), 10)
    # Engaged means engaged: a correctly addressed motion is refused now, nothing moves.
    stage.send(kind="joint_position", joint_positions=GOAL)
    assert stage.step_until(lambda: any(m.startswith("joint_position refused: e-stop engaged")
                                        for m in stage.arm_errors()))
    assert stage.svc.executed == 0 and all(np.allclose(q, HOME) for q in stage.arm.sent)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_reading_is_published_as_a_fault_reported_once_and_nothing_moves(stage, bad):
    stage.svc.publish_state(stage.arm.read())
    sent = len(stage.arm.sent)
    stage.arm.corrupt(bad, from_read=stage.arm.reads + 1)
    n_states = len(stage.states)
    # Its state keeps coming, and says what happened: a fault, not trusted, the e-stop latched.
    assert stage.step_until(lambda: any(m.mode == "fault" for m in stage.states[n_states:]))
    fault = next(m for m in stage.states[n_states:] if m.mode == "fault")
    assert not fault.trusted and fault.estop
    np.testing.assert_allclose(fault.joint_positions, HOME)  # the last finite reading, not a made-up one
    stage.send(kind="joint_position", joint_positions=GOAL)
    assert stage.step_until(lambda: any(m.startswith("joint_position refused: e-stop engaged (state fault: "
                                                     "measured joint positions are not 7 finite values")
                                        for m in stage.arm_errors()))
    for _ in range(30):
        stage.svc.step()
    assert wait_for(lambda: any(m.startswith("measured state not trusted, e-stop latched") for m in stage.arm_errors()))
    errors = stage.arm_errors()
    assert sum(m.startswith("measured state not trusted") for m in errors) == 1, errors
    assert not any("state update failed" in m for m in errors), errors  # no report at every tick
    # One hold at the last believed configuration, nothing else, never the goal.
    assert len(stage.arm.sent) == sent + 1 and np.allclose(stage.arm.sent[-1], HOME)
    assert stage.svc.executed == 0
