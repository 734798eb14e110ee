"""Multi-view fusion of the D³Fields implicit field (paper Eq. 3–7), pure torch.

Conventions (those of the original implementation):
- A point x (world frame, metres) is taken into camera i by the world→camera extrinsics T_i; r_i is its z.
- Pixel convention: column i / row j has its centre at (u, v) = (i, j), like cx, cy. A point projects
  into the image when 0 ≤ u ≤ W−1 and 0 ≤ v ≤ H−1 and z > 0.
- Depth is sampled nearest (rounded u, v); maps (colour, features, masks) bilinearly, with the map's corner
  cells aligned to the image's corner pixels (`align_corners=True` on u/(W−1), v/(H−1)), whatever the map's
  resolution.
- View i is valid for x when its depth there is > 0, x projects into it, and d_i = r'_i − r_i > −μ.
- d = Σ v_i clamp(d_i, ±μ) / (δ + Σ v_i); layers f = Σ v_i w_i f_i / (δ + Σ v_i), with
  w_i = exp(min(μ − |d_i|, 0) / μ).

The fast path gathers the four bilinear corners of every valid view from channel-last tables with one
weighted `embedding_bag` per chunk of points, so no (views × points × channels) intermediate is ever built.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

DEFAULT_MU_M = 0.02
DEFAULT_DELTA = 1e-6


class Cancelled(Exception):
    """A long evaluation stopped early because its `should_stop` hook said so."""


@dataclass
class View:
    """One RGB-D view. depth_m (H, W) metres, 0 = none; intrinsics (3, 3) pixels; world_to_camera (4, 4);
    color (H, W, 3) uint8 RGB, optional."""

    depth_m: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    color: np.ndarray | None = None
    camera_id: str = ""

    def __post_init__(self):
        if self.depth_m.ndim != 2:
            raise ValueError(f"view {self.camera_id}: depth_m must be (H, W), got {self.depth_m.shape}")
        if self.color is not None and self.color.shape[:2] != self.depth_m.shape:
            raise ValueError(f"view {self.camera_id}: color {self.color.shape} and depth {self.depth_m.shape} differ")
        if np.asarray(self.intrinsics).shape != (3, 3) or np.asarray(self.world_to_camera).shape != (4, 4):
            raise ValueError(f"view {self.camera_id}: intrinsics must be 3×3 and world_to_camera 4×4")
        if not (np.isfinite(self.intrinsics).all() and np.isfinite(self.world_to_camera).all()):
            raise ValueError(f"view {self.camera_id}: camera parameters contain NaN or inf")

    @property
    def camera_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_camera)


@dataclass
class FieldSample:
    """Field values at N points: dist (N,) metres, valid (N,) bool, layers name → (N, C).

    With `details`: occluded (N,) bool, some view has depth there but the point lies more than μ behind
    it; closest_view_dist (N,) metres, the smallest |d_i| over valid views (μ where none), which tells a point
    that one camera sees on a surface from one where opposite views' distances merely average to zero.
    """

    dist: torch.Tensor
    valid: torch.Tensor
    layers: dict[str, torch.Tensor] = field(default_factory=dict)
    occluded: torch.Tensor | None = None
    closest_view_dist: torch.Tensor | None = None


@dataclass
class _Layer:
    table: torch.Tensor  # (Σ h_k·w_k, C), channel-last, all views stacked
    offsets: torch.Tensor  # (K,) first row of each view
    sizes: torch.Tensor  # (K, 2) float (h_k, w_k)


class DescriptorField:
    """The fused field of K views, evaluated at arbitrary world points.

    Layers are per-view maps of any resolution with C channels (features, instance probabilities, …);
    `color` (fused RGB in [0, 1]) exists whenever every view has colour.

    `should_stop`: optional callable checked between chunks of points; when it returns True the evaluation
    raises Cancelled, so a service can stop mid-frame-set within one chunk's time (milliseconds).
    """

    should_stop: Callable[[], bool] | None = None

    def check_stop(self) -> None:
        """Raise Cancelled if `should_stop` asks for it."""
        if self.should_stop is not None and self.should_stop():
            raise Cancelled("field evaluation cancelled")

    def __init__(self, views: Sequence[View], mu: float = DEFAULT_MU_M, delta: float = DEFAULT_DELTA,
                 device: str | torch.device = "cpu", chunk_points: int = 16384):
        if not views:
            raise ValueError("at least one view is required")
        self.views = list(views)
        self.mu = float(mu)
        self.delta = float(delta)
        self.device = torch.device(device)
        self.chunk_points = int(chunk_points)
        k = len(views)
        self.num_views = k
        dev = self.device
        w2c = torch.tensor(np.stack([v.world_to_camera for v in views]), dtype=torch.float64)
        self._rot = w2c[:, :3, :3].to(dev, torch.float32)
        self._trans = w2c[:, :3, 3].to(dev, torch.float32)
        self._intr = torch.tensor(np.stack([v.intrinsics for v in views]), dtype=torch.float32, device=dev)
        hw = [v.depth_m.shape for v in views]
        self._img_hw = torch.tensor(hw, dtype=torch.float32, device=dev)  # (K, 2) H, W
        if (self._img_hw < 2).any():
            raise ValueError("images must be at least 2×2 pixels")
        sizes = [h * w for h, w in hw]
        self._depth_offsets = torch.tensor(np.cumsum([0] + sizes[:-1]), dtype=torch.long, device=dev)
        self._img_w_long = torch.tensor([w for _, w in hw], dtype=torch.long, device=dev)
        self._depth_flat = torch.from_numpy(
            np.concatenate([np.asarray(v.depth_m, dtype=np.float32).reshape(-1) for v in views])).to(dev)
        self._layers: dict[str, _Layer] = {}
        if all(v.color is not None for v in views):
            self.add_layer("color", [v.color.astype(np.float32) / 255.0 for v in views])

    # -- layers -------------------------------------------------------------------------------------------
    def add_layer(self, name: str, maps: Sequence, dtype: torch.dtype = torch.float32) -> None:
        """Register per-view maps (h_k, w_k, C), numpy or torch, one per view, any resolution, same C."""
        if len(maps) != self.num_views:
            raise ValueError(f"layer {name}: {len(maps)} maps for {self.num_views} views")
        tabs, offsets, sizes, channels, start = [], [], [], None, 0
        for i, m in enumerate(maps):
            # Decoded messages hold read-only buffers; torch wants writable memory, and cat copies anyway.
            t = torch.from_numpy(np.array(m)) if isinstance(m, np.ndarray) and not m.flags.writeable else torch.as_tensor(m)
            if t.ndim != 3:
                raise ValueError(f"layer {name}, view {i}: map must be (h, w, C), got {tuple(t.shape)}")
            h, w, c = t.shape
            if channels is None:
                channels = c
            elif c != channels:
                raise ValueError(f"layer {name}, view {i}: {c} channels, view 0 has {channels}")
            if h < 1 or w < 1:
                raise ValueError(f"layer {name}, view {i}: empty map")
            tabs.append(t.reshape(h * w, c).to(self.device, dtype))
            offsets.append(start)
            sizes.append((h, w))
            start += h * w
        self._layers[name] = _Layer(torch.cat(tabs).contiguous(),
                                    torch.tensor(offsets, dtype=torch.long, device=self.device),
                                    torch.tensor(sizes, dtype=torch.float32, device=self.device))

    @property
    def layer_names(self) -> list[str]:
        return list(self._layers)

    def layer_channels(self, name: str) -> int:
        return int(self._layers[name].table.shape[1])

    # -- evaluation ---------------------------------------------------------------------------------------
    def _project(self, pts: torch.Tensor):
        """pts (n, 3) → camera z, u, v (K, n) and the in-image mask (K, n)."""
        cam = torch.einsum("kij,nj->kni", self._rot, pts) + self._trans[:, None, :]
        z = cam[..., 2]
        in_front = z > 1e-9
        z_safe = torch.where(in_front, z, torch.ones_like(z))
        k = self._intr
        x = cam[..., 0] / z_safe
        y = cam[..., 1] / z_safe
        u = k[:, 0, 0, None] * x + k[:, 0, 1, None] * y + k[:, 0, 2, None]
        v = k[:, 1, 1, None] * y + k[:, 1, 2, None]
        hh = self._img_hw[:, 0, None]
        ww = self._img_hw[:, 1, None]
        inside = in_front & (u >= 0) & (u <= ww - 1) & (v >= 0) & (v <= hh - 1)
        zero = torch.zeros_like(u)
        return z, torch.where(inside, u, zero), torch.where(inside, v, zero), inside

    def _chunk(self, pts: torch.Tensor, layers: Sequence[str], want_details: bool):
        z, u, v, inside = self._project(pts)
        ui = torch.round(u).long()
        vi = torch.round(v).long()
        idx = self._depth_offsets[:, None] + vi * self._img_w_long[:, None] + ui
        r = self._depth_flat[idx]
        d = r - z
        has_depth = inside & (r > 0)
        vis = has_depth & (d > -self.mu)
        visf = vis.to(pts.dtype)
        denom = self.delta + visf.sum(0)
        dist = (visf * d.clamp(-self.mu, self.mu)).sum(0) / denom
        valid = vis.any(0)
        details = None
        if want_details:
            details = ((has_depth & (d <= -self.mu)).any(0),
                       torch.where(vis, d.abs().clamp(max=self.mu), torch.full_like(d, self.mu)).min(0).values)
        out = {}
        if layers:
            w = torch.exp(torch.clamp(self.mu - d.abs(), max=0.0) / self.mu)
            coef = torch.where(vis, w, torch.zeros_like(w)) / denom  # (K, n)
            for name in layers:
                out[name] = self._sample_layer(self._layers[name], u, v, coef)
        return dist, valid, out, details

    def _sample_layer(self, layer: _Layer, u, v, coef) -> torch.Tensor:
        """Bilinear samples of `layer` at image coordinates u, v (K, n), weighted per view by coef (K, n) and
        summed over views: (n, C)."""
        mh = layer.sizes[:, 0, None]
        mw = layer.sizes[:, 1, None]
        x = u * ((mw - 1) / (self._img_hw[:, 1, None] - 1))
        y = v * ((mh - 1) / (self._img_hw[:, 0, None] - 1))
        # x0 ≤ w − 2 keeps the right/bottom neighbours inside the map; a 1-wide map repeats its column.
        x0 = torch.minimum(torch.floor(x), (mw - 2).clamp(min=0))
        y0 = torch.minimum(torch.floor(y), (mh - 2).clamp(min=0))
        fx = (x - x0).clamp(0, 1)
        fy = (y - y0).clamp(0, 1)
        step_x = (mw > 1).long()
        step_y = (mh > 1).long() * mw.long()
        i00 = layer.offsets[:, None] + y0.long() * mw.long() + x0.long()
        idx = torch.stack([i00, i00 + step_x, i00 + step_y, i00 + step_y + step_x], dim=-1)  # (K, n, 4)
        gx = fx * coef
        hx = coef - gx
        wts = torch.stack([hx * (1 - fy), gx * (1 - fy), hx * fy, gx * fy], dim=-1)
        n = u.shape[1]
        idx = idx.transpose(0, 1).reshape(n, -1)
        wts = wts.transpose(0, 1).reshape(n, -1).to(layer.table.dtype)
        return F.embedding_bag(idx, layer.table, per_sample_weights=wts, mode="sum")

    def evaluate(self, points, layers: Sequence[str] = (), details: bool = False) -> FieldSample:
        """Evaluate at points (N, 3) world metres (numpy or torch). Returns float32 dist, bool valid and the
        requested layers (N, C) in each layer's dtype. Differentiable with respect to torch points."""
        for name in layers:
            if name not in self._layers:
                raise KeyError(f"unknown layer {name!r}; have {self.layer_names}")
        pts = torch.as_tensor(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {tuple(pts.shape)}")
        pts = pts.to(self.device, torch.float32)
        n = pts.shape[0]
        step = max(1, self.chunk_points)
        if torch.is_grad_enabled() and pts.requires_grad:
            parts = [self._chunk(pts[s:s + step], layers, details) for s in range(0, n, step)]
            if not parts:
                parts = [self._chunk(pts, layers, details)]
            return FieldSample(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]),
                               {name: torch.cat([p[2][name] for p in parts]) for name in layers},
                               torch.cat([p[3][0] for p in parts]) if details else None,
                               torch.cat([p[3][1] for p in parts]) if details else None)
        # Without autograd the outputs are filled in place, so peak memory is one output plus one chunk.
        dev = self.device
        dist = torch.empty(n, dtype=torch.float32, device=dev)
        valid = torch.empty(n, dtype=torch.bool, device=dev)
        occ = torch.empty(n, dtype=torch.bool, device=dev) if details else None
        closest = torch.empty(n, dtype=torch.float32, device=dev) if details else None
        out = {name: torch.empty(n, self.layer_channels(name), dtype=self._layers[name].table.dtype, device=dev)
               for name in layers}
        for s in range(0, n, step):
            self.check_stop()
            d, ok, vals, extra = self._chunk(pts[s:s + step], layers, details)
            dist[s:s + step] = d
            valid[s:s + step] = ok
            if details:
                occ[s:s + step], closest[s:s + step] = extra
            for name in layers:
                out[name][s:s + step] = vals[name]
        return FieldSample(dist, valid, out, occ, closest)

    def snap_to_surface(self, points) -> tuple[torch.Tensor, torch.Tensor]:
        """Move each point (N, 3) along the ray of the valid view that sees it nearest a surface onto that
        view's depth there: x' = c_i + (x − c_i) · r'_i / r_i, c_i the camera centre. Returns the moved
        points (N, 3), a mask (N,) of points some view could snap (others are returned unchanged) and the
        index (N,) of the view used."""
        pts = torch.as_tensor(points).to(self.device, torch.float32)
        out = pts.clone()
        ok_all = torch.zeros(pts.shape[0], dtype=torch.bool, device=self.device)
        view_all = torch.zeros(pts.shape[0], dtype=torch.long, device=self.device)
        centres = -torch.einsum("kji,kj->ki", self._rot, self._trans)  # camera centres in world, (K, 3)
        step = max(1, self.chunk_points)
        for s in range(0, pts.shape[0], step):
            p = pts[s:s + step]
            z, u, v, inside = self._project(p)
            idx = (self._depth_offsets[:, None] + torch.round(v).long() * self._img_w_long[:, None]
                   + torch.round(u).long())
            r = self._depth_flat[idx]
            d = r - z
            vis = inside & (r > 0) & (d > -self.mu)
            score = torch.where(vis, d.abs(), torch.full_like(d, float("inf")))
            best = score.argmin(0)
            ok = vis.any(0)
            cols = torch.arange(p.shape[0], device=self.device)
            ratio = r[best, cols] / z[best, cols].clamp(min=1e-9)
            c = centres[best]
            moved = c + (p - c) * ratio[:, None]
            out[s:s + step] = torch.where(ok[:, None], moved, p)
            ok_all[s:s + step] = ok
            view_all[s:s + step] = best
        return out, ok_all, view_all

    def sample_in_view(self, name: str, points, view_index) -> torch.Tensor:
        """Layer `name` of one view per point, bilinear at the point's projection: points (N, 3) world metres,
        view_index (N,) → (N, C); zeros where the point does not project into that view."""
        pts = torch.as_tensor(points).to(self.device, torch.float32)
        views = torch.as_tensor(view_index, dtype=torch.long, device=self.device)
        layer = self._layers[name]
        out = torch.empty(pts.shape[0], layer.table.shape[1], dtype=layer.table.dtype, device=self.device)
        step = max(1, self.chunk_points)
        for s in range(0, pts.shape[0], step):
            _, u, v, inside = self._project(pts[s:s + step])
            coef = F.one_hot(views[s:s + step], self.num_views).T.to(u.dtype) * inside.to(u.dtype)
            out[s:s + step] = self._sample_layer(layer, u, v, coef)
        return out

    def distance(self, points) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.evaluate(points)
        return s.dist, s.valid


def labels_to_probs(label_map: np.ndarray, num_instances: int) -> np.ndarray:
    """Label map (H, W) with 0 = background → one-hot probabilities (H, W, num_instances + 1) float32."""
    lm = np.asarray(label_map)
    if lm.ndim != 2:
        raise ValueError(f"label map must be (H, W), got {lm.shape}")
    if lm.size and (lm.min() < 0 or lm.max() > num_instances):
        raise ValueError(f"labels must lie in 0..{num_instances}, got {lm.min()}..{lm.max()}")
    return np.eye(num_instances + 1, dtype=np.float32)[lm]
