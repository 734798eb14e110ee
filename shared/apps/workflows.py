"""End-to-end jobs behind the command line: load a dataset frame, fuse it, query, keypoints, mesh, demo."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shared.core.datasets import DatasetError, load_d3fields_frame
from shared.core.fusion import DEFAULT_MU_M, DescriptorField, View, labels_to_probs
from shared.files import save_npz

log = logging.getLogger(__name__)


@dataclass
class LoadedFrame:
    views: list[View]
    field: DescriptorField
    masks: list[np.ndarray] | None  # per-view probabilities (H, W, M+1)
    num_instances: int


def masks_from_segmentation(segs: list[np.ndarray]) -> tuple[list[np.ndarray], int]:
    """Per-view instance-id maps (0 = background) → per-view one-hot probabilities over a shared id range."""
    num = int(max(int(s.max()) for s in segs))
    return [labels_to_probs(s, num) for s in segs], num


def load_frame(data: str | Path, time_index: int, mu: float = DEFAULT_MU_M, need_masks: bool = False,
               device: str = "cpu", mask_source: str = "seg") -> LoadedFrame:
    """Views of time `time_index` of a D³Fields-layout dataset, fused, with instance masks from
    `camera_<i>/seg/` (mask_source "seg": the simulator's ground truth, when present) or from a mask backend
    run on the frames (mask_source "geometry")."""
    views, segs = load_d3fields_frame(data, time_index, with_seg=True)
    field = DescriptorField(views, mu=mu, device=device)
    masks, num = None, 0
    if mask_source != "seg":
        from shared.perception.masks import make_mask_backend

        results = make_mask_backend(mask_source).segment_views(views)
        masks, num = masks_from_segmentation([r.label_map for r in results])
        field.add_layer("masks", masks)
    elif all(s is not None for s in segs):
        masks, num = masks_from_segmentation(segs)
        field.add_layer("masks", masks)
    elif need_masks:
        raise DatasetError(f"{data}: no camera_<i>/seg/{time_index}.png instance maps; use a mask backend "
                           f"instead (--masks geometry)")
    return LoadedFrame(views, field, masks, num)


def features(backend: str, image_path, out_path, weights=None, device: str = "cpu") -> dict:
    import cv2

    from shared.perception.features import make_feature_backend

    bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{image_path}: not a readable image")
    spec = {"type": backend}
    if backend == "dinov2":
        spec.update(weights=weights, device=device)
    res = make_feature_backend(spec).extract(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    out = {"feats": res.feats, "scale": np.float64(res.scale)}
    save_npz(out_path, **out)
    return out


def masks(backend: str, data, time_index: int, out_path, queries: str = "", weights=None,
          device: str = "cpu") -> dict:
    from shared.perception.masks import make_mask_backend

    views, segs = load_d3fields_frame(data, time_index, with_seg=True)
    spec: dict = {"type": backend}
    if backend == "grounded-sam":
        root = Path(weights) if weights else None
        spec.update(grounding_dino=root / "grounding-dino" if root else None, sam=root / "sam" if root else None,
                    device=device)
    qs = [q.strip() for q in queries.split(",") if q.strip()]
    results = make_mask_backend(spec).segment_views(views, qs, seg=segs)
    out = {"label_maps": np.stack([r.label_map for r in results]),
           "labels": np.array(results[0].labels if results else [], dtype=str),
           "scores": results[0].scores if results else np.zeros(0, np.float32),
           "backend": np.array(backend)}
    save_npz(out_path, **out)
    return out


def parse_bounds(values) -> np.ndarray:
    b = np.asarray(values, dtype=np.float64)
    if b.shape != (6,):
        raise ValueError("bounds must be six numbers: X0 X1 Y0 Y1 Z0 Z1 (metres, world frame)")
    b = b.reshape(3, 2)
    if not (b[:, 1] > b[:, 0]).all():
        raise ValueError(f"bounds must satisfy X0 < X1, Y0 < Y1, Z0 < Z1; got {values}")
    return b


def query(data, time_index: int, points_path, out_path, mu: float = DEFAULT_MU_M, features: str | None = None):
    frame = load_frame(data, time_index, mu)
    pts = np.load(points_path, allow_pickle=False)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.dtype.kind != "f":
        raise ValueError(f"{points_path}: expected an (N, 3) float array, got {pts.dtype} {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{points_path}: contains NaN or inf")
    layers = ()
    if features == "rgb":
        layers = ("color",)
    elif features is not None:
        raise ValueError(f"unknown features {features!r}; available until the feature service: rgb")
    s = frame.field.evaluate(torch.from_numpy(pts.astype(np.float32)), layers=layers)
    out = {"dist": s.dist.numpy(), "valid": s.valid.numpy()}
    if layers:
        out["feats"] = s.layers["color"].numpy()
    save_npz(out_path, **out)
    return out


def keypoints(data, time_index: int, bounds, per_instance: int = 100, out_path=None, mu: float = DEFAULT_MU_M,
              mask_source: str = "seg"):
    from shared.core.keypoints import extract_keypoints

    frame = load_frame(data, time_index, mu, need_masks=True, mask_source=mask_source)
    res = extract_keypoints(frame.field, parse_bounds(bounds), per_instance=per_instance, masks=frame.masks,
                            feature_layer="color")
    if out_path is not None:
        save_npz(out_path, points=res.points, instance=res.instance, feats=res.feats)
    return res


def _feature_backend(name: str, weights=None, device: str = "cpu"):
    from shared.perception.features import make_feature_backend

    spec = {"type": name}
    if name == "dinov2":
        spec.update(weights=weights, device=device)
    return make_feature_backend(spec)


def fit_pca(images, out_path, features_backend: str = "daisy", weights=None):
    """A 3-component PCA of the features of these images, saved for reuse (meshes, viewers)."""
    import cv2

    from shared.core.pca import FeaturePCA

    backend = _feature_backend(features_backend, weights)
    feats = []
    for path in images:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{path}: not a readable image")
        f = backend.extract(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).feats
        feats.append(f.reshape(-1, f.shape[-1]).astype(np.float32))
    pca = FeaturePCA.fit(np.concatenate(feats))
    pca.save(out_path)
    return pca


def mesh(data, time_index: int, bounds, out_path, voxel_m: float = 0.004, color_mode: str = "instance",
         mu: float = DEFAULT_MU_M, features_backend: str = "daisy", weights=None, pca_path=None):
    from shared.core.mesh import extract_mesh, vertex_colors, write_ply
    from shared.core.pca import FeaturePCA

    frame = load_frame(data, time_index, mu, need_masks=color_mode == "instance")
    verts, faces = extract_mesh(frame.field, parse_bounds(bounds), voxel_m)
    pca = None
    if color_mode == "pca":
        backend = _feature_backend(features_backend, weights)
        frame.field.add_layer("feats", [backend.extract(v.color).feats for v in frame.views])
        if pca_path:
            pca = FeaturePCA.load(pca_path)
        elif len(verts):
            feats = frame.field.evaluate(verts, layers=("feats",)).layers["feats"].float().numpy()
            pca = FeaturePCA.fit(feats)
            pca.save(f"{out_path}.pca.npz")
    cols = vertex_colors(frame.field, verts, color_mode, pca=pca) if len(verts) else None
    write_ply(out_path, verts, faces, cols)
    return verts, faces


def surface_points(views: list[View], stride: int = 2) -> np.ndarray:
    """World points (N, 3) of every `stride`-th depth pixel of every view (camera→world by inverse extrinsics)."""
    pts = []
    for v in views:
        d = v.depth_m[::stride, ::stride]
        rows, cols = np.nonzero(d > 0)
        z = d[rows, cols]
        k = v.intrinsics
        x = (cols * stride - k[0, 2]) / k[0, 0] * z
        y = (rows * stride - k[1, 2]) / k[1, 1] * z
        c2w = np.linalg.inv(v.world_to_camera)
        pts.append(np.stack([x, y, z], 1) @ c2w[:3, :3].T + c2w[:3, 3])
    return np.concatenate(pts).astype(np.float32)


def demo(out_dir: str | Path, seed: int = 0, scene: str = "sim", task: str = "rearrange") -> dict:
    """The pipeline on a built-in scene: a simulated task episode (MuJoCo, 4 RGB-D cameras; default) or the
    ray-cast synthetic scene → fused field, keypoints, meshes and a rerun recording under out_dir."""
    from shared.core.keypoints import extract_keypoints
    from shared.core.mesh import extract_mesh, instance_colors, vertex_colors, write_ply
    from shared.apps.viz import write_recording

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    truth_sdf = None
    if scene == "sim":
        from shared.sim.episode import render_episode

        render_episode(task, seed, 1, out / "scene")
        bounds = np.array([[-0.3, 0.35], [-0.35, 0.35], [0.0, 0.25]])
    elif scene == "synth":
        from shared.core.synth import SynthScene

        synth = SynthScene.random(seed, 3)
        synth.write(out / "scene")
        truth_sdf = synth.sdf
        bounds = np.array([[-0.4, 0.4], [-0.35, 0.35], [0.0, 0.2]])
    else:
        raise ValueError(f"unknown demo scene {scene!r}: sim or synth")
    log.info("%s scene written to %s", scene, out / "scene")
    frame = load_frame(out / "scene", 0, need_masks=True)
    kp = extract_keypoints(frame.field, bounds, per_instance=100, masks=frame.masks, feature_layer="color")
    save_npz(out / "keypoints.npz", points=kp.points, instance=kp.instance, feats=kp.feats)
    fused_d = frame.field.evaluate(kp.points).dist.abs().numpy()
    result = {"scene": out / "scene", "keypoints": out / "keypoints.npz"}
    stats = {"keypoints_per_instance": np.bincount(kp.instance, minlength=frame.num_instances + 1)[1:].tolist(),
             "median_keypoint_abs_d_mm": float(np.median(fused_d)) * 1000 if len(fused_d) else None}
    if truth_sdf is not None and len(kp.points):
        stats["median_keypoint_true_sdf_mm"] = float(np.median(np.abs(truth_sdf(kp.points)))) * 1000
    log.info("keypoints: %s", stats)
    mesh_bounds = bounds.copy()
    mesh_bounds[2, 0] = -0.02
    verts, faces = extract_mesh(frame.field, mesh_bounds, 0.004)
    write_ply(out / "mesh_instance.ply", verts, faces, vertex_colors(frame.field, verts, "instance"))
    write_ply(out / "mesh_color.ply", verts, faces, vertex_colors(frame.field, verts, "color"))
    from shared.core.pca import FeaturePCA

    frame.field.add_layer("feats", [_feature_backend("daisy").extract(v.color).feats for v in frame.views])
    pts = surface_points(frame.views, stride=3)
    s = frame.field.evaluate(pts, layers=("masks", "color", "feats"))
    ok = s.valid.numpy()
    pts, probs, rgb = pts[ok], s.layers["masks"].numpy()[ok], s.layers["color"].numpy()[ok]
    pca = FeaturePCA.fit(s.layers["feats"].numpy()[ok])
    pca.save(out / "pca.npz")
    descriptor_rgb = (pca.transform(s.layers["feats"].numpy()[ok]) * 255).astype(np.uint8)
    rrd = write_recording(out / "demo.rrd", frame.views,
                          {"points_by_instance": (pts, instance_colors(probs.argmax(1))),
                           "points_by_color": (pts, (np.clip(rgb, 0, 1) * 255).astype(np.uint8)),
                           "points_by_descriptor": (pts, descriptor_rgb)},
                          keypoints=(kp.points, kp.instance))
    result.update({"mesh_instance": out / "mesh_instance.ply", "mesh_color": out / "mesh_color.ply",
                   "recording": rrd, "mesh_vertices": len(verts), **stats,
                   "seconds": round(time.perf_counter() - t0, 2)})
    return result
