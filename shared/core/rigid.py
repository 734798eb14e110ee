"""Rigid motions: rotations as quaternions (w, x, y, z), poses (4, 4) and their 7-vectors, the weighted Kabsch
fit, RANSAC over it, and the planar alignment of an instance's keypoints onto its goal pixels."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shared.core.objective import ReprojectionCost


# -- rotations and poses ----------------------------------------------------------------------------------------------------
def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z) with w ≥ 0."""
    m = np.asarray(rot, float)
    tr = np.trace(m)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
    """Quaternion (w, x, y, z) → (3, 3) rotation."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by angle_rad about the axis (3,) (Rodrigues)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * kx + (1 - math.cos(angle_rad)) * kx @ kx


def pose_to_vec(pose: np.ndarray) -> np.ndarray:
    """(4, 4) pose → (7,) position (m) and quaternion (w, x, y, z)."""
    return np.concatenate([pose[:3, 3], quat_from_matrix(pose[:3, :3])])


def vec_to_pose(vec) -> np.ndarray:
    """(7,) position and quaternion (w, x, y, z) → (4, 4) pose."""
    vec = np.asarray(vec, float)
    out = np.eye(4)
    out[:3, :3] = matrix_from_quat(vec[3:7])
    out[:3, 3] = vec[:3]
    return out


def top_down_pose(xyz, yaw_rad: float) -> np.ndarray:
    """The primitives' top-down TCP pose (world): TCP z along world −z, fingers closing along yaw + 90°."""
    from shared.robot.primitives import top_down_pose as _td

    return _td(xyz, yaw_rad)


# -- rigid alignment ------------------------------------------------------------------------------------------
def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R (d, d) and translation t (d,) minimising Σ w ‖R src + t − dst‖², for (n, d) point sets
    with d = 2 or 3 (weighted Kabsch/Umeyama without scale; a reflection is turned into the nearest
    rotation)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or len(src) < 2:
        raise ValueError(f"kabsch needs two (n ≥ 2, d) sets of the same shape, got {src.shape}, {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    if w.sum() <= 0:
        raise ValueError("kabsch weights sum to zero")
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    cov = (dst - mu_d).T @ ((src - mu_s) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    fix = np.eye(src.shape[1])
    fix[-1, -1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ fix @ vt
    return rot, mu_d - rot @ mu_s


@dataclass
class Alignment:
    """R (d, d), t (d,): dst ≈ R src + t; inliers (n,) bool; rms_m the inlier RMS residual."""

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    rms_m: float


def ransac_rigid(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, threshold: float = 0.01,
                 iterations: int = 200, seed: int = 0) -> Alignment:
    """A rigid transform dst ≈ R src + t robust to outliers: minimal samples (2 points in 2D, 3 in 3D, drawn
    in proportion to the weights), the hypothesis with the largest inlier weight (residual ≤ threshold, in
    the points' units) wins, then a weighted Kabsch fit on its inliers, repeated once on the refit's inliers."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n, dim = src.shape
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    m = 2 if dim == 2 else 3
    ok = w > 0
    if ok.sum() < m:
        raise ValueError(f"ransac needs at least {m} points with positive weight, got {int(ok.sum())}")
    rng = np.random.default_rng(seed)
    p = w / w.sum()
    best_score, best_in = -1.0, None
    for _ in range(iterations):
        idx = rng.choice(n, m, replace=False, p=p)
        if np.linalg.norm(src[idx[0]] - src[idx[1]]) < 1e-6:
            continue
        rot, t = kabsch(src[idx], dst[idx])
        res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
        inl = (res <= threshold) & ok
        score = w[inl].sum()
        if score > best_score:
            best_score, best_in = score, inl
    if best_in is None or best_in.sum() < m:
        best_in = ok
    for _ in range(2):
        rot, t = kabsch(src[best_in], dst[best_in], w[best_in])
        res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
        refit = (res <= threshold) & ok
        if refit.sum() >= m:
            best_in = refit
    rot, t = kabsch(src[best_in], dst[best_in], w[best_in])
    res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
    return Alignment(rot, t, best_in, float(np.sqrt(np.mean(res[best_in] ** 2))))


def backproject_to_planes(uv: np.ndarray, z_world: np.ndarray, intrinsics: np.ndarray,
                          world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays through pixels uv (n, 2) of a camera (intrinsics (3, 3), world_to_camera (4, 4),
    world→camera) meet the horizontal planes z = z_world (n,) (world metres). Returns (n, 3) world points
    and ok (n,) bool: false where the ray is parallel to its plane or meets it behind the camera."""
    uv = np.asarray(uv, float)
    kinv = np.linalg.inv(intrinsics)
    rays_cam = np.c_[uv, np.ones(len(uv))] @ kinv.T
    c2w = np.linalg.inv(world_to_camera)
    rays = rays_cam @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    dz = rays[:, 2]
    safe = np.where(np.abs(dz) < 1e-9, 1e-9, dz)
    lam = (np.asarray(z_world, float) - origin[2]) / safe
    ok = (np.abs(dz) >= 1e-9) & (lam > 0)
    return origin + lam[:, None] * rays, ok


def planar_goal_alignment(points: np.ndarray, cost: ReprojectionCost, threshold_m: float = 0.01,
                          iterations: int = 200, seed: int = 0) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The planar rigid motion (rotation θ rad about the vertical axis through the points' xy centroid,
    translation t (2,) m) that best carries one instance's keypoints (n, 3, world) to their goal pixels:
    each goal pixel is back-projected onto the horizontal plane at its keypoint's current height (a planar
    motion on the table keeps heights), then a 2D Kabsch fit with RANSAC (outliers: wrong correspondences)
    on the xy coordinates, weighted by the confidences. `cost` covers exactly these points. Returns (θ, t,
    inliers (n,)), or None when fewer than 2 keypoints have a usable goal."""
    target, ok = backproject_to_planes(cost.goal_uv, points[:, 2], cost.intrinsics, cost.world_to_camera)
    use = ok & (cost.weights > 0)
    if use.sum() < 2:
        return None
    pivot = points[:, :2].mean(0)
    res = ransac_rigid(points[use, :2] - pivot, target[use, :2] - pivot, cost.weights[use], threshold_m,
                       iterations, seed)
    theta = float(math.atan2(res.rotation[1, 0], res.rotation[0, 0]))
    inliers = np.zeros(len(points), bool)
    inliers[np.nonzero(use)[0][res.inliers]] = True
    return theta, res.translation, inliers
