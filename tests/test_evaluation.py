"""Closed-loop evaluation: the pieces (2D baseline descriptors, summary, chart) and one short episode."""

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
                                   {10: 0.2 * (m == "d3fields"), 20: 0.4}) for s in range(3) for m in evaluation.METHODS]
    rows = evaluation.summarise(rs)
    assert [r["method"] for r in rows] == list(evaluation.METHODS)
    assert rows[0]["iou_final"] == pytest.approx(0.6) and rows[0]["success"] == pytest.approx(2 / 3)
    assert rows[0]["correspondence"][10] == pytest.approx(0.2) and rows[1]["correspondence"][10] == 0
    table = evaluation.format_table(rows)
    assert "push" in table and "d3fields" in table and "0.60" in table
    import cv2

    evaluation.bar_chart(rows, tmp_path / "fig5.png")
    img = cv2.imread(str(tmp_path / "fig5.png"))
    assert img is not None and img.shape[0] > 100 and (img < 250).any()


@pytest.mark.slow
def test_a_closed_loop_push_episode_moves_the_object_towards_its_goal():
    res = evaluation.run_episode("push", 0, "same", "d3fields", evaluation.EvalConfig(max_actions=2))
    assert res.actions >= 1, res.notes
    assert res.iou_final > res.iou_start + 0.2, res
    assert set(res.correspondence) == set(range(5, 55, 5))
    assert 0 <= res.correspondence[20] <= 1
