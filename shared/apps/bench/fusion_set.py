"""One simulated frame set through the fusion stage: the surface-seeded path against the box path it replaced
(per-stage split, keypoint agreement)."""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from shared.apps.bench.common import PIPELINE_RIG
from shared.core.fusion import View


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
