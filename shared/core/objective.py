"""The task cost (paper Eq. 10): keypoints projected into a reference camera, compared with their goal pixels.

c(s) = Σ_j c_j ‖π(K′(R′ s_j + t′)) − g_j‖² / Σ_j c_j, in pixels². s_j are current or predicted keypoints
(world frame, metres), g_j their goal-image pixels from Eq. 9 (`shared.core.correspondence`), c_j their
confidences, K′ (3, 3) the approximate intrinsics and T′ = [R′ | t′] (4, 4) the approximate **world→camera**
extrinsics of the camera the goal image was taken from. Dividing by Σ c_j (the paper sums) keeps the cost in
pixels² whatever the number of keypoints, so a tolerance in pixels means the same for every goal; the
minimiser is the same.

A keypoint closer to the camera plane than `z_min_m` (or behind it) has no meaningful projection; its
residual is replaced by `behind_penalty_px`² (the squared image diagonal by default) growing with how far
behind it is, so that a sampling planner is steered in front of the camera instead of being rewarded by the
mirrored projection.

Compositional goals (`GoalSequence`): several goal images, each a stage with its own cost; the active stage
advances when its RMS error falls below the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.core.camera import project  # noqa: F401 (re-exported: callers import it from here)


@dataclass
class ReprojectionCost:
    """Eq. 10 for one goal image.

    intrinsics (3, 3) K′ and world_to_camera (4, 4) T′ (world→camera) of the reference camera; goal_uv
    (N, 2) goal pixels and weights (N,) ≥ 0 (confidences) of the N keypoints, in the keypoints' order;
    image_hw (H, W) of the goal image (for the default behind-camera penalty).
    """

    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    goal_uv: np.ndarray
    weights: np.ndarray
    image_hw: tuple = (480, 640)
    z_min_m: float = 0.01
    behind_penalty_px: float | None = None

    def __post_init__(self):
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64)
        self.goal_uv = np.asarray(self.goal_uv, dtype=np.float64)
        self.weights = np.asarray(self.weights, dtype=np.float64)
        n = len(self.goal_uv)
        if self.intrinsics.shape != (3, 3) or self.world_to_camera.shape != (4, 4):
            raise ValueError("intrinsics must be (3, 3) and world_to_camera (4, 4)")
        if self.goal_uv.shape != (n, 2) or self.weights.shape != (n,):
            raise ValueError(f"goal_uv must be (N, 2) and weights (N,), got {self.goal_uv.shape}, "
                             f"{self.weights.shape}")
        if not (np.isfinite(self.goal_uv).all() and np.isfinite(self.weights).all()) or (self.weights < 0).any():
            raise ValueError("goal pixels and weights must be finite, weights ≥ 0")
        if self.behind_penalty_px is None:
            self.behind_penalty_px = float(np.hypot(*self.image_hw))

    @property
    def num_points(self) -> int:
        return len(self.goal_uv)

    @classmethod
    def from_features(cls, goal_feats: np.ndarray, keypoint_feats: np.ndarray, intrinsics: np.ndarray,
                      world_to_camera: np.ndarray, image_hw: tuple, instance: np.ndarray | None = None,
                      instance_masks: dict | None = None, s: float = 0.5, spread_scale_px: float = 10.0,
                      **kwargs) -> "ReprojectionCost":
        """The cost of a goal image from its feature map (h, w, C) and the keypoints' features (N, C):
        Eq. 9 per keypoint (restricted to its instance's goal mask, see `goal_correspondences`) gives the
        goal pixels and confidences."""
        from shared.core.correspondence import goal_correspondences

        corr = goal_correspondences(goal_feats, keypoint_feats, image_hw, instance, instance_masks, s,
                                    spread_scale_px)
        return cls(intrinsics, world_to_camera, corr.uv, corr.confidence, tuple(image_hw), **kwargs)

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """points (..., N, 3) world metres → squared pixel residuals (..., N), unweighted, with the
        behind-camera penalty where a point's camera depth is below z_min_m."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-2:] != (self.num_points, 3):
            raise ValueError(f"points must be (..., {self.num_points}, 3), got {points.shape}")
        uv, z = project(points, self.intrinsics, self.world_to_camera, self.z_min_m)
        r2 = ((uv - self.goal_uv) ** 2).sum(-1)
        behind = z < self.z_min_m
        if behind.any():
            # Grows with the distance behind the plane (per 10 cm), so there is always a way forward.
            pen = self.behind_penalty_px ** 2 * (1.0 + (self.z_min_m - z) / 0.1)
            r2 = np.where(behind, pen, r2)
        return r2

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (..., N, 3) world metres → cost (...,) px², the confidence-weighted mean squared
        reprojection error; 0 when every weight is 0 (nothing in this goal to reach)."""
        total = self.weights.sum()
        if total <= 0:
            return np.zeros(np.asarray(points).shape[:-2])
        return (self.residuals(points) * self.weights).sum(-1) / total

    def rms_px(self, points: np.ndarray) -> np.ndarray:
        """The cost as an RMS pixel error (...,)."""
        return np.sqrt(self(points))

    def instance_costs(self, points: np.ndarray, instance: np.ndarray) -> dict:
        """Per instance index k: (weighted mean px² over k's keypoints, k's share Σ_k c_j of the weights).
        points (N, 3) world; instance (N,)."""
        r2 = self.residuals(points)
        out = {}
        for k in np.unique(instance):
            sel = instance == k
            wk = self.weights[sel].sum()
            out[int(k)] = (float((r2[sel] * self.weights[sel]).sum() / wk) if wk > 0 else 0.0, float(wk))
        return out

    def subset(self, index: np.ndarray) -> "ReprojectionCost":
        """The cost restricted to keypoints `index` (a bool mask (N,) or indices), in that order."""
        return ReprojectionCost(self.intrinsics, self.world_to_camera, self.goal_uv[index], self.weights[index],
                                self.image_hw, self.z_min_m, self.behind_penalty_px)

    def with_weights(self, weights: np.ndarray) -> "ReprojectionCost":
        """The same goal pixels with other weights (N,)."""
        return ReprojectionCost(self.intrinsics, self.world_to_camera, self.goal_uv, weights, self.image_hw,
                                self.z_min_m, self.behind_penalty_px)


@dataclass
class RegionCost:
    """The goal as a region of the goal image rather than a pixel per keypoint: for granular material (debris),
    where no piece has a goal of its own, only the pile has. Each keypoint's residual is its projection's
    distance in pixels to the region (0 inside), squared; the cost is their weighted mean (px², as
    ReprojectionCost, so the same tolerance applies: done when every piece is within it of the region).

    region (H, W) bool: the goal image's pixels of the material, closed over gaps up to `closing_px` between
    pieces so the pile is one region; intrinsics (3, 3) and world_to_camera (4, 4, world→camera) of the goal
    camera; weights (N,) ≥ 0 of the N keypoints.
    """

    region: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    weights: np.ndarray
    closing_px: int = 15
    z_min_m: float = 0.01
    behind_penalty_px: float | None = None

    def __post_init__(self):
        import cv2

        self.region = np.asarray(self.region, dtype=bool)
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64)
        self.weights = np.asarray(self.weights, dtype=np.float64)
        if self.region.ndim != 2 or not self.region.any():
            raise ValueError(f"the goal region must be a non-empty (H, W) mask, got shape {self.region.shape} with "
                             f"{int(self.region.sum())} pixels")
        if self.intrinsics.shape != (3, 3) or self.world_to_camera.shape != (4, 4):
            raise ValueError("intrinsics must be (3, 3) and world_to_camera (4, 4)")
        if self.weights.ndim != 1 or not np.isfinite(self.weights).all() or (self.weights < 0).any():
            raise ValueError("weights must be (N,), finite and ≥ 0")
        self.image_hw = self.region.shape
        if self.closing_px > 0:
            k = np.ones((self.closing_px, self.closing_px), np.uint8)
            self.region = cv2.morphologyEx(self.region.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        # Distance (px) from every pixel to the nearest region pixel; 0 inside.
        self._dist = cv2.distanceTransform((~self.region).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
        if self.behind_penalty_px is None:
            self.behind_penalty_px = float(np.hypot(*self.image_hw))

    @property
    def num_points(self) -> int:
        return len(self.weights)

    def distance_px(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) → their distance (...,) to the region: bilinear in the image, and beyond its edge
        the edge's distance plus how far beyond it lies."""
        h, w = self._dist.shape
        u = np.clip(uv[..., 0], 0, w - 1)
        v = np.clip(uv[..., 1], 0, h - 1)
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
        fu, fv = u - u0, v - v0
        d = self._dist
        inside = (d[v0, u0] * (1 - fu) * (1 - fv) + d[v0, u1] * fu * (1 - fv) + d[v1, u0] * (1 - fu) * fv
                  + d[v1, u1] * fu * fv)
        return inside + np.hypot(uv[..., 0] - u, uv[..., 1] - v)

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """points (..., N, 3) world metres → squared distances to the region (..., N) px², with
        ReprojectionCost's penalty behind the camera."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-2:] != (self.num_points, 3):
            raise ValueError(f"points must be (..., {self.num_points}, 3), got {points.shape}")
        uv, z = project(points, self.intrinsics, self.world_to_camera, self.z_min_m)
        r2 = self.distance_px(uv) ** 2
        behind = z < self.z_min_m
        if behind.any():
            r2 = np.where(behind, self.behind_penalty_px ** 2 * (1.0 + (self.z_min_m - z) / 0.1), r2)
        return r2

    __call__ = ReprojectionCost.__call__
    rms_px = ReprojectionCost.rms_px
    instance_costs = ReprojectionCost.instance_costs

    def subset(self, index: np.ndarray) -> "RegionCost":
        return self._like(self.weights[index])

    def with_weights(self, weights: np.ndarray) -> "RegionCost":
        return self._like(weights)

    def _like(self, weights) -> "RegionCost":
        out = RegionCost.__new__(RegionCost)
        out.__dict__.update(self.__dict__)
        out.weights = np.asarray(weights, dtype=np.float64)
        return out

    def target_xy(self, z_m: float) -> np.ndarray:
        """World xy (2,) where the region's centre pixel looks at the plane z = z_m (metres): where to push."""
        vs, us = np.nonzero(self.region)
        ray_cam = np.linalg.solve(self.intrinsics, np.array([us.mean(), vs.mean(), 1.0]))
        rot, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        origin, ray = -rot.T @ t, rot.T @ ray_cam  # the camera centre and the ray, in the world
        if abs(ray[2]) < 1e-9:
            raise ValueError("the goal camera's view of its region is parallel to the table")
        return (origin + ray * (z_m - origin[2]) / ray[2])[:2]


@dataclass
class GoalSequence:
    """Compositional goals: stages (ReprojectionCost, one per goal image, all over the same N keypoints)
    reached in order. `update(points)` advances past every stage whose RMS error is ≤ tolerance_px
    (a stage that is already met when reached is skipped) and returns the active stage's cost; `done` is
    true once the last stage is met. A keypoint that a stage's goal image does not show has weight 0 there."""

    stages: list
    tolerance_px: float = 6.0
    index: int = 0
    history: list = field(default_factory=list)  # (stage index, RMS px) of every update

    def __post_init__(self):
        if not self.stages:
            raise ValueError("a goal sequence needs at least one stage")
        n = {s.num_points for s in self.stages}
        if len(n) != 1:
            raise ValueError(f"every stage must cover the same keypoints, got sizes {sorted(n)}")
        if self.tolerance_px <= 0:
            raise ValueError("tolerance_px must be > 0")

    @property
    def active(self) -> ReprojectionCost:
        return self.stages[self.index]

    def met(self, points: np.ndarray, stage: int | None = None) -> bool:
        cost = self.stages[self.index if stage is None else stage]
        return bool(cost.rms_px(points) <= self.tolerance_px)

    def update(self, points: np.ndarray) -> ReprojectionCost:
        """Advance past the met stages for the keypoints now (N, 3) world; returns the active cost."""
        while self.index < len(self.stages) - 1 and self.met(points):
            self.index += 1
        self.history.append((self.index, float(self.active.rms_px(points))))
        return self.active

    def done(self, points: np.ndarray) -> bool:
        return self.index == len(self.stages) - 1 and self.met(points)
