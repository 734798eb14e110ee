"""Closed-loop evaluation: the pieces (2D baseline descriptors, summary, chart, task layouts, bad input) and
short closed-loop episodes with the weight-free defaults (DAISY features, geometry masks)."""

import numpy as np
import pytest

from shared import evaluation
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
    f = evaluation.single_view_features(pts, [near, far], maps)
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

    for bad, why in ((dict(masks="oracle"), "masks must be sim-oracle or geometry"),
                     (dict(per_instance=1), "need per_instance ≥ 3"), (dict(min_tracked=0.0), "min_tracked must be in"),
                     (dict(tolerance_px=0.0), "the tolerances > 0")):
        with pytest.raises(ValueError, match=why):
            evaluation.EvalConfig(**bad).validate()
    with pytest.raises(ValueError, match=r"^method must be one of \('d3fields', '2d'\), got '3d'$"):
        evaluation.run_episode("push", 0, method="3d")
    assert main(["eval", "--task", "push", "--episodes", "1", "--max-actions", "-1"]) == 2
    assert main(["eval", "--task", "push", "--episodes", "0"]) == 2


# The closed loop on short episodes, with the defaults (DAISY features, geometry masks, goal camera refined,
# registration, tracking). Measured here (keypoints from the surface path): rearrange seed 11 (a box and a
# fork) ends at IoU 0.86 after 2 actions (2d the same), push seed 3 (a shoe) at 0.97 after 1 (2d the same);
# Eq. 9 within 20 px 0.62 vs 0.46 and 0.15 vs 0.08. The bars below leave margin for another machine's
# floating point.
@pytest.fixture(scope="module")
def short_episodes():
    # The push episodes run in a second process while this one runs the rearrange episodes: each episode is
    # one process's work, and the machine has two cores.
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        push = {m: pool.apply_async(evaluation.run_episode, ("push", 3, "same", m, evaluation.EvalConfig(max_actions=3)))
                for m in evaluation.METHODS}
        out = {("rearrange", m): evaluation.run_episode("rearrange", 11, "same", m, evaluation.EvalConfig(max_actions=5))
               for m in evaluation.METHODS}
        out.update({("push", m): r.get(timeout=600) for m, r in push.items()})
    return out


@pytest.mark.slow
@pytest.mark.parametrize("task", ["rearrange", "push"])
def test_a_closed_loop_episode_reaches_its_goal(short_episodes, task):
    res, base = short_episodes[(task, "d3fields")], short_episodes[(task, "2d")]
    assert res.actions >= 1, res.notes
    assert res.iou_final >= 0.6 and res.iou_final > res.iou_start + 0.3, (res.iou_final, res.notes)
    assert res.success
    assert set(res.correspondence) == set(range(5, 55, 5)) and set(res.registered) == set(range(5, 55, 5))
    # Fused descriptors find the goal pixels better than one camera's (Eq. 9, before the registration), and
    # the loop gets at least as close to the goal.
    assert res.correspondence[20] > base.correspondence[20]
    assert res.iou_final >= base.iou_final - 0.05
    # Every action is traced, the keypoints were tracked between actions, and the trace says where things went.
    assert len(res.trace) == res.actions
    first = res.trace[0]
    assert {"before", "planned", "reached", "goal", "plan_error_mm", "execution_error_mm", "iou"} <= set(first)
    assert "tracked" in first["tracking"].values()
