"""The fusion core against a plain reference of Eq. 3–7 and against scenes whose geometry is known."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shared.core.fusion import DescriptorField, View, labels_to_probs
from shared.core.synth import look_at

MU = 0.02
DELTA = 1e-6


# -- reference ------------------------------------------------------------------------------------------------
def oracle(points, views, layer_maps=None, mu=MU, delta=DELTA):
    """Eq. 3–7 point by point per view, float64, the original's conventions (DESIGN.md): inside when the
    nearest pixel round(u), round(v) is in the image, depth at that pixel, layers bilinear on the map with
    taps off the map counting 0.

    Returns dist (N,), valid (N,), fused layer (N, C) or None, and `ambiguous` (N,): points within a hair
    of a decision boundary (rounding of the depth pixel, which includes the image border at u = −0.5 and
    W − 0.5, the near limit, d = −μ), where float32 and float64 may legitimately disagree."""
    n = len(points)
    num = np.zeros(n)
    cnt = np.zeros(n)
    feat = None if layer_maps is None else np.zeros((n, layer_maps[0].shape[2]))
    ambiguous = np.zeros(n, bool)
    eps = 1e-3
    for vi, view in enumerate(views):
        h, w = view.depth_m.shape
        for j, x in enumerate(points):
            cam = view.world_to_camera[:3, :3] @ x + view.world_to_camera[:3, 3]
            z = cam[2]
            if abs(z - 1e-4) < 1e-9:
                ambiguous[j] = True
            if z < 1e-4:
                continue
            uvw = view.intrinsics @ cam
            u, v = uvw[0] / z, uvw[1] / z
            if abs((u % 1) - 0.5) < eps or abs((v % 1) - 0.5) < eps:
                ambiguous[j] = True
            col, row = int(np.rint(u)), int(np.rint(v))
            if not (0 <= col <= w - 1 and 0 <= row <= h - 1):
                continue
            r = view.depth_m[row, col]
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
                ax, ay = fx_ - x0, fy_ - y0
                val = np.zeros(m.shape[2])
                for yy, wy in ((y0, 1 - ay), (y0 + 1, ay)):
                    for xx, wx in ((x0, 1 - ax), (x0 + 1, ax)):
                        if 0 <= yy < mh and 0 <= xx < mw:  # zero padding: taps off the map add nothing
                            val += wy * wx * m[yy, xx]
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
        uv = rng.uniform([-0.6, -0.6], [w - 0.4, h - 0.4], (150, 2))  # the half-pixel band around the image too
        rows = np.clip(np.rint(uv[:, 1]), 0, h - 1).astype(int)
        cols = np.clip(np.rint(uv[:, 0]), 0, w - 1).astype(int)
        z = v.depth_m[rows, cols] + rng.uniform(-0.04, 0.04, 150)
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
    in_band = np.zeros(len(pts), bool)  # seen by some view only through the half-pixel band around its image
    for v in views:
        h, w = v.depth_m.shape
        cam = pts @ v.world_to_camera[:3, :3].T + v.world_to_camera[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ v.intrinsics.T)[:, :2] / cam[:, 2:]
        kept = (cam[:, 2] > 0) & (np.rint(uv) >= 0).all(1) & (np.rint(uv) <= [w - 1, h - 1]).all(1)
        in_band |= kept & ((uv < 0) | (uv > [w - 1, h - 1])).any(1)
    assert (in_band & ref_v & keep).sum() > 10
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


def test_layer_table_holds_each_map_inside_a_zero_border(rng):
    """The table is allocated uninitialised: every cell must still be the map or 0 in its border, for read-only
    (decoded) and writable maps, float16 sources, and borders wider than one cell (maps finer than the image)."""
    views = random_views(rng, k=3)
    h_img, w_img = views[0].depth_m.shape
    maps = [rng.standard_normal((7, 9, 5)).astype(np.float16),
            rng.standard_normal((h_img * 4, w_img * 4, 5)).astype(np.float32),  # 4 cells per pixel: border 3
            rng.standard_normal((3, 4, 5)).astype(np.float32)]
    ro = np.frombuffer(maps[0].tobytes(), np.float16).reshape(maps[0].shape)  # as decode gives it
    assert not ro.flags.writeable
    for _ in range(3):  # garbage in freed memory the allocator may hand out again
        torch.full((sum((m.shape[0] + 8) * (m.shape[1] + 8) for m in maps), 5), float("nan")).sum()
        field = DescriptorField(views)
        field.add_layer("f", [ro, maps[1], maps[2]])
        layer = field._layers["f"]
        for i, m in enumerate(maps):
            h, w = m.shape[:2]
            b = int(layer.border[i, 0])
            assert b == (3 if i == 1 else 1)
            off = int(layer.offsets[i, 0])
            block = layer.table[off:off + (h + 2 * b) * (w + 2 * b)].view(h + 2 * b, w + 2 * b, 5)
            expect = torch.zeros_like(block)
            expect[b:b + h, b:b + w] = torch.from_numpy(m.astype(np.float32))
            assert torch.equal(block, expect)
        assert int(layer.offsets[-1, 0]) + (3 + 2) * (4 + 2) == layer.table.shape[0]


@pytest.mark.parametrize("tabled", [True, False])
def test_window_layers_sample_like_the_whole_zero_padded_map(rng, tabled):
    """A map given as the window outside which it is zero samples like the whole map in a table: windows inside,
    at and across the corners of maps of the image's and of other resolutions, read-only float16 windows, a scale."""
    views = random_views(rng, k=3)
    full, wins, origins = [], [], []
    for i, v in enumerate(views):
        h, w = v.depth_m.shape if i != 1 else (9, 11)  # view 1: a coarser map than its image
        m = np.zeros((h, w, 4), np.float32)
        r0, c0 = [(0, 0), (2, 3), (h - 5, w - 6)][i]
        win = rng.uniform(0, 1, (5, 6, 4)).astype(np.float32)
        m[r0:r0 + 5, c0:c0 + 6] = win
        full.append(m)
        wins.append(np.frombuffer(win.astype(np.float16).tobytes(), np.float16).reshape(win.shape))  # read-only
        origins.append((r0, c0))
    field = DescriptorField(views)
    field.add_layer("table", [m.astype(np.float16).astype(np.float32) * 0.5 for m in full])
    field.add_window_layer("window", wins, origins, [m.shape[:2] for m in full], tabled=tabled, scale=0.5)
    pts = rng.uniform(-0.4, 0.4, (3000, 3))
    s = field.evaluate(pts, layers=("table", "window"))
    assert s.layers["window"].dtype == torch.float32 and s.valid.float().mean() > 0.3
    np.testing.assert_allclose(s.layers["window"].numpy(), s.layers["table"].numpy(), atol=1e-6)
    assert float(s.layers["table"].abs().sum()) > 1
    one = field.sample_in_view("window", pts, np.full(len(pts), 2))
    np.testing.assert_allclose(one.numpy(), field.sample_in_view("table", pts, np.full(len(pts), 2)).numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="does not fit"):
        field.add_window_layer("bad", wins, [(0, 0), (0, 0), (100, 0)], [m.shape[:2] for m in full])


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
    from shared.apps.workflows import surface_points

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


# -- the image border, against the original's grid_sample --------------------------------------------------------
def grid_sample_reference(points, views, maps, mu=MU, delta=DELTA):
    """Eq. 3–7 written as the original evaluates them, float32: `grid_sample` on u/(W−1)·2−1 with
    align_corners=True and zero padding, depth nearest, layers bilinear. A view counts only where the point is
    at least 0.1 mm in front of it (the original's |z| ≥ 1e-4, restricted to z > 0 as DESIGN.md states).

    points (N, 3) world metres; maps: name → per-view (h, w, C) maps. Returns dist (N,) metres (0 where no
    view is valid), valid (N,) bool, name → fused (N, C), pixel coordinates uv (K, N, 2) and `inside`
    (K, N), where nearest sampling lands on a pixel of the image."""
    pts = torch.as_tensor(points, dtype=torch.float32)
    dists, vis, wts, uvs, inside = [], [], [], [], []
    sampled = {name: [] for name in maps}
    for i, view in enumerate(views):
        h, w = view.depth_m.shape
        rt = torch.as_tensor(view.world_to_camera[:3], dtype=torch.float32)
        k = torch.as_tensor(view.intrinsics, dtype=torch.float32)
        cam = pts @ rt[:, :3].T + rt[:, 3]
        z = cam[:, 2]
        front = z >= 1e-4
        # The original's projection: a point behind the camera lands on the image point-mirrored.
        uv = (cam @ k.T)[:, :2] / torch.where(z.abs() < 1e-4, torch.full_like(z, 1e-3), z)[:, None]
        grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1)[None, None]

        def sample(img, mode):  # img (C, h, w) → (N, C)
            return F.grid_sample(img[None], grid, mode=mode, padding_mode="zeros", align_corners=True)[0, :, 0].T

        r = sample(torch.as_tensor(view.depth_m, dtype=torch.float32)[None], "nearest")[:, 0]
        inside.append(sample(torch.ones(1, h, w), "nearest")[:, 0] > 0)
        d = r - z
        ok = (r > 0) & front & (d > -mu)
        dists.append(d.clamp(-mu, mu))
        vis.append(ok.float())
        wts.append(torch.exp(torch.clamp(mu - d.abs(), max=0) / mu))
        uvs.append(uv)
        for name, per_view in maps.items():
            sampled[name].append(sample(torch.as_tensor(per_view[i], dtype=torch.float32).permute(2, 0, 1),
                                        "bilinear"))
    v = torch.stack(vis)
    denom = delta + v.sum(0)
    dist = (torch.stack(dists) * v).sum(0) / denom
    coef = v * torch.stack(wts)
    fused = {name: (torch.stack(s) * coef[..., None]).sum(0) / denom[:, None] for name, s in sampled.items()}
    return dist, v.sum(0) > 0, fused, torch.stack(uvs), torch.stack(inside)


def _border_views(rng):
    """Three cameras at z = 0 looking along world +z, with power-of-two focal lengths and dyadic principal
    points and positions, so that the pixel coordinates of dyadic points at z = ±1, 0.5 are exact in float32
    whatever the order of operations: a point put at u = −0.5 is at −0.5 in every implementation, and only
    the sampling rule decides. Image sizes where grid_sample keeps and where it drops an exact half pixel."""
    views = []
    for i, (h, w) in enumerate([(7, 6), (6, 5), (9, 12)]):
        w2c = np.eye(4)
        w2c[:2, 3] = [0.125 * i, -0.0625 * i]
        intr = np.array([[8.0, 0, (w - 1) / 2 + 0.25], [0, 8.0, (h - 1) / 2 - 0.25], [0, 0, 1]])
        depth = (1 + rng.uniform(-0.03, 0.03, (h, w))).astype(np.float32)
        depth[rng.random((h, w)) < 0.1] = 0  # holes, some on the border rows and columns
        views.append(View(depth, intr, w2c, camera_id=str(i)))
    return views


def _points_at_pixels(view, uv, z):
    """World points (n, 3) that view projects to pixel coordinates uv (n, 2) at camera depth z (n,) metres."""
    k = view.intrinsics
    cam = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0] * z, (uv[:, 1] - k[1, 2]) / k[1, 1] * z, z], 1)
    c2w = np.linalg.inv(view.world_to_camera)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def test_half_pixel_border_band_matches_the_originals_grid_sample(rng):
    """Points in the half-pixel band around the image (u ∈ [−0.5, 0) or (W−1, W−0.5]), exactly on its
    edges, a hair outside it, behind the cameras and at the near plane: validity, distance, a low-resolution
    feature layer and full-resolution masks equal the original's grid_sample evaluation."""
    views = _border_views(rng)
    eps = 2.0 ** -12

    def edges(n):  # pixel coordinates along an axis of n pixels, crowded at both borders
        return [-0.5 - eps, -0.5, -0.5 + eps, -0.25, 0.0, 0.5, 1.5, n - 1.5, n - 1, n - 0.75,
                n - 0.5 - eps, n - 0.5, n - 0.5 + eps]

    groups, targets = [], []
    for i, view in enumerate(views):
        h, w = view.depth_m.shape
        uv = np.array([(u, v) for u in edges(w) for v in edges(h)])
        ones = np.ones(len(uv))
        for z in (1.0, 0.5, -1.0):  # on the depth (d within ±3 cm); 0.5 m in front of it; behind the camera
            groups.append(_points_at_pixels(view, uv, ones * z))
            targets.append((i, z, uv))
    principal = [np.array([[v.intrinsics[0, 2], v.intrinsics[1, 2]]]) for v in views]
    near = np.concatenate([_points_at_pixels(v, c, np.array([2.0 ** -15])) for v, c in zip(views, principal)])
    pts = np.concatenate(groups + [near]).astype(np.float32)
    # Layers coarser than the image (features), at its resolution (masks), over twice as fine, and a single
    # row: the zero padding and the corner alignment hold at any resolution.
    layers = {
        "feats": [rng.standard_normal((int(rng.integers(3, 6)), int(rng.integers(3, 6)), 5)).astype(np.float32)
                  for _ in views],
        "masks": [labels_to_probs(rng.integers(0, 3, v.depth_m.shape), 2) for v in views],
        "fine": [rng.standard_normal((2 * v.depth_m.shape[0] + 3, 2 * v.depth_m.shape[1] + 1, 2))
                 .astype(np.float32) for v in views],
        "row": [rng.standard_normal((1, 4, 3)).astype(np.float32) for _ in views],
    }
    ref_d, ref_v, ref_l, uv, inside = grid_sample_reference(pts, views, layers)

    # The construction holds: every point sits exactly at its intended pixel coordinates.
    start = 0
    for i, z, want in targets:
        np.testing.assert_array_equal(uv[i, start:start + len(want)].numpy(), want.astype(np.float32))
        start += len(want)
    # The cases are really there: valid points seen only through the band, exact half-pixel edges both kept
    # and dropped (grid_sample rounds half to even after its own normalisation round trip), points behind
    # the cameras that project onto positive depth, and near-plane points onto positive depth.
    size = torch.tensor([v.depth_m.shape[::-1] for v in views], dtype=torch.float32)[:, None, :]
    band = inside & ((uv < 0) | (uv > size - 1)).any(-1)
    assert int((ref_v & band.any(0) & ~(inside & ~band).any(0)).sum()) > 20
    edge = ((uv == -0.5) | (uv == size - 0.5)).any(-1)
    front = torch.as_tensor(pts[:, 2] > 0)
    assert int((edge & inside & front).sum()) > 10 and int((edge & ~inside & front).sum()) > 10
    behind = ~front & inside.any(0)
    assert int(behind.sum()) > 100 and not ref_v[behind].any()
    assert not ref_v[-len(views):].any()

    field = DescriptorField(views, chunk_points=101)  # several chunks, ragged last one
    for name, maps in layers.items():
        field.add_layer(name, maps)
    s = field.evaluate(pts, layers=tuple(layers))
    np.testing.assert_array_equal(s.valid.numpy(), ref_v.numpy())
    ok = ref_v.numpy()
    np.testing.assert_allclose(s.dist.numpy()[ok], ref_d.numpy()[ok], atol=1e-6)
    for name in layers:
        np.testing.assert_allclose(s.layers[name].numpy(), ref_l[name].numpy(), atol=1e-5, err_msg=name)
    # sample_in_view: the same zero-padded bilinear sample of one view's map wherever the point is inside it.
    in_front = torch.as_tensor(pts[:, 2] >= 1e-4)  # every camera sits at z = 0 looking along +z
    for i, view in enumerate(views):
        h, w = view.depth_m.shape
        grid = torch.stack([uv[i, :, 0] / (w - 1) * 2 - 1, uv[i, :, 1] / (h - 1) * 2 - 1], -1)[None, None]
        fmap = torch.as_tensor(layers["fine"][i]).permute(2, 0, 1)[None]
        want = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[0, :, 0].T
        got = field.sample_in_view("fine", pts, np.full(len(pts), i))
        seen = inside[i] & in_front
        np.testing.assert_allclose(got[seen].numpy(), want[seen].numpy(), atol=1e-5)
        assert bool((got[~seen] == 0).all())
