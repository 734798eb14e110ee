"""Pinhole camera geometry shared by the goal correspondences and the task cost: world points into pixels."""

from __future__ import annotations

import numpy as np


def project(points: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray,
            z_min_m: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """points (..., 3) world metres → pixels (..., 2) (u right, v down) and camera depth z (...,) in
    metres, through `world_to_camera` (4, 4, world→camera, OpenCV axes: z forward) and `intrinsics`
    (3, 3). Depths below z_min_m are clamped for the division only; callers mask them with z."""
    pts = np.asarray(points, dtype=np.float64)
    rot, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    cam = pts @ rot.T + t
    z = cam[..., 2]
    zc = np.maximum(z, z_min_m)
    u = intrinsics[0, 0] * cam[..., 0] / zc + intrinsics[0, 1] * cam[..., 1] / zc + intrinsics[0, 2]
    v = intrinsics[1, 1] * cam[..., 1] / zc + intrinsics[1, 2]
    return np.stack([u, v], -1), z
