"""Keypoint tracking (paper Eq. 8): rigid motions in the MuJoCo sim, a blocked camera, warm start, a smoothly
deformed sheet, a static real scene, and malformed inputs."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from shared.core.fusion import DescriptorField, View
from shared.core.synth import look_at
from shared.core.tracking import KeypointTracker, TrackerConfig, so3_exp, so3_log, track_frame
from shared.perception.features import ClassicalFeatures

STEPS = 6  # frames of the rigid sequence: 5° and 5/6 cm each, 30° and 5 cm in all


def _median_mm(a, b) -> float:
    return float(np.median(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1))) * 1e3


# -- the simulated rigid sequence ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_sequence():
    """Three textured objects on the sim's table, seen by its four 640×480 RGB-D cameras; each turns by 5° about
    its vertical axis and slides 5/6 cm per frame for STEPS frames. Returns the keypoints of frame 0, per frame
    the rendered views with their classical feature maps, and the keypoints' true positions."""
    from shared.sim.objects import make_object
    from shared.sim.tasks import quat_mul, quat_z
    from shared.sim.world import SimConfig, SimWorld
    from shared.core.keypoints import extract_keypoints
    from shared.apps.workflows import masks_from_segmentation

    objs = [make_object("shoe", 1), make_object("box", 6), make_object("mug", 0)]  # checker-textured
    world = SimWorld(SimConfig(), objs)
    feats = ClassicalFeatures()
    place = {"shoe_1": (0.05, -0.12, 0.3), "box_6": (0.15, 0.1, 0.0), "mug_0": (-0.1, 0.12, 1.0)}
    poses = {n: (np.array([x, y, 0.001]), quat_z(a)) for n, (x, y, a) in place.items()}
    heading = {n: np.array([np.cos(2.1 * k), np.sin(2.1 * k), 0.0]) for k, n in enumerate(place)}

    def shoot():
        for name, (pos, quat) in poses.items():
            world.set_object_pose(name, pos, quat)
        world.forward()
        rendered = world.render_all(noise=False)
        maps = [feats.extract(r.color).feats for r in rendered]
        return rendered, maps, {n: world.object_transform(n) for n in place}

    try:
        first, maps0, tf0 = shoot()
        masks, _ = masks_from_segmentation([r.seg for r in first])
        fld = _field(first, maps0)
        kp = extract_keypoints(fld, np.array([[-0.25, 0.3], [-0.3, 0.3], [0.0, 0.15]]), 100, masks=masks,
                               feature_layer="feats")
        frames = []
        for _ in range(STEPS):
            poses = {n: (p + heading[n] * 0.05 / STEPS, quat_mul(quat_z(np.radians(30 / STEPS)), q))
                     for n, (p, q) in poses.items()}
            rendered, maps, tf = shoot()
            truth = kp.points.copy()
            for k, name in enumerate(place):
                motion = tf[name] @ np.linalg.inv(tf0[name])
                sel = kp.instance == k + 1
                truth[sel] = kp.points[sel] @ motion[:3, :3].T + motion[:3, 3]
            frames.append((rendered, maps, truth))
    finally:
        world.close()
    return kp, frames, tf0, tf


def _field(rendered, maps, blocked: int | None = None) -> DescriptorField:
    """The fused field of rendered views with feature maps as layer "feats"; camera `blocked` sees no depth."""
    views = [View(np.zeros_like(r.depth_m) if i == blocked else r.depth_m, r.intrinsics, r.world_to_camera, r.color)
             for i, r in enumerate(rendered)]
    fld = DescriptorField(views)
    fld.add_layer("feats", maps)
    return fld


def _run(kp, frames, config=None, blocked=None):
    trk = KeypointTracker(kp.points, kp.instance, kp.feats, config)
    results = [trk.step(_field(rendered, maps, blocked)) for rendered, maps, _ in frames]
    return results


@pytest.fixture(scope="module")
def warm_run(sim_sequence):
    """The sequence tracked with the defaults (warm start on)."""
    kp, frames, _, _ = sim_sequence
    return _run(kp, frames)


def test_sequence_is_a_rigid_motion_of_5cm_and_30deg(sim_sequence):
    kp, frames, tf0, tf_last = sim_sequence
    assert np.bincount(kp.instance).tolist() == [0, 100, 100, 100]
    for name in tf0:
        motion = tf_last[name] @ np.linalg.inv(tf0[name])
        angle = np.degrees(np.linalg.norm(so3_log(torch.from_numpy(motion[None, :3, :3])).numpy()))
        assert angle == pytest.approx(30, abs=0.5)
        assert np.linalg.norm(tf_last[name][:3, 3] - tf0[name][:3, 3]) == pytest.approx(0.05, abs=0.002)


def test_rigid_motion_is_tracked_within_5mm(sim_sequence, warm_run):
    kp, frames, _, _ = sim_sequence
    results = warm_run
    last, truth = results[-1], frames[-1][2]
    assert _median_mm(last.points, truth) < 5.0
    for inst in (1, 2, 3):  # every instance, not only the pooled median
        sel = kp.instance == inst
        assert _median_mm(last.points[sel], truth[sel]) < 8.0
    # The transforms say the same as the points: x = T s⁰ per instance.
    for row, inst in enumerate(last.instance_ids):
        sel = kp.instance == inst
        tf = last.transforms[row]
        assert np.allclose(kp.points[sel] @ tf[:3, :3].T + tf[:3, 3], last.points[sel], atol=1e-5)
        angle = np.degrees(np.linalg.norm(so3_log(torch.from_numpy(tf[None, :3, :3])).numpy()))
        assert angle == pytest.approx(30, abs=3)


def test_rigid_motion_with_one_camera_blocked_is_tracked_within_1cm(sim_sequence):
    kp, frames, _, _ = sim_sequence
    results = _run(kp, frames, blocked=0)
    assert _median_mm(results[-1].points, frames[-1][2]) < 10.0


def test_warm_start_needs_fewer_iterations_for_the_same_error(sim_sequence, warm_run):
    """Constant velocity: predicting each frame from the last motion saves iterations and keeps the error."""
    kp, frames, _, _ = sim_sequence
    warm = warm_run
    cold = _run(kp, frames, TrackerConfig(warm_start=False))
    # The first frame has no history: both start from rest.
    assert warm[0].iterations == cold[0].iterations
    assert sum(r.iterations for r in warm[1:]) < sum(r.iterations for r in cold[1:])
    truth = frames[-1][2]
    assert _median_mm(warm[-1].points, truth) <= _median_mm(cold[-1].points, truth) + 0.5


# -- a deformable sheet ---------------------------------------------------------------------------------------
def _cameras(num=4, radius=0.45, height=0.4, size=(240, 320), f=300.0):
    h, w = size
    k = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    return [(k, look_at((radius * np.cos(a), radius * np.sin(a), height), (0, 0, 0.01)), size)
            for a in np.pi / 4 + 2 * np.pi * np.arange(num) / num]


def _texture(rng):
    """A smooth random colour pattern of material coordinates (a, b) metres: 8 plane waves per channel."""
    waves = rng.normal(size=(3, 8, 2)) * 2 * np.pi / rng.uniform(0.015, 0.05, size=(3, 8, 1))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 8))

    def colour(a, b):
        arg = a[:, None, None] * waves[None, :, :, 0] + b[:, None, None] * waves[None, :, :, 1] + phases[None]
        return np.clip(128 + 200 * np.sin(arg).mean(2), 0, 255)

    return colour


def _render_sheet(cameras, surface, colour, extent=(0.12, 0.09), spacing=0.001):
    """Views of a textured sheet over a checkered table (the plane z = 0). surface(a, b) → (n, 3) world points
    of material coordinates a ∈ [−ex, ex], b ∈ [−ey, ey] metres; the sheet is splatted with a depth buffer at
    `spacing` (finer than a pixel's footprint, so no holes), the table ray-cast exactly. Returns the views and
    their segmentations (1 = sheet)."""
    a, b = np.meshgrid(np.arange(-extent[0], extent[0], spacing), np.arange(-extent[1], extent[1], spacing),
                       indexing="ij")
    a, b = a.ravel(), b.ravel()
    pts, col_sheet = surface(a, b), colour(a, b)
    views, segs = [], []
    for k, w2c, (h, w) in cameras:
        c2w = np.linalg.inv(w2c)
        uu, vv = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones((h, w))], -1).reshape(-1, 3)
        dirs = rays @ c2w[:3, :3].T
        t = -c2w[2, 3] / dirs[:, 2]  # rays have camera z = 1: t is the depth
        hit = t > 0
        p = c2w[:3, 3] + dirs * t[:, None]
        shade = 110 + 50 * (np.sin(p[:, 0] * 70) * np.sin(p[:, 1] * 70) > 0)
        depth = np.where(hit, t, 0.0)
        color = np.stack([shade, shade * 0.8, shade * 0.6], 1) * hit[:, None]
        seg = np.zeros(h * w, np.uint8)
        cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        u = np.round(k[0, 0] * cam[:, 0] / z + k[0, 2]).astype(int)
        v = np.round(k[1, 1] * cam[:, 1] / z + k[1, 2]).astype(int)
        ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix, z, col = (v * w + u)[ok], z[ok], col_sheet[ok]
        order = np.lexsort((z, pix))
        first = order[np.unique(pix[order], return_index=True)[1]]  # nearest sample per pixel
        first = first[(z[first] < depth[pix[first]]) | (depth[pix[first]] == 0)]
        depth[pix[first]], color[pix[first]], seg[pix[first]] = z[first], col[first], 1
        views.append(View(depth.reshape(h, w).astype(np.float32), k, w2c, color.reshape(h, w, 3).astype(np.uint8)))
        segs.append(seg.reshape(h, w))
    return views, segs


def _bump(height, shift):
    """A sheet 1 cm above the table, lifted by a Gaussian bump (σ 5 cm) of `height` that also pushes it along x."""
    def surface(a, b):
        g = np.exp(-(a ** 2 + b ** 2) / (2 * 0.05 ** 2))
        return np.stack([a + shift * g, b, 0.01 + height * g], 1)
    return surface


def _sheet_keypoints(fld, surface, layer="feats", count=10):
    """count × count keypoints on the sheet (a regular grid of material coordinates 1.5 cm inside its edge):
    points (N, 3), labels (N,) all 1, their features in `layer` (N, C), and their material coordinates."""
    a, b = np.meshgrid(np.linspace(-0.105, 0.105, count), np.linspace(-0.075, 0.075, count), indexing="ij")
    a, b = a.ravel(), b.ravel()
    points = surface(a, b).astype(np.float32)
    s = fld.evaluate(points, layers=(layer,))
    assert s.valid.all()
    return points, np.ones(len(points), np.int32), s.layers[layer].numpy(), (a, b)


def _feature_field(views):
    fld = DescriptorField(views)
    fld.add_layer("feats", [ClassicalFeatures().extract(v.color).feats for v in views])
    return fld


def test_nonrigid_mode_follows_a_smooth_deformation_that_rigid_cannot():
    """A bump rising 1 cm and sliding 5 mm per frame for 4 frames: the per-point displacements follow it."""
    cams, colour = _cameras(), _texture(np.random.default_rng(0))
    points, labels, feats, (a, b) = _sheet_keypoints(_feature_field(_render_sheet(cams, _bump(0.0, 0.0), colour)[0]),
                                                     _bump(0.0, 0.0))
    steps = [(0.01 * i, 0.005 * i) for i in range(1, 5)]
    fields = [_feature_field(_render_sheet(cams, _bump(h, s), colour)[0]) for h, s in steps]
    truth = _bump(*steps[-1])(a, b)
    errors = {}
    for nonrigid in (False, True):
        trk = KeypointTracker(points, labels, feats, TrackerConfig(nonrigid=nonrigid))
        for fld in fields:
            res = trk.step(fld)
        errors[nonrigid] = np.linalg.norm(res.points - truth, axis=1)
        assert np.array_equal(res.instance, labels)
        assert (res.displacements is not None) == nonrigid
    rigid, nonrigid = errors[False], errors[True]
    moving = np.linalg.norm(truth - points, axis=1) > 0.01  # the bump; the rim hardly moves
    assert moving.sum() >= 10
    assert np.median(nonrigid[moving]) < 0.4 * np.median(rigid[moving])
    assert np.percentile(nonrigid, 90) < 0.4 * np.percentile(rigid, 90)
    assert np.median(nonrigid) < min(0.005, np.median(rigid))


# -- a moving textured plane: fast checks of the solver's contract ------------------------------------------
@pytest.fixture(scope="module")
def sliding_sheet():
    """A flat textured sheet turned by 4° and moved by (8, −5) mm in its plane: the colour layer of the views
    before and after, keypoints with colour features, and their true positions."""
    cams, colour = _cameras(size=(180, 240), f=225.0), _texture(np.random.default_rng(1))
    flat = _bump(0.0, 0.0)
    points, labels, feats, _ = _sheet_keypoints(DescriptorField(_render_sheet(cams, flat, colour)[0]), flat,
                                                layer="color")
    rot = so3_exp(torch.tensor([[0.0, 0.0, np.radians(4)]], dtype=torch.float64))[0].numpy()
    shift = np.array([0.008, -0.005, 0.0])

    def moved(a, b):
        return flat(a, b) @ rot.T + shift

    after, _ = _render_sheet(cams, moved, colour)
    kp = SimpleNamespace(points=points, instance=labels, feats=feats)
    return kp, DescriptorField(after), points @ rot.T + shift


def test_any_layer_tracks_and_instance_labels_come_back_sorted(sliding_sheet):
    kp, fld, truth = sliding_sheet
    # Split the sheet into two instances with arbitrary labels, both moving alike.
    labels = np.where(kp.points[:, 0] > 0, 7, 3).astype(np.int32)
    res = track_frame(fld, kp.points, labels, kp.feats, config=TrackerConfig(feature_layer="color"))
    assert res.instance_ids.tolist() == [3, 7]
    assert res.transforms.shape == (2, 4, 4) and res.cost.shape == (2,)
    assert np.array_equal(res.instance, labels)
    assert _median_mm(res.points, truth) < 2.0
    assert res.valid.all() and res.evaluated_points > 0 and 1 <= res.iterations <= 15


@pytest.mark.parametrize("loss", ["norm", "huber", "cauchy", "squared"])
def test_every_robust_loss_recovers_the_motion(sliding_sheet, loss):
    kp, fld, truth = sliding_sheet
    res = track_frame(fld, kp.points, kp.instance, kp.feats,
                      config=TrackerConfig(feature_layer="color", loss=loss, loss_scale=0.05))
    assert _median_mm(res.points, truth) < 3.0


def test_robust_loss_resists_corrupted_reference_features(sliding_sheet):
    """A third of the keypoints carry wrong reference features: a redescending loss (Cauchy) ignores them,
    plain least squares is pulled off."""
    kp, fld, truth = sliding_sheet
    feats = kp.feats.copy()
    rng = np.random.default_rng(0)
    bad = rng.random(len(feats)) < 0.33
    feats[bad] = rng.random((bad.sum(), 3)).astype(np.float32)
    err = {}
    for loss in ("squared", "cauchy"):
        res = track_frame(fld, kp.points, kp.instance, feats,
                          config=TrackerConfig(feature_layer="color", loss=loss, loss_scale=0.03))
        err[loss] = _median_mm(res.points[~bad], truth[~bad])
    assert err["cauchy"] < 3.0
    assert err["cauchy"] < err["squared"]


def test_bad_inputs_give_clear_errors(sliding_sheet):
    kp, fld, _ = sliding_sheet
    pts, inst, feats = kp.points, kp.instance, kp.feats
    cfg = TrackerConfig(feature_layer="color")
    with pytest.raises(KeyError, match="no layer 'feats'"):
        track_frame(fld, pts, inst, feats)
    with pytest.raises(ValueError, match="ref_feats has 5 channels, layer 'color' has 3"):
        track_frame(fld, pts, inst, np.zeros((len(pts), 5), np.float32), config=cfg)
    with pytest.raises(ValueError, match=r"ref_points must be \(N, 3\)"):
        track_frame(fld, pts[:, :2], inst, feats, config=cfg)
    bad = pts.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="ref_points must be finite"):
        track_frame(fld, bad, inst, feats, config=cfg)
    with pytest.raises(ValueError, match="instance must be"):
        track_frame(fld, pts, inst[:-1], feats, config=cfg)
    with pytest.raises(ValueError, match="instance must be"):
        track_frame(fld, pts, inst.astype(np.float32), feats, config=cfg)
    with pytest.raises(ValueError, match="ref_feats has 99 rows"):
        track_frame(fld, pts, inst, feats[:99], config=cfg)
    with pytest.raises(ValueError, match="no keypoints"):
        track_frame(fld, pts[:0], inst[:0], feats[:0], config=cfg)
    with pytest.raises(ValueError, match=r"init must be \(1, 4, 4\)"):
        track_frame(fld, pts, inst, feats, init=np.eye(4), config=cfg)
    with pytest.raises(ValueError, match="prior: rotation parts must be orthonormal"):
        track_frame(fld, pts, inst, feats, prior=np.diag([2.0, 1, 1, 1])[None], config=cfg)
    with pytest.raises(TypeError, match="DescriptorField"):
        track_frame(object(), pts, inst, feats, config=cfg)
    with pytest.raises(ValueError, match="unknown loss"):
        TrackerConfig(loss="l1").check()
    with pytest.raises(ValueError, match="fd_step_m"):
        track_frame(fld, pts, inst, feats, config=TrackerConfig(feature_layer="color", fd_step_m=(0.001, 0.002)))
    with pytest.raises(ValueError, match="max_iters"):
        KeypointTracker(pts, inst, feats, TrackerConfig(max_iters=0))
    with pytest.raises(ValueError, match=r"displacements must be \(100, 3\)"):
        track_frame(fld, pts, inst, feats, config=TrackerConfig(feature_layer="color", nonrigid=True),
                    displacements=np.zeros((3, 3)))


def test_the_original_loop_sees_the_same_field_and_follows_the_motion(sliding_sheet):
    """The benchmark's baseline: its own evaluation (the original's) agrees with the project's fusion, and its
    Adam loop moves the keypoints towards the truth."""
    from shared.core.tracking import OriginalField, original_adam_tracking

    kp, fld, truth = sliding_sheet
    colour = np.stack([v.color.astype(np.float32) / 255 for v in fld.views])
    orig = OriginalField(fld.views, torch.from_numpy(colour))
    rng = np.random.default_rng(0)
    pts = torch.from_numpy((truth + rng.normal(0, 0.01, truth.shape)).astype(np.float32))
    dist, valid, feats = orig.eval(pts)
    ours = fld.evaluate(pts, layers=("color",))
    assert torch.equal(valid, ours.valid)
    assert torch.allclose(dist[valid], ours.dist[valid], atol=1e-6)
    assert torch.allclose(feats, ours.layers["color"], atol=1e-5)
    out = original_adam_tracking(orig, kp.feats, kp.points[None])
    assert out.shape == (1, len(kp.points), 3)
    assert _median_mm(out[0], truth) < 0.5 * _median_mm(kp.points, truth)


def test_the_tracker_predicts_by_constant_velocity(sliding_sheet):
    import dataclasses

    kp, fld, _ = sliding_sheet
    trk = KeypointTracker(kp.points, kp.instance, kp.feats, TrackerConfig(feature_layer="color"))
    assert np.allclose(trk.prediction()[0], np.eye(4))  # only the first frame: at rest
    first = trk.step(fld)
    step = first.transforms[0]
    assert np.allclose(trk.prediction()[0][0], step @ step)  # the motion since the first frame, once more
    trk.update(dataclasses.replace(first, transforms=(step @ step)[None]))
    assert np.allclose(trk.prediction()[0][0], step @ step @ step)
    trk.config.warm_start = False
    assert np.allclose(trk.prediction()[0][0], step @ step)  # the last motion
    with pytest.raises(ValueError, match="not for these keypoints"):
        trk.update(dataclasses.replace(first, points=first.points[:5]))


def test_a_track_result_travels_as_a_track_message(sliding_sheet):
    from shared.codec import decode, encode
    from shared.messages import MessageError, Track

    kp, fld, _ = sliding_sheet
    labels = np.where(kp.points[:, 0] > 0, 7, 3).astype(np.int32)
    res = track_frame(fld, kp.points, labels, kp.feats, config=TrackerConfig(feature_layer="color", nonrigid=True))
    msg = Track(seq=4, source_seq=3, loss=float(res.cost.mean()), points=res.points, instance=res.instance,
                transforms=res.transforms, instance_ids=res.instance_ids.astype(np.int32),
                displacements=res.displacements)
    back = decode(encode(msg))
    assert np.array_equal(back.instance_ids, [3, 7]) and np.allclose(back.transforms, res.transforms)
    assert np.allclose(back.displacements, res.displacements)
    bad = res.transforms.copy()
    bad[0, :3, :3] *= 2
    with pytest.raises(MessageError, match="transforms"):
        decode(encode(Track(points=res.points, instance=res.instance, transforms=bad)))
    with pytest.raises(MessageError, match="instance_ids"):
        decode(encode(Track(points=res.points, instance=res.instance, transforms=res.transforms,
                            instance_ids=np.array([3], np.int32))))
    with pytest.raises(MessageError, match="instance"):
        decode(encode(Track(points=res.points, instance=res.instance, transforms=res.transforms,
                            instance_ids=np.array([3, 8], np.int32))))


def test_so3_exp_and_log_are_inverse():
    rng = np.random.default_rng(0)
    w = torch.from_numpy(rng.normal(size=(200, 3)))
    w = w / w.norm(dim=1, keepdim=True) * torch.from_numpy(rng.uniform(0, np.pi - 1e-3, (200, 1)))
    w[0] = 0
    w[1] = torch.tensor([1e-9, 0, 0])
    r = so3_exp(w)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-12)
    assert torch.allclose(so3_log(r), w, atol=1e-7)
    half_turn = so3_exp(torch.tensor([[0.0, np.pi, 0.0]], dtype=torch.float64))
    assert torch.allclose(so3_log(half_turn).abs(), torch.tensor([[0.0, np.pi, 0.0]], dtype=torch.float64), atol=1e-6)


# -- real data ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.realdata
def test_static_real_scene_does_not_drift(seven_scenes):
    """7-Scenes is static: keypoints of one 4-frame rig (frames 0, 20, 40, 60), tracked into another rig of
    the same place (10, 30, 50, 70), should stay where they are. Three instances: the kitchen cut in thirds."""
    from shared.core.datasets import load_7scenes_frames
    from shared.core.keypoints import farthest_point_sampling
    from shared.apps.workflows import surface_points

    rig_a = load_7scenes_frames(seven_scenes, [0, 20, 40, 60])
    rig_b = load_7scenes_frames(seven_scenes, [10, 30, 50, 70])
    fa, fb = _feature_field(rig_a), _feature_field(rig_b)
    pts = surface_points(rig_a, stride=8)
    lo, hi = np.percentile(pts, 10, 0), np.percentile(pts, 90, 0)
    s = fa.evaluate(pts, details=True)
    # Points seen on the surface by rig A, inside the central box.
    ok = (s.valid & (s.closest_view_dist < 0.003) & (s.dist.abs() < 0.005)).numpy()
    cand = pts[ok & (pts >= lo).all(1) & (pts <= hi).all(1)]
    third = np.clip(np.digitize(cand[:, 0], np.linspace(lo[0], hi[0], 4)), 1, 3)
    chosen, labels = [], []
    for inst in (1, 2, 3):
        c = torch.from_numpy(cand[third == inst])
        chosen.append(c[farthest_point_sampling(c, 100)].numpy())
        labels.append(np.full(len(chosen[-1]), inst, np.int32))
    points, labels = np.concatenate(chosen), np.concatenate(labels)
    feats = fa.evaluate(points, layers=("feats",)).layers["feats"].numpy()
    res = track_frame(fb, points, labels, feats)
    drift = np.linalg.norm(res.points - points, axis=1)
    assert np.median(drift) < 0.01
    for inst in (1, 2, 3):
        assert np.median(drift[labels == inst]) < 0.01
