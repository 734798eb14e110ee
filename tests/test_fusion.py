"""The fusion core against a plain reference of Eq. 3–7 and against scenes whose geometry is known."""

import numpy as np
import pytest
import torch

from shared.core.fusion import DescriptorField, View, labels_to_probs
from shared.core.synth import look_at

MU = 0.02
DELTA = 1e-6


# -- reference ------------------------------------------------------------------------------------------------
def oracle(points, views, layer_maps=None, mu=MU, delta=DELTA):
    """Eq. 3–7 point by point per view, float64, the original's conventions (DESIGN.md).

    Returns dist (N,), valid (N,), fused layer (N, C) or None, and `ambiguous` (N,): points within a hair
    of a decision boundary (rounding of the depth pixel, the image border, d = −μ), where float32 and
    float64 may legitimately disagree."""
    n = len(points)
    num = np.zeros(n)
    cnt = np.zeros(n)
    feat = None if layer_maps is None else np.zeros((n, layer_maps[0].shape[2]))
    ambiguous = np.zeros(n, bool)
    for vi, view in enumerate(views):
        h, w = view.depth_m.shape
        for j, x in enumerate(points):
            cam = view.world_to_camera[:3, :3] @ x + view.world_to_camera[:3, 3]
            z = cam[2]
            if z <= 0:
                continue
            uvw = view.intrinsics @ cam
            u, v = uvw[0] / z, uvw[1] / z
            eps = 1e-3
            if min(abs(u), abs(u - (w - 1)), abs(v), abs(v - (h - 1))) < eps:
                ambiguous[j] = True
            if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
                continue
            if abs((u % 1) - 0.5) < eps or abs((v % 1) - 0.5) < eps:
                ambiguous[j] = True
            r = view.depth_m[int(np.rint(v)), int(np.rint(u))]
            if r <= 0:
                continue
            d = r - z
            if abs(d + mu) < 1e-4:
                ambiguous[j] = True
            if d <= -mu:
                continue
            num[j] += np.clip(d, -mu, mu)
            cnt[j] += 1
            if feat is not None:
                m = layer_maps[vi]
                mh, mw = m.shape[:2]
                fx_ = u / (w - 1) * (mw - 1)
                fy_ = v / (h - 1) * (mh - 1)
                x0, y0 = int(np.floor(fx_)), int(np.floor(fy_))
                x1, y1 = min(x0 + 1, mw - 1), min(y0 + 1, mh - 1)
                ax, ay = fx_ - x0, fy_ - y0
                val = ((1 - ax) * (1 - ay) * m[y0, x0] + ax * (1 - ay) * m[y0, x1]
                       + (1 - ax) * ay * m[y1, x0] + ax * ay * m[y1, x1])
                wgt = np.exp(min(mu - abs(d), 0) / mu)
                feat[j] += wgt * val
    dist = num / (delta + cnt)
    if feat is not None:
        feat /= (delta + cnt)[:, None]
    return dist, cnt > 0, feat, ambiguous


def random_views(rng, k=3):
    views = []
    for i in range(k):
        h, w = int(rng.integers(20, 40)), int(rng.integers(25, 50))
        eye = rng.uniform([-1, -1, 0.5], [1, 1, 1.2])
        f = rng.uniform(20, 40)
        intr = np.array([[f, 0.0, (w - 1) / 2 + rng.uniform(-2, 2)], [0, f * rng.uniform(0.9, 1.1), (h - 1) / 2],
                         [0, 0, 1]])
        depth = rng.uniform(0.6, 1.8, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.1] = 0  # holes
        views.append(View(depth, intr, look_at(eye, rng.uniform(-0.1, 0.1, 3)),
                          rng.integers(0, 256, (h, w, 3), dtype=np.uint8), camera_id=str(i)))
    return views


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    views = random_views(rng)
    # Points spread widely (many behind some camera, off-image, or beyond the depth) and points near the
    # observed depth of some view, in front of and behind it.
    near = []
    for v in views:
        h, w = v.depth_m.shape
        uv = rng.uniform([0, 0], [w - 1, h - 1], (150, 2))
        z = v.depth_m[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)] + rng.uniform(-0.04, 0.04, 150)
        cam = np.stack([(uv[:, 0] - v.intrinsics[0, 2]) / v.intrinsics[0, 0] * z,
                        (uv[:, 1] - v.intrinsics[1, 2]) / v.intrinsics[1, 1] * z, z], 1)
        c2w = np.linalg.inv(v.world_to_camera)
        near.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
    pts = np.concatenate([rng.uniform(-1.5, 1.5, (400, 3))] + near)
    maps = [rng.standard_normal((int(rng.integers(3, 12)), int(rng.integers(3, 12)), 7)).astype(np.float32)
            for _ in views]
    ref_d, ref_v, ref_f, amb = oracle(pts, views, maps)
    field = DescriptorField(views, chunk_points=97)  # several chunks, ragged last one
    field.add_layer("feats", maps)
    s = field.evaluate(pts, layers=("feats",))
    keep = ~amb
    assert keep.mean() > 0.9
    behind_some = np.array([[(v.world_to_camera[:3, :3] @ p + v.world_to_camera[:3, 3])[2] < 0 for v in views]
                            for p in pts]).any(1)
    assert behind_some.sum() > 50  # the case is really exercised
    assert ref_v.sum() > 50 and (~ref_v).sum() > 50
    np.testing.assert_array_equal(s.valid.numpy()[keep], ref_v[keep])
    np.testing.assert_allclose(s.dist.numpy()[keep], ref_d[keep], atol=1e-4)
    np.testing.assert_allclose(s.layers["feats"].numpy()[keep], ref_f[keep], atol=1e-4)


def test_colour_layer_is_fused_colour(rng):
    views = random_views(rng, k=2)
    pts = rng.uniform(-1, 1, (300, 3))
    ref_d, ref_v, ref_c, amb = oracle(pts, views, [v.color.astype(np.float64) / 255 for v in views])
    s = DescriptorField(views).evaluate(pts, layers=("color",))
    np.testing.assert_allclose(s.layers["color"].numpy()[~amb], ref_c[~amb], atol=1e-4)


def test_half_precision_layers(rng):
    views = random_views(rng)
    pts = rng.uniform(-1, 1, (400, 3))
    maps = [rng.standard_normal((8, 9, 16)).astype(np.float32) for _ in views]
    full = DescriptorField(views)
    full.add_layer("f", maps)
    ref = full.evaluate(pts, layers=("f",)).layers["f"]
    for dtype in (torch.float16, torch.bfloat16):
        half = DescriptorField(views)
        half.add_layer("f", maps, dtype=dtype)
        out = half.evaluate(pts, layers=("f",)).layers["f"]
        assert out.dtype == dtype
        tol = 2e-2 if dtype == torch.float16 else 8e-2
        assert float((out.float() - ref).abs().max()) < tol


def test_gradients_flow_to_points(rng):
    views = random_views(rng)
    field = DescriptorField(views)
    field.add_layer("f", [rng.standard_normal((10, 12, 4)).astype(np.float32) for _ in views])
    pts = torch.tensor(rng.uniform(-0.3, 0.3, (50, 3)), dtype=torch.float32, requires_grad=True)
    s = field.evaluate(pts, layers=("f",))
    (s.layers["f"].sum() + s.dist.sum()).backward()
    assert pts.grad is not None and torch.isfinite(pts.grad).all() and pts.grad.abs().sum() > 0


def test_bad_inputs_are_named(rng):
    views = random_views(rng, k=2)
    field = DescriptorField(views)
    with pytest.raises(ValueError, match="points"):
        field.evaluate(np.zeros((5, 2)))
    with pytest.raises(KeyError, match="nope"):
        field.evaluate(np.zeros((5, 3)), layers=("nope",))
    with pytest.raises(ValueError, match="2 views"):
        field.add_layer("x", [np.zeros((3, 3, 2))])
    with pytest.raises(ValueError, match="channels"):
        field.add_layer("x", [np.zeros((3, 3, 2)), np.zeros((3, 3, 3))])
    with pytest.raises(ValueError, match="NaN"):
        View(np.zeros((4, 4), np.float32), np.full((3, 3), np.nan), np.eye(4))
    assert field.evaluate(np.zeros((0, 3))).dist.shape == (0,)


# -- known geometry --------------------------------------------------------------------------------------------
def _surface_samples(scene, views, rng, count=4000):
    """True surface points (on the analytic geometry) seen by at least one camera."""
    from shared.workflows import surface_points

    pts = surface_points(views, stride=1)
    pts = pts[rng.choice(len(pts), count, replace=False)].astype(np.float64)
    assert np.abs(scene.sdf(pts)).max() < 1e-4  # ray-cast depth lands on the geometry
    return pts


def test_surface_points_have_small_distance(synth_scene, rng):
    scene, views, _ = synth_scene
    pts = _surface_samples(scene, views, rng)
    s = DescriptorField(views).evaluate(pts)
    assert s.valid.all()
    assert float(np.median(np.abs(s.dist.numpy()))) < 1e-3


def test_sign_and_projective_bound_in_the_band(synth_scene, rng):
    scene, views, _ = synth_scene
    surf = _surface_samples(scene, views, rng, 20000)
    pts = surf + rng.normal(0, 0.012, surf.shape)
    sdf = scene.sdf(pts)
    s = DescriptorField(views).evaluate(pts)
    d, valid = s.dist.numpy(), s.valid.numpy()
    band = valid & (np.abs(sdf) > 0.003) & (np.abs(sdf) < MU)
    assert band.sum() > 5000
    assert (np.sign(d[band]) == np.sign(sdf[band])).mean() > 0.995
    # Projective distance never underestimates the true one by more than the pixel discretisation.
    near = valid & (np.abs(sdf) < MU)
    holds = np.abs(d[near]) >= np.minimum(np.abs(sdf[near]), MU) - 1e-3
    assert holds.mean() > 0.995


def test_occluded_views_do_not_count(synth_scene):
    scene, views, _ = synth_scene
    view = views[0]
    # An object pixel of camera 0, and points along its ray 1 cm and 5 cm behind the observed surface.
    _, _, segs = synth_scene
    rows, cols = np.nonzero(segs[0] > 0)
    r, c = rows[len(rows) // 2], cols[len(cols) // 2]
    surf = _backproject(view, r, c)
    centre = np.linalg.inv(view.world_to_camera)[:3, 3]
    ray = (surf - centre) / np.linalg.norm(surf - centre)
    z_dir = float((view.world_to_camera[:3, :3] @ ray)[2])
    shallow, deep = surf + ray * 0.01 / z_dir, surf + ray * 0.05 / z_dir
    s0 = DescriptorField([view]).evaluate(np.stack([shallow, deep]), details=True)
    assert bool(s0.valid[0]) and abs(float(s0.dist[0]) + 0.01) < 2e-3
    assert not bool(s0.valid[1]) and bool(s0.occluded[1])  # hidden > μ behind the surface: not counted
    # Fused over all cameras, each point's distance is the mean over exactly the views that see it.
    fused = DescriptorField(views).evaluate(np.stack([shallow, deep]))
    for j, p in enumerate((shallow, deep)):
        single = [DescriptorField([v]).evaluate(p[None]) for v in views]
        seen = [float(s.dist[0]) for s in single if s.valid[0]]
        if seen:
            assert abs(float(fused.dist[j]) - np.mean(seen)) < 1e-5
        else:
            assert not bool(fused.valid[j])


def _backproject(view, row, col):
    z = view.depth_m[row, col]
    k = view.intrinsics
    cam = np.array([(col - k[0, 2]) / k[0, 0] * z, (row - k[1, 2]) / k[1, 1] * z, z])
    c2w = np.linalg.inv(view.world_to_camera)
    return c2w[:3, :3] @ cam + c2w[:3, 3]


def test_points_outside_every_view_are_invalid(synth_scene):
    _, views, _ = synth_scene
    pts = np.array([[0.0, 0.0, 5.0], [3.0, 3.0, 0.0], [0.0, 0.0, -2.0], [10.0, -10.0, 1.0]])
    s = DescriptorField(views).evaluate(pts, layers=("color",))
    assert not s.valid.any()
    assert torch.all(s.dist == 0) and torch.all(s.layers["color"] == 0)


def test_masks_follow_eq7(synth_scene, rng):
    scene, views, segs = synth_scene
    m = scene.num_instances
    probs = [labels_to_probs(s, m) for s in segs]
    field = DescriptorField(views)
    field.add_layer("masks", probs)
    surf = _surface_samples(scene, views, rng, 300)
    pts = surf + rng.normal(0, 0.01, surf.shape)
    ref_d, ref_v, ref_p, amb = oracle(pts, views, probs)
    s = field.evaluate(pts, layers=("masks",))
    keep = ~amb
    np.testing.assert_allclose(s.layers["masks"].numpy()[keep], ref_p[keep], atol=1e-4)
    # On surfaces of object k, the fused probability of k dominates.
    surf_s = field.evaluate(surf, layers=("masks",))
    inst = np.array([min(range(m + 1), key=lambda i: abs(_inst_sdf(scene, p, i))) for p in surf])
    agree = (surf_s.layers["masks"].numpy().argmax(1) == inst).mean()
    assert agree > 0.95


def _inst_sdf(scene, p, i):
    return float(scene.instance_sdf(p[None], i)[0])


def test_snap_to_surface_lands_on_geometry(synth_scene, rng):
    scene, views, _ = synth_scene
    surf = _surface_samples(scene, views, rng, 2000)
    pts = surf + rng.normal(0, 0.003, surf.shape)
    moved, ok, _ = DescriptorField(views).snap_to_surface(pts)
    assert ok.float().mean() > 0.95
    err = np.abs(scene.sdf(moved.numpy()[ok.numpy()]))
    assert np.median(err) < 5e-4 and np.median(err) < np.median(np.abs(scene.sdf(pts)))


def test_sample_in_view_picks_one_view(rng):
    views = random_views(rng, k=3)
    field = DescriptorField(views)
    maps = [np.full((5, 6, 2), float(i + 1), np.float32) for i in range(3)]
    field.add_layer("m", maps)
    pts = rng.uniform(-0.2, 0.2, (200, 3))
    which = rng.integers(0, 3, 200)
    out = field.sample_in_view("m", pts, which).numpy()
    inside = np.array([DescriptorField([views[w]])._project(torch.tensor(p[None], dtype=torch.float32))[3][0, 0]
                       for p, w in zip(pts, which)])
    np.testing.assert_allclose(out[inside, 0], which[inside] + 1.0, rtol=1e-5)
    assert np.all(out[~inside] == 0)
