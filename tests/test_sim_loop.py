"""The planner's closed loop over the in-process simulator (`SimLoopIO`): each way a loop ends, on the stages of
deploy/sim.yaml, with the world, the arm controller and the safety layer real."""

import dataclasses

import numpy as np
import pytest

from shared.apps import evaluation
from shared.pipeline.planner import ClosedLoop
from shared.pipeline.sim_loop import SimLoopIO
from shared.sim.episode import build_episode_worlds
from shared.sim.tasks import goal_iou

# The goal camera's refinement (a few seconds per episode) has no part in how these loops end.
NO_REFINEMENT = "planner.refine_goal_camera=false"


def _episode(task="push", seed=11, sets=(), io_class=SimLoopIO):
    cfg = evaluation.EvalConfig(sets=list(sets))
    stages = evaluation.stage_configs(cfg.deployment, evaluation.episode_sets(cfg, task, seed, "same", "d3fields"))
    ep, world, goal = build_episode_worlds(task, seed, "same")
    return ep, world, goal, io_class(stages, world, goal), stages


@pytest.fixture
def episode(request):
    made = []

    def make(*args, **kw):
        made.append(_episode(*args, **kw))
        return made[-1]

    yield make
    for ep, world, *_ in made:
        world.close()


def test_the_loop_ends_done_when_every_instance_is_at_its_goal(episode):
    """A push episode with a generous tolerance: a few pushes, then `done`, the object near its goal."""
    ep, world, goal, io, stages = episode(sets=["planner.planning.tolerance_px=25", "planner.max_actions=4"])
    start = goal_iou(world, ep, goal.seg, world.render("reference", noise=False).seg)
    end = ClosedLoop(stages.planner, io).run()
    assert end.state == "done" and "≤ 25 px" in end.reason, end
    assert 1 <= end.actions_executed <= 4 and io.executed > 0
    assert goal_iou(world, ep, goal.seg, world.render("reference", noise=False).seg) > start + 0.3
    assert [s.state for s in io.statuses][:2] == ["waiting", "planning"] and io.statuses[-1].final
    assert len(io.plans) == end.actions_executed + 1  # one plan per look, the last one says done


def test_the_loop_ends_refused_when_no_safe_action_helps(episode):
    """The planner's safety limits (as the arm's) keep the TCP above 0.5 m: no push can reach the object."""
    limits = "planner.limits={workspace_min_m: [-0.95, -0.75, 0.5], workspace_max_m: [0.7, 0.75, 1.3]}"
    ep, world, goal, io, stages = episode(sets=[limits, NO_REFINEMENT])
    q0 = world.arm_state().q_rad.copy()
    end = ClosedLoop(stages.planner, io).run()
    assert end.state == "refused" and end.actions_executed == 0, end
    assert io.executed == 0 and np.abs(world.arm_state().q_rad - q0).max() < 0.01  # the arm never moved


def test_an_estop_mid_action_ends_the_loop_failed_and_nothing_moves_after_it(episode):
    class EstopDuringPush(SimLoopIO):
        executed_at_estop = None

        def send(self, cmd):
            if cmd.source.endswith(" push"):  # the push stroke itself, after the approach and descent
                self.ctl.engage_estop("test: operator pressed the e-stop", "operator")
                self.executed_at_estop = self.executed
            super().send(cmd)

    ep, world, goal, io, stages = episode(sets=[NO_REFINEMENT], io_class=EstopDuringPush)
    end = ClosedLoop(stages.planner, io).run()
    assert end.state == "failed" and "estop" in end.reason, end
    assert any("refused" in e.message and "e-stop engaged" in e.message for e in io.errors), io.errors
    assert io.executed == io.executed_at_estop  # no motion after it, not even the way home
    held = world.arm_state().target_q_rad.copy()
    world.step(0.5)
    np.testing.assert_array_equal(world.arm_state().target_q_rad, held)


def test_a_motion_the_arm_never_reports_ends_the_loop_failed_after_the_motion_timeout(episode):
    class Silent(SimLoopIO):
        def send(self, cmd):
            if cmd.kind != "cartesian_pose":
                super().send(cmd)  # poses vanish: no refusal, no execution

    ep, world, goal, io, stages = episode(sets=["planner.motion_timeout_s=0.3", NO_REFINEMENT], io_class=Silent)
    end = ClosedLoop(stages.planner, io).run()
    assert end.state == "failed" and "not executed within 0.3 s" in end.reason, end
    assert end.actions_executed == 0


def test_a_track_that_cannot_be_planned_from_is_reported_and_the_next_one_is_used(episode):
    class OneBadTrack(SimLoopIO):
        spoiled = False

        def track_after(self, stamp_ns, timeout_s):
            t = super().track_after(stamp_ns, timeout_s)
            if t is not None and not self.spoiled:
                self.spoiled = True
                return dataclasses.replace(t, feats=np.zeros((len(t.points), 3), np.float32))
            return t

    ep, world, goal, io, stages = episode(sets=["planner.max_actions=1", NO_REFINEMENT], io_class=OneBadTrack)
    end = ClosedLoop(stages.planner, io).run()
    bad = [e.message for e in io.errors if "channel descriptors" in e.message]
    assert len(bad) == 1 and "fusion's and the planner's `features` must match" in bad[0], io.errors
    assert end.state in ("limit", "done") and end.actions_executed == 1, end


def test_the_same_seed_gives_the_same_actions(episode):
    """Simulated time and one thread per stage: two runs of an episode plan the same actions."""
    runs = []
    for _ in range(2):
        ep, world, goal, io, stages = episode(sets=["planner.max_actions=1"])
        ClosedLoop(stages.planner, io).run()
        runs.append(np.concatenate([p.actions[:1] for p in io.plans if len(p.actions)]))
    assert runs[0].shape == runs[1].shape and len(runs[0]) == 2  # the action, and the plan after it
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-9)
