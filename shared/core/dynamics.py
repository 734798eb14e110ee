"""Dynamics models over keypoints: where the keypoints go under an action, batched over candidate actions.

All positions are world metres (z up, table top z = 0); `points` (N, 3) are one scene's keypoints and
`instance` (N,) their instance indices. Every `predict` takes B candidate actions and returns (B, N, 3).

- `RigidPickPlace`: the grasped instance moves with the gripper, by place · grasp⁻¹ (both TCP poses in the
  world), then settles vertically so that its lowest keypoint is back at its height before the grasp (it is
  put down on the same support). Other instances do not move.
- `RigidPush`: a quasi-static planar pusher; the model is documented on the class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def planar_matrix(theta: np.ndarray, t_xy: np.ndarray, pivot_xy: np.ndarray) -> np.ndarray:
    """(B, 4, 4) world transforms that rotate by theta (B,) rad about the vertical axis through pivot_xy
    (B, 2) and then translate by t_xy (B, 2) metres: x ↦ R(x − p) + p + t, z unchanged."""
    theta = np.asarray(theta, float)
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((len(theta), 4, 4))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    p = np.asarray(pivot_xy, float)
    rp = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], 1)
    out[:, :2, 3] = p - rp + np.asarray(t_xy, float)
    return out


def transform_points(tf: np.ndarray, points: np.ndarray) -> np.ndarray:
    """tf (B, 4, 4) applied to points (n, 3) or (B, n, 3) → (B, n, 3)."""
    pts = np.asarray(points, float)
    if pts.ndim == 2:
        return np.einsum("bij,nj->bni", tf[:, :3, :3], pts) + tf[:, None, :3, 3]
    return np.einsum("bij,bnj->bni", tf[:, :3, :3], pts) + tf[:, None, :3, 3]


class RigidPickPlace:
    """Pick-and-place as a rigid motion of one instance.

    predict(points (N, 3), instance (N,), target (B,) instance indices, grasp_world (B, 4, 4),
    place_world (B, 4, 4)) → (B, N, 3): the target instance's keypoints moved by place · grasp⁻¹ (the
    object is held rigidly between grasp and release), then shifted along z so that their lowest point is
    at the height it had before the grasp (`settle`; a top-down grasp and place at one height leaves z as
    it is). A target index with no keypoints moves nothing.
    """

    def __init__(self, settle: bool = True):
        self.settle = settle

    def predict(self, points, instance, target, grasp_world, place_world) -> np.ndarray:
        points = np.asarray(points, float)
        instance = np.asarray(instance)
        target = np.atleast_1d(np.asarray(target))
        grasp_world, place_world = np.asarray(grasp_world, float), np.asarray(place_world, float)
        b = len(target)
        out = np.broadcast_to(points, (b, *points.shape)).copy()
        motion = place_world @ np.linalg.inv(grasp_world)  # (B, 4, 4): grasp → place, world
        for k in np.unique(target):
            rows = np.nonzero(target == k)[0]
            sel = instance == k
            if not sel.any():
                continue
            moved = transform_points(motion[rows], points[sel])
            if self.settle:
                moved[..., 2] += points[sel, 2].min() - moved[..., 2].min(axis=1, keepdims=True)
            out[np.ix_(rows, np.nonzero(sel)[0])] = moved
        return out


@dataclass
class PushConfig:
    """The pusher: the closed gripper's two fingers side by side, `width_m` across the push direction and
    `depth_m` along it (the Gen3 gripper's closed finger pads: 2 × 2 cm across, 2.2 cm along), its centre at
    the TCP. `substeps` integration steps per push; `contact_tol_m` how far behind the deepest contact a
    keypoint still counts as touching (a flat face pushed by the flat pusher touches along a line)."""

    width_m: float = 0.04
    depth_m: float = 0.022
    substeps: int = 24
    contact_tol_m: float = 0.004


class RigidPush:
    """Planar quasi-static pushing of rigid instances by a straight pusher stroke.

    The pusher is a segment `width_m` wide, perpendicular to the stroke direction d, moving its front face
    (TCP + depth/2 · d) from start + depth/2 · d to end + depth/2 · d. An instance is touched by the keypoints
    inside the pusher's lateral band (|(p − start)·n| ≤ width/2, n = d turned +90°) that lie ahead of the
    front; keypoints heights are ignored (objects are taller than the pusher's height above the table).
    Per substep, when the front has passed the nearest such keypoint by δ > 0:

    - the contact point c is the mean of the band keypoints within `contact_tol_m` of the deepest one, e its
      lateral offset from the instance's keypoint centroid g (along n), ρ² the mean squared distance of the
      keypoints from g (their radius of gyration);
    - with an ellipsoidal limit surface of size ρ (friction spread uniformly under the object), the object
      translates δ·ρ²/(ρ² + e²) along d and turns by −δ·e/(ρ² + e²) rad about g: pushed off its centre, it
      turns away from the push until the contact lines up with its centroid or a face lies flat on the pusher;
    - then it is translated along d by whatever penetration remains, so no keypoint is behind the front.

    Instances do not push each other. Keypoints within the band behind the starting front (the pusher would
    come down onto them) are not pushed; `landed` reports, per candidate, whether that happened to any
    instance, so that a planner can reject such strokes. z never changes.
    """

    def __init__(self, config: PushConfig | None = None):
        self.cfg = config or PushConfig()
        self.landed: np.ndarray | None = None

    def predict(self, points, instance, start_xy, end_xy) -> np.ndarray:
        """points (N, 3) or (B, N, 3), instance (N,), start_xy/end_xy (B, 2) TCP positions of the stroke
        (world metres) → (B, N, 3). Sets `self.landed` (B,) bool."""
        cfg = self.cfg
        start = np.asarray(start_xy, float)
        end = np.asarray(end_xy, float)
        b = len(start)
        pts = np.asarray(points, float)
        out = (np.broadcast_to(pts, (b, *pts.shape)) if pts.ndim == 2 else pts).copy()
        instance = np.asarray(instance)
        vec = end - start
        length = np.linalg.norm(vec, axis=1)
        d = vec / np.maximum(length, 1e-9)[:, None]
        nrm = np.stack([-d[:, 1], d[:, 0]], 1)
        front0 = start + d * (cfg.depth_m / 2)  # the front face's centre at the start
        landed = np.zeros(b, bool)
        half_w = cfg.width_m / 2
        for k in np.unique(instance):
            sel = np.nonzero(instance == k)[0]
            xy = out[:, sel, :2]  # (B, n, 2)
            rel = xy - front0[:, None]
            a = (rel * d[:, None]).sum(-1)  # along the stroke, from the starting front
            lat = (rel * nrm[:, None]).sum(-1)
            in_band = np.abs(lat) <= half_w
            behind = in_band & (a < 0) & (a > -cfg.depth_m)
            landed |= behind.any(1)
            pushable = ~(in_band & (a < 0))  # keypoints under or behind the pusher at the start stay out
            for step in range(1, cfg.substeps + 1):
                front = length * (step / cfg.substeps)  # (B,) front position along d
                rel = xy - front0[:, None]
                a = (rel * d[:, None]).sum(-1)
                lat = (rel * nrm[:, None]).sum(-1)
                band = (np.abs(lat) <= half_w) & pushable
                pen = np.where(band, front[:, None] - a, -np.inf)
                deepest = pen.max(1)
                active = deepest > 0
                if not active.any():
                    continue
                touching = band & (pen >= deepest[:, None] - cfg.contact_tol_m)
                cnt = np.maximum(touching.sum(1), 1)
                c_lat = np.where(touching, lat, 0).sum(1) / cnt
                g = xy.mean(1)  # (B, 2)
                g_lat = ((g - front0) * nrm).sum(-1)
                e = c_lat - g_lat
                rho2 = ((xy - g[:, None]) ** 2).sum(-1).mean(1) + 1e-8
                delta = np.where(active, deepest, 0.0)
                trans = delta * rho2 / (rho2 + e ** 2)
                theta = -delta * e / (rho2 + e ** 2)
                c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
                q = xy - g[:, None]
                xy = np.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1) + g[:, None]
                xy = xy + (trans[:, None] * d)[:, None]
                # Whatever still penetrates is pushed straight ahead (no keypoint ends behind the front).
                rel = xy - front0[:, None]
                a = (rel * d[:, None]).sum(-1)
                lat = (rel * nrm[:, None]).sum(-1)
                band = (np.abs(lat) <= half_w) & pushable
                rest = np.where(band, front[:, None] - a, 0.0).max(1).clip(min=0) * active
                xy = xy + (rest[:, None] * d)[:, None]
            out[:, sel, :2] = xy
        self.landed = landed
        return out
