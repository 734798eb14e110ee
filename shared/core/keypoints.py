"""Per-instance surface keypoints from a fused field, without a dense fine grid.

The original evaluates a dense 1 mm grid over the workspace (~1e8 points). Here a coarse grid is refined
octree-style: at each level only cells that may still hold surface points of a wanted instance are split,
judged by |d| against a margin of the cell size and by instance probabilities sampled from masks dilated by
the cell's image footprint (so thin parts are not lost at coarse levels). Features are evaluated only at
the chosen keypoints. Survivors at the finest level are filtered like the original (|d| < 5 mm, instance
probability > 0.6, and seen within that distance by at least one camera), moved onto the observed surface along the ray of the camera that sees them nearest to it (a
band 2·5 mm thick would otherwise bias farthest point sampling to its outer face), and sampled per
instance by farthest point sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from shared.core.fusion import Cancelled, DescriptorField

MASK_LAYER = "masks"
# A cell is split when some camera sees a surface within dist_thresh + COARSE_MARGIN × cell size of its
# centre. It must stay below μ / coarse step − 1 so that free space (nearest distance μ) is pruned.
COARSE_MARGIN = 1.5


@dataclass
class KeypointResult:
    """points (n, 3) world metres, instance (n,) int, feats (n, C) or None, and work counters."""

    points: np.ndarray
    instance: np.ndarray
    feats: np.ndarray | None
    evaluated_points: int
    candidates_per_instance: dict


def farthest_point_sampling(points: torch.Tensor, count: int, should_stop=None) -> torch.Tensor:
    """Indices (min(count, n),) of a farthest point sample of points (n, 3); starts at the point farthest
    from the centroid, so the result is deterministic. `should_stop`: optional callable polled before each
    pick; True raises Cancelled."""
    n = points.shape[0]
    if n == 0 or count <= 0:
        return torch.zeros(0, dtype=torch.long)
    count = min(count, n)
    pts = points.to(torch.float32)
    chosen = torch.empty(count, dtype=torch.long)
    first = torch.argmax(((pts - pts.mean(0)) ** 2).sum(1))
    chosen[0] = first
    best = ((pts - pts[first]) ** 2).sum(1)
    for i in range(1, count):
        if should_stop is not None and should_stop():
            raise Cancelled("farthest point sampling cancelled")
        nxt = torch.argmax(best)
        chosen[i] = nxt
        best = torch.minimum(best, ((pts - pts[nxt]) ** 2).sum(1))
    return chosen


def _grid(lo: np.ndarray, hi: np.ndarray, step: float) -> torch.Tensor:
    axes = [torch.arange(lo[i] + step / 2, hi[i], step, dtype=torch.float32) for i in range(3)]
    g = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
    return g.reshape(-1, 3)


_CHILD_OFFSETS = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float32)


def _dilated_mask_layer(field: DescriptorField, masks: list[np.ndarray], step: float, name: str) -> None:
    """Register masks max-filtered by the image footprint of a cell of size `step` (pixels, per view)."""
    maps = []
    for view, m in zip(field.views, masks):
        field.check_stop()
        depth = view.depth_m[view.depth_m > 0]
        z_near = float(depth.min()) if depth.size else 0.1
        f = float(max(view.intrinsics[0, 0], view.intrinsics[1, 1]))
        scale_x = (m.shape[1] - 1) / max(view.depth_m.shape[1] - 1, 1)
        radius = int(np.ceil(f * step * 0.87 / max(z_near, 0.05) * scale_x)) + 1
        kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        dil = np.stack([cv2.dilate(np.ascontiguousarray(m[..., c]), kernel) for c in range(m.shape[2])], axis=-1)
        maps.append(dil)
    field.add_layer(name, maps)


def extract_keypoints(field: DescriptorField, bounds, per_instance: int = 100, instances=None,
                      masks: list[np.ndarray] | None = None, dist_thresh_m: float = 0.005,
                      prob_thresh: float = 0.6, final_step_m: float = 0.001, coarse_step_m: float = 0.008,
                      feature_layer: str | None = None, snap: bool = True) -> KeypointResult:
    """Keypoints of each instance inside `bounds` ((x0, x1), (y0, y1), (z0, z1)) world metres.

    `masks`: per-view instance probabilities (H, W, M+1), channel 0 = background; used for the coarse
    test and registered as the field's "masks" layer if it does not have one. `instances`: indices 1..M
    to extract (default all). Each instance gets `per_instance` points when it has that many candidates.
    Honours the field's `should_stop` hook (Cancelled) between chunks, levels and instances.
    """
    b = np.asarray(bounds, dtype=np.float64).reshape(3, 2)
    if not (b[:, 1] > b[:, 0]).all():
        raise ValueError(f"bounds must be increasing per axis, got {b.tolist()}")
    if MASK_LAYER not in field.layer_names:
        if masks is None:
            raise ValueError("the field has no 'masks' layer and no masks were given")
        field.add_layer(MASK_LAYER, masks)
    if masks is None:
        raise ValueError("masks (per-view probability maps) are needed for the coarse instance test")
    num_inst = field.layer_channels(MASK_LAYER) - 1
    wanted = list(range(1, num_inst + 1)) if instances is None else [int(i) for i in instances]
    if any(i < 1 or i > num_inst for i in wanted):
        raise ValueError(f"instances must lie in 1..{num_inst}, got {wanted}")
    wanted_t = torch.tensor(wanted, dtype=torch.long)

    steps = [coarse_step_m]
    while steps[-1] / 2 >= final_step_m * 0.999:
        steps.append(steps[-1] / 2)
    pts = _grid(b[:, 0], b[:, 1], steps[0])
    evaluated = 0
    for level, step in enumerate(steps):
        field.check_stop()
        final = level == len(steps) - 1
        if not final:
            name = f"_masks_dilated_{level}"
            if name not in field.layer_names:
                _dilated_mask_layer(field, masks, step, name)
            s = field.evaluate(pts, details=True)
            evaluated += pts.shape[0]
            # The fused d of a cell centre can differ from its children's by much more than the cell size
            # (at depth edges and grazing views); the nearest single-view distance is far steadier.
            near = s.valid & (s.closest_view_dist < dist_thresh_m + COARSE_MARGIN * step)
            pts = pts[near]
            probs = field.evaluate(pts, layers=(name,)).layers[name][:, wanted_t]
            parents = pts[probs.max(1).values > 0.05]
            child = step / 4
            pts = (parents[:, None, :] + _CHILD_OFFSETS[None] * child).reshape(-1, 3)
            lo = torch.tensor(b[:, 0], dtype=torch.float32)
            hi = torch.tensor(b[:, 1], dtype=torch.float32)
            pts = pts[((pts >= lo) & (pts <= hi)).all(1)]
        else:
            s = field.evaluate(pts, details=True)
            evaluated += pts.shape[0]
            # Some camera must see the point near a surface: near edges, a point just outside an object can be
            # in front of the surface in one view and behind it in another, and the two average to d ≈ 0.
            pts = pts[s.valid & (s.dist.abs() < dist_thresh_m) & (s.closest_view_dist < dist_thresh_m)]
            probs = field.evaluate(pts, layers=(MASK_LAYER,)).layers[MASK_LAYER].float()
            best = probs.argmax(1)
    all_pts, all_inst, candidates = [], [], {}
    for inst in wanted:
        field.check_stop()
        sel = (best == inst) & (probs[:, inst] > prob_thresh)
        cand = pts[sel]
        if snap and cand.shape[0]:
            cand, _, view = field.snap_to_surface(cand)
            # Snapping moves points across mask edges, and near contacts the fused probability can be carried
            # by views in which the point is hidden behind the object: both the fused masks at the snapped
            # point and the camera that sees it on its surface must still name the instance.
            own = field.sample_in_view(MASK_LAYER, cand, view).float()
            fused = field.evaluate(cand, layers=(MASK_LAYER,)).layers[MASK_LAYER].float()
            cand = cand[(own.argmax(1) == inst) & (own[:, inst] > 0.5)
                        & (fused.argmax(1) == inst) & (fused[:, inst] > prob_thresh)]
            # The band collapses onto the surface: keep one point per final-step voxel.
            cells = torch.floor(cand / final_step_m).long() + (1 << 20)
            key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
            _, first = np.unique(key.numpy(), return_index=True)
            cand = cand[torch.from_numpy(np.sort(first))]
        candidates[inst] = int(cand.shape[0])
        chosen = cand[farthest_point_sampling(cand, per_instance, field.should_stop)]
        all_pts.append(chosen)
        all_inst.append(torch.full((chosen.shape[0],), inst, dtype=torch.int32))
    points = torch.cat(all_pts) if all_pts else torch.zeros(0, 3)
    inst_arr = torch.cat(all_inst) if all_inst else torch.zeros(0, dtype=torch.int32)
    feats = None
    if feature_layer is not None and points.shape[0]:
        feats = field.evaluate(points, layers=(feature_layer,)).layers[feature_layer].float().numpy()
    return KeypointResult(points.numpy().astype(np.float32), inst_arr.numpy(), feats, evaluated, candidates)
