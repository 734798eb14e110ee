"""Goal-image correspondence (paper Eq. 9): where each 3D keypoint's feature appears in a goal image.

For keypoint j with feature f_j and goal feature map W (h, w, C), the heatmap over map cells i is
w_ij = softmax_i(−s · ‖W[u_i] − f_j‖₂) and the goal position is Σ_i w_ij u_i (a soft argmax), in image
pixels. The paper prints exp(+distance); a heatmap that peaks where features agree needs the negative
distance, as implemented here. `s` sets how peaked the heatmap is and depends on the feature scale: s = 0.5
suits raw DINOv2 tokens (distances of tens), L2-normalised descriptors (distances ≤ 2) need s of ~20–50.

`goal_correspondences` extends this to several instances: each keypoint's heatmap is restricted to its own
instance's mask in the goal image when one is given, and every keypoint gets a confidence from how
concentrated its heatmap is (its spread in pixels), which weighs it in the task cost (`shared.core.objective`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from shared.core.camera import project


def cell_pixels(h: int, w: int, image_hw: tuple[int, int]) -> np.ndarray:
    """Image pixel (u, v) of every map cell, (h·w, 2), corners aligned (cell (0, 0) at pixel (0, 0), the
    last cell at (W − 1, H − 1))."""
    H, W = image_hw
    us = np.linspace(0, W - 1, w)
    vs = np.linspace(0, H - 1, h)
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], 1)


def correspond(goal_feats: np.ndarray, query_feats: np.ndarray, image_hw: tuple[int, int], s: float = 0.5,
               mask: np.ndarray | None = None, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """goal_feats (h, w, C), query_feats (N, C) → positions (N, 2) pixels (u, v) and peak weights (N,).
    `mask` (h, w) bool limits the heatmap to some cells (e.g. one instance's goal mask)."""
    uv, peak, _ = _soft_argmax(goal_feats, query_feats, image_hw, s, mask, chunk)
    return uv, peak


def heatmap(goal_feats: np.ndarray, query_feats: np.ndarray, s: float = 0.5,
            mask: np.ndarray | None = None) -> np.ndarray:
    """The Eq. 9 weights themselves: (N, h, w), each keypoint's softmax over the map cells of
    −s·‖W[u_i] − f_j‖₂, zero outside `mask` (h, w) bool. For inspection and tests; `correspond` never
    materialises more than `chunk` rows of it."""
    h, w, c = goal_feats.shape
    table, q, keep = _tables(goal_feats, query_feats, mask)
    wts = torch.softmax(-s * torch.cdist(q, table[keep]), dim=1)
    out = torch.zeros(len(q), h * w)
    out[:, keep] = wts
    return out.reshape(len(q), h, w).numpy()


def _tables(goal_feats, query_feats, mask):
    h, w, c = goal_feats.shape
    if query_feats.ndim != 2 or query_feats.shape[1] != c:
        raise ValueError(f"query features must be (N, {c}), got {query_feats.shape}")
    if mask is not None and mask.shape != (h, w):
        raise ValueError(f"mask must be the feature map's (h, w) = {(h, w)}, got {mask.shape}")
    table = torch.from_numpy(np.ascontiguousarray(goal_feats.reshape(-1, c), dtype=np.float32))
    keep = torch.ones(h * w, dtype=torch.bool) if mask is None else torch.from_numpy(
        np.ascontiguousarray(mask.reshape(-1), dtype=bool))
    if not keep.any():
        raise ValueError("the mask leaves no cells")
    q = torch.from_numpy(np.asarray(query_feats, dtype=np.float32))
    return table, q, keep


def _soft_argmax(goal_feats, query_feats, image_hw, s, mask, chunk):
    """(N, 2) soft-argmax pixels, (N,) peak weights and (N,) spreads in pixels (the heatmap's RMS distance
    from its own mean: 0 for a single-cell peak)."""
    h, w, _ = goal_feats.shape
    table, q, keep = _tables(goal_feats, query_feats, mask)
    pix = torch.from_numpy(cell_pixels(h, w, image_hw)).float()
    table, pix = table[keep], pix[keep]
    out_uv, out_peak, out_spread = [], [], []
    for k in range(0, len(q), chunk):
        dist = torch.cdist(q[k:k + chunk], table)  # (n, cells)
        wts = torch.softmax(-s * dist, dim=1)
        uv = wts @ pix
        # E‖u‖² − ‖E u‖², computed about the first kept cell so that large pixel values do not cancel.
        rel = pix - pix[:1]
        var = wts @ (rel * rel).sum(1) - ((uv - pix[:1]) ** 2).sum(1)
        out_uv.append(uv)
        out_peak.append(wts.max(1).values)
        out_spread.append(var.clamp_min(0).sqrt())
    if not out_uv:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    return torch.cat(out_uv).numpy(), torch.cat(out_peak).numpy(), torch.cat(out_spread).numpy()


def mask_to_cells(mask: np.ndarray, map_hw: tuple[int, int]) -> np.ndarray:
    """An image mask (H, W) bool → the (h, w) feature-map cells it touches: a cell counts when any mask pixel
    lies within half a cell of the cell's pixel (corner-aligned, as `cell_pixels`). A thin instance (a fork
    in a 10-pixel grid) keeps its cells, where sampling the mask at the cell pixel alone could miss it.
    A mask already at (h, w) is returned as it is."""
    mask = np.asarray(mask, dtype=bool)
    h, w = map_hw
    if mask.shape == (h, w):
        return mask
    H, W = mask.shape
    step = max((H - 1) / max(h - 1, 1), (W - 1) / max(w - 1, 1))
    r = int(step // 2)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) if r > 0 \
        else mask.astype(np.uint8)
    pix = np.rint(cell_pixels(h, w, (H, W))).astype(int)
    return grown[pix[:, 1], pix[:, 0]].reshape(h, w).astype(bool)


@dataclass
class GoalCorrespondence:
    """Per keypoint: uv (N, 2) goal-image pixels (u right, v down, pixel centres at integers); confidence (N,)
    in [0, 1] (σ²/(σ² + spread²), σ = `spread_scale_px`: 1 for a single-cell peak, ½ when the heatmap spreads
    over σ pixels RMS, 0 where the keypoint's instance has an empty goal mask); peak (N,) the largest heatmap
    weight; spread_px (N,) the heatmap's RMS radius in pixels."""

    uv: np.ndarray
    confidence: np.ndarray
    peak: np.ndarray
    spread_px: np.ndarray


def goal_correspondences(goal_feats: np.ndarray, query_feats: np.ndarray, image_hw: tuple[int, int],
                         instance: np.ndarray | None = None, instance_masks: dict | None = None,
                         s: float = 0.5, spread_scale_px: float = 10.0, chunk: int = 256) -> GoalCorrespondence:
    """Eq. 9 for every keypoint, restricted per instance to its goal mask.

    goal_feats (h, w, C): the goal image's feature map; query_feats (N, C): the keypoints' (fused) features;
    image_hw: the goal image's (H, W) in pixels; instance (N,) int: each keypoint's instance index;
    instance_masks: instance index → its mask in the goal image, (H, W) image pixels or (h, w) map cells,
    bool. An instance absent from the dict searches the whole image (no mask information for it); one whose
    mask is empty (not visible in the goal) gets confidence 0 and uv (nan-free) zeros, so that it weighs
    nothing in the cost. Without `instance_masks` every heatmap covers the whole image.
    """
    h, w, _ = goal_feats.shape
    query_feats = np.asarray(query_feats)
    n = len(query_feats)
    if spread_scale_px <= 0:
        raise ValueError("spread_scale_px must be > 0")
    uv, peak, spread = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
    conf = np.zeros(n)
    if instance is None or not instance_masks:
        groups = [(np.arange(n), None)]
    else:
        instance = np.asarray(instance)
        if instance.shape != (n,):
            raise ValueError(f"instance must be ({n},), got {instance.shape}")
        groups = []
        for k in np.unique(instance):
            idx = np.nonzero(instance == k)[0]
            m = instance_masks.get(int(k))
            groups.append((idx, None if m is None else mask_to_cells(m, (h, w))))
    for idx, cells in groups:
        if len(idx) == 0:
            continue
        if cells is not None and not cells.any():
            continue  # not in the goal image: confidence stays 0
        u, p, sp = _soft_argmax(goal_feats, query_feats[idx], image_hw, s, cells, chunk)
        uv[idx], peak[idx], spread[idx] = u, p, sp
        conf[idx] = spread_scale_px ** 2 / (spread_scale_px ** 2 + sp ** 2)
    return GoalCorrespondence(uv, conf, peak, spread)


# -- rigid registration against the goal image ---------------------------------------------------------------
# Eq. 9 matches every keypoint on its own. Weight-free descriptors seen from the four ring cameras and from
# the goal's reference camera disagree too much for that on the simulated objects (many are one flat colour,
# where no descriptor can tell one surface point from the next; DAISY is not rotation invariant, and the
# objects' goal yaw is arbitrary): measured on `d3f eval` episodes, 13–38 % of the Eq. 9 goal pixels lie
# within 20 px, and a RANSAC fit on them gets the turn wrong by tens of degrees. An object on a table moves
# rigidly in the plane, though, and its goal mask shows where it must end up. `register_planar` searches that
# planar motion (θ about the vertical through the keypoints' centroid, t in the plane) directly: every
# hypothesis projects the moved keypoints into the reference camera and is scored by how well they fill the
# instance's goal mask (silhouette), plus the Eq. 9 feature distance ‖W[π(T s_j)] − f_j‖ at the pixels they
# land on, which decides between poses the silhouette cannot tell apart (a box turned by 180°, a mug whose
# handle is hidden). The registered goal pixels π(T s_j) are then the keypoints' goal correspondences.


@dataclass
class Registration:
    """A planar rigid motion of one instance's keypoints onto its goal mask: x' = R(θ)(x − p) + p + t in xy
    (z kept), p = `pivot` (2,) the keypoints' xy centroid (world m), θ rad, t (2,) m. uv (n, 2) the moved
    keypoints' pixels in the goal image; silhouette_px2 the silhouette cost there (mean squared pixel
    distance of the keypoints outside the mask plus of the mask's pixels from the nearest keypoint);
    feature_dist the mean feature distance at uv (weighted sum over the feature terms, 0 without any);
    cost = silhouette_px2 + Σ weight · feature distance; hypotheses the number of silhouette minima
    compared."""

    theta: float
    translation: np.ndarray
    pivot: np.ndarray
    uv: np.ndarray
    silhouette_px2: float
    feature_dist: float
    cost: float
    hypotheses: int

    @property
    def transform(self) -> np.ndarray:
        """(4, 4) world → world: the motion as a homogeneous transform."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        out = np.eye(4)
        out[:2, :2] = [[c, -s], [s, c]]
        out[:2, 3] = self.pivot + self.translation - out[:2, :2] @ self.pivot
        return out


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """img (H, W) or (H, W, C) sampled at pixel positions uv (..., 2), clamped to the image."""
    H, W = img.shape[:2]
    u = np.clip(uv[..., 0], 0, W - 1.0001)
    v = np.clip(uv[..., 1], 0, H - 1.0001)
    u0, v0 = u.astype(int), v.astype(int)
    du, dv = u - u0, v - v0
    if img.ndim == 3:
        du, dv = du[..., None], dv[..., None]
    return (img[v0, u0] * (1 - du) * (1 - dv) + img[v0, u0 + 1] * du * (1 - dv)
            + img[v0 + 1, u0] * (1 - du) * dv + img[v0 + 1, u0 + 1] * du * dv)


class _PlanarProblem:
    def __init__(self, points, mask, intrinsics, world_to_camera, features, allowed, cap_px, n_cover, seed):
        self.points = np.asarray(points, np.float64)
        self.pivot = self.points[:, :2].mean(0)
        self.K = np.asarray(intrinsics, np.float64)
        self.T = np.asarray(world_to_camera, np.float64)
        self.H, self.W = mask.shape
        inside = mask if allowed is None else (mask | allowed)
        self.edt = cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
        ys, xs = np.nonzero(mask)
        pick = np.random.default_rng(seed).choice(len(xs), min(n_cover, len(xs)), replace=False)
        self.cover = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
        self.mask_centroid = np.array([xs.mean(), ys.mean()])
        self.cover_rel = self.cover - self.mask_centroid
        self.cover_sq = (self.cover_rel ** 2).sum(1)
        self.cap = float(cap_px)
        self.features = []
        for term in features or ():
            kf, gmap, weight = term[:3]
            turn = term[3] if len(term) > 3 else None
            kf = np.asarray(kf, np.float64)
            gmap = np.asarray(gmap, np.float64)
            if kf.shape != (len(self.points), gmap.shape[-1]):
                raise ValueError(f"keypoint features must be ({len(self.points)}, {gmap.shape[-1]}), got {kf.shape}")
            h, w = gmap.shape[:2]
            scale = np.array([(w - 1) / max(self.W - 1, 1), (h - 1) / max(self.H - 1, 1)])
            self.features.append((kf, gmap, float(weight), scale, turn))

    def uv(self, x: np.ndarray) -> np.ndarray:
        c, s = np.cos(x[:, 0])[:, None], np.sin(x[:, 0])[:, None]
        rel = self.points[None, :, :2] - self.pivot
        moved = np.empty((len(x), len(self.points), 3))
        moved[..., 0] = c * rel[..., 0] - s * rel[..., 1] + self.pivot[0] + x[:, 1:2]
        moved[..., 1] = s * rel[..., 0] + c * rel[..., 1] + self.pivot[1] + x[:, 2:3]
        moved[..., 2] = self.points[None, :, 2]
        return project(moved, self.K, self.T)[0]

    def silhouette(self, uv: np.ndarray) -> np.ndarray:
        outside = np.minimum(_bilinear(self.edt, uv), self.cap) ** 2
        # ‖c − u‖² = ‖c‖² + ‖u‖² − 2 c·u for every cover pixel c and keypoint pixel u, nearest keypoint
        rel = uv - self.mask_centroid  # about the mask, so that the expansion keeps its precision
        cross = np.matmul(self.cover_rel[None], rel.transpose(0, 2, 1))  # (B, m, n)
        d2 = (self.cover_sq[None, :, None] + (rel * rel).sum(-1)[:, None, :] - 2 * cross).min(2)
        return outside.mean(1) + np.minimum(np.maximum(d2, 0), self.cap ** 2).mean(1)

    def feature(self, uv: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """The feature cost of keypoint pixels uv (B, n, 2); with the motion x (3,) that put them there, a
        term with a turn rule compares the keypoints' descriptors turned as the motion turns them in the
        goal image (`image_turn`), so a descriptor that is not rotation invariant still matches a part the
        goal shows turned."""
        out = np.zeros(len(uv))
        for kf, gmap, weight, scale, turn in self.features:
            if turn is not None and x is not None:
                kf = np.asarray(turn(kf, self.image_turn(x)), np.float64)
            g = _bilinear(gmap, uv * scale)
            out += weight * np.linalg.norm(g - kf[None], axis=-1).mean(1)
        return out

    def image_turn(self, x: np.ndarray) -> float:
        """The angle (rad, image axes from +u towards +v) by which the motion x (3,) turns the instance's
        appearance in the goal image, measured at its moved centroid: the turn of a short horizontal
        segment's image under the motion."""
        z = float(np.median(self.points[:, 2]))
        centre = self.pivot + x[1:]
        c, s = math.cos(x[0]), math.sin(x[0])
        ends = np.array([[*centre, z], [*(centre + [0.05, 0.0]), z], [*(centre + [0.05 * c, 0.05 * s]), z]])
        uv = project(ends, self.K, self.T)[0]
        a, b = uv[1] - uv[0], uv[2] - uv[0]
        return float(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b))

    def refine(self, x0, rng, samples, iterations, std) -> tuple[np.ndarray, float]:
        """CEM on the silhouette cost from x0 (3,)."""
        mean, std = np.asarray(x0, float).copy(), np.asarray(std, float).copy()
        best_x, best_c = mean.copy(), float(self.silhouette(self.uv(mean[None]))[0])
        n_elite = max(2, samples // 8)
        for _ in range(iterations):
            xs = mean + rng.standard_normal((samples, 3)) * std
            xs[0] = mean
            cs = self.silhouette(self.uv(xs))
            i = int(np.argmin(cs))
            if cs[i] < best_c:
                best_x, best_c = xs[i].copy(), float(cs[i])
            elite = xs[np.argsort(cs)[:n_elite]]
            mean, std = elite.mean(0), np.maximum(elite.std(0), [1e-3, 2e-4, 2e-4])
        return best_x, best_c

    def plane_point(self, uv, z) -> np.ndarray:
        """World xy where the ray through pixel uv meets the plane at height z."""
        c2w = np.linalg.inv(self.T)
        ray = c2w[:3, :3] @ (np.linalg.inv(self.K) @ np.array([uv[0], uv[1], 1.0]))
        o = c2w[:3, 3]
        lam = (z - o[2]) / ray[2] if abs(ray[2]) > 1e-9 else 0.0
        return (o + lam * ray)[:2]


def register_planar(points: np.ndarray, goal_mask: np.ndarray, intrinsics: np.ndarray,
                    world_to_camera: np.ndarray, features=(), allowed: np.ndarray | None = None,
                    n_theta: int = 36, cap_px: float = 40.0, n_cover: int = 200, ambiguity_px2: float = 15.0,
                    seed: int = 0, prior_theta: float | None = None,
                    prior_window: float = math.radians(60)) -> Registration | None:
    """The planar rigid motion that carries one instance's keypoints onto its goal mask (see above).

    points (n, 3) world metres (n ≥ 3), goal_mask (H, W) bool in the goal image, intrinsics (3, 3) and
    world_to_camera (4, 4) of the goal's reference camera. features: (keypoint features (n, C), goal map
    (h, w, C) corner-aligned with the image, weight px² per unit of distance[, turn]) terms; turn(feats,
    angle_rad), where given, turns the keypoints' descriptors as an image turn by angle_rad would (a
    FeatureBackend's `turned`), and each pose is compared with them turned as it turns the instance in the
    goal image. allowed (H, W) bool:
    pixels where a keypoint may fall without penalty besides the mask (other instances' goal masks, which
    can hide part of this one). Search: n_theta turns, each with its translation refined on the silhouette
    from the mask centroid; the turns at local minima within 1.5 × the best + ambiguity_px2 are refined
    further, and the one with the lowest silhouette + feature cost wins. prior_theta (rad): the turn expected
    from what is known of the instance (an earlier registration and the motion since): of the minima, only
    those within prior_window of it compete (all of them when none is). None when the mask is empty."""
    goal_mask = np.asarray(goal_mask, bool)
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"points must be (n ≥ 3, 3), got {points.shape}")
    if goal_mask.ndim != 2 or not goal_mask.any():
        return None
    pb = _PlanarProblem(points, goal_mask, intrinsics, world_to_camera, features, allowed, cap_px, n_cover, seed)
    rng = np.random.default_rng(seed)
    target = pb.plane_point(pb.mask_centroid, float(np.median(points[:, 2])))
    thetas = np.linspace(-math.pi, math.pi, n_theta, endpoint=False)
    coarse = [pb.refine([th, *(target - pb.pivot)], rng, 24, 3, (math.radians(180 / n_theta), 0.01, 0.01))
              for th in thetas]
    cs = np.array([c for _, c in coarse])
    n = len(cs)
    minima = [i for i in range(n) if cs[i] <= cs[(i - 1) % n] and cs[i] <= cs[(i + 1) % n]
              and cs[i] <= 1.5 * cs.min() + ambiguity_px2]
    if prior_theta is not None:
        near = [i for i in minima if abs(math.remainder(thetas[i] - prior_theta, 2 * math.pi)) <= prior_window]
        minima = near or minima
    best = None
    for i in minima:
        x, sil = pb.refine(coarse[i][0], rng, 48, 4, (math.radians(4), 0.006, 0.006))
        uv = pb.uv(x[None])
        feat = float(pb.feature(uv, x)[0]) if pb.features else 0.0
        if best is None or sil + feat < best[1] + best[2]:
            best = (x, sil, feat, uv[0])
    x, sil, feat, uv = best
    return Registration(float(math.remainder(x[0], 2 * math.pi)), x[1:].copy(), pb.pivot.copy(), uv, float(sil),
                        float(feat), float(sil + feat), len(minima))


def registered_correspondences(points: np.ndarray, instance: np.ndarray, instance_masks: dict,
                               intrinsics: np.ndarray, world_to_camera: np.ndarray, features=(),
                               misfit_px2: float = 400.0, seed: int = 0, occluders=None, priors=None, **kwargs):
    """`register_planar` for every instance that has a goal mask → (GoalCorrespondence with the registered
    goal pixels, {instance: Registration}). features: (keypoint features (N, C) of all keypoints, goal map,
    weight[, turn]) terms; occluders: goal masks (H, W) bool of everything that may hide an instance in the goal
    image (default: the other instances' masks); priors: {instance: prior_theta} (see register_planar).
    Confidence: misfit_px2 / (misfit_px2 + silhouette cost),
    near 1 for a good fit; 0 for an instance without a goal mask (empty or not in the dict)."""
    points = np.asarray(points, np.float64)
    instance = np.asarray(instance)
    n = len(points)
    uv, conf = np.zeros((n, 2)), np.zeros(n)
    regs = {}
    masks = {int(k): np.asarray(m, bool) for k, m in instance_masks.items()}
    for k in np.unique(instance):
        k = int(k)
        idx = np.nonzero(instance == k)[0]
        if k not in masks or len(idx) < 3:
            continue
        others = [m for j, m in masks.items() if j != k] if occluders is None else \
            [np.asarray(m, bool) for m in occluders]
        allowed = np.logical_or.reduce(others) if others else None
        reg = register_planar(points[idx], masks[k], intrinsics, world_to_camera,
                              [(np.asarray(t[0])[idx], *t[1:]) for t in features], allowed, seed=seed + k,
                              prior_theta=(priors or {}).get(k), **kwargs)
        if reg is None:
            continue
        regs[k] = reg
        uv[idx] = reg.uv
        conf[idx] = misfit_px2 / (misfit_px2 + reg.silhouette_px2)
    return GoalCorrespondence(uv, conf, conf.copy(), np.zeros(n)), regs


# -- the goal camera, refined against the static scene -----------------------------------------------------------
@dataclass
class CameraRefinement:
    """intrinsics (3, 3) and world_to_camera (4, 4) after refinement (the input where it was not accepted);
    params (7,): rotation vector (rad) and translation (m) of the left correction, log focal scale; points
    the table points used; cost_before/cost_after the mean robust photometric residual (colour units);
    accepted whether the result replaced the input."""

    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    params: np.ndarray
    points: int
    cost_before: float
    cost_after: float
    accepted: bool


def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def _corrected(p: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray):
    k = np.asarray(intrinsics, np.float64).copy()
    k[0, 0] *= math.exp(p[6])
    k[1, 1] *= math.exp(p[6])
    d = np.eye(4)
    d[:3, :3], d[:3, 3] = _so3_exp(p[:3]), p[3:6]
    return k, d @ np.asarray(world_to_camera, np.float64)


def refine_goal_camera(goal_rgb: np.ndarray, field, intrinsics: np.ndarray, world_to_camera: np.ndarray,
                       exclude_goal: np.ndarray | None = None, exclude_xy: np.ndarray | None = None,
                       table_z_m: float = 0.0, extent_m=((-0.6, 0.6), (-0.5, 0.5)), step_m: float = 0.008,
                       max_rotation_rad: float = 0.05, max_shift_m: float = 0.05, max_log_focal: float = 0.05
                       ) -> CameraRefinement:
    """The goal image's camera as given (a user's approximate calibration) corrected by what the image shows
    of the static scene: table points (a grid of step_m over extent_m at table_z_m) that the rig's calibrated
    cameras see, with their fused colour (`field`, a DescriptorField with its "color" layer), are projected
    into the goal image (goal_rgb (H, W, 3) uint8), and a rotation, translation and focal scale of the camera
    are fitted (Gauss-Newton with Huber weights, coarse to fine on the image blurred by 4, 2 and 1 px) so
    that the image's colour there matches. Points that may show a moved object are left out: pixels of
    exclude_goal (H, W) bool (the goal's instance masks, dilated by 15 px) and table points within 3 cm of
    exclude_xy (m, 2) (where the objects stand now). The correction is accepted when it lowers the cost and
    stays within the bounds (a calibration a few millimetres and tenths of a degree off); else the camera
    is returned as given."""
    from shared.core.camera import project

    K, T = np.asarray(intrinsics, np.float64), np.asarray(world_to_camera, np.float64)
    H, W = goal_rgb.shape[:2]
    (x0, x1), (y0, y1) = extent_m
    xs, ys = np.meshgrid(np.arange(x0, x1, step_m), np.arange(y0, y1, step_m))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, float(table_z_m))], 1)
    uv, z = project(pts, K, T)
    ok = (z > 0.05) & (uv[:, 0] > 8) & (uv[:, 0] < W - 9) & (uv[:, 1] > 8) & (uv[:, 1] < H - 9)
    pts, uv = pts[ok], uv[ok]
    if exclude_goal is not None:
        free = cv2.dilate(np.asarray(exclude_goal, np.uint8), np.ones((31, 31), np.uint8)) == 0
        pts = pts[free[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]]
    if exclude_xy is not None and len(exclude_xy) and len(pts):
        from scipy.spatial import cKDTree

        d, _ = cKDTree(np.asarray(exclude_xy, np.float64)[:, :2]).query(pts[:, :2])
        pts = pts[d > 0.03]
    none = CameraRefinement(K, T, np.zeros(7), 0, math.nan, math.nan, False)
    if len(pts) < 200:
        return none
    s = field.evaluate(pts, layers=("color",), details=True)
    seen = s.valid.numpy() & (s.closest_view_dist.numpy() < 0.004)  # on the table as a camera sees it
    pts, colour = pts[seen], s.layers["color"].numpy().astype(np.float64)[seen]
    if len(pts) < 200:
        return none
    img = goal_rgb.astype(np.float64) / 255.0
    p = np.zeros(7)

    def residuals(pp, blurred):
        k, t = _corrected(pp, K, T)
        return (_bilinear(blurred, project(pts, k, t)[0]) - colour).ravel()

    def robust(r):
        scale = 1.345 * 1.4826 * float(np.median(np.abs(r))) + 1e-9
        return scale, np.where(np.abs(r) <= scale, 1.0, scale / np.abs(r))

    sharp = cv2.GaussianBlur(img, (0, 0), 1.0)
    before = float(np.abs(residuals(p, sharp)).mean())
    for sigma, iterations in ((4.0, 8), (2.0, 8), (1.0, 5)):
        blurred = cv2.GaussianBlur(img, (0, 0), sigma)
        for _ in range(iterations):
            r = residuals(p, blurred)
            jac = np.empty((len(r), 7))
            for i in range(7):
                e = np.zeros(7)
                e[i] = 1e-4
                jac[:, i] = (residuals(p + e, blurred) - residuals(p - e, blurred)) / 2e-4
            _, w = robust(r)
            a = jac.T @ (jac * w[:, None])
            a += 1e-6 * np.trace(a) / 7 * np.eye(7)
            p = p - np.linalg.solve(a, jac.T @ (w * r))
    after = float(np.abs(residuals(p, sharp)).mean())
    ok = (after < before and np.linalg.norm(p[:3]) <= max_rotation_rad and np.linalg.norm(p[3:6]) <= max_shift_m
          and abs(p[6]) <= max_log_focal and np.isfinite(p).all())
    k, t = _corrected(p, K, T) if ok else (K, T)
    return CameraRefinement(k, t, p, len(pts), before, after, bool(ok))
