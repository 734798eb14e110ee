import numpy as np
import pytest
import torch

from shared.core.fusion import Cancelled, DescriptorField, labels_to_probs
from shared.core.keypoints import extract_keypoints, extract_keypoints_box, farthest_point_sampling
from shared.core.mesh import extract_mesh, read_ply, vertex_colors, write_ply

BOUNDS = np.array([[-0.4, 0.4], [-0.35, 0.35], [0.0, 0.2]])


@pytest.fixture(scope="module")
def fused(synth_scene):
    scene, views, segs = synth_scene
    masks = [labels_to_probs(s, scene.num_instances) for s in segs]
    return scene, DescriptorField(views), masks


def test_keypoints_lie_on_their_instance_surfaces(fused):
    scene, field, masks = fused
    res = extract_keypoints(field, BOUNDS, per_instance=100, masks=masks, feature_layer="color")
    for inst in range(1, scene.num_instances + 1):
        pts = res.points[res.instance == inst]
        assert len(pts) == 100, f"instance {inst} got {len(pts)}"
        assert np.abs(scene.instance_sdf(pts, inst)).max() < 3e-3
        # Spread over the object, not clumped: FPS keeps points apart.
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts))
        assert d.min() > 1e-3
    assert np.all((res.points >= BOUNDS[:, 0] - 1e-6) & (res.points <= BOUNDS[:, 1] + 1e-6))
    assert res.feats.shape == (300, 3)
    # Coarse-to-fine: far fewer evaluations than the dense 1 mm grid (1.12e8 points).
    assert res.evaluated_points < 1.12e8 / 20


def test_coarse_to_fine_finds_what_a_dense_grid_finds(fused):
    scene, field, masks = fused
    obj = next(p for p in scene.primitives if p.instance == 1)
    c = np.array(obj.center)
    box = np.stack([c - 0.07, c + 0.07], 1)
    box[2, 0] = max(box[2, 0], 0.0)
    res = extract_keypoints_box(field, box, per_instance=1, masks=masks, instances=[1], snap=False)
    # The same filter on every point of the 1 mm grid over the box.
    axes = [np.arange(box[i, 0] + 0.0005, box[i, 1], 0.001) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    s = field.evaluate(grid, layers=("masks",), details=True)
    p = s.layers["masks"]
    dense = (s.valid & (s.dist.abs() < 0.005) & (s.closest_view_dist < 0.005) & (p.argmax(1) == 1)
             & (p[:, 1] > 0.6)).sum().item()
    assert dense > 1000
    assert res.candidates_per_instance[1] >= 0.99 * dense
    assert res.candidates_per_instance[1] <= dense


def _same_points(a, b):
    """Whether each point of a (n, 3) is a point of b (m, 3), float32 coordinate for coordinate."""
    rows = np.dtype((np.void, 12))
    return np.isin(np.ascontiguousarray(a, np.float32).view(rows).ravel(),
                   np.ascontiguousarray(b, np.float32).view(rows).ravel())


def test_surface_path_accepts_box_path_points_without_its_snap(fused):
    """Unsnapped, the surface path's candidates are grid points the box path keeps, and they cover the surface of
    the dense grid's survivors to within a few millimetres."""
    scene, field, masks = fused
    obj = next(p for p in scene.primitives if p.instance == 1)
    c = np.array(obj.center)
    box = np.stack([c - 0.07, c + 0.07], 1)
    box[2, 0] = max(box[2, 0], 0.0)
    ref = extract_keypoints_box(field, box, per_instance=1, masks=masks, instances=[1], snap=False, keep_accepted=True)
    res = extract_keypoints(field, box, per_instance=1, masks=masks, instances=[1], snap=False, keep_accepted=True)
    assert res.evaluated_points < ref.evaluated_points / 5
    got, want = res.accepted[1], ref.accepted[1]
    assert len(got) > 1000 and _same_points(got, want).all()
    near = torch.cdist(torch.from_numpy(want[::7]).double(), torch.from_numpy(got).double()).min(1).values
    assert float(near.quantile(0.99)) < 4e-3


def test_keypoints_agree_with_the_box_path_on_a_simulated_frame_set():
    """On a capture of the simulated tabletop (three objects, the sim's depth noise), fused as the service fuses it
    (messages from the bus, the pool's FeatureMaps, 3 instances × 100 keypoints): the same instances, and every
    keypoint, and every point the surface path accepts, is a point the box path accepts for the same instance;
    the keypoints spread over the box path's accepted points as far as its own keypoints do."""
    from shared.apps.bench.fusion_set import frame_set_blobs, sim_frame_set
    from shared.codec import decode
    from shared.perception.features import make_feature_backend
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig

    views, segs = sim_frame_set()
    blobs = frame_set_blobs(views, segs, make_feature_backend({"type": "daisy", "stride": 8}))
    entry = {k: decode(b) for k, b in blobs.items()}
    cams = [v.camera_id for v in views]
    out = {}
    for path in ("box", "surface"):
        cfg = FusionServiceConfig(cameras=cams, features="bus", per_instance=100, keypoints=path)
        out[path] = FrameSetFuser(cfg)(entry, keep_accepted=True).keypoints
    new, box = out["surface"], out["box"]
    assert sorted(set(new.instance.tolist())) == sorted(set(box.instance.tolist())) == [1, 2, 3]
    for i in (1, 2, 3):
        kp, acc = new.points[new.instance == i], box.accepted[i]
        assert len(kp) == 100
        # The agreement asked for is 1 mm; by construction it is exact.
        near = torch.cdist(torch.from_numpy(kp).double(), torch.from_numpy(acc).double()).min(1).values
        assert float(near.max()) < 1e-3
        assert _same_points(kp, acc).all() and _same_points(new.accepted[i], acc).all()
        spread = [torch.cdist(torch.from_numpy(acc[::5]).double(), torch.from_numpy(k).double()).min(1).values
                  .quantile(0.99).item() for k in (kp, box.points[box.instance == i])]
        assert spread[0] < 1.1 * spread[1] + 1e-3
    assert new.feats.shape == (300, box.feats.shape[1])
    assert new.evaluated_points < box.evaluated_points / 5


@pytest.mark.parametrize("after", [1, 3, 6, 12, 40])
def test_surface_path_stops_at_the_poll_that_asks(fused, after):
    """The stop hook is polled between views, levels and chunks of points and before each pick: the extraction
    raises Cancelled at the first poll that says so, wherever it falls."""
    _, field, masks = fused
    polls = []

    def stop():
        polls.append(1)
        return len(polls) > after

    field.should_stop = stop
    try:
        with pytest.raises(Cancelled):
            extract_keypoints(field, BOUNDS, per_instance=100, masks=masks)
    finally:
        field.should_stop = None
    assert len(polls) == after + 1


def test_keypoint_arguments_are_checked(fused):
    _, field, masks = fused
    for extract in (extract_keypoints, extract_keypoints_box):
        with pytest.raises(ValueError, match="bounds"):
            extract(field, [[0, -1], [0, 1], [0, 1]], masks=masks)
        with pytest.raises(ValueError, match="instances"):
            extract(field, BOUNDS, masks=masks, instances=[17])


def test_only_the_wanted_instances(fused):
    _, field, masks = fused
    res = extract_keypoints(field, BOUNDS, per_instance=20, masks=masks, instances=[2])
    assert set(res.instance.tolist()) == {2} and len(res.points) == 20 and list(res.candidates_per_instance) == [2]


def test_farthest_point_sampling():
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0, 1, 0], [0.05, 0.05, 0]])
    idx = farthest_point_sampling(pts, 3).tolist()
    assert set(idx) == {0, 1, 3} or set(idx) == {1, 3, 0}
    assert len(farthest_point_sampling(pts, 10)) == 5
    assert len(farthest_point_sampling(pts[:0], 3)) == 0


def test_mesh_lies_on_surfaces_and_round_trips(fused, tmp_path):
    scene, field, masks = fused
    field.add_layer("masks", masks)
    verts, faces = extract_mesh(field, [[-0.4, 0.4], [-0.35, 0.35], [-0.02, 0.2]], voxel_m=0.005)
    assert len(verts) > 1000 and len(faces) > 1000
    err = np.abs(scene.sdf(verts))
    assert np.median(err) < 2e-3
    cols = vertex_colors(field, verts, "instance")
    # Vertices near object k take k's palette colour.
    near1 = np.abs(scene.instance_sdf(verts, 1)) < 1e-3
    assert near1.sum() > 50
    assert len({tuple(c) for c in cols[near1]}) <= 3
    path = tmp_path / "m.ply"
    write_ply(path, verts, faces, cols)
    v2, f2, c2 = read_ply(path)
    np.testing.assert_array_equal(v2, verts)
    np.testing.assert_array_equal(f2, faces)
    np.testing.assert_array_equal(c2, cols)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_mesh_pca_colours(fused, rng):
    _, field, _ = fused
    field.add_layer("feats", [rng.standard_normal((48, 64, 16)).astype(np.float32) for _ in field.views])
    verts, _ = extract_mesh(field, [[-0.2, 0.2], [-0.2, 0.2], [-0.02, 0.1]], voxel_m=0.01)
    cols = vertex_colors(field, verts, "pca")
    assert cols.shape == (len(verts), 3) and cols.dtype == np.uint8 and cols.std() > 5
