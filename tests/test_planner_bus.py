"""The planner service over a real Zenoh session on loopback: fed what its manifest says it subscribes to (a
goal, tracks, the arm's state and errors), it publishes the action as arm commands in the arm base frame, one
after the other as the arm carries them out, its plans and its loop status; junk on its inputs is reported on
its errors key and the service goes on with the next goal; an arm that refuses a command ends the episode as
failed, the arm sent home, the heartbeat saying so. The optimiser is replaced by a fixed plan (it has tests of
its own): what is under test is the service's bus I/O."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from shared import keys
from shared.messages import ArmCommand, ArmState, ErrorReport, Goal, LoopStatus, Plan, Track
from shared.robot.mount import ArmMount
from tests.conftest import wait_for
from tests.test_loop import Hub, Services, _plan_and_inputs, services  # noqa: F401 (a fixture)
from tests.test_safety_refusals import HOME

RIG = "plbus"
JUNK = b"D3FM\x00\xff not a message at all"
KINDS = ["gripper", "cartesian_pose", "cartesian_pose", "gripper", "cartesian_pose", "cartesian_pose",
         "cartesian_pose", "gripper", "cartesian_pose", "joint_position"]


class ArmAndScene:
    """The hub's side: an arm that carries out every motion at once (or refuses the ones whose source names
    `refuse`), its state and a fresh track of the scene published every 50 ms."""

    def __init__(self, hub: Hub, track: Track):
        self.hub, self.track = hub, track
        self.commands: list[ArmCommand] = []
        self.executed = 0
        self.refuse = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        hub.bus.subscribe(keys.arm_command(RIG), self._on_command, expected=ArmCommand)
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    def _state(self) -> ArmState:
        return ArmState(rig=RIG, stamp_ns=time.time_ns(), mode="ready", commands_executed=self.executed,
                        joint_positions=HOME, joint_velocities=np.zeros(7), tcp_pose=np.eye(4))

    def _on_command(self, key, cmd: ArmCommand) -> None:
        with self._lock:
            self.commands.append(cmd)
            if self.refuse and self.refuse in cmd.source:
                message = f"{cmd.kind} refused: outside the test's box"
                self.hub.bus.publish(keys.errors(RIG, "arm"), ErrorReport(rig=RIG, stamp_ns=time.time_ns(),
                                                                          source="arm", key=key, message=message))
                return
            if cmd.kind != "gripper":
                self.executed += 1
            self.hub.bus.publish(keys.arm_state(RIG), self._state())

    def _publish(self) -> None:
        seq = 0
        while not self._stop.wait(0.05):
            seq += 1
            with self._lock:
                self.hub.bus.publish(keys.arm_state(RIG), self._state())
            self.hub.bus.publish(keys.tracks(RIG), dataclasses.replace(self.track, rig=RIG, seq=seq,
                                                                       stamp_ns=time.time_ns()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def planner(services, monkeypatch):  # noqa: F811 (the fixture imported above)
    from services.planner.service import run as run_planner
    from shared.core.planning import Planner
    from shared.pipeline.planner import PlannerServiceConfig

    track, goal, grasp, place, make_plan = _plan_and_inputs()
    monkeypatch.setattr(Planner, "plan", lambda self, *a, **kw: make_plan(self))
    hub = Hub(RIG)
    world = ArmAndScene(hub, track)
    try:
        cfg = PlannerServiceConfig(rig=RIG, max_actions=1, max_failed_actions=1, settle_s=0.0, gripper_wait_s=0.01,
                                   refine_goal_camera=False, motion_timeout_s=20.0, track_timeout_s=20.0,
                                   bus=hub.peer())
        services.start("planner", run_planner, cfg)
        assert wait_for(lambda: hub.beat("planner", pred=lambda m: m.status in ("ok", "degraded")), 20), hub.beats
        yield hub, world, dataclasses.replace(goal, rig=RIG), grasp, place
    finally:
        services.stop_all()
        world.close()
        hub.bus.close()


def _episode_end(statuses, after: int):
    return next((s for s in list(statuses)[after:] if s.final), None)


def test_the_planner_service_turns_a_goal_and_tracks_into_arm_commands_over_the_bus(planner):
    hub, world, goal, grasp, place = planner
    statuses = hub.record(keys.loop_status(RIG), LoopStatus, history=True)
    plans = hub.record(keys.plan(RIG), Plan)
    # Junk on three of its inputs first: each reported on the planner's errors key, naming the key.
    junk_keys = (keys.tracks(RIG), keys.arm_state(RIG), keys.goal(RIG))
    for key in junk_keys:
        hub.bus.session.put(key, JUNK)

    def reported():
        return {e.key for e in list(hub.errors) if e.source == "planner" and e.message.startswith("malformed")}

    assert wait_for(lambda: reported() == set(junk_keys), 10), [(e.key, e.message) for e in hub.errors]
    # It goes on: a goal starts an episode that runs to its end.
    hub.bus.publish_latched(keys.goal(RIG), dataclasses.replace(goal, stamp_ns=time.time_ns()))
    assert wait_for(lambda: _episode_end(statuses, 0), 30), [(s.state, s.reason) for s in statuses]
    end = _episode_end(statuses, 0)
    assert end.state == "limit" and end.actions_executed == 1, end
    states = [s.state for s in statuses]
    for a, b in (("waiting", "planning"), ("planning", "executing"), ("executing", "limit")):
        assert states.index(a) < states.index(b), states
    # The action as arm commands: in order, addressed to this rig's arm, each after the one before was carried
    # out, the poses in the arm base frame, home where the arm was at the start.
    cmds = list(world.commands)
    assert [c.kind for c in cmds] == KINDS, [c.kind for c in cmds]
    assert all(c.rig == RIG and c.arm_id == "gen3" for c in cmds)
    assert [c.seq for c in cmds] == list(range(1, len(KINDS) + 1))
    assert all(c.source.startswith("planner: action 1 ") for c in cmds)
    mount = ArmMount()
    np.testing.assert_allclose(mount.to_world(cmds[2].pose), grasp, atol=1e-9)
    np.testing.assert_allclose(mount.to_world(cmds[6].pose), place, atol=1e-9)
    np.testing.assert_allclose(cmds[-1].joint_positions, HOME)
    assert len(plans) >= 2 and all(p.action_type == plans[0].action_type for p in plans)
    assert wait_for(lambda: hub.beat("planner", time.monotonic() - 1.5), 5), "the planner stopped beating"


def test_an_arm_refusal_ends_the_episode_failed_and_the_arm_goes_home(planner):
    """With max_failed_actions 1, the first refused command ends the episode."""
    hub, world, goal, grasp, place = planner
    statuses = hub.record(keys.loop_status(RIG), LoopStatus, history=True)
    world.refuse = "descend_place"
    hub.bus.publish_latched(keys.goal(RIG), dataclasses.replace(goal, stamp_ns=time.time_ns()))
    assert wait_for(lambda: _episode_end(statuses, 0), 30), [(s.state, s.reason) for s in statuses]
    end = _episode_end(statuses, 0)
    assert end.state == "failed" and end.actions_executed == 0, end
    assert "descend_place" in end.reason and "cartesian_pose refused: outside the test's box" in end.reason
    cmds = list(world.commands)
    refused = next(i for i, c in enumerate(cmds) if "descend_place" in c.source)
    assert [c.kind for c in cmds[refused + 1:]] == ["joint_position"]  # nothing after the refusal but home
    np.testing.assert_allclose(cmds[-1].joint_positions, HOME)
    assert wait_for(lambda: hub.beat("planner", time.monotonic() - 0.5,
                                     pred=lambda m: m.status == "error" and "loop failed" in m.detail), 10), \
        [m for _, m in hub.beats[-3:]]
