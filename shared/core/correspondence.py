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

from dataclasses import dataclass

import cv2
import numpy as np
import torch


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
