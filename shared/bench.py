"""Benchmarks: figures of the project's paths and ratios against baselines run in the same process.

Peak memory of a step is the rise of the process's resident high-water mark (VmHWM, reset through
/proc/self/clear_refs) above its resident size before the step.
"""

from __future__ import annotations

import gc
import logging
import os
import platform
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from shared.core.constants import DEFAULT_MU_M
from shared.core.fusion import DescriptorField, View

log = logging.getLogger(__name__)


# -- memory ------------------------------------------------------------------------------------------------
def _status_kb(field_name: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def measure(fn, repeats: int = 3):
    """Run fn `repeats` times: (best seconds, peak extra resident MiB of one run or None, last result)."""
    best, peak, result = float("inf"), None, None
    for _ in range(repeats):
        result = None
        gc.collect()
        reset = False
        try:
            Path("/proc/self/clear_refs").write_text("5")
            reset = True
        except OSError:
            pass
        before = _status_kb("VmRSS")
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
        hwm = _status_kb("VmHWM")
        if reset and before is not None and hwm is not None:
            extra = max(0, hwm - before) / 1024
            peak = extra if peak is None else max(peak, extra)
    return best, peak, result


# -- the original's way of evaluating features ---------------------------------------------------------------
def baseline_fused_features(points: torch.Tensor, views: list[View], feats_chw: list[torch.Tensor],
                            mu: float = DEFAULT_MU_M, delta: float = 1e-6):
    """Eq. 3–7 as the original evaluates them: per view, `grid_sample` on u/(W−1)·2−1 with align_corners=True
    and zero padding (depth nearest, so a view counts where the rounded pixel is in the image; a (1, C, h, w)
    fp32 map bilinear), every view's (N, C) result stacked before the weighted sum. Points (N, 3) world
    metres; feats_chw per view (C, h, w). Returns dist (N,) metres, valid (N,), feats (N, C)."""
    dists, vis, wts, sampled = [], [], [], []
    for view, fmap in zip(views, feats_chw):
        w2c = torch.as_tensor(view.world_to_camera, dtype=torch.float32)
        k = torch.as_tensor(view.intrinsics, dtype=torch.float32)
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        # The original's guard against dividing by ~0; points behind the camera are dropped below (the
        # original keeps them, point-mirrored onto the image), as DESIGN.md states and the project does.
        uvw = cam @ k.T
        z_div = torch.where(z.abs() < 1e-4, torch.full_like(z, 1e-3), z)
        u = uvw[:, 0] / z_div
        v = uvw[:, 1] / z_div
        hgt, wid = view.depth_m.shape
        grid = torch.stack([u / (wid - 1) * 2 - 1, v / (hgt - 1) * 2 - 1], dim=-1)[None, None]
        depth = torch.as_tensor(view.depth_m, dtype=torch.float32)[None, None]
        # Off the image the zero padding reads depth 0, so no separate in-image test is needed.
        r = F.grid_sample(depth, grid, mode="nearest", padding_mode="zeros", align_corners=True)[0, 0, 0]
        d = r - z
        ok = (z >= 1e-4) & (r > 0) & (d > -mu)
        dists.append(d.clamp(-mu, mu))
        vis.append(ok.float())
        wts.append(torch.exp(torch.clamp(mu - d.abs(), max=0) / mu))
        sampled.append(F.grid_sample(fmap[None], grid, mode="bilinear", padding_mode="zeros",
                                     align_corners=True)[0, :, 0].T)
    vis_t = torch.stack(vis)
    denom = delta + vis_t.sum(0)
    dist = (torch.stack(dists) * vis_t).sum(0) / denom
    stacked = torch.stack(sampled)  # (K, N, C): the intermediate the project's path avoids
    feats = (stacked * (vis_t * torch.stack(wts))[..., None]).sum(0) / denom[:, None]
    return dist, vis_t.sum(0) > 0, feats


# -- scenes --------------------------------------------------------------------------------------------------
def bench_scene(seed: int = 0):
    from shared.core.synth import SynthScene

    scene = SynthScene.random(seed, 3)
    views, segs = scene.views()
    return scene, views, segs


def query_points(views: list[View], n: int, seed: int = 0) -> torch.Tensor:
    """n points near observed surfaces (surface samples plus up to ±3 cm noise), world metres."""
    from shared.workflows import surface_points

    rng = np.random.default_rng(seed)
    surf = surface_points(views, stride=2)
    pts = surf[rng.choice(len(surf), n)] + rng.uniform(-0.03, 0.03, (n, 3)).astype(np.float32)
    return torch.from_numpy(pts.astype(np.float32))


def bench_fusion(quick: bool = False) -> dict:
    torch.manual_seed(0)
    _, views, segs = bench_scene()
    pts = query_points(views, 60_000)
    repeats = 1 if quick else 3
    out = {"views": len(views), "image": list(views[0].depth_m.shape), "points_per_call": int(pts.shape[0]),
           "threads": torch.get_num_threads(), "cases": []}
    for channels in (384, 1024):
        h, w = 48, 64  # 1/10 of 480 × 640, as the original
        maps_hwc = [torch.randn(h, w, channels) for _ in views]
        maps_chw = [m.permute(2, 0, 1).contiguous() for m in maps_hwc]
        field = DescriptorField(views)
        field.add_layer("feats", maps_hwc)
        with torch.no_grad():
            t_base, m_base, (bd, bv, bf) = measure(lambda: baseline_fused_features(pts, views, maps_chw), repeats)
            t_fast, m_fast, s = measure(lambda: field.evaluate(pts, layers=("feats",)), repeats)
        diff_f = float((s.layers["feats"] - bf).abs().max())
        diff_d = float((s.dist - bd).abs().max())
        same_valid = bool((s.valid == bv).all())
        case = {"channels": channels, "baseline_points_per_s": pts.shape[0] / t_base,
                "project_points_per_s": pts.shape[0] / t_fast, "speedup": t_base / t_fast,
                "baseline_peak_mib": m_base, "project_peak_mib": m_fast,
                "memory_ratio": (m_fast / m_base) if (m_base and m_fast is not None) else None,
                "max_abs_diff_feats": diff_f, "max_abs_diff_dist": diff_d, "same_valid": same_valid}
        for dtype in (torch.float16, torch.bfloat16):
            f16 = DescriptorField(views)
            f16.add_layer("feats", maps_hwc, dtype=dtype)
            with torch.no_grad():
                t16, _, s16 = measure(lambda: f16.evaluate(pts, layers=("feats",)), repeats)
            case[f"project_{str(dtype).split('.')[-1]}_points_per_s"] = pts.shape[0] / t16
            case[f"max_abs_diff_{str(dtype).split('.')[-1]}"] = float((s16.layers["feats"].float() - bf).abs().max())
        out["cases"].append(case)
        field = None  # release the tables before the next channel count
        gc.collect()
    # Distance + masks only (what keypoint search evaluates most).
    from shared.workflows import masks_from_segmentation

    masks, _ = masks_from_segmentation(segs)
    field = DescriptorField(views)
    field.add_layer("masks", masks)
    with torch.no_grad():
        t_dm, _, _ = measure(lambda: field.evaluate(pts, layers=("masks",)), repeats)
    out["distance_and_masks_points_per_s"] = pts.shape[0] / t_dm
    out["keypoints"] = bench_keypoints(views, segs, repeats)
    return out


def bench_keypoints(views, segs, repeats: int = 3) -> dict:
    from shared.core.keypoints import extract_keypoints
    from shared.workflows import masks_from_segmentation

    masks, num = masks_from_segmentation(segs)
    field = DescriptorField(views)
    bounds = np.array([[-0.4, 0.4], [-0.35, 0.35], [0.0, 0.2]])  # 0.8 × 0.7 × 0.2 m
    with torch.no_grad():
        t, _, res = measure(lambda: extract_keypoints(field, bounds, 100, masks=masks, feature_layer="color"),
                            repeats)
    dense = int(np.prod(np.round((bounds[:, 1] - bounds[:, 0]) / 0.001)))
    return {"instances": num, "per_instance": [int((res.instance == i).sum()) for i in range(1, num + 1)],
            "seconds": t, "evaluated_points": res.evaluated_points, "dense_1mm_grid_points": dense,
            "evaluation_ratio": dense / max(res.evaluated_points, 1)}


def bench_sim(quick: bool = False) -> dict:
    """Physics, 4-camera rendering and IK timings of the simulated tabletop."""
    from shared.sim.tasks import apply_state, make_episode
    from shared.sim.world import SimConfig, SimWorld
    from shared.robot.kinematics import Gen3Kinematics

    ep = make_episode("rearrange", 0)
    world = SimWorld(SimConfig(), ep.objects)
    apply_state(world, ep.start)
    n_steps = 200 if quick else 1000
    t0 = time.perf_counter()
    world.step(n_steps * world.model.opt.timestep)
    physics = n_steps / (time.perf_counter() - t0)
    world.render_all()  # renderer warm-up
    sets = 2 if quick else 5
    t0 = time.perf_counter()
    for _ in range(sets):
        world.step(world.cfg.control_period_s)
        world.render_all()
    frame_sets = sets / (time.perf_counter() - t0)
    kin = Gen3Kinematics(base_to_world=world.base_transform)
    home = np.asarray(world.cfg.home_q_rad)
    rng = np.random.default_rng(0)
    times, ok = [], 0
    for _ in range(50 if quick else 300):
        target = kin.fk(np.clip(home + rng.normal(0, 0.5, 7), kin.lower, kin.upper))
        t0 = time.perf_counter()
        res = kin.ik(target, home)
        times.append(time.perf_counter() - t0)
        ok += res.success
    world.close()
    return {"physics_steps_per_s": physics, "timestep_s": world.model.opt.timestep,
            "frame_sets_per_s_4x640x480_rgb_depth_seg": frame_sets, "ik_median_ms": float(np.median(times)) * 1e3,
            "ik_p99_ms": float(np.percentile(times, 99)) * 1e3, "ik_success_rate": ok / len(times)}


def bench_perception(quick: bool = False) -> dict:
    """Images/s of the feature backends (DINOv2 with random weights of the real ViT-S/14 and ViT-L/14 sizes)
    and the time of fusion + cross-view consensus for a simulated frame set."""
    import tempfile

    from shared.perception.features import ClassicalFeatures, DaisyFeatures, Dinov2Features

    _, views, segs = bench_scene()
    img = views[0].color
    out: dict = {"image": list(img.shape[:2])}
    t, _, _ = measure(lambda: DaisyFeatures().extract(img), 1 if quick else 3)
    out["daisy_images_per_s"] = 1 / t
    t, _, _ = measure(lambda: ClassicalFeatures().extract(img), 1 if quick else 3)
    out["classical_images_per_s"] = 1 / t
    from transformers import Dinov2Config, Dinov2Model

    sizes = {"vit_s14": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536),
             "vit_l14": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096)}
    for name, cfg in sizes.items():
        with tempfile.TemporaryDirectory() as d:
            torch.manual_seed(0)
            Dinov2Model(Dinov2Config(**cfg)).save_pretrained(d)
            backend = Dinov2Features(d)
            t, _, res = measure(lambda: backend.extract(img), 1)
            out[f"dinov2_{name}_images_per_s"] = 1 / t
            out[f"dinov2_{name}_map"] = list(res.feats.shape)
            backend = None
    if not quick:
        out.update(bench_grounded_sam(img))
    out["mask_consensus"] = bench_consensus(views, segs, quick)
    return out


SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes"
POSE_VERIFIED_PX = 8.0


def bench_descriptor(quick: bool = False, reference: bool = False, data: str | Path | None = None) -> dict:
    """Weight-free descriptors on real 7-Scenes pairs 30 frames apart: the fraction of correspondences
    within 20 px (nearest neighbour over the whole target map, truth from depth and poses; see
    shared/perception/descriptor_eval.py) and images/s, the default `daisy` against `classical` on the same
    pairs and points, backends taking turns on every image. Also reported on the pairs whose poses agree
    with the images (verified sparse matches within POSE_VERIFIED_PX of the projection), where the truth
    itself is good to better than the 20 px asked. `reference` adds dense RootSIFT (3–5 s per image)."""
    from shared.perception.descriptor_eval import DenseRootSift, evaluate_pairs, seven_scenes_pairs
    from shared.perception.features import ClassicalFeatures, DaisyFeatures

    root = Path(data) if data is not None else SEVEN_SCENES
    if not root.is_dir():
        return {"skipped": f"7-Scenes folder {root} is absent"}
    pairs = seven_scenes_pairs(root, gap=30)
    if not pairs:
        return {"skipped": f"{root} holds no frame pairs 30 frames apart"}
    if quick:
        pairs = pairs[::8]
    backends = {"daisy": DaisyFeatures(), "classical": ClassicalFeatures()}
    if reference:
        backends["rootsift"] = DenseRootSift()
    n = 1000
    scores, disagreement = evaluate_pairs(root, pairs, backends, n=n, tol_px=20.0)
    verified = disagreement <= POSE_VERIFIED_PX  # nan (not measurable) counts as not verified
    out: dict = {"pairs": len(pairs), "gap_frames": 30, "points_per_pair": n, "tol_px": 20.0,
                 "pose_verified_pairs": int(verified.sum()), "pose_verified_px": POSE_VERIFIED_PX,
                 "pose_disagreement_median_px": float(np.nanmedian(disagreement)), "backends": {}}
    for name, sc in scores.items():
        acc = np.asarray(sc.within_tol)
        out["backends"][name] = {
            "channels": sc.channels, "images_per_s": sc.images_per_s, "within_20px": float(acc.mean()),
            "within_20px_pose_verified": float(acc[verified].mean()) if verified.any() else None}
    d, c = out["backends"]["daisy"], out["backends"]["classical"]
    out["daisy_vs_classical"] = {"accuracy_ratio": d["within_20px"] / max(c["within_20px"], 1e-9),
                                 "speed_ratio": d["images_per_s"] / c["images_per_s"]}
    return out


def bench_grounded_sam(img: np.ndarray) -> dict:
    """Grounded-SAM with random weights of the smallest public sizes (Grounding-DINO tiny: Swin-T + BERT-base;
    SAM ViT-B) at their default preprocessing, 5 boxes per image."""
    import tempfile

    from transformers import (BertTokenizerFast, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoImageProcessor, GroundingDinoProcessor, SamConfig, SamImageProcessor,
                              SamModel, SamProcessor)

    from shared.perception.masks import GroundedSam

    with tempfile.TemporaryDirectory() as d:
        gd, sam = Path(d) / "gd", Path(d) / "sam"
        gd.mkdir()
        words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "mug", "fork"]
        (gd / "vocab.txt").write_text("\n".join(words + [f"w{i}" for i in range(30522 - len(words))]) + "\n")
        torch.manual_seed(0)
        GroundingDinoForObjectDetection(GroundingDinoConfig()).save_pretrained(gd)
        GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(),
                               tokenizer=BertTokenizerFast(vocab_file=str(gd / "vocab.txt"))).save_pretrained(gd)
        SamModel(SamConfig()).save_pretrained(sam)
        SamProcessor(image_processor=SamImageProcessor()).save_pretrained(sam)
        backend = GroundedSam(str(gd), str(sam), box_threshold=0.0, text_threshold=0.0, max_instances=5)
        t, _, res = measure(lambda: backend.segment(img, ["mug", "fork"]), 1)
    return {"grounded_sam_tiny_vitb_images_per_s": 1 / t, "grounded_sam_instances": res.num_instances}


def bench_consensus(views, segs, quick: bool = False) -> dict:
    from shared.perception.consensus import merge_views
    from shared.perception.masks import GeometryMasks, MaskResult

    rng = np.random.default_rng(0)
    n = int(max(s.max() for s in segs))
    per_view = []
    for s in segs:
        lut = np.concatenate([[0], rng.permutation(np.arange(1, n + 1))])
        per_view.append(MaskResult(lut[s].astype(np.int32), ["obj"] * n, np.ones(n, np.float32)))
    reps = 1 if quick else 3
    t_merge, _, _ = measure(lambda: merge_views(views, per_view), reps)
    t_geo, _, _ = measure(lambda: GeometryMasks().segment_views(views), reps)

    def fuse_and_keypoints():
        from shared.core.keypoints import extract_keypoints
        from shared.workflows import masks_from_segmentation

        masks, _ = masks_from_segmentation([r.label_map for r in merge_views(views, per_view)])
        field = DescriptorField(views)
        return extract_keypoints(field, np.array([[-0.4, 0.4], [-0.35, 0.35], [0.0, 0.2]]), 100, masks=masks)

    t_all, _, _ = measure(fuse_and_keypoints, reps)
    return {"consensus_s": t_merge, "geometry_masks_s": t_geo, "consensus_fusion_keypoints_s": t_all}


def tracking_scene(steps: int, channels: int = 1024, seed: int = 0):
    """A simulated tracking sequence: three checker-textured objects (shoe, box, mug) on the sim's table, seen
    by its four 640×480 cameras, each turning 5° about its vertical axis and sliding 5/6 cm per frame (30° and
    5 cm in 6 frames). Features: the classical descriptor on the original's 1/10 patch grid (48×64), lifted to
    `channels` by a fixed random projection (distances kept, the original's DINOv2 width). Returns the
    keypoints of frame 0 (extract_keypoints, 100 per instance), and per frame: its views, the feature maps
    (K, 48, 64, C) and the keypoints' true positions (N, 3)."""
    from shared.sim.objects import make_object
    from shared.sim.tasks import quat_mul, quat_z
    from shared.sim.world import SimConfig, SimWorld
    from shared.core.keypoints import extract_keypoints
    from shared.perception.features import ClassicalFeatures
    from shared.workflows import masks_from_segmentation

    objs = [make_object("shoe", 1), make_object("box", 6), make_object("mug", 0)]
    place = {"shoe_1": (0.05, -0.12, 0.3), "box_6": (0.15, 0.1, 0.0), "mug_0": (-0.1, 0.12, 1.0)}
    poses = {n: (np.array([x, y, 0.001]), quat_z(a)) for n, (x, y, a) in place.items()}
    heading = {n: np.array([np.cos(2.1 * k), np.sin(2.1 * k), 0.0]) for k, n in enumerate(place)}
    backend = ClassicalFeatures(stride=10)
    proj = torch.randn(backend.channels, channels, generator=torch.Generator().manual_seed(seed)) / backend.channels ** 0.5
    world = SimWorld(SimConfig(), objs)

    def shoot():
        for name, (pos, quat) in poses.items():
            world.set_object_pose(name, pos, quat)
        world.forward()
        rendered = world.render_all(noise=False)
        views = [View(r.depth_m, r.intrinsics, r.world_to_camera, r.color) for r in rendered]
        maps = torch.stack([torch.from_numpy(backend.extract(v.color).feats) @ proj for v in views])
        return views, maps, [r.seg for r in rendered], {n: world.object_transform(n) for n in place}

    try:
        views, maps, segs, tf0 = shoot()
        masks, _ = masks_from_segmentation(segs)
        fld = DescriptorField(views)
        fld.add_layer("feats", list(maps))
        with torch.no_grad():
            kp = extract_keypoints(fld, np.array([[-0.25, 0.3], [-0.3, 0.3], [0.0, 0.15]]), 100, masks=masks,
                                   feature_layer="feats")
        frames = []
        for _ in range(steps):
            poses = {n: (p + heading[n] * 0.05 / 6, quat_mul(quat_z(np.radians(5)), q)) for n, (p, q) in poses.items()}
            views, maps, _, tf = shoot()
            truth = kp.points.copy()
            for k, name in enumerate(place):
                motion = tf[name] @ np.linalg.inv(tf0[name])
                sel = kp.instance == k + 1
                truth[sel] = kp.points[sel] @ motion[:3, :3].T + motion[:3, 3]
            frames.append((views, maps, truth))
    finally:
        world.close()
    return kp, frames


def bench_tracking(quick: bool = False) -> dict:
    """Tracking: ms per frame for 3 instances × 100 keypoints with 1024-channel features, the project's solver
    (Levenberg–Marquardt, warm start) against the original's loop (Adam, lr 0.01, 100 iterations, its own field
    evaluation) on the same frames, alternating the two per frame; and each one's median keypoint error."""
    from shared.core.tracking import KeypointTracker, OriginalField, original_adam_tracking, track_frame

    steps = 3 if quick else 6
    repeats = 1 if quick else 3
    kp, frames = tracking_scene(steps)
    order = np.argsort(kp.instance, kind="stable")  # the original's layout: instance-major (M, P, 3)
    m = len(np.unique(kp.instance))
    last = kp.points[order].reshape(m, -1, 3)
    src = kp.feats[order]
    trk = KeypointTracker(kp.points, kp.instance, kp.feats)
    t_proj, t_orig, rows = [], [], []
    for views, maps, truth in frames:
        fld = DescriptorField(views)
        fld.add_layer("feats", list(maps))
        orig_field = OriginalField(views, maps)
        pred, _ = trk.prediction()
        for _ in range(repeats):  # the same solve again: the two alternate, so load hits both alike
            t0 = time.perf_counter()
            res = track_frame(fld, trk.ref_points, trk.instance, trk.ref_feats, init=pred, prior=pred,
                              config=trk.config)
            t_proj.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            out = original_adam_tracking(orig_field, src, last)
            t_orig.append(time.perf_counter() - t0)
        trk.update(res)
        last = out
        err_p = np.linalg.norm(res.points - truth, axis=1)
        err_o = np.linalg.norm(out.reshape(-1, 3) - truth[order], axis=1)
        rows.append({"project_median_error_mm": float(np.median(err_p)) * 1e3,
                     "original_median_error_mm": float(np.median(err_o)) * 1e3,
                     "project_iterations": res.iterations, "project_evaluated_points": res.evaluated_points})
    ms_p, ms_o = float(np.median(t_proj)) * 1e3, float(np.median(t_orig)) * 1e3
    return {"instances": m, "keypoints": int(len(kp.points)), "channels": int(kp.feats.shape[1]),
            "frames": steps, "repeats": repeats, "per_frame_motion": "5 deg, 8.3 mm",
            "project_ms_per_frame": ms_p, "original_ms_per_frame": ms_o, "speedup": ms_o / ms_p,
            "project_final_error_mm": rows[-1]["project_median_error_mm"],
            "original_final_error_mm": rows[-1]["original_median_error_mm"],
            "project_mean_error_mm": float(np.mean([r["project_median_error_mm"] for r in rows])),
            "original_mean_error_mm": float(np.mean([r["original_median_error_mm"] for r in rows])),
            "per_frame": rows}


def bench_planning(quick: bool = False) -> dict:
    """Planner ms per MPC step (one `Planner.plan` call: alignment, CEM, safety checks with IK) on a scene of
    upright boxes of 100 keypoints each whose goal is a known planar motion, seen by the simulator's reference
    camera: pick-and-place of 3 instances, and a 2-push horizon for one instance."""
    from shared.core.dynamics import planar_matrix
    from shared.core.objective import ReprojectionCost, project
    from shared.core.planning import Planner, PlannerConfig
    from shared.core.synth import look_at
    from shared.robot.kinematics import Gen3Kinematics
    from shared.robot.mount import ArmMount
    from shared.robot.safety import SafetyMonitor

    kin = Gen3Kinematics(mount=ArmMount())
    monitor = SafetyMonitor(kin)
    k_ref = np.array([[461.0, 0, 319.5], [0, 461.0, 239.5], [0, 0, 1]])
    t_ref = look_at((0.4, -0.05, 0.7), (0.02, 0.0, 0.0))
    home = np.array((0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2))
    rng = np.random.default_rng(0)

    def box(centre, half, n=100):
        pts = rng.uniform(-1, 1, (n, 3)) * half
        face = rng.integers(0, 3, n)
        pts[np.arange(n), face] = rng.choice([-1.0, 1.0], n) * np.asarray(half)[face]
        return pts + [centre[0], centre[1], half[2]]

    def scene(centres, motions):
        pts, inst, goal = [], [], []
        for k, (c, (th, tx, ty)) in enumerate(zip(centres, motions), start=1):
            p = box(c, (0.025, 0.018, 0.025))
            tf = planar_matrix(np.array([th]), np.array([[tx, ty]]), p[:, :2].mean(0)[None])[0]
            pts.append(p)
            inst.append(np.full(len(p), k))
            goal.append(p @ tf[:3, :3].T + tf[:3, 3])
        pts, inst, goal = np.vstack(pts), np.concatenate(inst), np.vstack(goal)
        uv, _ = project(goal, k_ref, t_ref)
        return pts, inst, ReprojectionCost(k_ref, t_ref, uv, np.ones(len(uv)))

    out = {"keypoints_per_instance": 100}
    repeats = 2 if quick else 5
    cases = {"pick_place_3_instances": (PlannerConfig(mode="pick_place"),
                                        scene([(-0.1, 0.15), (0.0, -0.1), (0.05, 0.1)],
                                              [(0.6, 0.06, -0.08), (-0.4, -0.05, 0.06), (0.3, 0.05, 0.05)])),
             "push_1_instance_horizon_2": (PlannerConfig(mode="push"), scene([(0.0, 0.1)], [(0.0, 0.07, -0.03)]))}
    for name, (cfg, (pts, inst, cost)) in cases.items():
        planner = Planner(kin, monitor, cfg)
        planner.plan(pts, inst, cost, home)  # warm-up (imports, first IK)
        times, res = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = planner.plan(pts, inst, cost, home)
            times.append(time.perf_counter() - t0)
        out[name] = {"ms_per_step_median": float(np.median(times)) * 1e3, "ms_per_step_min": min(times) * 1e3,
                     "samples": cfg.samples, "iterations": cfg.iterations, "status": res.status,
                     "actions": len(res.actions), "rms_px_now": float(np.sqrt(res.cost)),
                     "rms_px_predicted": float(np.sqrt(res.predicted_costs[-1])) if len(res.predicted_costs)
                     else None}
    out["gnn"] = bench_gnn(planner_case=(kin, monitor, home, *cases["push_1_instance_horizon_2"][1]), quick=quick)
    return out


def bench_gnn(planner_case=None, quick: bool = False) -> dict:
    """GNN rollout steps/s (the default ParticleGnn, random weights, 100 keypoints and the pusher; rollouts
    run on one torch thread, see `shared.core.gnn.single_thread`) for one scene and for a batch of 64
    candidate scenes, and the planner's ms per MPC step with the learned push model (16 samples × 2
    iterations, one push)."""
    from shared.core.gnn import GnnConfig, LearnedPush, ParticleGnn, rollout
    from shared.core.planning import Planner, PlannerConfig

    torch.manual_seed(0)
    model = ParticleGnn(GnnConfig()).eval()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.05], (100, 3))
    inst = np.ones(100, int)
    steps = 5 if quick else 10
    path = np.c_[np.linspace(-0.06, -0.06 + 0.01 * steps, steps + 1), np.zeros(steps + 1), np.full(steps + 1, 0.025)]
    out = {"config": GnnConfig().__dict__, "keypoints": 100}
    for b in (1, 64):
        scenes = np.broadcast_to(pts, (b, *pts.shape)).copy()
        paths = np.broadcast_to(path, (b, *path.shape)).copy()
        t, _, _ = measure(lambda: rollout(model, scenes, inst, paths), 1 if quick else 2)
        out[f"batch_{b}_steps_per_s"] = steps / t
        out[f"batch_{b}_scene_steps_per_s"] = steps * b / t
    if planner_case is not None:
        kin, monitor, home, p, i, cost = planner_case
        planner = Planner(kin, monitor, PlannerConfig(mode="push", samples=16, iterations=2, push_horizon=1),
                          push_model=LearnedPush(model))
        t0 = time.perf_counter()
        res = planner.plan(p, i, cost, home)
        out["planner_learned_push_ms_per_step"] = (time.perf_counter() - t0) * 1e3
        out["planner_learned_push_status"] = res.status
    return out


# -- recording -------------------------------------------------------------------------------------------------
def bench_recording(quick: bool = False) -> dict:
    """Recording throughput, replay rate and query latency (`shared.recording.benchmark`) on the bench scene."""
    from shared.recording.benchmark import bench_recording as run_recording

    _, views, _ = bench_scene()
    return run_recording(views, quick)

def run(suite: str, quick: bool = False, reference: bool = False, data: str | None = None,
        variants: list[str] | None = None) -> dict:
    """`reference` and `data` are for the descriptor suite: add dense RootSIFT; the 7-Scenes folder;
    `variants` for the pipeline suite (`PIPELINE_VARIANTS`)."""
    results = {"machine": {"python": platform.python_version(), "torch": torch.__version__,
                           "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()}}
    if suite in ("fusion", "all"):
        results["fusion"] = bench_fusion(quick)
    if suite in ("sim", "all"):
        results["sim"] = bench_sim(quick)
    if suite in ("perception", "all"):
        results["perception"] = bench_perception(quick)
    if suite in ("planning", "all"):
        results["planning"] = bench_planning(quick)
    if suite in ("descriptor", "all"):
        results["descriptor"] = bench_descriptor(quick, reference, data)
    if suite in ("tracking", "all"):
        results["tracking"] = bench_tracking(quick)
    if suite in ("recording", "all"):
        results["recording"] = bench_recording(quick)
    if suite in ("pipeline", "all"):
        results["pipeline"] = bench_pipeline(quick, variants=variants)
    if suite in ("gpu", "all"):
        results["gpu"] = bench_gpu(quick)
    return results


def print_results(results: dict) -> None:
    m = results["machine"]
    print(f"machine: {m['cpu']}, {m['threads']} threads, torch {m['torch']}")
    fu = results.get("fusion")
    if fu:
        print(f"\nfusion: {fu['views']} views of {fu['image'][0]}×{fu['image'][1]}, "
              f"{fu['points_per_call']} points per call, feature maps 48×64 (1/10)")
        print(f"{'C':>6} {'baseline pts/s':>15} {'project pts/s':>14} {'speedup':>8} {'fp16 pts/s':>11} "
              f"{'bf16 pts/s':>11} {'base MiB':>9} {'proj MiB':>9} {'mem ratio':>9} {'max |Δf|':>9}")
        for c in fu["cases"]:
            mr = f"{c['memory_ratio']:.3f}" if c["memory_ratio"] is not None else "n/a"
            bm = f"{c['baseline_peak_mib']:.0f}" if c["baseline_peak_mib"] is not None else "n/a"
            pm = f"{c['project_peak_mib']:.0f}" if c["project_peak_mib"] is not None else "n/a"
            print(f"{c['channels']:>6} {c['baseline_points_per_s']:>15,.0f} {c['project_points_per_s']:>14,.0f} "
                  f"{c['speedup']:>7.1f}× {c['project_float16_points_per_s']:>11,.0f} "
                  f"{c['project_bfloat16_points_per_s']:>11,.0f} {bm:>9} {pm:>9} {mr:>9} "
                  f"{c['max_abs_diff_feats']:>9.1e}")
        print(f"distance + masks: {fu['distance_and_masks_points_per_s']:,.0f} points/s")
        k = fu["keypoints"]
        print(f"keypoints: {k['per_instance']} per instance for {k['instances']} instances in {k['seconds']:.3f} s, "
              f"{k['evaluated_points']:,} field evaluations vs {k['dense_1mm_grid_points']:,} for a dense 1 mm grid "
              f"({k['evaluation_ratio']:.0f}× fewer)")
    sim = results.get("sim")
    if sim:
        print(f"\nsim: physics {sim['physics_steps_per_s']:,.0f} steps/s (dt {sim['timestep_s']} s); step + render of "
              f"4 cameras at 640×480 (RGB, depth, segmentation): {sim['frame_sets_per_s_4x640x480_rgb_depth_seg']:.2f} "
              f"frame sets/s")
        print(f"IK: median {sim['ik_median_ms']:.2f} ms, p99 {sim['ik_p99_ms']:.1f} ms, "
              f"{sim['ik_success_rate'] * 100:.1f} % of random reachable targets")
    per = results.get("perception")
    if per:
        print(f"\nperception on {per['image'][0]}×{per['image'][1]}: daisy {per['daisy_images_per_s']:.2f} images/s, "
              f"classical {per['classical_images_per_s']:.2f} images/s; DINOv2 ViT-S/14 {per['dinov2_vit_s14_images_per_s']:.3f} images/s, ViT-L/14 "
              f"{per['dinov2_vit_l14_images_per_s']:.3f} images/s (random weights, maps "
              f"{per['dinov2_vit_l14_map']})")
        if "grounded_sam_tiny_vitb_images_per_s" in per:
            print(f"Grounded-SAM (Grounding-DINO tiny + SAM ViT-B, random weights, "
                  f"{per['grounded_sam_instances']} boxes): {per['grounded_sam_tiny_vitb_images_per_s']:.3f} images/s")
        mc = per["mask_consensus"]
        print(f"masks: cross-view consensus {mc['consensus_s']:.3f} s, geometry backend {mc['geometry_masks_s']:.3f} s, "
              f"consensus + fusion + keypoints {mc['consensus_fusion_keypoints_s']:.3f} s per 4-view frame set")
    pl = results.get("planning")
    if pl:
        print(f"\nplanning ({pl['keypoints_per_instance']} keypoints per instance, CEM, IK safety checks):")
        for name, c in pl.items():
            if not isinstance(c, dict) or name == "gnn":
                continue
            pred = f"{c['rms_px_predicted']:.1f}" if c["rms_px_predicted"] is not None else "n/a"
            print(f"  {name}: {c['ms_per_step_median']:.0f} ms per MPC step (min {c['ms_per_step_min']:.0f}), "
                  f"{c['samples']} samples × {c['iterations']} iterations, {c['actions']} actions, RMS "
                  f"{c['rms_px_now']:.1f} → {pred} px predicted")
        g = pl.get("gnn")
        if g:
            print(f"  GNN rollout ({g['keypoints']} keypoints + pusher, hidden {g['config']['hidden']}, "
                  f"{g['config']['layers']} layers, random weights): {g['batch_1_steps_per_s']:.0f} steps/s for one "
                  f"scene, {g['batch_64_steps_per_s']:.1f} steps/s for 64 candidate scenes "
                  f"({g['batch_64_scene_steps_per_s']:.0f} scene-steps/s)")
            if "planner_learned_push_ms_per_step" in g:
                print(f"  planner with the learned push model (16 samples × 2 iterations, 1 push): "
                      f"{g['planner_learned_push_ms_per_step']:.0f} ms per MPC step ({g['planner_learned_push_status']})")
    de = results.get("descriptor")
    if de and "skipped" in de:
        print(f"\ndescriptor: skipped: {de['skipped']}")
    elif de:
        print(f"\ndescriptor correspondence on 7-Scenes: {de['pairs']} pairs {de['gap_frames']} frames apart, "
              f"{de['points_per_pair']} points each, nearest neighbour over the whole target map; "
              f"{de['pose_verified_pairs']} pairs whose poses agree with the images within "
              f"{de['pose_verified_px']:.0f} px (median disagreement over all pairs "
              f"{de['pose_disagreement_median_px']:.1f} px)")
        print(f"{'backend':>10} {'channels':>9} {'images/s':>9} {'within 20 px':>13} {'pose-verified':>14}")
        for name, b in de["backends"].items():
            pv = f"{b['within_20px_pose_verified'] * 100:.1f} %" if b["within_20px_pose_verified"] is not None else "n/a"
            print(f"{name:>10} {b['channels']:>9} {b['images_per_s']:>9.2f} {b['within_20px'] * 100:>11.1f} % {pv:>14}")
        r = de["daisy_vs_classical"]
        print(f"daisy vs classical: {r['accuracy_ratio']:.2f}× the accuracy, {r['speed_ratio']:.2f}× the images/s")
    if results.get("pipeline"):
        print_pipeline(results["pipeline"])
    if results.get("gpu"):
        print_gpu(results["gpu"])
    tr = results.get("tracking")
    if tr:
        print(f"\ntracking: {tr['instances']} instances × {tr['keypoints'] // tr['instances']} keypoints, "
              f"{tr['channels']}-channel features, {tr['frames']} frames of {tr['per_frame_motion']} per object "
              f"(median of {tr['frames'] * tr['repeats']} runs each)")
        print(f"{'':>22} {'ms/frame':>9} {'final err mm':>13} {'mean err mm':>12}")
        print(f"{'project (LM)':>22} {tr['project_ms_per_frame']:>9.0f} {tr['project_final_error_mm']:>13.2f} "
              f"{tr['project_mean_error_mm']:>12.2f}")
        print(f"{'original (Adam ×100)':>22} {tr['original_ms_per_frame']:>9.0f} {tr['original_final_error_mm']:>13.2f} "
              f"{tr['original_mean_error_mm']:>12.2f}")
        print(f"speedup {tr['speedup']:.1f}×; project iterations per frame "
              f"{[r['project_iterations'] for r in tr['per_frame']]}")
    rc = results.get("recording")
    if rc:
        print(f"\nrecording over loopback: {rc['cameras']} cameras of {rc['image'][0]}×{rc['image'][1]} RGB + float32 "
              f"depth ({rc['frame_set_mb']:.1f} MB per frame set), blocking publisher as fast as it goes, fsync per chunk")
        for r in rc["throughput"]:
            print(f"  {r['compression']:>5}: {r['mb_per_s']:.0f} MB/s, {r['frame_sets_per_s']:.1f} frame sets/s, "
                  f"{r['samples_written']}/{r['samples_sent']} samples written ({r['dropped']} dropped), "
                  f"file {r['file_mb']:.0f} MB for {r['payload_mb']:.0f} MB")
        su = rc["sustained"]
        print(f"  sustained, zstd, paced at {su['rate_hz']:.1f} frame sets/s for {su['frame_sets']} sets "
              f"({su['seconds'] - su['drain_s']:.0f} s): {su['dropped']} dropped, at most {su['max_queued_mb']:.0f} MB "
              f"waiting (bound {su['max_queue_mb']:.0f} MB), on disk {su['drain_s']:.2f} s after the last put")
        rp = rc["replay"]
        print(f"  replay at full speed: {rp['frame_sets_per_s']:.1f} frame sets/s ({rp['mb_per_s']:.0f} MB/s), "
              f"{rp['received']}/{rp['samples']} received")
        q = rc["query"]
        print(f"  queries on a {q['minutes']:.0f}-minute live recording ({q['samples']:,} samples, {q['file_mb']:.0f} MB): "
              f"1 s range ({q['samples_per_1s_range']} samples) median {q['range_query_median_ms']:.1f} ms, "
              f"p95 {q['range_query_p95_ms']:.1f} ms; latest of {q['latest_keys']} keys {q['latest_query_ms']:.1f} ms; "
              f"same range from the closed file {q['file_range_read_median_ms']:.1f} ms")


# -- the pipeline over Zenoh: camera → dispatcher → extractor workers → features → fusion → tracker ----------------
PIPELINE_RIG = "bench"

# What each pipeline variant runs differently: the tracker's descriptors and the workers' DAISY stride (image
# pixels between map cells). `tracker-bus` is deploy/sim.yaml's configuration.
PIPELINE_VARIANTS = {
    "tracker-daisy": {"tracker": ["features={type: daisy}"], "stride": 4,
                      "about": "the tracker computes DAISY of every frame itself (as deploy/sim.yaml)"},
    "tracker-bus": {"tracker": ["features=bus"], "stride": 4,
                    "about": "the tracker takes the pool's FeatureMaps"},
    "tracker-daisy-stride8": {"tracker": ["features={type: daisy, stride: 8}"], "stride": 8,
                              "about": "as tracker-daisy, DAISY maps every 8 pixels (a quarter of the cells)"},
    "tracker-bus-stride8": {"tracker": ["features=bus"], "stride": 8,
                            "about": "as tracker-bus, DAISY maps every 8 pixels"},
}
# `--quick`: the deployment's configuration and the cheapest one, in the same run.
PIPELINE_QUICK_VARIANTS = ["tracker-daisy", "tracker-bus-stride8"]
# Figures the deployment aims at; printed beside the measured ones, never asserted.
PIPELINE_TARGETS = {"sets_per_s": 2.0, "tracks_median_ms": 500.0, "transport_share": 0.05}


def _proc_sample(pid: int) -> tuple[float, float] | None:
    """(CPU seconds used so far, resident MiB) of a process, from /proc; None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        rss = next(int(ln.split()[1]) for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if ln.startswith("VmRSS:")) / 1024
        return cpu, rss
    except (OSError, StopIteration, IndexError, ValueError):
        return None


def _start_service(name: str, port: int, sets: list[str], log_dir: Path):
    """`d3f service NAME` with its deploy config, joined to the bench's session on `port`, started as `d3f up`
    starts its processes (`deployment.Supervised`: it dies with the bench); its thread budget comes from that
    config (`threads`), as under `d3f up`."""
    from shared.deployment import Supervised

    repo = Path(__file__).resolve().parents[1]
    args = [sys.executable, "-m", "shared.cli", "service", name, "--config", f"deploy/services/{name}.yaml",
            "--set", f"rig={PIPELINE_RIG}", "--set", f"bus.connect=[tcp/127.0.0.1:{port}]"]
    for s in sets:
        args += ["--set", s]
    log = log_dir / f"{name}-{len(list(log_dir.iterdir()))}.log"
    proc = Supervised(name, args, log, dict(os.environ, PYTHONPATH=str(repo)), cwd=repo)
    proc.start()
    return proc


def _stop(procs: dict, name: str) -> None:
    procs.pop(name).stop()


class _PipelineProbe:
    """The bench's own session: it plays the cameras (publishes frame sets with a fresh capture stamp, and
    sim-oracle InstanceMasks for fusion) and the consumer: FeatureMaps with the dispatcher's timing
    attachment, KeypointSets and Tracks with fusion's and the tracker's (see their services)."""

    def __init__(self, port: int, views, segs):
        import json

        import zenoh

        from shared import keys
        from shared.bus import Bus
        from shared.codec import decode
        from shared.config import BusConfig
        from shared.messages import PoolStats

        self.keys, self.json = keys, json
        self.bus = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), PIPELINE_RIG, "bench")
        self.views, self.segs = views, segs
        self.lock = threading.Lock()
        self.frames: dict[tuple, dict] = {}  # (camera, seq) → timings
        self.sets: dict[int, dict] = {}  # seq → {stamp_ns, masks_encode_start_ns, masks_sent_ns}
        self.keypoints: dict[int, dict] = {}  # capture stamp → timings of the KeypointSet of that capture
        self.tracks: dict[int, dict] = {}  # capture stamp → timings of the Track of that capture
        self.stats = None
        self.seq = 0

        def on_features(sample):
            t_recv = time.time_ns()
            msg = decode(sample.payload.to_bytes())
            t_dec = time.time_ns()
            timing = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
            with self.lock:
                rec = self.frames.get((msg.camera_id, msg.frame_seq))
                if rec is not None:
                    rec.update(timing, consumer_recv_ns=t_recv, consumer_decoded_ns=t_dec,
                               bytes=len(sample.payload), count=rec.get("count", 0) + 1)

        def on_output(store):
            def callback(sample):
                t_recv = time.time_ns()
                msg = decode(sample.payload.to_bytes())
                t_dec = time.time_ns()
                timing = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
                with self.lock:
                    store.setdefault(msg.stamp_ns, dict(timing, recv_ns=t_recv, decoded_ns=t_dec,
                                                        bytes=len(sample.payload), points=int(msg.points.shape[0])))
            return callback

        s = self.bus.session
        self._subs = [s.declare_subscriber(keys.all_features(PIPELINE_RIG), on_features),
                      s.declare_subscriber(keys.keypoints(PIPELINE_RIG), on_output(self.keypoints)),
                      s.declare_subscriber(keys.tracks(PIPELINE_RIG), on_output(self.tracks))]
        self.bus.subscribe(keys.pool_stats(PIPELINE_RIG, "features"), lambda k, m: setattr(self, "stats", m),
                           expected=PoolStats)
        self._pubs = {v.camera_id: s.declare_publisher(keys.rgbd(PIPELINE_RIG, v.camera_id),
                                                       congestion_control=zenoh.CongestionControl.BLOCK)
                      for v in views}
        self._mask_pubs = {v.camera_id: s.declare_publisher(keys.masks(PIPELINE_RIG, v.camera_id),
                                                            congestion_control=zenoh.CongestionControl.BLOCK)
                           for v in views}

    def publish_set(self, with_masks: bool = True) -> int:
        """One frame set (and, `with_masks`, its sim-oracle InstanceMasks) with a fresh capture stamp."""
        from shared.codec import encode
        from shared.messages import InstanceMasks, RgbdFrame

        self.seq += 1
        stamp = time.time_ns()
        with self.lock:
            self.sets[self.seq] = {"stamp_ns": stamp}
        for v in self.views:
            t0 = time.time_ns()
            blob = encode(RgbdFrame(rig=PIPELINE_RIG, seq=self.seq, stamp_ns=stamp, camera_id=v.camera_id,
                                    color=v.color, depth=v.depth_m, intrinsics=v.intrinsics,
                                    world_to_camera=v.world_to_camera))
            t1 = time.time_ns()
            with self.lock:
                self.frames[(v.camera_id, self.seq)] = {"stamp_ns": stamp, "encode_start_ns": t0, "sent_ns": t1,
                                                        "frame_bytes": len(blob)}
            self._pubs[v.camera_id].put(blob)
        if with_masks:
            t0 = time.time_ns()
            for v, seg in zip(self.views, self.segs):
                ids = np.unique(seg[seg > 0]).astype(np.int32)
                self._mask_pubs[v.camera_id].put(encode(InstanceMasks(
                    rig=PIPELINE_RIG, seq=self.seq, stamp_ns=stamp, camera_id=v.camera_id, frame_seq=self.seq,
                    backend="sim-oracle", labels=[f"object_{i}" for i in ids], label_map=seg.astype(np.int32),
                    scores=np.ones(len(ids), np.float32), instance_ids=ids)))
            with self.lock:
                self.sets[self.seq].update(masks_encode_start_ns=t0, masks_sent_ns=time.time_ns())
        return self.seq

    def set_done(self, seq: int) -> bool:
        with self.lock:
            return all("consumer_decoded_ns" in self.frames.get((v.camera_id, seq), {}) for v in self.views)

    def newest_track_stamp(self) -> int:
        with self.lock:
            return max(self.tracks, default=0)

    def close(self):
        for s in self._subs + list(self._pubs.values()) + list(self._mask_pubs.values()):
            s.undeclare()
        self.bus.close()


# The hops of one frame through the pool up to the dispatcher's publish (the consumer's own hop excluded).
_POOL_PARTS = {"camera_encode": ("encode_start_ns", "sent_ns"),
               "camera_to_dispatcher (send, receive, decode)": ("sent_ns", "received_ns"),
               "dispatcher_to_worker (send, receive)": ("dispatched_ns", "recv_ns"),
               "worker_decode": ("recv_ns", "decoded_ns"),
               "worker_encode": ("computed_ns", "encoded_ns"),
               "worker_to_dispatcher (reply)": ("encoded_ns", "reply_ns"),
               "dispatcher_check_and_publish": ("reply_ns", "published_ns")}


def _stage_latency(probe: _PipelineProbe, seqs: range, store: dict, inputs: tuple, wall: float) -> dict:
    """capture → a stage's output at the consumer (KeypointSets or Tracks of the captures `seqs`), split along
    the critical path: the stage's input that was sent last (a camera frame, masks, or a FeatureMap with its
    pool hops), that input's hop into the stage (sent → the set complete there: send, receive, decode), the
    stage's wait and compute, and its output's hop to the consumer (encode, send, receive, decode)."""
    with probe.lock:
        rows = []
        for s in seqs:
            st = probe.sets.get(s, {})
            out = store.get(st.get("stamp_ns"))
            if out is None:
                continue
            stamp = st["stamp_ns"]
            cand = []  # (sent ns, what, transport before it was sent, ms)
            for v in probe.views:
                fr = probe.frames.get((v.camera_id, s), {})
                if "rgbd" in inputs and "sent_ns" in fr:
                    cand.append((fr["sent_ns"], "camera frame", (fr["sent_ns"] - fr["encode_start_ns"]) * 1e-6))
                if "features" in inputs:
                    if "published_ns" not in fr:
                        cand.append((None, "feature map the consumer missed", None))
                    else:
                        cand.append((fr["published_ns"], "feature map",
                                     sum(fr[b] - fr[a] for a, b in _POOL_PARTS.values()) * 1e-6))
            if "masks" in inputs and "masks_sent_ns" in st:
                cand.append((st["masks_sent_ns"], "masks", (st["masks_sent_ns"] - st["masks_encode_start_ns"]) * 1e-6))
            row = {"e2e": (out["decoded_ns"] - stamp) * 1e-6}
            if "complete_ns" in out and cand and all(c[0] is not None for c in cand):
                sent, what, before = max(cand, key=lambda c: c[0])
                hop_in = (out["complete_ns"] - sent) * 1e-6
                hop_out = (out["decoded_ns"] - out["publish_ns"]) * 1e-6
                row.update(last_input=what, upstream=before, hop_in=hop_in, hop_out=hop_out,
                           wait=(out["start_ns"] - out["complete_ns"]) * 1e-6,
                           compute=(out["done_ns"] - out["start_ns"]) * 1e-6,
                           transport=before + hop_in + hop_out)
            rows.append(row)
    res = {"count": len(rows), "per_s": len(rows) / wall}
    if not rows:
        return res
    e2e = np.array([r["e2e"] for r in rows])
    res.update(median_ms=float(np.median(e2e)), p95_ms=float(np.percentile(e2e, 95)))
    split = [r for r in rows if "transport" in r]
    if split:
        med = lambda k: float(np.median([r[k] for r in split]))  # noqa: E731
        res.update(split_sets=len(split), transport_median_ms=med("transport"),
                   transport_share=float(np.median([r["transport"] / r["e2e"] for r in split])),
                   parts_median_ms={"input transport before the stage (last input)": med("upstream"),
                                    "last input → stage (send, receive, decode)": med("hop_in"),
                                    "stage waiting": med("wait"), "stage compute": med("compute"),
                                    "stage → consumer (encode, send, receive, decode)": med("hop_out")},
                   last_input={w: sum(r["last_input"] == w for r in split) for w in {r["last_input"] for r in split}})
    return res


def _pipeline_phase(probe: _PipelineProbe, procs: dict, seconds: float, rate_hz: float | None,
                    window: int = 2, tracker_inputs: tuple = ("rgbd",)) -> dict:
    """Frame sets for `seconds`: at `rate_hz` (open loop, like cameras), or with None as fast as the pool
    finishes them with at most `window` sets outstanding. Returns sets/s, latency to the features, keypoints
    and tracks with their split, CPU/memory per process."""
    first = probe.seq + 1
    before = {name: _proc_sample(p.pid) for name, p in procs.items()}
    me0, t0 = time.process_time(), time.monotonic()
    outstanding: list[int] = []
    while time.monotonic() - t0 < seconds:
        if rate_hz is not None:
            probe.publish_set()
            time.sleep(max(0.0, 1.0 / rate_hz - (time.monotonic() - t0) % (1.0 / rate_hz)))
            continue
        outstanding = [s for s in outstanding if not probe.set_done(s)]
        if len(outstanding) < window:
            outstanding.append(probe.publish_set())
        else:
            time.sleep(0.002)
    last = probe.seq
    # Rates count over the time frames were sent (the sets still in the pool then finish during the drain);
    # the drain ends when every set is done or the dispatcher reports nothing waiting or in flight, and then
    # gives the tracker up to 3 s for the last capture.
    wall = time.monotonic() - t0
    deadline, idle_since = time.monotonic() + 15, None
    while time.monotonic() < deadline and not all(probe.set_done(s) for s in range(first, last + 1)):
        st = probe.stats
        idle = st is not None and st.stamp_ns > time.time_ns() - int(1.5e9) and st.pending == 0 and st.busy_workers == 0
        idle_since = (idle_since or time.monotonic()) if idle else None
        if idle_since is not None and time.monotonic() - idle_since > 1.2:
            break
        time.sleep(0.01)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and probe.newest_track_stamp() < probe.sets[last]["stamp_ns"]:
        time.sleep(0.02)
    after = {name: _proc_sample(p.pid) for name, p in procs.items()}
    me1 = time.process_time()
    with probe.lock:
        recs = [probe.frames[(v.camera_id, s)] for s in range(first, last + 1) for v in probe.views]
    done = [r for r in recs if "consumer_decoded_ns" in r]
    complete = sum(probe.set_done(s) for s in range(first, last + 1))
    ms = lambda a, b: np.array([(r[b] - r[a]) * 1e-6 for r in done])  # noqa: E731
    out = {"sets_sent": last - first + 1, "sets_complete": int(complete), "frames_done": len(done),
           "frames_sent": len(recs), "duplicates": int(sum(r.get("count", 1) - 1 for r in done)),
           "wall_s": wall, "sets_per_s": complete / wall, "frames_per_s": len(done) / wall}
    seqs = range(first, last + 1)
    out["keypoints"] = _stage_latency(probe, seqs, probe.keypoints, ("rgbd", "masks", "features"), wall)
    out["tracks"] = _stage_latency(probe, seqs, probe.tracks, tracker_inputs, wall)
    if done:
        e2e = ms("stamp_ns", "consumer_decoded_ns")
        compute = ms("decoded_ns", "computed_ns")
        queue_wait = ms("received_ns", "dispatched_ns")
        parts = {k: ms(a, b) for k, (a, b) in _POOL_PARTS.items()}
        parts["dispatcher_to_consumer (send, receive, decode)"] = ms("published_ns", "consumer_decoded_ns")
        transport = sum(parts.values())
        out.update(latency_median_ms=float(np.median(e2e)), latency_p95_ms=float(np.percentile(e2e, 95)),
                   compute_median_ms=float(np.median(compute)), queue_median_ms=float(np.median(queue_wait)),
                   transport_median_ms=float(np.median(transport)),
                   transport_share=float(np.median(transport / e2e)),
                   transport_parts_median_ms={k: float(np.median(v)) for k, v in parts.items()},
                   frame_mib=done[0]["frame_bytes"] / 2 ** 20, features_mib=done[0]["bytes"] / 2 ** 20,
                   workers_used=sorted({r["worker"] for r in done}))
    per = {}
    for name in procs:
        if before.get(name) and after.get(name):
            cpu_s = after[name][0] - before[name][0]
            per[name] = {"cpu_percent": 100 * cpu_s / wall, "rss_mib": after[name][1]}
            # CPU per unit of output: per frame for the pool, per KeypointSet / Track for fusion / the tracker.
            if name.startswith("extractor "):
                n_out = sum(r.get("worker") == name.split(" ", 1)[1] for r in done)
            else:
                n_out = {"dispatcher": len(done), "fusion": out["keypoints"]["count"],
                         "tracker": out["tracks"]["count"]}.get(name, 0)
            if n_out:
                per[name]["cpu_ms_per_output"] = 1e3 * cpu_s / n_out
    per["bench (cameras + consumer)"] = {"cpu_percent": 100 * (me1 - me0) / wall,
                                         "rss_mib": (_status_kb("VmRSS") or 0) / 1024}
    out["processes"] = per
    if probe.stats is not None:
        out["dispatcher_dropped_stale_total"] = int(probe.stats.dropped_stale)
    out["load_average_1min_at_end"] = os.getloadavg()[0]
    return out


def _stage_costs(views, segs, strides=(4, 8), repeats: int = 2) -> dict:
    """CPU time (this thread, one torch thread, as the services run) of each stage's library call for one
    4-camera frame set, per DAISY stride: the backend per image, FeatureMap (float16) and RgbdFrame encode and
    decode, fusion of the set (features and masks from messages, 40 keypoints per instance) and one tracker
    step (descriptors from the maps, and computed in the tracker). Medians of `repeats`, ms."""
    from shared.codec import decode, encode
    from shared.messages import FeatureMap, InstanceMasks, KeypointSet, RgbdFrame
    from shared.perception.features import make_feature_backend
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig
    from shared.pipeline.tracker import TrackerServiceConfig, TrackerStage

    def cpu_ms(fn):
        times, out = [], None
        for _ in range(repeats):
            t0 = time.thread_time()
            out = fn()
            times.append(1e3 * (time.thread_time() - t0))
        return float(np.median(times)), out

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cams = [v.camera_id for v in views]
    res = {}
    try:
        for stride in strides:
            spec = {"type": "daisy", "stride": stride}
            backend = make_feature_backend(spec)
            r = res[stride] = {}
            entry = {}
            for v, seg in zip(views, segs):
                f = backend.extract(v.color)
                fm = FeatureMap(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1,
                                backend="daisy", scale=f.scale, feats=f.feats.astype(np.float16))
                rgbd = RgbdFrame(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, color=v.color,
                                 depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
                ids = np.unique(seg[seg > 0]).astype(np.int32)
                masks = InstanceMasks(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1,
                                      backend="sim-oracle", labels=[f"object_{i}" for i in ids],
                                      label_map=seg.astype(np.int32), scores=np.ones(len(ids), np.float32),
                                      instance_ids=ids)
                for part, msg in (("features", fm), ("rgbd", rgbd), ("masks", masks)):
                    entry[(v.camera_id, part)] = decode(encode(msg))
            r["daisy_per_image"], fr = cpu_ms(lambda: backend.extract(views[0].color))  # after 4 warm calls
            r["map_cells"] = list(fr.feats.shape)
            fm_blob = encode(entry[(cams[0], "features")])
            r["feature_map_mib"] = len(fm_blob) / 2 ** 20
            r["feature_map_encode"], _ = cpu_ms(lambda: encode(entry[(cams[0], "features")]))
            r["feature_map_decode"], _ = cpu_ms(lambda: decode(fm_blob))
            rgbd_blob = encode(entry[(cams[0], "rgbd")])
            r["frame_encode"], _ = cpu_ms(lambda: encode(entry[(cams[0], "rgbd")]))
            r["frame_decode"], _ = cpu_ms(lambda: decode(rgbd_blob))
            fuser = FrameSetFuser(FusionServiceConfig(rig=PIPELINE_RIG, cameras=cams, features="bus", masks="bus",
                                                      per_instance=40))
            r["fusion_per_set"], fused = cpu_ms(lambda: fuser(entry))
            kp = fused.keypoints
            ks = KeypointSet(rig=PIPELINE_RIG, seq=1, stamp_ns=1, labels=fused.labels, points=kp.points,
                             instance=kp.instance.astype(np.int32), feats=kp.feats.astype(np.float32),
                             instance_ids=fused.instance_ids)
            for name, feats in (("tracker_bus_per_set", "bus"), ("tracker_daisy_per_set", spec)):
                stage = TrackerStage(TrackerServiceConfig(rig=PIPELINE_RIG, cameras=cams, features=feats))
                stage.offer_keypoints(ks)
                stage.step(1, entry)  # the reference, from this very capture
                step = iter(range(2, 2 + repeats))
                r[name], out = cpu_ms(lambda: stage.step(next(step), entry))
                r[name.replace("per_set", "lost")] = bool(out.lost)
    finally:
        torch.set_num_threads(threads)
    return res


# -- one frame set through the fusion stage: the box path against the surface-seeded path ----------------------
# Three objects on the simulated table: (category, seed, (x, y, yaw)) world metres and radians.
FUSION_SET_OBJECTS = (("shoe", 1, (0.05, -0.12, 0.3)), ("box", 6, (0.15, 0.1, 0.0)), ("mug", 0, (-0.1, 0.12, 1.0)))
FUSION_SET_STAGES = ("decode", "assembly", "back-projection", "mask dilation", "field evaluations", "filter and snap",
                     "farthest point sampling", "features", "encode")


def sim_frame_set(seed: int = 0) -> tuple[list[View], list[np.ndarray]]:
    """One capture of the simulated tabletop with three objects (`FUSION_SET_OBJECTS`) by its four 480×640
    cameras, with deploy/services/sim.yaml's depth noise (1 mm at 1 m, growing with depth²) and holes (0.2 % of
    pixels): Views (world→camera extrinsics) and the sim-oracle segmentations (H, W) int32, instances 1..3."""
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render offscreen (read when mujoco is imported)
    from shared.sim.objects import make_object
    from shared.sim.tasks import quat_z
    from shared.sim.world import SimConfig, SimWorld

    objs = [make_object(kind, variant) for kind, variant, _ in FUSION_SET_OBJECTS]
    world = SimWorld(SimConfig(depth_noise_std_m=0.001, depth_hole_fraction=0.002, seed=seed), objs)
    try:
        for obj, (_, _, (x, y, yaw)) in zip(objs, FUSION_SET_OBJECTS):
            world.set_object_pose(obj.name, np.array([x, y, 0.001]), quat_z(yaw))
        world.forward()
        rendered = world.render_all()
    finally:
        world.close()
    views = [View(r.depth_m, r.intrinsics, r.world_to_camera, r.color, camera_id=str(i)) for i, r in enumerate(rendered)]
    return views, [r.seg for r in rendered]


def frame_set_blobs(views, segs, feature_backend=None, rig: str = PIPELINE_RIG) -> dict:
    """The encoded messages of one frame set as the fusion service receives them, {(camera, part): bytes}: an
    RgbdFrame and sim-oracle InstanceMasks per camera and, with a feature backend, its float16 FeatureMap."""
    from shared.codec import encode
    from shared.messages import FeatureMap, InstanceMasks, RgbdFrame

    out = {}
    for v, seg in zip(views, segs):
        ids = np.unique(seg[seg > 0]).astype(np.int32)
        out[(v.camera_id, "rgbd")] = encode(RgbdFrame(rig=rig, seq=1, stamp_ns=1, camera_id=v.camera_id, color=v.color,
                                                      depth=v.depth_m, intrinsics=v.intrinsics,
                                                      world_to_camera=v.world_to_camera))
        out[(v.camera_id, "masks")] = encode(InstanceMasks(
            rig=rig, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1, backend="sim-oracle",
            labels=[f"object_{i}" for i in ids], label_map=seg.astype(np.int32), scores=np.ones(len(ids), np.float32),
            instance_ids=ids))
        if feature_backend is not None:
            f = feature_backend.extract(v.color)
            out[(v.camera_id, "features")] = encode(FeatureMap(
                rig=rig, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1, backend=feature_backend.name,
                scale=f.scale, feats=f.feats.astype(np.float16)))
    return out


def _nearest_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (len(a),) millimetres from each point of a (n, 3) to the nearest of b (m, 3), metres."""
    if not len(a):
        return np.zeros(0)
    if not len(b):
        return np.full(len(a), np.inf)
    ta, tb = torch.from_numpy(np.asarray(a, np.float64)), torch.from_numpy(np.asarray(b, np.float64))
    return np.concatenate([torch.cdist(ta[i:i + 256], tb).min(1).values.numpy() for i in range(0, len(ta), 256)]) * 1e3


def _same_points(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether each point of a (n, 3) is a point of b (m, 3), coordinate for coordinate (float32 bits): (n,) bool."""
    rows = np.dtype((np.void, 12))
    return np.isin(np.ascontiguousarray(a, np.float32).view(rows).ravel(),
                   np.ascontiguousarray(b, np.float32).view(rows).ravel())


def keypoint_agreement(new, box) -> dict:
    """How keypoints `new` of a frame set relate to the box path's `box` (KeypointResults, `box` with its accepted
    points): the instances each has keypoints of; per instance the largest distance (mm) from a new keypoint to the
    nearest point the box path accepted for that instance, the share within 1 mm, the share of new accepted points
    that are box-accepted points (the same float32 coordinates) when `new` has them, and the spread of each path's
    keypoints over the box path's accepted points (99th percentile of the distance to the nearest keypoint, mm)."""
    out = {"instances_new": sorted({int(i) for i in new.instance}), "instances_box": sorted({int(i) for i in box.instance}),
           "per_instance": {}}
    out["same_instances"] = out["instances_new"] == out["instances_box"]
    for i in out["instances_new"]:
        acc = box.accepted.get(i, np.zeros((0, 3), np.float32))
        d = _nearest_mm(new.points[new.instance == i], acc)
        r = {"keypoints": int(d.size), "max_mm": float(d.max()), "within_1mm": float((d <= 1.0).mean()),
             "candidates_box": box.candidates_per_instance.get(i, 0), "candidates_new": new.candidates_per_instance[i],
             "spread_p99_box_mm": float(np.percentile(_nearest_mm(acc, box.points[box.instance == i]), 99)),
             "spread_p99_new_mm": float(np.percentile(_nearest_mm(acc, new.points[new.instance == i]), 99))}
        if new.accepted is not None:
            r["accepted_exact"] = float(_same_points(new.accepted[i], acc).mean()) if len(new.accepted[i]) else 1.0
        out["per_instance"][i] = r
    per = out["per_instance"].values()
    out["max_mm"] = max((r["max_mm"] for r in per), default=0.0)
    out["within_1mm"] = float(np.mean([r["within_1mm"] for r in per])) if per else 1.0
    return out


def bench_fusion_set(quick: bool = False, per_instance: int = 100, views=None, segs=None) -> dict:
    """The CPU (time.process_time, one torch thread as the service runs) of one 4-camera 480×640 frame set of
    `sim_frame_set` in the fusion stage, per stage (`FUSION_SET_STAGES`: decode of its messages, assembly of
    views, masks and layers, the keypoint stages, encode of the KeypointSet), for the box path (before) and the
    surface-seeded path (after), with masks from the bus (sim-oracle) and as descriptors the pool's DAISY
    FeatureMaps (`features: bus`, as deploy/sim.yaml) or the fused colour; 3 instances × `per_instance`
    keypoints. Medians of 5 sets after one warm-up (2 with `quick`), and the keypoints' agreement
    (`keypoint_agreement`) of the warm-up sets."""
    from shared.codec import decode, encode
    from shared.messages import KeypointSet
    from shared.perception.features import make_feature_backend
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig

    if views is None:
        views, segs = sim_frame_set()
    repeats = 2 if quick else 5
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cams = [v.camera_id for v in views]
    try:
        blobs = frame_set_blobs(views, segs, make_feature_backend({"type": "daisy"}))
        out = {"cameras": len(views), "image": list(views[0].depth_m.shape), "per_instance": per_instance,
               "repeats": repeats, "cases": {}}
        for feats in ("bus", "color"):
            parts = ("rgbd", "masks") + (("features",) if feats == "bus" else ())
            case = out["cases"][feats] = {}
            results = {}
            for path in ("box", "surface"):
                fuser = FrameSetFuser(FusionServiceConfig(rig=PIPELINE_RIG, cameras=cams, features=feats, masks="bus",
                                                          per_instance=per_instance, keypoints=path))
                runs = []
                for rep in range(repeats + 1):
                    prof: dict = {}
                    t0 = time.process_time()
                    entry = {(c, p): decode(blobs[(c, p)]) for c in cams for p in parts}
                    prof["decode"] = time.process_time() - t0
                    fused = fuser(entry, profile=prof, keep_accepted=rep == 0)
                    t1 = time.process_time()
                    kp = fused.keypoints
                    encode(KeypointSet(rig=PIPELINE_RIG, seq=1, stamp_ns=1, labels=fused.labels, points=kp.points,
                                       instance=kp.instance.astype(np.int32), feats=kp.feats.astype(np.float32),
                                       instance_ids=fused.instance_ids))
                    t2 = time.process_time()
                    prof["encode"] = t2 - t1
                    prof["total"] = t2 - t0
                    if rep == 0:
                        results[path] = kp
                    else:
                        runs.append(prof)
                case[path] = {"stages_ms": {k: 1e3 * float(np.median([r.get(k, 0.0) for r in runs]))
                                            for k in FUSION_SET_STAGES + ("total",)},
                              "evaluated_points": results[path].evaluated_points,
                              "keypoints": int(len(results[path].points))}
            case["ratio"] = case["box"]["stages_ms"]["total"] / case["surface"]["stages_ms"]["total"]
            case["agreement"] = keypoint_agreement(results["surface"], results["box"])
        out["instances"] = out["cases"]["bus"]["agreement"]["instances_box"]
    finally:
        torch.set_num_threads(threads)
    return out


def print_fusion_set(fs: dict) -> None:
    print(f"  fusion of one frame set ({fs['cameras']} cameras of {fs['image'][0]}×{fs['image'][1]}, the simulated "
          f"tabletop, {len(fs['instances'])} instances × {fs['per_instance']} keypoints, sim-oracle masks): CPU ms "
          f"(time.process_time, one thread), median of {fs['repeats']} sets, box path (before) → surface-seeded "
          f"path (after)")
    for feats, c in fs["cases"].items():
        b, s = c["box"]["stages_ms"], c["surface"]["stages_ms"]
        what = "the pool's DAISY FeatureMaps (features: bus)" if feats == "bus" else "fused colour (features: color)"
        print(f"   descriptors {what}: total {b['total']:.0f} → {s['total']:.0f} ms ({c['ratio']:.1f}× less); "
              + ", ".join(f"{k} {b[k]:.0f} → {s[k]:.0f}" for k in FUSION_SET_STAGES)
              + f"; field evaluations {c['box']['evaluated_points']:,} → {c['surface']['evaluated_points']:,} points")
        a = c["agreement"]
        per = a["per_instance"].values()
        exact = [r["accepted_exact"] for r in per if "accepted_exact" in r]
        print(f"    agreement: instances {a['instances_box']} → {a['instances_new']} (same: {a['same_instances']}); "
              f"every keypoint within {a['max_mm']:.3f} mm of a point the box path accepts for its instance "
              f"({100 * a['within_1mm']:.1f} % within 1 mm); " + (f"{100 * min(exact):.1f} % of the accepted points are "
              "the box path's; " if exact else "") + "spread (p99 distance of the box path's points to the nearest "
              "keypoint) " + ", ".join(f"{r['spread_p99_box_mm']:.1f} → {r['spread_p99_new_mm']:.1f}" for r in per)
              + " mm; candidates " + ", ".join(f"{r['candidates_box']} → {r['candidates_new']}" for r in per))


def bench_gpu(quick: bool = False) -> dict:
    """On a CUDA device: DINOv2 ViT-L/14 in float16 on 480×640 images (a 672×896 input, 48×64×1024 maps), images/s
    with the maps' copy back to the host, as a worker publishes them; the weights are random, from a Dinov2Config of
    ViT-L/14's size (none can be downloaded here; the arithmetic is the model's). Then frame sets/s of the fusion
    stage on the device (device: cuda, the code path the CPU runs) for one 4-camera frame set of the simulator with
    those maps as the pool's FeatureMaps and sim-oracle masks, 3 instances × 100 keypoints, decode included; and the
    same set on the CPU in one thread. Without a CUDA device: {"skipped": why}, nothing measured."""
    import tempfile

    if not torch.cuda.is_available():
        return {"skipped": "no CUDA device here (torch.cuda.is_available() is false): nothing measured"}
    from transformers import Dinov2Config, Dinov2Model

    from shared.codec import decode
    from shared.perception.features import Dinov2Features
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig

    out: dict = {"device": torch.cuda.get_device_name(0), "image": [480, 640]}
    views, segs = sim_frame_set()
    with tempfile.TemporaryDirectory() as d:
        torch.manual_seed(0)
        Dinov2Model(Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16,
                                 intermediate_size=4096)).save_pretrained(d)
        backend = Dinov2Features(d, device="cuda", dtype="float16")
        for v in views:  # warm-up: kernels, allocator
            backend.extract(v.color)
        n = 8 if quick else 40
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for i in range(n):
            res = backend.extract(views[i % len(views)].color)
        out["dinov2_vit_l14_fp16_images_per_s"] = n / (time.perf_counter() - t0)
        out["dinov2_map"] = list(res.feats.shape)
        blobs = frame_set_blobs(views, segs, backend)
        backend = None
    torch.cuda.empty_cache()
    cams = [v.camera_id for v in views]
    threads = torch.get_num_threads()
    try:
        for device in ("cuda", "cpu"):
            if device == "cpu":
                torch.set_num_threads(1)
            fuser = FrameSetFuser(FusionServiceConfig(cameras=cams, features="bus", masks="bus", per_instance=100,
                                                      device=device))
            sets = 3 if quick else 10
            for rep in range(sets + 1):
                if rep == 1:  # the first set warms up
                    torch.cuda.synchronize()
                    t0 = time.perf_counter()
                fused = fuser({k: decode(b) for k, b in blobs.items()})
            torch.cuda.synchronize()
            out[f"fusion_{device}_sets_per_s"] = sets / (time.perf_counter() - t0)
            out[f"fusion_{device}_keypoints"] = int(len(fused.keypoints.points))
    finally:
        torch.set_num_threads(threads)
    return out


def print_gpu(g: dict) -> None:
    if "skipped" in g:
        print(f"\ngpu: skipped: {g['skipped']}")
        return
    print(f"\ngpu ({g['device']}): DINOv2 ViT-L/14 float16 (random weights from a Dinov2Config of ViT-L/14's size) "
          f"{g['dinov2_vit_l14_fp16_images_per_s']:.1f} images/s on {g['image'][0]}×{g['image'][1]} (maps "
          f"{'×'.join(map(str, g['dinov2_map']))}, copied to the host); fusion of a 4-camera frame set with those maps "
          f"(sim-oracle masks, {g['fusion_cuda_keypoints']} keypoints): {g['fusion_cuda_sets_per_s']:.1f} sets/s on the "
          f"GPU, {g['fusion_cpu_sets_per_s']:.1f} sets/s on the CPU in one thread")


def bench_pipeline(quick: bool = False, worker_counts=(1, 2), camera_rate_hz: float = 2.0,
                   feature_dtype: str = "float16", variants: list[str] | None = None) -> dict:
    """The closed loop's perception as real processes: `d3f service dispatcher`, N × `d3f service extractor`
    (the weight-free DAISY backend), `d3f service fusion` (features: bus, masks: bus, 40 keypoints per
    instance) and `d3f service tracker` (reinit_after_s 5 as deploy/sim.yaml, descriptors per variant), fed
    4-camera 480×640 frame sets of the synthetic scene and its sim-oracle masks by this process, which also
    receives the FeatureMaps, KeypointSets and Tracks. First the CPU of each stage's library call in this
    process (`_stage_costs`). Then per variant (`PIPELINE_VARIANTS`; `PIPELINE_QUICK_VARIANTS` with `quick`,
    all without) and worker count: capacity (sets/s with 2 sets outstanding; not with `quick`) and the cameras'
    rate, with latency capture → features / keypoints / tracks (median, p95), its split into compute, waiting
    and transport (encode + send + receive + decode of every hop on the critical path), CPU and memory per
    process. Before all that, one frame set of the simulator through the fusion stage, box path against
    surface-seeded path, stage by stage (`bench_fusion_set`)."""
    import tempfile

    from shared.core.synth import SynthScene

    variants = list(variants or (PIPELINE_QUICK_VARIANTS if quick else list(PIPELINE_VARIANTS)))
    unknown = set(variants) - set(PIPELINE_VARIANTS)
    if unknown:
        raise ValueError(f"unknown pipeline variants {sorted(unknown)} (known: {sorted(PIPELINE_VARIANTS)})")
    scene = SynthScene.random(seed=0, num_objects=3)
    views, segs = scene.views()
    seconds = 4.0 if quick else 10.0
    strides = sorted({PIPELINE_VARIANTS[v]["stride"] for v in variants})
    fusion_set = bench_fusion_set(quick)
    stage_costs = _stage_costs(views, segs, strides, repeats=1 if quick else 3)
    log_dir = Path(tempfile.mkdtemp(prefix="d3f-bench-pipeline-"))
    port = _free_port()
    probe = _PipelineProbe(port, views, segs)
    procs: dict = {}  # name → deployment.Supervised
    out = {"cameras": len(views), "image": list(views[0].color.shape[:2]), "backend": "daisy",
           "feature_dtype": feature_dtype, "camera_rate_hz": camera_rate_hz, "logs": str(log_dir),
           "targets": PIPELINE_TARGETS, "variants": {}, "load_average_1min_at_start": os.getloadavg()[0],
           "stage_cpu_ms": stage_costs, "fusion_set": fusion_set}
    running = {"stride": None, "tracker": None}
    started = 0
    try:
        procs["dispatcher"] = _start_service("dispatcher", port, [], log_dir)
        procs["fusion"] = _start_service("fusion", port, ["features=bus", "masks=bus", "per_instance=40"], log_dir)
        for name in variants:
            var = PIPELINE_VARIANTS[name]
            res = out["variants"][name] = {"about": var["about"], "stride": var["stride"],
                                           "tracker": var["tracker"], "workers": {}}
            tracker_sets = var["tracker"] + ["reinit_after_s=5"]
            tracker_inputs = ("rgbd", "features") if "features=bus" in var["tracker"] else ("rgbd",)
            for n in worker_counts:
                workers = sorted(k for k in procs if k.startswith("extractor "))
                for k in workers if running["stride"] != var["stride"] else workers[n:]:
                    _stop(procs, k)
                running["stride"] = var["stride"]
                while sum(k.startswith("extractor ") for k in procs) < n:
                    started += 1
                    procs[f"extractor bench-{started}"] = _start_service(
                        "extractor", port, [f"worker_id=bench-{started}", f"feature_dtype={feature_dtype}",
                                            f"features={{type: daisy, stride: {var['stride']}}}"], log_dir)
                if running["tracker"] != tracker_sets:
                    if "tracker" in procs:
                        _stop(procs, "tracker")
                    procs["tracker"] = _start_service("tracker", port, tracker_sets, log_dir)
                    running["tracker"] = tracker_sets
                deadline = time.monotonic() + 90
                while time.monotonic() < deadline and not (probe.stats is not None and len(probe.stats.workers) == n):
                    if any(p.exited() for p in procs.values()):
                        raise RuntimeError(f"a pipeline service exited early; logs in {log_dir}")
                    time.sleep(0.1)
                if probe.stats is None or len(probe.stats.workers) != n:
                    raise RuntimeError(f"the dispatcher did not see {n} workers within 90 s; logs in {log_dir}")
                # Warm-up at the cameras' rate until the tracker (new or restarted) publishes a track of a capture
                # from now on: first-call costs of every process, fusion's first keypoints, the tracker's reference.
                since, deadline = time.time_ns(), time.monotonic() + 60
                while time.monotonic() < deadline and probe.newest_track_stamp() < since:
                    if any(p.exited() for p in procs.values()):
                        raise RuntimeError(f"a pipeline service exited early; logs in {log_dir}")
                    probe.publish_set()
                    time.sleep(1.0 / camera_rate_hz)
                warm_s = 60 - (deadline - time.monotonic())
                time.sleep(1.0)
                res["workers"][n] = {"warm_up_s": warm_s}
                if not quick:  # --quick: the cameras' rate only (whether the pipeline keeps up is what it tells)
                    res["workers"][n]["capacity"] = _pipeline_phase(probe, procs, seconds, None,
                                                                    tracker_inputs=tracker_inputs)
                res["workers"][n][f"at_{camera_rate_hz:g}_hz"] = _pipeline_phase(
                    probe, procs, seconds, camera_rate_hz, tracker_inputs=tracker_inputs)
    finally:
        for p in procs.values():
            p.signal(signal.SIGTERM)
        for p in procs.values():
            p.stop()
        probe.close()
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stage_line(what: str, r: dict, target_ms: float | None = None) -> str:
    if not r.get("count"):
        return f"    capture→{what}: none arrived"
    line = (f"    capture→{what}: {r['per_s']:.2f}/s ({r['count']} captures), median {r['median_ms']:.0f} ms, "
            f"p95 {r['p95_ms']:.0f} ms" + (f" (target: median < {target_ms:.0f} ms)" if target_ms else ""))
    if "transport_median_ms" in r:
        p = r["parts_median_ms"]
        line += (f"; transport {r['transport_median_ms']:.1f} ms = {100 * r['transport_share']:.1f} % (target < "
                 f"{100 * PIPELINE_TARGETS['transport_share']:.0f} %) over {r['split_sets']} sets: last input "
                 f"{', '.join(f'{k} ×{v}' for k, v in sorted(r['last_input'].items()))}, its transport before the "
                 f"stage {p['input transport before the stage (last input)']:.1f}, → stage "
                 f"{p['last input → stage (send, receive, decode)']:.1f}, stage waiting {p['stage waiting']:.0f}, "
                 f"compute {p['stage compute']:.0f}, → consumer "
                 f"{p['stage → consumer (encode, send, receive, decode)']:.1f} ms")
    return line


def print_pipeline(pl: dict) -> None:
    t = pl["targets"]
    print(f"\npipeline: {pl['cameras']} cameras of {pl['image'][0]}×{pl['image'][1]} at {pl['camera_rate_hz']:g} Hz, "
          f"{pl['backend']} workers, features as {pl['feature_dtype']}, fusion (features: bus, masks: bus) and "
          f"tracker; load average {pl['load_average_1min_at_start']:.1f} on {os.cpu_count()} CPUs at the start "
          f"(service logs in {pl['logs']})")
    print(f"  targets: {t['sets_per_s']:g} frame sets/s (the cameras' rate) with 1 and 2 workers; capture→tracks "
          f"median < {t['tracks_median_ms']:.0f} ms; transport < {100 * t['transport_share']:.0f} % of end to end")
    print("  (the KeypointSet reaches the tracker off the tracks' critical path: it is the reference tracks follow)")
    for stride, c in pl.get("stage_cpu_ms", {}).items():
        print(f"  CPU per stage, one thread, DAISY stride {stride} (maps {'×'.join(map(str, c['map_cells']))}, "
              f"{c['feature_map_mib']:.2f} MiB): DAISY {c['daisy_per_image']:.0f} ms per image; FeatureMap encode "
              f"{c['feature_map_encode']:.1f}, decode {c['feature_map_decode']:.1f} ms; frame encode "
              f"{c['frame_encode']:.1f}, decode {c['frame_decode']:.1f} ms; fusion {c['fusion_per_set']:.0f} ms per "
              f"set; tracker {c['tracker_bus_per_set']:.0f} ms per set with the pool's maps, "
              f"{c['tracker_daisy_per_set']:.0f} ms computing DAISY itself")
    if pl.get("fusion_set"):
        print_fusion_set(pl["fusion_set"])
    for vname, var in pl["variants"].items():
        print(f"  variant {vname}: {var['about']} (DAISY stride {var['stride']}, tracker {' '.join(var['tracker'])})")
        for n, phases in var["workers"].items():
            for name, r in phases.items():
                if name == "warm_up_s":
                    continue
                if "latency_median_ms" not in r:
                    print(f"   {n} worker(s), {name}: no results")
                    continue
                print(f"   {n} worker(s), {name}: {r['sets_per_s']:.2f} frame sets/s through the pool "
                      f"({r['frames_per_s']:.1f} frames/s, {r['sets_complete']}/{r['sets_sent']} sets complete, "
                      f"{r['duplicates']} duplicates; load average {r['load_average_1min_at_end']:.1f} at the end)")
                print(f"    capture→features median {r['latency_median_ms']:.0f} ms, p95 {r['latency_p95_ms']:.0f} ms "
                      f"(compute {r['compute_median_ms']:.0f}, waiting {r['queue_median_ms']:.0f}, transport "
                      f"{r['transport_median_ms']:.1f} ms = {100 * r['transport_share']:.1f} %): " + ", ".join(
                          f"{k} {v:.1f}" for k, v in r["transport_parts_median_ms"].items()))
                print(_stage_line("keypoints", r["keypoints"]))
                print(_stage_line("tracks", r["tracks"], t["tracks_median_ms"]))
                print(f"    frame {r['frame_mib']:.2f} MiB, features {r['features_mib']:.2f} MiB; processes: " + ", ".join(
                    f"{k} {v['cpu_percent']:.0f} % CPU" + (f" ({v['cpu_ms_per_output']:.0f} ms/output)"
                                                           if "cpu_ms_per_output" in v else "")
                    + f" {v['rss_mib']:.0f} MiB" for k, v in r["processes"].items()))
