"""Closed-loop evaluation: the pieces (2D baseline descriptors, summary, chart, task layouts, bad input) and
short closed-loop episodes with the weight-free defaults (DAISY features, geometry masks)."""

import numpy as np
import pytest

from shared.apps import evaluation
from shared.core.keypoints import single_view_features
from shared.core.fusion import View


def _view(depth_m=1.0, fx=100.0, hw=(40, 60)):
    h, w = hw
    k = np.array([[fx, 0, (w - 1) / 2], [0, fx, (h - 1) / 2], [0, 0, 1.0]])
    color = np.zeros((h, w, 3), np.uint8)
    color[:, :, 0] = np.arange(w)[None, :] * 4  # red encodes the column
    return View(np.full((h, w), depth_m, np.float32), k, np.eye(4), color, camera_id="0")


def test_single_view_features_read_the_pixel_that_sees_the_point():
    near, far = _view(1.0), _view(2.0)
    maps = [v.color.astype(np.float32) / 255 for v in (near, far)]
    pts = np.array([[0.0, 0.0, 1.0],  # on the near view's surface, at its centre column (29.5 → 30 rounded)
                    [0.1, 0.0, 1.0],  # 10 px right
                    [0.0, 0.0, 1.5],  # no view's depth agrees: unseen
                    [0.0, 0.0, -1.0]])  # behind the cameras
    f = single_view_features(pts, [near, far], maps)
    assert f[0, 0] == pytest.approx(30 * 4 / 255, abs=1e-6) or f[0, 0] == pytest.approx(29 * 4 / 255, abs=1e-6)
    assert f[1, 0] == pytest.approx(f[0, 0] + 40 / 255, abs=1e-6)
    assert not f[2].any() and not f[3].any()


def test_summary_table_and_chart(tmp_path):
    rs = [evaluation.EpisodeResult("push", s, "same", m, 0.1, 0.5 + 0.1 * s, 0.5 + 0.1 * s >= 0.6, 2,
                                   {10: 0.2 * (m == "d3fields"), 20: 0.4}, {20: 0.9}, seconds=3.0)
          for s in range(3) for m in evaluation.METHODS]
    rows = evaluation.summarise(rs)
    assert [r["method"] for r in rows] == list(evaluation.METHODS)
    assert rows[0]["iou_final"] == pytest.approx(0.6) and rows[0]["success"] == pytest.approx(2 / 3)
    assert rows[0]["correspondence"][10] == pytest.approx(0.2) and rows[1]["correspondence"][10] == 0
    assert rows[0]["registered"][20] == pytest.approx(0.9) and rows[0]["actions"] == 2 and rows[0]["seconds"] == 3
    table = evaluation.format_table(rows)
    assert "push" in table and "d3fields" in table and "0.60" in table and "reg@20" in table
    import cv2

    evaluation.bar_chart(rows, tmp_path / "fig5.png")
    img = cv2.imread(str(tmp_path / "fig5.png"))
    assert img is not None and img.shape[0] > 100 and (img < 250).any()


def test_task_objects_start_and_end_within_the_arms_reach():
    from shared.robot.description import DEFAULT_BASE_XYZ_M
    from shared.sim.tasks import PUSH_REACH_M, REACH_M, make_episode

    base = np.asarray(DEFAULT_BASE_XYZ_M[:2])
    for task, reach in (("rearrange", REACH_M), ("push", PUSH_REACH_M)):
        for seed in range(40):
            ep = make_episode(task, seed)
            for name in ep.scored:
                for pose in (ep.start[name], ep.goal[name]):
                    assert np.linalg.norm(pose[0][:2] - base) <= reach + 1e-9, (task, seed, name)


def test_bad_configurations_are_refused():
    from shared.cli import main

    with pytest.raises(ValueError, match=r"success_iou must be in \(0, 1\]"):
        evaluation.EvalConfig(success_iou=0.0).validate()
    with pytest.raises(ValueError, match="expected PROCESS.key=value"):
        evaluation.EvalConfig(sets=["max_actions=3"]).validate()
    with pytest.raises(ValueError, match=r"^method must be one of \('d3fields', '2d', 'rigid'\), got '3d'$"):
        evaluation.run_episode("push", 0, method="3d")
    with pytest.raises(ValueError, match=r"task 'stack': the closed loop runs \['debris', 'mug-upright', 'push', "
                                         r"'rearrange'\]"):
        evaluation.run_episode("stack", 0)
    with pytest.raises(ValueError, match="record: in-process episodes only"):
        evaluation.EvalConfig(record="x", services=True).validate()
    with pytest.raises(ValueError, match=r"sets name processes \['nosuch'\]"):
        evaluation.stage_configs("deploy/sim.yaml", ["nosuch.seed=1"])
    assert main(["eval", "--task", "push", "--episodes", "0"]) == 2
    assert main(["eval", "--task", "push", "--episodes", "1", "--set", "planner.max_actions=-1"]) == 2


def test_debris_episodes_push_into_a_region_with_the_learned_dynamics_or_the_rigid_model(tmp_path):
    """The debris task's episode: the planner pushes every piece into the goal pile's region; with d3fields the
    MPC rolls out the learned GNN (trained when absent, here a checkpoint already there), with `rigid` the rigid
    push model on the same seed."""
    import torch

    from shared.core.gnn import GnnConfig, ParticleGnn, save_checkpoint
    from shared.pipeline.planner import PlannerServiceConfig, push_model

    torch.manual_seed(0)
    (tmp_path / "debris").mkdir()
    ck = save_checkpoint(ParticleGnn(GnnConfig(hidden=8, layers=1)), tmp_path / "debris" / "dynamics.pt",
                         {"task": "debris"})
    cfg = evaluation.EvalConfig(dynamics_dir=str(tmp_path), sets=["planner.max_actions=4"])
    learned = evaluation.stage_configs(cfg.deployment, evaluation.episode_sets(cfg, "debris", 3, "same", "d3fields"))
    rigid = evaluation.stage_configs(cfg.deployment, evaluation.episode_sets(cfg, "debris", 3, "same", "rigid"))
    for stages in (learned, rigid):
        p = stages.planner
        assert (p.mode, p.objective, p.max_actions) == ("push", "region", 4)  # the evaluation's sets win
        assert stages.sim.task == "debris" and stages.sim.seed == 3 and stages.fusion.per_instance == 8
    assert learned.planner.dynamics == "learned" and learned.planner.dynamics_checkpoint == str(ck.resolve())
    assert rigid.planner.dynamics == "rigid" and push_model(rigid.planner) is None
    from shared.core.gnn import LearnedPush

    assert isinstance(push_model(learned.planner), LearnedPush)
    with pytest.raises(FileNotFoundError, match="d3f train-dynamics --task debris"):
        push_model(PlannerServiceConfig(mode="push", dynamics="learned", dynamics_checkpoint=str(tmp_path / "no.pt")))
    with pytest.raises(ValueError, match="needs dynamics_checkpoint"):
        PlannerServiceConfig(mode="push", dynamics="learned").validate()
    with pytest.raises(ValueError, match="reached by pushing: set mode: push"):
        PlannerServiceConfig(objective="region").validate()


def test_pieces_inside_the_goal_pile_are_counted_in_the_world():
    from shared.sim.episode import build_episode_worlds
    from shared.sim.tasks import apply_state, pieces_inside
    from shared.sim.world import SimConfig

    ep, world, _ = build_episode_worlds("debris", 2, "same", SimConfig(seed=2))
    try:
        start = pieces_inside(world, ep)
        apply_state(world, ep.goal, settle_s=0.0)
        assert start < 0.5 and pieces_inside(world, ep) == 1.0
        name = ep.scored[0]
        far = dict(ep.goal)
        far[name] = (np.array([ep.goal[name][0][0] + 0.3, ep.goal[name][0][1], 0.001]), ep.goal[name][1])
        apply_state(world, far, settle_s=0.0)
        assert pieces_inside(world, ep) == pytest.approx(1 - 1 / len(ep.scored))
    finally:
        world.close()


def test_an_episode_runs_the_deployments_configs_with_its_own_overrides():
    """The stages an episode runs are deploy/sim.yaml's processes as `d3f up` would start them: their config
    files, the deployment's `set`, then the episode's task, seed, planner mode and fusion descriptors."""
    cfg = evaluation.EvalConfig(sets=["planner.max_actions=3"])
    stages = evaluation.stage_configs(cfg.deployment, evaluation.episode_sets(cfg, "push", 7, "same", "2d"))
    assert stages.sim.task == "push" and stages.sim.seed == 7 and stages.planner.mode == "push"
    assert stages.fusion.descriptors == "single_view" and stages.fusion.per_instance == 60  # sim.yaml's set
    assert stages.fusion.features == "bus" and stages.extractor.features == {"type": "daisy"}
    assert stages.planner.max_actions == 3 and stages.arm.speed_scale == 0.7
    assert {stages.sim.rig, stages.fusion.rig, stages.planner.rig, stages.arm.rig} == {"sim"}
    fused = evaluation.stage_configs(cfg.deployment, evaluation.episode_sets(cfg, "rearrange", 7, "same", "d3fields"))
    assert fused.fusion.descriptors == "fused" and fused.planner.mode == "pick_place"


# Short closed-loop episodes of the deployment's loop (deploy/sim.yaml: sim-oracle masks, DAISY from the
# extraction stage, the goal camera refined, registration), in process. Measured here: rearrange seed 11 (a box
# and a fork) IoU 0.00 → 0.94 after two actions (2d 0.45 after one), push seed 11 (a box) 0.01 → 0.78 after
# three (0.59 after two; 2d 0.37 after one); Eq. 9 within 20 px 0.64 vs 0.43 and 0.87 vs 0.57. The action caps
# below keep them short.
@pytest.fixture(scope="module")
def short_episodes(recorded_push_episode):
    # The baseline is compared on its first look's correspondences: one action of it is enough. Push with
    # D³Fields (three actions) is the run's recorded episode (tests/conftest.py).
    caps = {("rearrange", "d3fields"): 2, ("rearrange", "2d"): 1, ("push", "2d"): 1}
    out = {(task, m): evaluation.run_episode(task, 11, "same", m, evaluation.EvalConfig(
        sets=[f"planner.max_actions={cap}"])) for (task, m), cap in caps.items()}
    out[("push", "d3fields")] = recorded_push_episode[0]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("task", ["rearrange", "push"])
def test_a_closed_loop_episode_reaches_its_goal(short_episodes, task):
    res, base = short_episodes[(task, "d3fields")], short_episodes[(task, "2d")]
    assert res.actions >= 1, res.notes
    assert res.iou_final >= 0.6 and res.iou_final > res.iou_start + 0.3, (res.iou_final, res.notes)
    assert res.success and res.mode == "in-process" and res.loop in ("done", "limit", "refused"), res.notes
    assert set(res.correspondence) == set(range(5, 55, 5)) and set(res.registered) == set(range(5, 55, 5))
    # Fused descriptors find the goal pixels better than one camera's (Eq. 9, before the registration). The
    # final IoUs of one short episode are too close to rank the methods (the evaluation table does, over seeds).
    assert res.correspondence[20] > base.correspondence[20]
    assert base.actions == 1 and base.iou_final > base.iou_start
    # The goal camera as given is a few px off at the objects' height; refined, a fraction of a pixel.
    assert res.goal_camera_px["given"] > 1.0 and res.goal_camera_px["used"] < 0.5, res.goal_camera_px
    # Every executed action is traced, with where its object was, went and should go.
    assert len(res.trace) == res.actions
    for entry in res.trace:
        assert entry["object"] is not None and {"before", "reached", "goal", "error_mm", "iou"} <= set(entry)
        assert entry["action"] == ("pick_place" if task == "rearrange" else "push")
    assert "planned" in res.trace[0] if task == "rearrange" else "planned" not in res.trace[0]
    first = res.trace[0]
    assert first["error_mm"] < 0.5 * np.hypot(first["before"][0] - first["goal"][0], first["before"][1] - first["goal"][1])


def test_turned_goal_correspondence_is_scored_against_where_each_keypoint_lands():
    """One seed, the goal turned by 0° and 180° in place: a row per turn, every scored keypoint counted; at
    0° the registration puts the keypoints where they are (the goal is the start scene)."""
    rows = evaluation.turned_correspondence([11], turns_deg=(0, 180), progress=False)
    assert [r["turn_deg"] for r in rows] == [0, 180]
    assert all(r["keypoints"] >= 60 for r in rows), rows
    for r in rows:
        assert all(0.0 <= v <= 1.0 for k, v in r.items() if "@" in k and v is not None), r
    assert rows[0]["reg@20"] >= 0.9 and "reg_plain@20" in rows[0], rows[0]
    assert "reg@20" in evaluation.format_turn_table(rows) and "180°" in evaluation.format_turn_table(rows)


@pytest.mark.slow
def test_the_loop_stands_the_lying_mug_up_and_brings_it_to_its_goal():
    """mug-upright, seed 4, in process (the deployment's loop, planner mode upright): the first action stands
    the mug up (it leans 90° before; after, on one end or the other: the simulated mug is the same shape either
    way up), the correction after it brings it onto its goal (measured: IoU 0 → 0.90 in two actions)."""
    res = evaluation.run_episode("mug-upright", 4, "same", "d3fields", evaluation.EvalConfig())
    first = res.trace[0]
    assert first["object"] == "mug_0" and first["action"] == "pick_place", res.trace

    def standing(tilt_deg):
        return tilt_deg < 15 or tilt_deg > 165

    assert first["tilt_deg"][0] > 60 and standing(first["tilt_deg"][1]), first
    assert all(standing(t["tilt_deg"][1]) for t in res.trace if t.get("object") == "mug_0")  # it stays standing
    assert res.iou_start < 0.1 and res.iou_final >= 0.6, (res.iou_final, res.notes)
