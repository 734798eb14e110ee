import re

import cv2
import numpy as np
import pytest

from shared.core.datasets import (DatasetError, list_times, load_7scenes_frames, load_d3fields_frame,
                                  write_d3fields_frame)
from shared.core.fusion import DescriptorField


@pytest.fixture
def written(tmp_path, synth_scene):
    scene, views, segs = synth_scene
    write_d3fields_frame(tmp_path, 0, views, segs)
    return tmp_path, views, segs


def test_round_trip(written):
    root, views, segs = written
    back, back_segs = load_d3fields_frame(root, 0, with_seg=True)
    assert list_times(root) == [0]
    assert len(back) == len(views)
    for a, b, sa, sb in zip(views, back, segs, back_segs):
        np.testing.assert_array_equal(a.color, b.color)
        assert np.abs(a.depth_m - b.depth_m).max() <= 0.0005 + 1e-6  # millimetre PNG
        np.testing.assert_allclose(a.world_to_camera, b.world_to_camera)
        np.testing.assert_allclose(a.intrinsics, b.intrinsics)
        np.testing.assert_array_equal(sa, sb)


def _expect(root, fragment):
    with pytest.raises(DatasetError, match=re.escape(fragment)) as err:
        load_d3fields_frame(root, 0)
    assert fragment in str(err.value), str(err.value)


def test_missing_files_are_named(written):
    root, _, _ = written
    (root / "camera_2" / "depth" / "0.png").unlink()
    _expect(root, "camera_2/depth/0.png")


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_d3fields_frame(tmp_path / "nope", 0)
    with pytest.raises(DatasetError, match="no camera_"):
        load_d3fields_frame(tmp_path, 0)


def test_mismatched_sizes(written):
    root, _, _ = written
    cv2.imwrite(str(root / "camera_1" / "depth" / "0.png"), np.zeros((10, 10), np.uint16))
    _expect(root, "camera_1/depth/0.png")


def test_wrong_depth_dtype(written):
    root, _, _ = written
    cv2.imwrite(str(root / "camera_0" / "depth" / "0.png"), np.zeros((480, 640), np.uint8))
    _expect(root, "uint16")


def test_non_finite_and_non_rigid_poses(written):
    root, _, _ = written
    pose = np.eye(4)
    pose[0, 3] = np.nan
    np.save(root / "camera_3" / "camera_extrinsics.npy", pose)
    _expect(root, "camera_3/camera_extrinsics.npy")
    np.save(root / "camera_3" / "camera_extrinsics.npy", np.diag([2.0, 1, 1, 1]))
    _expect(root, "rigid")
    np.save(root / "camera_3" / "camera_extrinsics.npy", np.eye(3))
    _expect(root, "shape")
    np.save(root / "camera_3" / "camera_extrinsics.npy", np.array(["a"] * 16).reshape(4, 4))
    _expect(root, "dtype")


def test_corrupt_image(written):
    root, _, _ = written
    (root / "camera_0" / "color" / "0.png").write_bytes(b"not a png")
    _expect(root, "camera_0/color/0.png")


def test_7scenes_bad_pose(tmp_path, seven_scenes):
    for name in ("camera-intrinsics.txt", "frame-000000.color.jpg", "frame-000000.depth.png"):
        (tmp_path / name).write_bytes((seven_scenes / name).read_bytes())
    (tmp_path / "frame-000000.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DatasetError, match="pose.txt"):
        load_7scenes_frames(tmp_path, [0])
    with pytest.raises(DatasetError, match="frame-000010"):
        load_7scenes_frames(tmp_path, [10])


@pytest.mark.realdata
def test_7scenes_fusion_reprojects_into_a_fifth_frame(seven_scenes):
    """Fuse 4 real frames; their surface points, re-projected into a fifth frame, match its depth."""
    from shared.apps.workflows import surface_points

    views = load_7scenes_frames(seven_scenes, [0, 20, 40, 60])
    fifth = load_7scenes_frames(seven_scenes, [30])[0]
    field = DescriptorField(views)
    rng = np.random.default_rng(0)
    cand = surface_points(views, stride=2)
    cand = cand[rng.choice(len(cand), 200_000, replace=False)]
    s = field.evaluate(cand, details=True)
    # Surface points of the fused field: valid, |d| small, and seen on a surface by a camera.
    pts = cand[(s.valid & (s.dist.abs() < 0.005) & (s.closest_view_dist < 0.005)).numpy()]
    moved, ok, _ = field.snap_to_surface(pts)
    pts = moved.numpy()[ok.numpy()]
    cam = pts @ fifth.world_to_camera[:3, :3].T + fifth.world_to_camera[:3, 3]
    z = cam[:, 2]
    u = fifth.intrinsics[0, 0] * cam[:, 0] / z + fifth.intrinsics[0, 2]
    v = fifth.intrinsics[1, 1] * cam[:, 1] / z + fifth.intrinsics[1, 2]
    h, w = fifth.depth_m.shape
    inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    r = np.zeros_like(z)
    r[inside] = fifth.depth_m[np.rint(v[inside]).astype(int), np.rint(u[inside]).astype(int)]
    use = inside & (r > 0)
    err = np.abs(r[use] - z[use])
    assert use.sum() > 5000
    # Points hidden from the fifth camera by something nearer are counted too; measured: median 5 mm.
    median = float(np.median(err))
    assert median < 0.02, f"median depth error {median * 1000:.1f} mm"
