"""The micro-benchmarks, one per library: fusion (against the original's evaluation), simulation, perception,
descriptors on 7-Scenes, tracking, planning and the learned dynamics, recording, the GPU path."""

from __future__ import annotations

import gc
import time
from pathlib import Path

import numpy as np
import torch

from shared.apps.bench.common import baseline_fused_features, bench_scene, measure, query_points
from shared.apps.bench.fusion_set import frame_set_blobs, sim_frame_set
from shared.core.fusion import DescriptorField, View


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
    from shared.apps.workflows import masks_from_segmentation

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
    from shared.apps.workflows import masks_from_segmentation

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


SEVEN_SCENES = Path(__file__).resolve().parents[4] / "shared" / "data" / "7scenes"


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
        from shared.apps.workflows import masks_from_segmentation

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
    from shared.apps.workflows import masks_from_segmentation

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
