"""How well dense descriptors correspond on real RGB-D frame pairs (e.g. 7-Scenes), against geometric truth.

Truth: a pixel of the source view with valid depth is back-projected with the source pose into the world
and projected into the target view; it counts when it lands in the image and the target's own depth there
agrees within `depth_tol_m` (so occluded points are left out). The descriptor's answer: the source map read
at the pixel (bilinear, corners aligned, as the fusion core reads maps), matched by nearest neighbour (L2)
against every cell of the target map; the cell's pixel is the prediction. Accuracy = the fraction of
predictions within `tol_px` of the truth.

The truth is only as good as the poses and the colour/depth alignment. On 7-Scenes pairs 30 frames apart
the poses disagree with what the images show by 3 to 60 pixels (median of sparse SIFT matches that pass a
ratio test and a RANSAC epipolar check, compared with the pose-and-depth projection); where they disagree
by more than 20 pixels no descriptor can be "within 20 pixels". `pose_disagreement_px` measures that per
pair, independently of the descriptors under test, so results can also be reported on the pairs whose
truth is trustworthy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from shared.core.fusion import View
from shared.perception.features import FeatureBackend, FeatureResult, _check_rgb, _scale, aligned_grid


def project_pixels(src: View, dst: View, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source pixels uv (n, 2) (u = column, v = row; their depth is read at the nearest pixel) → target
    pixels (n, 2), target camera z (n,) metres, and whether the source depth was valid (n,)."""
    uv = np.asarray(uv, dtype=np.float64)
    h, w = src.depth_m.shape
    cols = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    z = src.depth_m[rows, cols].astype(np.float64)
    k = np.asarray(src.intrinsics, dtype=np.float64)
    cam = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0] * z, (uv[:, 1] - k[1, 2]) / k[1, 1] * z, z], 1)
    # world_to_camera of each view: source camera → world → target camera.
    src_to_dst = np.asarray(dst.world_to_camera, np.float64) @ np.linalg.inv(np.asarray(src.world_to_camera, np.float64))
    cb = cam @ src_to_dst[:3, :3].T + src_to_dst[:3, 3]
    proj = cb @ np.asarray(dst.intrinsics, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = proj[:, :2] / proj[:, 2:]
    return out, cb[:, 2], z > 0


def true_correspondences(src: View, dst: View, n: int = 1000, seed: int = 0,
                         depth_tol_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Up to n random source pixels with valid depth that are visible in the target, and where they land:
    (src_uv (m, 2) integer pixel positions, dst_uv (m, 2) fractional), m ≤ n, pixels."""
    rows, cols = np.nonzero(src.depth_m > 0)
    uv = np.stack([cols, rows], 1).astype(np.float64)
    out, z, _ = project_pixels(src, dst, uv)
    h, w = dst.depth_m.shape
    inside = (z > 1e-4) & (out[:, 0] >= -0.5) & (out[:, 0] < w - 0.5) & (out[:, 1] >= -0.5) & (out[:, 1] < h - 0.5)
    seen = np.zeros(len(uv))
    ok = np.nonzero(inside)[0]
    seen[ok] = dst.depth_m[np.rint(out[ok, 1]).astype(int), np.rint(out[ok, 0]).astype(int)]
    visible = np.nonzero(inside & (seen > 0) & (np.abs(seen - z) < depth_tol_m))[0]
    pick = np.random.default_rng(seed).choice(visible, min(n, len(visible)), replace=False)
    return uv[pick], out[pick]


def sample_cells(feats: np.ndarray, uv: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """feats (h, w, C) read bilinearly at image pixels uv (n, 2), corners aligned → (n, C) float32."""
    h_img, w_img = image_hw
    h, w, _ = feats.shape
    # Cell j sits at pixel j·(W − 1)/(w − 1): the map coordinate of pixel u is u·(w − 1)/(W − 1).
    x = np.clip(np.asarray(uv[:, 0], np.float64) * (w - 1) / max(w_img - 1, 1), 0, w - 1)
    y = np.clip(np.asarray(uv[:, 1], np.float64) * (h - 1) / max(h_img - 1, 1), 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(int), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    f = np.asarray(feats, dtype=np.float32)
    out = ((f[y0, x0] * (1 - fx) + f[y0, x1] * fx) * (1 - fy) + (f[y1, x0] * (1 - fx) + f[y1, x1] * fx) * fy)
    return out.astype(np.float32)


def nearest_cell_pixels(query: np.ndarray, feats: np.ndarray, image_hw: tuple[int, int],
                        chunk: int = 1024) -> np.ndarray:
    """Pixel (u, v) of the cell of feats (h, w, C) nearest (L2) to each query (n, C) → (n, 2)."""
    from shared.core.correspondence import cell_pixels

    h, w, c = feats.shape
    table = torch.from_numpy(np.ascontiguousarray(feats.reshape(-1, c), dtype=np.float32))
    sq = (table * table).sum(1)
    q = torch.from_numpy(np.ascontiguousarray(query, dtype=np.float32))
    best = []
    for k in range(0, len(q), chunk):
        # argmin ‖q − t‖² = argmin ‖t‖² − 2 q·t: one matrix product, no (n, cells, C) intermediate.
        best.append(torch.argmin(sq[None] - 2 * q[k:k + chunk] @ table.T, dim=1))
    idx = torch.cat(best).numpy() if best else np.zeros(0, int)
    return cell_pixels(h, w, image_hw)[idx]


def pose_disagreement_px(src: View, dst: View, ratio: float = 0.7) -> tuple[float, int]:
    """How far the pose-and-depth truth is from what the images show: (median pixel distance between
    verified sparse SIFT matches and the projection of their source keypoints, number of matches used;
    nan and 0 when fewer than 8 matches survive). Verified = Lowe's ratio test and a RANSAC fundamental
    matrix (2-pixel threshold), so the matches depend on neither the poses nor the descriptors tested."""
    sift = cv2.SIFT_create(4000)
    ka, da = sift.detectAndCompute(cv2.cvtColor(src.color, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(dst.color, cv2.COLOR_RGB2GRAY), None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 2:
        return float("nan"), 0
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, *rest in pairs if rest and m.distance < ratio * rest[0].distance]
    if len(good) < 8:
        return float("nan"), 0
    pa = np.array([ka[m.queryIdx].pt for m in good])
    pb = np.array([kb[m.trainIdx].pt for m in good])
    _, inliers = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 2.0, 0.999)
    if inliers is None:
        return float("nan"), 0
    keep = inliers.ravel().astype(bool)
    proj, z, valid = project_pixels(src, dst, pa[keep])
    ok = valid & (z > 1e-4)
    if ok.sum() < 8:
        return float("nan"), 0
    return float(np.median(np.linalg.norm(proj[ok] - pb[keep][ok], axis=1))), int(ok.sum())


class DenseRootSift(FeatureBackend):
    """Reference only (not a registered backend): OpenCV SIFT computed at every cell of a corners-aligned
    grid `stride` pixels apart with keypoint size `size` (upright), then RootSIFT (L1-normalise, square
    root; Arandjelović & Zisserman 2012). 128 channels, unit L2 norm. Slow: ~3 s for 480 × 640 at stride 4."""

    name = "rootsift"

    def __init__(self, stride: int = 4, size: float = 16.0):
        self.stride, self.size = int(stride), float(size)

    def extract(self, rgb: np.ndarray) -> FeatureResult:
        rgb = _check_rgb(rgb)
        h_img, w_img = rgb.shape[:2]
        rows, cols = aligned_grid(h_img, w_img, self.stride)
        kps = [cv2.KeyPoint(float(x), float(y), self.size, 0.0) for y in rows for x in cols]
        got, desc = cv2.SIFT_create().compute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), kps)
        if len(got) != len(kps):
            raise RuntimeError(f"SIFT dropped {len(kps) - len(got)} of {len(kps)} grid keypoints")
        desc = np.sqrt(desc / (desc.sum(1, keepdims=True) + 1e-7)).astype(np.float32)
        return FeatureResult(desc.reshape(len(rows), len(cols), -1), _scale(w_img, len(cols)), self.name)


def seven_scenes_pairs(root: str | Path, gap: int = 30) -> list[tuple[int, int]]:
    """Every (i, i + gap) of frame ids both present in a 7-Scenes folder (frame-XXXXXX.color.jpg)."""
    ids = sorted(int(p.name[6:12]) for p in Path(root).glob("frame-??????.color.jpg"))
    have = set(ids)
    return [(i, i + gap) for i in ids if i + gap in have]


@dataclass
class DescriptorScores:
    """Per pair: within_tol (fraction of correspondences within tol_px), in pair order; seconds per image."""

    within_tol: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    channels: int = 0

    @property
    def images_per_s(self) -> float:
        return 1.0 / float(np.median(self.seconds))


def evaluate_pairs(root: str | Path, pairs: list[tuple[int, int]], backends: dict[str, FeatureBackend],
                   n: int = 1000, tol_px: float = 20.0, seed: int = 0, pose_check: bool = True):
    """Score every backend on the same pairs and the same sampled points of a 7-Scenes folder.

    Returns ({name: DescriptorScores}, pose disagreement per pair in pixels (nan where not measured or
    pose_check is off)). Each image is described once per backend; backends take turns on every image
    (in rotating order) so that load from other processes falls on all of them alike."""
    from shared.core.datasets import load_7scenes_frames

    names = list(backends)
    scores = {name: DescriptorScores() for name in names}
    frames: dict[int, View] = {}
    feats: dict[tuple[str, int], np.ndarray] = {}
    last_use = {}
    for k, (i, j) in enumerate(pairs):
        last_use[i] = last_use[j] = k
    disagreement = []
    turn = 0
    for k, (i, j) in enumerate(pairs):
        for fid in (i, j):
            if fid in frames:
                continue
            frames[fid] = load_7scenes_frames(root, [fid])[0]
            order = names[turn % len(names):] + names[:turn % len(names)]
            turn += 1
            for name in order:
                t0 = time.perf_counter()
                res = backends[name].extract(frames[fid].color)
                scores[name].seconds.append(time.perf_counter() - t0)
                scores[name].channels = int(res.feats.shape[2])
                feats[(name, fid)] = res.feats
        a, b = frames[i], frames[j]
        image_hw = a.depth_m.shape
        src, dst = true_correspondences(a, b, n, seed=seed + k)
        for name in names:
            pred = nearest_cell_pixels(sample_cells(feats[(name, i)], src, image_hw), feats[(name, j)], image_hw)
            scores[name].within_tol.append(float((np.linalg.norm(pred - dst, axis=1) <= tol_px).mean()))
        disagreement.append(pose_disagreement_px(a, b)[0] if pose_check else float("nan"))
        for fid in (i, j):  # free what no later pair needs
            if last_use[fid] == k:
                frames.pop(fid)
                for name in names:
                    feats.pop((name, fid), None)
    return scores, np.array(disagreement)
