"""Perception backends: tiny random transformers models built from configs (no network), the weight-free
backends, consistency across views and over time on simulated scenes, and real-data correspondence."""

import importlib.util

import numpy as np
import pytest
import torch

from shared.core.fusion import View
from shared.perception.features import (ClassicalFeatures, DaisyFeatures, Dinov2Features, aligned_grid,
                                        make_feature_backend)
from shared.perception.masks import GeometryMasks, MaskResult, SimOracleMasks, make_mask_backend

RNG_IMAGE = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)


# -- tiny models ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory):
    from transformers import Dinov2Config, Dinov2Model

    d = tmp_path_factory.mktemp("dinov2")
    Dinov2Model(Dinov2Config(hidden_size=48, num_hidden_layers=2, num_attention_heads=3,
                             intermediate_size=96)).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def tiny_grounded_sam(tmp_path_factory):
    from transformers import (BertConfig, BertTokenizerFast, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoImageProcessor, GroundingDinoProcessor, SamConfig, SamImageProcessor,
                              SamMaskDecoderConfig, SamModel, SamProcessor, SamPromptEncoderConfig,
                              SamVisionConfig, SwinConfig)

    root = tmp_path_factory.mktemp("gsam")
    gd, sam = root / "grounding-dino", root / "sam"
    gd.mkdir()
    vocab = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "mug", "fork", "box", "shoe"]
    (gd / "vocab.txt").write_text("\n".join(vocab) + "\n")
    tok = BertTokenizerFast(vocab_file=str(gd / "vocab.txt"))
    cfg = GroundingDinoConfig(
        backbone_config=SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4,
                                   out_indices=[2, 3, 4], image_size=64),
        use_timm_backbone=False,
        text_config=BertConfig(vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                               intermediate_size=64, max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
        encoder_ffn_dim=64, decoder_ffn_dim=64, num_queries=20, num_feature_levels=3, encoder_n_points=2,
        decoder_n_points=2, max_text_len=32)
    GroundingDinoForObjectDetection(cfg).save_pretrained(gd)
    GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 96,
                                                                            "longest_edge": 128}),
                           tokenizer=tok).save_pretrained(gd)
    vc = SamVisionConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=64, patch_size=16,
                         output_channels=32, global_attn_indexes=[1], mlp_dim=64, window_size=2, num_pos_feats=16)
    pc = SamPromptEncoderConfig(hidden_size=32, image_size=64, patch_size=16, mask_input_channels=4)
    mc = SamMaskDecoderConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_dim=64,
                              iou_head_hidden_dim=32)
    SamModel(SamConfig(vision_config=vc, prompt_encoder_config=pc, mask_decoder_config=mc)).save_pretrained(sam)
    SamProcessor(image_processor=SamImageProcessor(size={"longest_edge": 64},
                                                   pad_size={"height": 64, "width": 64})).save_pretrained(sam)
    return gd, sam


def test_dinov2_backend_from_a_local_directory(tiny_dinov2):
    fb = make_feature_backend({"type": "dinov2", "weights": str(tiny_dinov2)})
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    res = fb.extract(img)
    assert res.feats.shape == (48, 64, 48)  # H/10 × W/10 patch grid, C = hidden size
    assert res.feats.dtype == np.float32 and np.isfinite(res.feats).all()
    assert res.scale == pytest.approx(639 / 63)
    assert fb.model.device.type == "cpu" and fb.dtype == torch.float32  # half precision only on GPUs
    # Preprocessing really is ImageNet-normalised RGB: swapping channels changes the features.
    assert not np.allclose(fb.extract(img[..., ::-1].copy()).feats, res.feats)


def test_dinov2_missing_directory_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"^DINOv2 weights not found: no config\.json in .*nowhere") as err:
        Dinov2Features(str(tmp_path / "nowhere"))
    msg = str(err.value)
    assert "nowhere" in msg and "huggingface-cli download facebook/dinov2" in msg
    with pytest.raises(FileNotFoundError, match="none was given"):
        Dinov2Features(None)


def test_grounded_sam_backend(tiny_grounded_sam):
    gd, sam = tiny_grounded_sam
    backend = make_mask_backend({"type": "grounded-sam", "grounding_dino": str(gd), "sam": str(sam),
                                 "box_threshold": {"mug": 0.0, "fork": 0.0}, "text_threshold": 0.0})
    boxes, qidx, scores, queries = backend.detect(RNG_IMAGE, ["mug", "fork"])
    assert queries == ["mug", "fork"] and len(boxes) >= 1
    assert np.all(boxes[:, 0] <= boxes[:, 2]) and np.all(boxes[:, 2] <= 159) and set(qidx) <= {0, 1}
    res = backend.segment(RNG_IMAGE, ["mug", "fork"])
    m = res.num_instances
    assert res.label_map.shape == (120, 160) and res.label_map.dtype == np.int32
    assert res.probs.shape == (m + 1, 120, 160) and set(res.labels) <= {"mug", "fork"}
    assert res.label_map.max() <= m and len(res.scores) == m
    # A threshold nothing passes gives an empty, well-formed result.
    strict = make_mask_backend({"type": "grounded-sam", "grounding_dino": str(gd), "sam": str(sam),
                                "box_threshold": 1.01})
    empty = strict.segment(RNG_IMAGE, ["mug"])
    assert empty.num_instances == 0 and not empty.label_map.any()


def test_grounded_sam_missing_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="Grounding-DINO"):
        make_mask_backend({"type": "grounded-sam", "grounding_dino": str(tmp_path), "sam": str(tmp_path)})


def test_sam2_tracker_reports_missing_weights(tmp_path):
    from shared.perception.tracking import Sam2Tracker

    with pytest.raises(FileNotFoundError, match="SAM2"):
        Sam2Tracker(str(tmp_path))


def test_sam2_tracker_reports_missing_torchvision(tmp_path):
    """Where torchvision is absent, a weights folder is not enough: the error names the missing package."""
    if importlib.util.find_spec("torchvision") is not None:
        pytest.skip("torchvision is installed: test_sam2_tracker_with_a_random_model runs the tracker instead")
    from shared.perception.tracking import Sam2Tracker

    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(RuntimeError, match="torchvision"):
        Sam2Tracker(str(tmp_path))


def test_classical_features():
    fb = ClassicalFeatures()
    res = fb.extract(RNG_IMAGE)
    assert res.feats.shape == (30, 40, fb.channels) and 32 <= fb.channels <= 64
    np.testing.assert_allclose(np.linalg.norm(res.feats, axis=2), 1.0, atol=1e-4)
    with pytest.raises(ValueError, match="RGB uint8"):
        fb.extract(np.zeros((50, 50), np.uint8))


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth, non-repeating colour texture (noise summed over several blurs), uint8 RGB."""
    import cv2

    rng = np.random.default_rng(seed)
    img = sum(cv2.GaussianBlur(rng.normal(0, 1, (h, w, 3)).astype(np.float32), (0, 0), s) * s for s in (1.5, 4, 10))
    img = (img - img.min()) / (img.max() - img.min())
    return (40 + 170 * img).astype(np.uint8)


def test_daisy_features_shapes_and_defaults():
    fb = DaisyFeatures()
    res = fb.extract(RNG_IMAGE)
    assert res.feats.shape == (30, 40, fb.channels) and fb.channels == 202 and res.feats.dtype == np.float32
    assert res.feats.flags.c_contiguous and res.backend == "daisy"
    np.testing.assert_allclose(np.linalg.norm(res.feats, axis=2), 1.0, atol=1e-5)
    assert res.scale == pytest.approx(159 / 39)
    assert isinstance(make_feature_backend({}), DaisyFeatures)  # the weight-free default
    assert isinstance(make_feature_backend("classical"), ClassicalFeatures)  # still available
    small = DaisyFeatures(stride=1).extract(RNG_IMAGE[:16, :20])  # rings far off a tiny image still work
    assert small.feats.shape == (16, 20, 202) and np.isfinite(small.feats).all()


@pytest.mark.parametrize("bad", [np.zeros((50, 50), np.uint8), np.zeros((50, 50, 3), np.float32),
                                 np.zeros((50, 50, 4), np.uint8), np.zeros((10, 50, 3), np.uint8)])
def test_daisy_features_reject_bad_images(bad):
    with pytest.raises(ValueError,
                       match=r"^(expected an RGB uint8 image \(H, W, 3\), got|image \(10, 50\) is too small)"):
        DaisyFeatures().extract(bad)


@pytest.mark.parametrize("kwargs", [dict(stride=0), dict(radius=0), dict(rings=0), dict(orientations=1),
                                    dict(floor=-1), dict(colour_weight=-0.5)])
def test_daisy_features_reject_bad_parameters(kwargs):
    with pytest.raises(ValueError, match=r"^(stride must be ≥ 1|need radius > 0, rings ≥ 1|"
                                         r"presmooth, floor and colour_weight must be ≥ 0)"):
        DaisyFeatures(**kwargs)


def test_daisy_matches_a_shifted_brighter_view():
    """The same texture seen 23 px right and 11 px down, 30 % brighter with an offset, in another window:
    nearest-neighbour matches of interior cells land on the true offset (a whole-image gain and offset of
    the grey level cancels in the per-histogram normalisation; chroma moves little)."""
    from shared.perception.descriptor_eval import nearest_cell_pixels, sample_cells

    big = _texture(300, 400)
    dx, dy = 23, 11
    a = big[40:280, 40:360]  # 240 × 320
    b = np.clip(big[40 - dy:280 - dy, 40 - dx:360 - dx].astype(np.float32) * 1.3 + 10, 0, 255).astype(np.uint8)
    fb = DaisyFeatures()
    fa, fbm = fb.extract(a).feats, fb.extract(b).feats
    rng = np.random.default_rng(0)
    src = np.stack([rng.uniform(50, 270, 300), rng.uniform(50, 190, 300)], 1)  # away from the borders
    pred = nearest_cell_pixels(sample_cells(fa, src, (240, 320)), fbm, (240, 320))
    err = np.linalg.norm(pred - (src + [dx, dy]), axis=1)
    assert (err <= 3.0).mean() >= 0.95  # a cell is ~4 px: the nearest one is at most 2.9 px away


@pytest.mark.parametrize("turn_deg", [90, -90, 180, 45])
def test_daisy_descriptors_turn_with_the_image_by_their_rule(turn_deg):
    """The texture turned by turn_deg about the image centre (from +u towards +v): a cell's descriptor in the
    turned image is the original cell's descriptor turned by `DaisyFeatures.turned` (exactly at multiples of
    90°, up to resampling at 45°), and far from it as it is."""
    import cv2

    img = _texture(256, 256)
    fb = DaisyFeatures()
    rot = cv2.getRotationMatrix2D((127.5, 127.5), -turn_deg, 1.0)  # OpenCV's angle turns from +u towards −v
    f0 = fb.extract(img).feats
    f1 = fb.extract(cv2.warpAffine(img, rot, (256, 256), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT)).feats
    turned = fb.turned(f0, np.radians(turn_deg))
    assert turned.shape == f0.shape
    d_turned, d_plain = [], []
    for i in range(20, 44):  # cells away from the borders: cell (i, j) describes pixel (4j + 1.5, 4i + 1.5)
        for j in range(20, 44):
            u, v = rot @ np.array([4 * j + 1.5, 4 * i + 1.5, 1.0])
            ii, jj = int(round((v - 1.5) / 4)), int(round((u - 1.5) / 4))
            d_turned.append(np.linalg.norm(turned[i, j] - f1[ii, jj]))
            d_plain.append(np.linalg.norm(f0[i, j] - f1[ii, jj]))
    exact = turn_deg % 90 == 0
    assert np.mean(d_turned) < (0.01 if exact else 0.25 * np.mean(d_plain)), (np.mean(d_turned), np.mean(d_plain))
    assert np.mean(d_plain) > 0.2
    np.testing.assert_array_equal(fb.turned(f0, 0.0), f0)
    with pytest.raises(ValueError, match="202 channels"):
        fb.turned(f0[..., :10], 1.0)


@pytest.mark.parametrize("backend", [DaisyFeatures, ClassicalFeatures])
def test_map_cells_sit_at_corner_aligned_pixels(backend):
    """Cell (i, j) describes pixel (j·(W − 1)/(w − 1), i·(H − 1)/(h − 1)), fractional in general: the
    stride-4 map equals the per-pixel (stride-1) map read bilinearly there, and is further from the map read
    at the rounded pixels (what sampling at integer pixels would give)."""
    from shared.perception.descriptor_eval import sample_cells

    img = _texture(120, 160, seed=2)
    coarse = backend(stride=4).extract(img).feats
    fine = backend(stride=1).extract(img).feats
    rows, cols = aligned_grid(120, 160, 4)
    assert coarse.shape[:2] == (len(rows), len(cols)) == (30, 40)
    uu, vv = np.meshgrid(cols, rows)
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    exact = sample_cells(fine, uv, (120, 160))
    rounded = sample_cells(fine, np.rint(uv), (120, 160))
    got = coarse.reshape(-1, coarse.shape[2])
    inner = ((uv[:, 0] > 8) & (uv[:, 0] < 151) & (uv[:, 1] > 8) & (uv[:, 1] < 111))
    d_exact = np.linalg.norm(got - exact, axis=1)[inner]
    d_round = np.linalg.norm(got - rounded, axis=1)[inner]
    assert np.median(d_exact) < 0.5 * np.median(d_round)


# -- consistency on simulated scenes -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_views():
    from shared.sim.tasks import apply_state, make_episode
    from shared.sim.world import SimConfig, SimWorld

    scenes = []
    for seed in (5, 11):
        ep = make_episode("rearrange", seed)
        world = SimWorld(SimConfig(), ep.objects)
        apply_state(world, ep.start)
        rendered = world.render_all()
        views = [View(r.depth_m, r.intrinsics, r.world_to_camera, r.color, str(i)) for i, r in enumerate(rendered)]
        scenes.append((ep, views, [r.seg for r in rendered]))
        world.close()
    return scenes


def assert_consistent(results, segs, num_objects, min_purity=0.9):
    """Every object: one predicted id, the same in every view that sees it; different objects, different ids.
    Purity is counted inside the object, a one-pixel band along its outline left out (there depth mixes the
    object and what is behind it; a thin fork far from a camera is mostly outline)."""
    import cv2

    ids = {}
    for g in range(1, num_objects + 1):
        seen = []
        for res, s in zip(results, segs):
            if (s == g).sum() < 200:
                continue
            px = cv2.erode((s == g).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            vals, counts = np.unique(res.label_map[px], return_counts=True)
            assert vals[counts.argmax()] != 0, f"object {g} unlabelled"
            assert counts.max() / px.sum() >= min_purity
            seen.append(int(vals[counts.argmax()]))
        assert len(set(seen)) == 1, f"object {g} has ids {seen} across views"
        ids[g] = seen[0]
    assert len(set(ids.values())) == len(ids)


@pytest.mark.parametrize("backend", ["geometry", "sim-oracle"])
def test_masks_consistent_across_views(sim_views, backend):
    for ep, views, segs in sim_views:
        assert 2 <= len(ep.objects) <= 5
        results = make_mask_backend(backend).segment_views(views, seg=segs)
        assert_consistent(results, segs, len(ep.objects))


def test_consensus_merges_per_view_ids(sim_views):
    from shared.perception.consensus import merge_views

    ep, views, segs = sim_views[0]
    rng = np.random.default_rng(0)
    per_view = []
    n = len(ep.objects)
    for s in segs:  # every view numbers the objects its own way, as a per-image model would
        lut = np.concatenate([[0], rng.permutation(np.arange(1, n + 1))])
        per_view.append(MaskResult(lut[s].astype(np.int32), ["thing"] * n, np.ones(n, np.float32)))
    merged = merge_views(views, per_view)
    assert_consistent(merged, segs, n, min_purity=0.95)
    assert len(merged[0].labels) == n


def test_geometry_labels_from_prototypes(sim_views):
    ep, views, segs = sim_views[0]
    fb = ClassicalFeatures()
    feats = [fb.extract(v.color).feats for v in views]
    # Prototypes: the mean descriptor of two objects in view 0.
    protos = {}
    for g in (1, 2):
        rows, cols = np.nonzero(segs[0] == g)
        fr = np.rint(rows / 479 * (feats[0].shape[0] - 1)).astype(int)
        fc = np.rint(cols / 639 * (feats[0].shape[1] - 1)).astype(int)
        protos[f"obj{g}"] = feats[0][fr, fc].mean(0)
    results = GeometryMasks().segment_views(views, prototypes=protos, features=feats)
    for g in (1, 2):
        vals, counts = np.unique(results[0].label_map[segs[0] == g], return_counts=True)
        assert results[0].labels[vals[counts.argmax()] - 1] == f"obj{g}"


def test_sim_oracle_needs_segmentation(sim_views):
    _, views, _ = sim_views[0]
    with pytest.raises(ValueError, match="segmentation"):
        SimOracleMasks().segment_views(views)


def test_ids_stay_fixed_while_objects_move():
    from shared.sim.tasks import apply_state, make_episode
    from shared.sim.world import SimConfig, SimWorld
    from shared.perception.tracking import IdTracker

    ep = make_episode("rearrange", 5)
    world = SimWorld(SimConfig(), ep.objects)
    apply_state(world, ep.start)
    tracker = IdTracker()
    first_ids = None
    geometry = GeometryMasks()
    for step in range(6):
        # Every object slides 1.5 cm per frame; the geometry backend numbers clusters afresh each time.
        for k, o in enumerate(world.objects):
            pos, quat = world.object_pose(o.name)
            world.set_object_pose(o.name, pos + [0.015 * np.cos(k), 0.015 * np.sin(k), 0], quat)
        world.forward()
        rendered = world.render_all()
        views = [View(r.depth_m, r.intrinsics, r.world_to_camera, r.color, str(i)) for i, r in enumerate(rendered)]
        segs = [r.seg for r in rendered]
        results = tracker.update(views, geometry.segment_views(views))
        ids = {}
        for g in range(1, len(ep.objects) + 1):
            vals, counts = np.unique(np.concatenate([r.label_map[s == g] for r, s in zip(results, segs)]),
                                     return_counts=True)
            ids[g] = int(vals[counts.argmax()])
        if first_ids is None:
            first_ids = ids
        assert ids == first_ids, f"frame {step}: {ids} vs {first_ids}"
    world.close()


# -- real data ----------------------------------------------------------------------------------------------------
@pytest.mark.realdata
def test_classical_correspondence_on_7scenes(seven_scenes):
    """Keypoints of frame 0 matched into frame 10 by Eq. 9 with classical descriptors; true positions from
    the known poses and depth. Measured: 52 % within 10 px (36 % within 5, 66 % within 20, 84 % within 50)."""
    from shared.core.correspondence import correspond
    from shared.core.datasets import load_7scenes_frames

    a, b = load_7scenes_frames(seven_scenes, [0, 10])
    fb = ClassicalFeatures(stride=4)
    fa, fbm = fb.extract(a.color).feats, fb.extract(b.color).feats
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(a.depth_m > 0)
    pick = rng.choice(len(rows), 3000, replace=False)
    r, c = rows[pick], cols[pick]
    z = a.depth_m[r, c]
    k = a.intrinsics
    cam = np.stack([(c - k[0, 2]) / k[0, 0] * z, (r - k[1, 2]) / k[1, 1] * z, z], 1)
    c2w = np.linalg.inv(a.world_to_camera)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    cb = world @ b.world_to_camera[:3, :3].T + b.world_to_camera[:3, 3]
    uv = cb @ b.intrinsics.T
    uv = uv[:, :2] / uv[:, 2:]
    inside = (cb[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= 639) & (uv[:, 1] >= 0) & (uv[:, 1] <= 479)
    depth_b = np.zeros(len(uv))
    depth_b[inside] = b.depth_m[np.rint(uv[inside, 1]).astype(int), np.rint(uv[inside, 0]).astype(int)]
    visible = inside & (depth_b > 0) & (np.abs(depth_b - cb[:, 2]) < 0.05)
    fr = np.rint(r / 479 * (fa.shape[0] - 1)).astype(int)
    fc = np.rint(c / 639 * (fa.shape[1] - 1)).astype(int)
    pred, _ = correspond(fbm, fa[fr, fc][visible], (480, 640), s=200.0)
    err = np.linalg.norm(pred - uv[visible], axis=1)
    assert visible.sum() > 1500
    assert (err <= 10).mean() >= 0.4


@pytest.mark.slow
@pytest.mark.realdata
def test_daisy_correspondence_on_7scenes(seven_scenes_descriptors):
    """7-Scenes pairs 30 frames apart (every 8th pair of the folder), 1000 points each, nearest neighbour over
    the whole target map (see shared/perception/descriptor_eval.py). The target, ≥ 65 % within 20 px, is
    asserted on the pairs whose poses agree with the images (verified sparse SIFT matches within 8 px of the
    pose-and-depth projection): on the others the truth itself is off by 13–32 px here. Measured: 84 % on
    the 7 verified pairs of these 13 (3 of the other 6, with truth off by 27–32 px, under 15 %), 65 % on
    all 13; classical 31 % on all 13."""
    pairs, scores, disagreement = seven_scenes_descriptors  # shared with the descriptor benchmark's test
    assert len(pairs) >= 10
    acc = np.asarray(scores["daisy"].within_tol)
    verified = disagreement <= 8.0
    assert verified.sum() >= 4, disagreement
    assert acc[verified].mean() >= 0.65, (acc, disagreement)
    assert acc.mean() >= 0.55, acc


def test_sam2_tracker_with_a_random_model():
    """Runs where torchvision is installed (transformers' SAM2 processors need it); skipped elsewhere."""
    pytest.importorskip("torchvision", reason="transformers' SAM2 processors need torchvision")
    import tempfile

    from transformers import Sam2ImageProcessor, Sam2VideoConfig, Sam2VideoModel, Sam2VideoProcessor
    from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor

    from shared.perception.tracking import Sam2Tracker

    with tempfile.TemporaryDirectory() as d:
        torch.manual_seed(0)
        Sam2VideoModel(Sam2VideoConfig()).save_pretrained(d)
        Sam2VideoProcessor(image_processor=Sam2ImageProcessor(),
                           video_processor=Sam2VideoVideoProcessor()).save_pretrained(d)
        tracker = Sam2Tracker(d)
        frames = [np.random.default_rng(i).integers(0, 255, (120, 160, 3), dtype=np.uint8) for i in range(3)]
        first = np.zeros((120, 160), np.int32)
        first[20:60, 30:80] = 1
        first[70:110, 90:150] = 2
        out = tracker.track(frames, MaskResult(first, ["a", "b"], np.ones(2, np.float32)))
    assert len(out) == 3 and all(o.shape == (120, 160) and o.dtype == np.int32 for o in out)
    assert set(np.unique(out[0])) == {0, 1, 2}  # the prompts come back on their own frame
    assert all(set(np.unique(o)) <= {0, 1, 2} for o in out)
