"""Goal-image correspondence (paper Eq. 9): where each 3D keypoint's feature appears in a goal image.

For keypoint j with feature f_j and goal feature map W (h, w, C), the heatmap over map cells i is
w_ij = softmax_i(−s · ‖W[u_i] − f_j‖₂) and the goal position is Σ_i w_ij u_i (a soft argmax), in image
pixels. The paper prints exp(+distance); a heatmap that peaks where features agree needs the negative
distance, as implemented here. `s` sets how peaked the heatmap is and depends on the feature scale: s = 0.5
suits raw DINOv2 tokens (distances of tens), L2-normalised descriptors (distances ≤ 2) need s of ~20–50.
"""

from __future__ import annotations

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
    h, w, c = goal_feats.shape
    if query_feats.ndim != 2 or query_feats.shape[1] != c:
        raise ValueError(f"query features must be (N, {c}), got {query_feats.shape}")
    table = torch.from_numpy(np.ascontiguousarray(goal_feats.reshape(-1, c), dtype=np.float32))
    pix = torch.from_numpy(cell_pixels(h, w, image_hw)).float()
    keep = torch.ones(h * w, dtype=torch.bool) if mask is None else torch.from_numpy(mask.reshape(-1))
    if not keep.any():
        raise ValueError("the mask leaves no cells")
    table, pix = table[keep], pix[keep]
    q = torch.from_numpy(np.asarray(query_feats, dtype=np.float32))
    out_uv, out_peak = [], []
    for k in range(0, len(q), chunk):
        dist = torch.cdist(q[k:k + chunk], table)  # (n, cells)
        wts = torch.softmax(-s * dist, dim=1)
        out_uv.append(wts @ pix)
        out_peak.append(wts.max(1).values)
    if not out_uv:
        return np.zeros((0, 2)), np.zeros(0)
    return torch.cat(out_uv).numpy(), torch.cat(out_peak).numpy()
