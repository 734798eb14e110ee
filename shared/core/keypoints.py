"""Per-instance surface keypoints from a fused field, without a dense fine grid.

The original evaluates a dense 1 mm grid over the workspace (~1e8 points), keeps the points near a surface of a
wanted instance and samples them by farthest point sampling. Two paths here find those points:

- `extract_keypoints_box` refines a coarse grid over the whole box octree-style: at each level only cells that may
  still hold surface points of a wanted instance are split, judged by the nearest single-view distance against a
  margin of the cell size and by instance probabilities sampled from masks dilated by the cell's image footprint
  (so thin parts are not lost at coarse levels). Survivors at the finest level are filtered like the original
  (|d| < 5 mm, instance probability > 0.6, and seen within that distance by at least one camera), moved onto the
  observed surface along the ray of the camera that sees them nearest to it (a band 2·5 mm thick would otherwise
  bias farthest point sampling to its outer face), checked again there, thinned to one per finest cell and sampled
  per instance by farthest point sampling. Most of its ~2e6 evaluations per 4-view frame set fall in the 1 cm band
  around every surface, which the snap then collapses onto the surface.
- `extract_keypoints` (the default) starts where the depth images already say the surfaces are: each depth pixel
  that a view labels as a wanted instance, back-projected, names the finest cell of the box path's grid that holds
  it (and, where that cell yields nothing, the cells its ray crosses in the band on the side the cell's fused
  distance points to). Only those cells are evaluated, each with exactly the box path's tests: the coarse tests of
  its ancestors (a cell counts only where the box path would have refined down to it), the final filter, the snap
  and the checks after it. So every point it accepts is a point the box path accepts (the same float32
  coordinates, the same evaluations), with ~1e5 evaluations instead of ~2e6. The thinning keeps of each cell the
  first of its points in the box path's order, and farthest point sampling runs on what remains.

Features are evaluated only at the chosen keypoints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from shared.core.fusion import Cancelled, DescriptorField

MASK_LAYER = "masks"
# A cell is split when some camera sees a surface within dist_thresh + COARSE_MARGIN × cell size of its
# centre. It must stay below μ / coarse step − 1 so that free space (nearest distance μ) is pruned.
COARSE_MARGIN = 1.5
# Stage names of the `profile` both paths fill (CPU seconds of this process, time.process_time); "assembly" is
# the masks' table when the field has none yet.
STAGES = ("assembly", "back-projection", "mask dilation", "field evaluations", "filter and snap",
          "farthest point sampling", "features")


@dataclass
class KeypointResult:
    """points (n, 3) world metres, instance (n,) int, feats (n, C) or None, and work counters.

    accepted: with `keep_accepted`, per instance every point the filter accepted (after the snap, before the
    thinning to one per finest cell), (m, 3) float32 world metres; else None."""

    points: np.ndarray
    instance: np.ndarray
    feats: np.ndarray | None
    evaluated_points: int
    candidates_per_instance: dict
    accepted: dict | None = None


class _Stages:
    """Adds the CPU time since the previous lap to a named stage of `profile` (nothing when it is None)."""

    def __init__(self, profile: dict | None):
        self.profile = profile
        self.t = time.process_time()

    def lap(self, name: str) -> None:
        if self.profile is None:
            return
        now = time.process_time()
        self.profile[name] = self.profile.get(name, 0.0) + now - self.t
        self.t = now


def farthest_point_sampling(points: torch.Tensor, count: int, should_stop=None) -> torch.Tensor:
    """Indices (min(count, n),) long (CPU) of a farthest point sample of points (n, 3); starts at the point farthest
    from the centroid, so the result is deterministic. `should_stop`: optional callable polled before each
    pick; True raises Cancelled.

    Each pick updates the n nearest-pick distances in place, per coordinate in numpy: at ~1e4 points the loop
    is bound by per-operation overhead, which numpy's in-place ufuncs keep a fraction of torch's."""
    n = points.shape[0]
    if n == 0 or count <= 0:
        return torch.zeros(0, dtype=torch.long)
    count = min(count, n)
    pts = points.detach().to("cpu", torch.float32)
    first = int(torch.argmax(((pts - pts.mean(0)) ** 2).sum(1)))
    p = pts.numpy()
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    chosen = np.empty(count, np.int64)
    chosen[0] = first
    best = np.empty(n, np.float32)
    tmp = np.empty(n, np.float32)

    def distance_to(i: int, out: np.ndarray) -> np.ndarray:  # squared, (x−xi)² + (y−yi)² + (z−zi)² in float32
        np.subtract(x, x[i], out=out)
        np.multiply(out, out, out=out)
        for c in (y, z):
            d = np.subtract(c, c[i])
            np.multiply(d, d, out=d)
            out += d
        return out

    distance_to(first, best)
    for i in range(1, count):
        if should_stop is not None and should_stop():
            raise Cancelled("farthest point sampling cancelled")
        nxt = int(best.argmax())
        chosen[i] = nxt
        np.minimum(best, distance_to(nxt, tmp), out=best)
    return torch.from_numpy(chosen)


def _farthest_point_sampling_box(points: torch.Tensor, count: int, should_stop=None) -> torch.Tensor:
    """`farthest_point_sampling` as the box path has always run it (torch, a new (n, 3) difference per pick): the
    same picks, kept so that the box path stays the baseline it is measured as."""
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
    axes = _grid_axes(lo, hi, step)
    g = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
    return g.reshape(-1, 3)


def _grid_axes(lo: np.ndarray, hi: np.ndarray, step: float) -> list[torch.Tensor]:
    """Cell centres (n_i,) float32 of the coarse grid along each axis (the last partial cell is left out when
    its centre is not below hi)."""
    return [torch.arange(lo[i] + step / 2, hi[i], step, dtype=torch.float32) for i in range(3)]


_CHILD_OFFSETS = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float32)


def _check_arguments(field: DescriptorField, bounds, masks, instances):
    """Validated bounds (3, 2) float64 and the wanted instance indices; registers the masks layer if needed."""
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
    return b, wanted


def _refinement_steps(coarse_step_m: float, final_step_m: float) -> list[float]:
    steps = [coarse_step_m]
    while steps[-1] / 2 >= final_step_m * 0.999:
        steps.append(steps[-1] / 2)
    return steps


def _thin_to_cells(cand: torch.Tensor, final_step_m: float) -> torch.Tensor:
    """Indices of the first point (in the given order) in each final-step cell."""
    cells = torch.floor(cand / final_step_m).long() + (1 << 20)
    key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    _, first = np.unique(key.cpu().numpy(), return_index=True)
    return torch.from_numpy(np.sort(first)).to(cand.device)


def _dilated_mask_layer(field: DescriptorField, masks: list[np.ndarray], step: float, name: str) -> None:
    """Register masks max-filtered by the image footprint of a cell of size `step` (pixels, per view)."""
    maps = []
    for view, m in zip(field.views, masks):
        field.check_stop()
        depth = view.depth_m[view.depth_m > 0]
        z_near = float(depth.min()) if depth.size else 0.1
        radius = _footprint_radius(view, m, step, z_near)
        kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        dil = np.stack([cv2.dilate(np.ascontiguousarray(m[..., c]), kernel) for c in range(m.shape[2])], axis=-1)
        maps.append(dil)
    field.add_layer(name, maps)


def _footprint_radius(view, m: np.ndarray, step: float, z_near: float) -> int:
    """Mask cells (radius) that a cell of size `step` metres covers at the view's nearest depth z_near."""
    f = float(max(view.intrinsics[0, 0], view.intrinsics[1, 1]))
    scale_x = (m.shape[1] - 1) / max(view.depth_m.shape[1] - 1, 1)
    return int(np.ceil(f * step * 0.87 / max(z_near, 0.05) * scale_x)) + 1


def extract_keypoints_box(field: DescriptorField, bounds, per_instance: int = 100, instances=None,
                          masks: list[np.ndarray] | None = None, dist_thresh_m: float = 0.005,
                          prob_thresh: float = 0.6, final_step_m: float = 0.001, coarse_step_m: float = 0.008,
                          feature_layer: str | None = None, snap: bool = True, keep_accepted: bool = False,
                          profile: dict | None = None) -> KeypointResult:
    """Keypoints of each instance inside `bounds` ((x0, x1), (y0, y1), (z0, z1)) world metres, by coarse-to-fine
    refinement of a grid over the whole box (see the module's doc); `extract_keypoints` finds a subset of the same
    accepted points from the depth images, and is checked and benchmarked against this path.

    `masks`: per-view instance probabilities (H, W, M+1), channel 0 = background; used for the coarse
    test and registered as the field's "masks" layer if it does not have one. `instances`: indices 1..M
    to extract (default all). Each instance gets `per_instance` points when it has that many candidates.
    `keep_accepted`: also return every accepted point before the thinning (`KeypointResult.accepted`).
    `profile`: a dict that gains the CPU seconds of each stage (`STAGES`).
    Honours the field's `should_stop` hook (Cancelled) between chunks, levels and instances.
    """
    stages = _Stages(profile)
    b, wanted = _check_arguments(field, bounds, masks, instances)
    stages.lap("assembly")  # the masks' table
    wanted_t = torch.tensor(wanted, dtype=torch.long)

    steps = _refinement_steps(coarse_step_m, final_step_m)
    pts = _grid(b[:, 0], b[:, 1], steps[0])
    evaluated = 0
    for level, step in enumerate(steps):
        field.check_stop()
        final = level == len(steps) - 1
        if not final:
            name = f"_masks_dilated_{level}"
            stages.lap("filter and snap")
            if name not in field.layer_names:
                _dilated_mask_layer(field, masks, step, name)
            stages.lap("mask dilation")
            s = field.evaluate(pts, details=True)
            evaluated += pts.shape[0]
            stages.lap("field evaluations")
            # The fused d of a cell centre can differ from its children's by much more than the cell size
            # (at depth edges and grazing views); the nearest single-view distance is far steadier.
            near = s.valid & (s.closest_view_dist < dist_thresh_m + COARSE_MARGIN * step)
            pts = pts[near]
            stages.lap("filter and snap")
            probs = field.evaluate(pts, layers=(name,)).layers[name][:, wanted_t]
            stages.lap("field evaluations")
            parents = pts[probs.max(1).values > 0.05]
            child = step / 4
            pts = (parents[:, None, :] + _CHILD_OFFSETS[None] * child).reshape(-1, 3)
            lo = torch.tensor(b[:, 0], dtype=torch.float32)
            hi = torch.tensor(b[:, 1], dtype=torch.float32)
            pts = pts[((pts >= lo) & (pts <= hi)).all(1)]
        else:
            stages.lap("filter and snap")
            s = field.evaluate(pts, details=True)
            evaluated += pts.shape[0]
            stages.lap("field evaluations")
            # Some camera must see the point near a surface: near edges, a point just outside an object can be
            # in front of the surface in one view and behind it in another, and the two average to d ≈ 0.
            pts = pts[s.valid & (s.dist.abs() < dist_thresh_m) & (s.closest_view_dist < dist_thresh_m)]
            stages.lap("filter and snap")
            probs = field.evaluate(pts, layers=(MASK_LAYER,)).layers[MASK_LAYER].float()
            stages.lap("field evaluations")
            best = probs.argmax(1)
    all_pts, all_inst, candidates, accepted = [], [], {}, {}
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
            if keep_accepted:
                accepted[inst] = cand.cpu().numpy().astype(np.float32)
            # The band collapses onto the surface: keep one point per final-step voxel.
            cand = cand[_thin_to_cells(cand, final_step_m)]
        elif keep_accepted:
            accepted[inst] = cand.cpu().numpy().astype(np.float32)
        candidates[inst] = int(cand.shape[0])
        stages.lap("filter and snap")
        chosen = cand[_farthest_point_sampling_box(cand, per_instance, field.should_stop)]
        stages.lap("farthest point sampling")
        all_pts.append(chosen)
        all_inst.append(torch.full((chosen.shape[0],), inst, dtype=torch.int32))
    points = torch.cat(all_pts) if all_pts else torch.zeros(0, 3)
    inst_arr = torch.cat(all_inst) if all_inst else torch.zeros(0, dtype=torch.int32)
    feats = None
    if feature_layer is not None and points.shape[0]:
        feats = field.evaluate(points, layers=(feature_layer,)).layers[feature_layer].float().numpy()
    stages.lap("features")
    return KeypointResult(points.numpy().astype(np.float32), inst_arr.numpy(), feats, evaluated, candidates,
                          accepted if keep_accepted else None)


# -- the surface-seeded path -------------------------------------------------------------------------------------
class _BoxGrid:
    """The box path's grids, addressed by integer cell indices: level l (0 = coarse) has cells of steps[l], index
    i (per axis) at level l refining coarse cell i >> l. Coordinates are computed exactly as the box path
    computes them (the coarse axes, then ± step/4 per level in float32), so a cell evaluates to the same values."""

    def __init__(self, b: np.ndarray, steps: list[float], device: torch.device):
        self.steps = steps
        self.levels = len(steps)
        self.device = device
        self.axes = [a.to(device) for a in _grid_axes(b[:, 0], b[:, 1], steps[0])]
        self.coarse_cells = torch.tensor([len(a) for a in self.axes], dtype=torch.long, device=device)
        self.lo = torch.tensor(b[:, 0], dtype=torch.float32, device=device)
        self.hi = torch.tensor(b[:, 1], dtype=torch.float32, device=device)
        self.lo64 = torch.tensor(b[:, 0], dtype=torch.float64, device=device)

    def cells(self, level: int) -> torch.Tensor:
        """(3,) cells per axis at `level`."""
        return self.coarse_cells << level

    def index_of(self, pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Finest-level cell (n, 3) long holding each point (n, 3) world metres, and whether the grid has it."""
        idx = torch.floor((pts.to(torch.float64) - self.lo64) / self.steps[-1]).long()
        inside = ((idx >= 0) & (idx < self.cells(self.levels - 1))).all(1)
        return torch.where(inside[:, None], idx, 0), inside

    def key(self, idx: torch.Tensor, level: int) -> torch.Tensor:
        n = self.cells(level)
        return (idx[:, 0] * n[1] + idx[:, 1]) * n[2] + idx[:, 2]

    def unkey(self, key: torch.Tensor, level: int) -> torch.Tensor:
        n = self.cells(level)
        return torch.stack([key // (n[1] * n[2]), (key // n[2]) % n[1], key % n[2]], 1)

    def coords(self, idx: torch.Tensor, level: int) -> torch.Tensor:
        """Centres (n, 3) float32 of cells idx (n, 3) at `level`, as the box path's refinement computes them."""
        top = idx >> level
        pts = torch.stack([self.axes[a][top[:, a]] for a in range(3)], 1)
        for j in range(1, level + 1):
            sign = (((idx >> (level - j)) & 1) * 2 - 1).to(torch.float32)
            pts = pts + sign * (self.steps[j - 1] / 4)
        return pts

    def in_bounds(self, pts: torch.Tensor) -> torch.Tensor:
        return ((pts >= self.lo) & (pts <= self.hi)).all(1)

    def order(self, idx: torch.Tensor) -> torch.Tensor:
        """Position (n,) of finest cells idx (n, 3) in the box path's order of points (coarse cell, then the child
        at each level), which decides which point of a cell its thinning keeps."""
        last = self.levels - 1
        key = self.key(idx >> last, 0)
        for j in range(1, last + 1):
            bit = (idx >> (last - j)) & 1
            key = key * 8 + bit[:, 0] * 4 + bit[:, 1] * 2 + bit[:, 2]
        return key


def _most_probable(m: np.ndarray) -> np.ndarray:
    """Channel (h, w) int64 of the largest value of each cell of m (h, w, C), the first on ties (argmax): a pass
    per channel, several times faster than argmax over a short last axis."""
    best = np.array(m[..., 0])
    label = np.zeros(best.shape, np.int64)
    for c in range(1, m.shape[2]):
        more = m[..., c] > best
        np.copyto(best, m[..., c], where=more)
        label[more] = c
    return label


def _instance_boxes(masks: list[np.ndarray], wanted: list[int]) -> list[tuple | None]:
    """Per view the mask cells (r0, r1, c0, c1), end exclusive, that hold every non-zero value of the wanted
    channels, or None where there is none: outside them no wanted instance can be the most probable, and their
    dilation is zero."""
    out = []
    for m in masks:
        nonzero = np.zeros(m.shape[:2], bool)
        for c in wanted:
            nonzero |= m[..., c] > 0
        rows, cols = np.nonzero(nonzero.any(1))[0], np.nonzero(nonzero.any(0))[0]
        out.append((int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1) if rows.size else None)
    return out


def _surface_seeds(field: DescriptorField, masks: list[np.ndarray], wanted: list[int], boxes: list):
    """World points (n, 3) float32 of every depth pixel whose most probable mask channel is a wanted instance,
    back-projected through its view (the pixel's centre at its depth), and each one's ray (n, 3) float32: the
    world displacement per metre of camera depth along the line of sight. `boxes`: `_instance_boxes`."""
    lut = np.zeros(masks[0].shape[2], bool)
    lut[wanted] = True
    pts, rays = [], []
    for view, m, box in zip(field.views, masks, boxes):
        field.check_stop()
        if box is None:
            continue
        h, w = view.depth_m.shape
        m = np.asarray(m)
        if m.shape[:2] == (h, w):  # the usual case: only the box can hold seeds
            r0, r1, c0, c1 = box
            label = _most_probable(m[r0:r1, c0:c1])
        else:  # masks at another resolution: the cell nearest each pixel's centre
            r0, c0 = 0, 0
            rr = np.rint(np.arange(h) * (m.shape[0] - 1) / max(h - 1, 1)).astype(np.int64)
            cc = np.rint(np.arange(w) * (m.shape[1] - 1) / max(w - 1, 1)).astype(np.int64)
            label = _most_probable(m)[rr][:, cc]
        depth = view.depth_m[r0:r0 + label.shape[0], c0:c0 + label.shape[1]]
        rows, cols = np.nonzero(lut[label] & (depth > 0))
        z = torch.from_numpy(depth[rows, cols].astype(np.float64))
        rows, cols = torch.from_numpy(rows + r0).double(), torch.from_numpy(cols + c0).double()
        k = torch.as_tensor(view.intrinsics, dtype=torch.float64)
        yn = (rows - k[1, 2]) / k[1, 1]
        xn = (cols - k[0, 2] - k[0, 1] * yn) / k[0, 0]
        c2w = torch.as_tensor(view.camera_to_world, dtype=torch.float64)
        ray = torch.stack([xn, yn, torch.ones_like(xn)], 1) @ c2w[:3, :3].T
        pts.append((ray * z[:, None] + c2w[:3, 3]).float())
        rays.append(ray.float())
    if not pts:
        return torch.zeros(0, 3, device=field.device), torch.zeros(0, 3, device=field.device)
    return torch.cat(pts).to(field.device), torch.cat(rays).to(field.device)


def _dilated_mask_windows(field: DescriptorField, masks: list[np.ndarray], wanted: list[int], steps: list[float],
                          prefix: str, boxes: list) -> list[str]:
    """Register, per coarse level, the wanted channels of the masks max-filtered by a cell's image footprint, as
    the box path's dilated layers, but as window layers: each view's window is its box of wanted instances
    (`_instance_boxes`) widened by the filter's radius, outside which the dilated masks are 0. Probabilities are
    ≥ 0, so dilating only the window gives the box path's values in it. Returns the layer names, one per coarse
    level."""
    names = [f"{prefix}{level}" for level in range(len(steps) - 1)]
    per_level = [([], []) for _ in names]
    for view, m, box in zip(field.views, masks, boxes):
        field.check_stop()
        depth = view.depth_m[view.depth_m > 0]
        z_near = float(depth.min()) if depth.size else 0.1
        h, w = m.shape[:2]
        for level, (wins, origins) in enumerate(per_level):
            if box is None:
                wins.append(np.zeros((1, 1, len(wanted)), np.float32))
                origins.append((0, 0))
                continue
            radius = _footprint_radius(view, m, steps[level], z_near)
            r0, r1 = max(box[0] - radius, 0), min(box[1] + radius, h)
            c0, c1 = max(box[2] - radius, 0), min(box[3] + radius, w)
            kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
            wins.append(np.stack([cv2.dilate(np.ascontiguousarray(m[r0:r1, c0:c1, c]), kernel) for c in wanted], -1))
            origins.append((r0, c0))
    for name, (wins, origins) in zip(names, per_level):
        field.add_window_layer(name, wins, origins, [m.shape[:2] for m in masks])
    return names


def _accept_cells(field: DescriptorField, grid: _BoxGrid, keys: torch.Tensor, dilated: list[str],
                  wanted_lut: torch.Tensor, dist_thresh_m: float, prob_thresh: float, snap: bool, stages: _Stages,
                  known: list):
    """The box path's tests on finest cells (keys (n,) at the last level): their ancestors' coarse tests, the
    bounds at every refined level, the final filter, the snap and the checks after it. `known`: per coarse level
    the ancestors tested so far, (sorted keys, passed), which this extends. Returns the accepted cells' keys
    (m,), points (m, 3) (snapped when `snap`), instances (m,), the number of field evaluations, and the keys
    (f,) and fused distances (f,) metres of the cells the final filter saw (in the order of `keys`)."""
    last = grid.levels - 1
    idx = grid.unkey(keys, last)
    evaluated = 0
    for level in range(last):
        field.check_stop()
        akey, inv = torch.unique(grid.key(idx >> (last - level), level), return_inverse=True)
        seen_keys, seen_ok = known[level]
        pos = torch.searchsorted(seen_keys, akey).clamp(max=max(len(seen_keys) - 1, 0))
        seen = (seen_keys[pos] == akey) if len(seen_keys) else torch.zeros_like(akey, dtype=torch.bool)
        ok = torch.zeros(len(akey), dtype=torch.bool, device=akey.device)
        ok[seen] = seen_ok[pos[seen]]
        fresh = torch.nonzero(~seen)[:, 0]
        pts = grid.coords(grid.unkey(akey[fresh], level), level)
        test = grid.in_bounds(pts) if level else torch.ones(len(fresh), dtype=torch.bool, device=pts.device)
        stages.lap("filter and snap")
        s = field.evaluate(pts[test], layers=(dilated[level],), details=True)
        evaluated += int(test.sum())
        stages.lap("field evaluations")
        near = s.valid & (s.closest_view_dist < dist_thresh_m + COARSE_MARGIN * grid.steps[level])
        test[test.clone()] = near & (s.layers[dilated[level]].max(1).values > 0.05)
        ok[fresh] = test
        merged, order = torch.sort(torch.cat([seen_keys, akey[fresh]]))
        known[level] = (merged, torch.cat([seen_ok, test])[order])
        keep = ok[inv]
        keys, idx = keys[keep], idx[keep]
    pts = grid.coords(idx, last)
    if last:
        inside = grid.in_bounds(pts)
        keys, idx, pts = keys[inside], idx[inside], pts[inside]
    stages.lap("filter and snap")
    s = field.evaluate(pts, layers=(MASK_LAYER,), details=True)
    evaluated += pts.shape[0]
    stages.lap("field evaluations")
    final_keys, final_dist = keys, s.dist
    probs = s.layers[MASK_LAYER].float()
    best = probs.argmax(1)
    sel = (s.valid & (s.dist.abs() < dist_thresh_m) & (s.closest_view_dist < dist_thresh_m) & wanted_lut[best]
           & (probs.gather(1, best[:, None])[:, 0] > prob_thresh))
    keys, pts, inst = keys[sel], pts[sel], best[sel]
    if snap and pts.shape[0]:
        pts, _, view = field.snap_to_surface(pts)
        own = field.sample_in_view(MASK_LAYER, pts, view).float()
        stages.lap("filter and snap")
        fused = field.evaluate(pts, layers=(MASK_LAYER,)).layers[MASK_LAYER].float()
        stages.lap("field evaluations")
        col = inst[:, None]
        good = ((own.argmax(1) == inst) & (own.gather(1, col)[:, 0] > 0.5)
                & (fused.argmax(1) == inst) & (fused.gather(1, col)[:, 0] > prob_thresh))
        keys, pts, inst = keys[good], pts[good], inst[good]
    return keys, pts, inst, evaluated, final_keys, final_dist


def extract_keypoints(field: DescriptorField, bounds, per_instance: int = 100, instances=None,
                      masks: list[np.ndarray] | None = None, dist_thresh_m: float = 0.005,
                      prob_thresh: float = 0.6, final_step_m: float = 0.001, coarse_step_m: float = 0.008,
                      feature_layer: str | None = None, snap: bool = True, keep_accepted: bool = False,
                      profile: dict | None = None) -> KeypointResult:
    """Keypoints of each instance inside `bounds` ((x0, x1), (y0, y1), (z0, z1)) world metres, from the cells
    that the depth pixels of each wanted instance name (see the module's doc): the box path's points, found
    without searching the box. Arguments and result as `extract_keypoints_box`.

    `masks`: per-view instance probabilities (h, w, M+1), channel 0 = background (any resolution; seeds take each
    depth pixel's nearest mask cell); registered as the field's "masks" layer if it has none. `instances`: indices
    1..M to extract (default all). Each instance gets `per_instance` points when it has that many candidates.
    `keep_accepted`: also return every accepted point before the thinning. `profile`: a dict that gains the CPU
    seconds of each stage (`STAGES`). Honours the field's `should_stop` hook (Cancelled) between chunks of points,
    views, levels and instances.
    """
    stages = _Stages(profile)
    b, wanted = _check_arguments(field, bounds, masks, instances)
    stages.lap("assembly")  # the masks' table
    dev = field.device
    wanted_lut = torch.zeros(field.layer_channels(MASK_LAYER), dtype=torch.bool, device=dev)
    wanted_lut[wanted] = True
    grid = _BoxGrid(b, _refinement_steps(coarse_step_m, final_step_m), dev)
    last = grid.levels - 1
    boxes = _instance_boxes(masks, wanted)
    seeds, rays = _surface_seeds(field, masks, wanted, boxes)
    stages.lap("back-projection")
    dilated = _dilated_mask_windows(field, masks, wanted, grid.steps, "_masks_window_", boxes)
    stages.lap("mask dilation")

    # First the cells holding the seeds; then, for seeds whose cell yields nothing (mostly where the fused distance
    # crosses zero off the observed surface, the views disagreeing by more than the band), the cells their rays
    # cross within the band, a final step apart in camera depth. Deeper along the ray every view's distance falls,
    # so where the cell's fused distance is beyond the band only that side is tried.
    idx, inside = grid.index_of(seeds)
    seed_keys = torch.where(inside, grid.key(idx, last), -1)
    tried = torch.unique(seed_keys[inside])
    known = [(torch.zeros(0, dtype=torch.long, device=dev), torch.zeros(0, dtype=torch.bool, device=dev))
             for _ in range(last)]
    keys, pts, inst, evaluated, seen, dist = _accept_cells(field, grid, tried, dilated, wanted_lut, dist_thresh_m,
                                                           prob_thresh, snap, stages, known)
    stages.lap("filter and snap")
    lost = inside & ~torch.isin(seed_keys, keys)
    reach = int(np.ceil(dist_thresh_m / grid.steps[-1])) - 1
    if reach > 0 and bool(lost.any()):
        lost_keys = seed_keys[lost]
        pos = torch.searchsorted(seen, lost_keys).clamp(max=max(len(seen) - 1, 0))
        d0 = torch.where(seen[pos] == lost_keys, dist[pos], 0.0) if len(seen) else torch.zeros_like(lost_keys,
                                                                                                      dtype=torch.float32)
        side = torch.where(d0 >= dist_thresh_m, 1, torch.where(d0 <= -dist_thresh_m, -1, 0))
        steps = torch.arange(1, reach + 1, device=dev, dtype=torch.float32) * grid.steps[-1]
        along = []
        for sign, which in ((1, side > 0), (-1, side < 0), (0, side == 0)):
            offs = steps * sign if sign else torch.cat([-steps, steps])
            along.append((seeds[lost][which][:, None, :] + rays[lost][which][:, None, :] * offs[None, :, None])
                         .reshape(-1, 3))
        idx, inside2 = grid.index_of(torch.cat(along))
        more = torch.unique(grid.key(idx[inside2], last))
        more = more[~torch.isin(more, tried)]
        stages.lap("back-projection")
        k2, p2, i2, e2, _, _ = _accept_cells(field, grid, more, dilated, wanted_lut, dist_thresh_m, prob_thresh, snap,
                                             stages, known)
        keys, pts, inst = torch.cat([keys, k2]), torch.cat([pts, p2]), torch.cat([inst, i2])
        evaluated += e2
    # The box path's order of points, so that its thinning keeps the same point of a cell where both have it.
    order = torch.argsort(grid.order(grid.unkey(keys, last)))
    pts, inst = pts[order], inst[order]
    stages.lap("filter and snap")

    all_pts, all_inst, candidates, accepted = [], [], {}, {}
    for i in wanted:
        field.check_stop()
        cand = pts[inst == i]
        if keep_accepted:
            accepted[i] = cand.cpu().numpy().astype(np.float32)
        if snap and cand.shape[0]:
            cand = cand[_thin_to_cells(cand, final_step_m)]
        candidates[i] = int(cand.shape[0])
        stages.lap("filter and snap")
        chosen = cand[farthest_point_sampling(cand, per_instance, field.should_stop).to(dev)]
        stages.lap("farthest point sampling")
        all_pts.append(chosen)
        all_inst.append(torch.full((chosen.shape[0],), i, dtype=torch.int32, device=dev))
    points = torch.cat(all_pts) if all_pts else torch.zeros(0, 3, device=dev)
    inst_arr = torch.cat(all_inst) if all_inst else torch.zeros(0, dtype=torch.int32, device=dev)
    feats = None
    if feature_layer is not None and points.shape[0]:
        feats = field.evaluate(points, layers=(feature_layer,)).layers[feature_layer].float().cpu().numpy()
    stages.lap("features")
    return KeypointResult(points.cpu().numpy().astype(np.float32), inst_arr.cpu().numpy(), feats, evaluated,
                          candidates, accepted if keep_accepted else None)


def single_view_features(points: np.ndarray, views, maps) -> np.ndarray:
    """Descriptors without fusion (the 2D baseline's, fusion's `descriptors: single_view`): each point (N, 3) world reads the map (h, w, C) of the one view that
    sees it nearest (in front, inside the image, its depth within 1 cm of the point's), nearest cell with
    corners aligned; points no view sees get zeros."""
    n, c = len(points), maps[0].shape[-1]
    out = np.zeros((n, c), np.float32)
    best = np.full(n, np.inf)
    homog = np.c_[points, np.ones(n)]
    for v, fmap in zip(views, maps):
        cam = homog @ v.world_to_camera.T
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = v.intrinsics[0, 0] * cam[:, 0] / z + v.intrinsics[0, 2]
            vv = v.intrinsics[1, 1] * cam[:, 1] / z + v.intrinsics[1, 2]
        H, W = v.depth_m.shape
        ui, vi = np.round(u), np.round(vv)
        inside = (z > 1e-4) & (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)
        idx = np.nonzero(inside)[0]
        d = v.depth_m[vi[idx].astype(int), ui[idx].astype(int)]
        seen = idx[(d > 0) & (np.abs(d - z[idx]) < 0.01) & (z[idx] < best[idx])]
        if not len(seen):
            continue
        h, w = fmap.shape[:2]
        cu = np.clip(np.round(u[seen] * (w - 1) / max(W - 1, 1)), 0, w - 1).astype(int)
        cv_ = np.clip(np.round(vv[seen] * (h - 1) / max(H - 1, 1)), 0, h - 1).astype(int)
        out[seen] = fmap[cv_, cu]
        best[seen] = z[seen]
    return out
