"""Multi-view fusion of the D³Fields implicit field (paper Eq. 3–7), pure torch.

Conventions (those of the original implementation, which samples with `grid_sample(align_corners=True,
padding_mode="zeros")` on the grid g = u/(W−1)·2−1, v/(H−1)·2−1):
- A point x (world frame, metres) is taken into camera i by the world→camera extrinsics T_i; r_i is its z.
  The view can count only when z ≥ 1e-4 m (the original rejects |z| < 1e-4; behind the camera is rejected
  too, which the original's projection does not do).
- Pixel convention: column i / row j has its centre at (u, v) = (i, j), like cx, cy.
- Depth is sampled nearest: at the pixel round(u), round(v), rounded half to even after grid_sample's own
  round trip through g, so the point is inside the image when those lie in [0, W−1] × [0, H−1], i.e.
  u ∈ [−0.5, W−0.5) up to how exact halves round. Outside, the depth is 0 and the view does not count.
- Maps (colour, features, masks) are sampled bilinearly on g, their corner cells aligned to the image's
  corner pixels whatever the map's resolution, and corner taps that fall outside the map contribute 0
  (zero padding, not clamping): in the half-pixel band around the image a map fades towards 0.
- View i is valid for x when its depth there is > 0, x projects into it, and d_i = r'_i − r_i > −μ.
- d = Σ v_i clamp(d_i, ±μ) / (δ + Σ v_i); layers f = Σ v_i w_i f_i / (δ + Σ v_i), with
  w_i = exp(min(μ − |d_i|, 0) / μ).

The fast path gathers the four bilinear corners of every valid view from channel-last tables with one
weighted `embedding_bag` per chunk of points, so no (views × points × channels) intermediate is ever built.
Window layers (`add_window_layer`) keep each view's map as given, or only the window of it that is not zero, and
gather from it directly: no table is built, which suits maps sampled at few points (descriptors at keypoints)
or mostly zero (instance masks dilated around their objects).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

# Layers are built from decoded messages, whose arrays view the read-only payload: `add_layer` wraps them
# without a copy and only reads them (into its table), so torch's warning about non-writable arrays is noise.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable", category=UserWarning)

from shared.core.constants import DEFAULT_DELTA, DEFAULT_MU_M  # noqa: F401 (re-exported)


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
    table: torch.Tensor  # (Σ (h_k+2b_k)·(w_k+2b_k), C), channel-last, each view's map inside b_k cells of zeros
    offsets: torch.Tensor  # (K, 1) long, first row of each view's bordered map
    half: torch.Tensor  # (K, 2) float ((h_k − 1)/2, (w_k − 1)/2): grid_sample's un-normalisation factors
    border: torch.Tensor  # (K, 1) float b_k
    stride: torch.Tensor  # (K, 1) long w_k + 2b_k, rows of the bordered map

    @property
    def dtype(self) -> torch.dtype:
        return self.table.dtype

    @property
    def channels(self) -> int:
        return int(self.table.shape[1])


@dataclass
class _WindowLayer:
    origins: torch.Tensor  # (K, 2) long (row, col) of each window's first cell in its map
    size: torch.Tensor  # (K, 2) long (h_k, w_k) of each window
    half: torch.Tensor  # (K, 2) float ((H_k − 1)/2, (W_k − 1)/2) of the whole maps: grid_sample's factors
    dtype: torch.dtype  # what sampling returns
    channels: int
    scale: float  # a factor on the windows' values (applied to the table, or after gathering)
    # Tabled: the windows one after another in one table (Σ h_k·w_k + 1, C) of `dtype`, the last row zero, taps
    # outside a window reading it. Untabled: each view's window (h_k, w_k, C) as given, gathered per view.
    table: torch.Tensor | None = None
    offsets: torch.Tensor | None = None  # (K, 1) long, first row of each window in the table
    windows: list | None = None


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
        self._img_hw_m1 = self._img_hw - 1  # (K, 2) H − 1, W − 1: the grid's scale
        self._img_hw_half = self._img_hw_m1 / 2  # grid_sample's un-normalisation factor (exact)
        # The original divides by the Python int W − 1. Torch does that as a true division on the CPU but, on
        # CUDA, as a product with the float32 reciprocal computed on the host, which rounds differently at
        # exact half pixels; the grid is computed the way the original's device computes it.
        self._grid_by_reciprocal = self.device.type == "cuda"
        self._img_hw_inv = (1 / torch.tensor(hw, dtype=torch.float32).sub(1)).to(dev)  # (K, 2)
        sizes = [h * w for h, w in hw]
        self._depth_offsets = torch.tensor(np.cumsum([0] + sizes[:-1]), dtype=torch.long, device=dev)
        self._img_w_long = torch.tensor([w for _, w in hw], dtype=torch.long, device=dev)
        # row·W + col is an exact float32 integer while a view has at most 2^24 pixels: one index op fewer.
        self._flat_in_float = max(sizes) <= 2 ** 24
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
        tensors, offsets, sizes, channels, start = [], [], [], None, 0
        for i, m in enumerate(maps):
            # Decoded messages hold read-only buffers: wrapped as they are (no copy), only read below.
            t = torch.from_numpy(m) if isinstance(m, np.ndarray) and not m.flags.writeable else torch.as_tensor(m)
            if t.ndim != 3:
                raise ValueError(f"layer {name}, view {i}: map must be (h, w, C), got {tuple(t.shape)}")
            h, w, c = t.shape
            if channels is None:
                channels = c
            elif c != channels:
                raise ValueError(f"layer {name}, view {i}: {c} channels, view 0 has {channels}")
            if h < 1 or w < 1:
                raise ValueError(f"layer {name}, view {i}: empty map")
            # Each map sits inside a border of b zero cells: bilinear taps that fall off the map read 0, which
            # is grid_sample's zero padding, without a per-tap bounds test. A point inside the image lies at most
            # half an image pixel, s/2 map cells, off the map (s map cells per image pixel), so b > s/2 keeps both
            # taps of every such point in the bordered map (b = 1 unless the map is finer than half the image).
            img_h, img_w = self.views[i].depth_m.shape
            scale = max((h - 1) / (img_h - 1), (w - 1) / (img_w - 1))
            b = 1 + int(scale / 2 + 0.01)
            tensors.append(t)
            offsets.append(start)
            sizes.append((h, w, b))
            start += (h + 2 * b) * (w + 2 * b)
        # Every cell is written once: the map inside, zeros in its border (not a zeroed table written over).
        table = torch.empty(start, channels, dtype=dtype, device=self.device)
        for t, off, (h, w, b) in zip(tensors, offsets, sizes):
            block = table[off:off + (h + 2 * b) * (w + 2 * b)].view(h + 2 * b, w + 2 * b, channels)
            block[:b] = 0
            block[b + h:] = 0
            block[b:b + h, :b] = 0
            block[b:b + h, b + w:] = 0
            block[b:b + h, b:b + w] = t
        dev = self.device
        self._layers[name] = _Layer(
            table, torch.tensor(offsets, dtype=torch.long, device=dev)[:, None],
            torch.tensor([((h - 1) / 2, (w - 1) / 2) for h, w, _ in sizes], dtype=torch.float32, device=dev),
            torch.tensor([[b] for _, _, b in sizes], dtype=torch.float32, device=dev),
            torch.tensor([[w + 2 * b] for _, w, b in sizes], dtype=torch.long, device=dev))

    def add_window_layer(self, name: str, windows: Sequence, origins=None, map_shapes=None,
                         dtype: torch.dtype = torch.float32, tabled: bool = True, scale: float = 1.0) -> None:
        """Register per-view maps that are zero outside one window each.

        windows: per view (h_k, w_k, C), numpy or torch, any float dtype; origins: per view (row, col) of the
        window's first cell in its map (default (0, 0)); map_shapes: per view (H_k, W_k) of the whole map
        (default: the window itself, i.e. the window is the map). The whole map is sampled like `add_layer`'s
        maps (bilinear on the image grid, corner cells at the corner pixels, zero padding) and reads 0 outside
        its window; sampling returns `dtype`. Tabled, the windows are copied into one table (as `add_layer`,
        but only the windows: cheap for masks that are zero away from their objects). Untabled, they are kept
        as given (no copy on the CPU) and gathered per view in float32: for maps sampled at few points, such
        as descriptors at the keypoints. `scale`: a factor on the maps' values (1/255 for 8-bit colour).
        """
        if len(windows) != self.num_views:
            raise ValueError(f"layer {name}: {len(windows)} windows for {self.num_views} views")
        origins = [(0, 0)] * self.num_views if origins is None else [tuple(int(x) for x in o) for o in origins]
        tensors, shapes, channels = [], [], None
        for i, m in enumerate(windows):
            t = torch.from_numpy(m) if isinstance(m, np.ndarray) and not m.flags.writeable else torch.as_tensor(m)
            if t.ndim != 3:
                raise ValueError(f"layer {name}, view {i}: window must be (h, w, C), got {tuple(t.shape)}")
            if channels is None:
                channels = int(t.shape[2])
            elif t.shape[2] != channels:
                raise ValueError(f"layer {name}, view {i}: {t.shape[2]} channels, view 0 has {channels}")
            full = tuple(t.shape[:2]) if map_shapes is None else tuple(int(x) for x in map_shapes[i])
            r0, c0 = origins[i]
            if min(full) < 1 or r0 < 0 or c0 < 0 or r0 + t.shape[0] > full[0] or c0 + t.shape[1] > full[1]:
                raise ValueError(f"layer {name}, view {i}: window {tuple(t.shape[:2])} at {origins[i]} does not "
                                 f"fit its map {full}")
            tensors.append(t)
            shapes.append(full)
        dev = self.device
        layer = _WindowLayer(torch.tensor(origins, dtype=torch.long, device=dev),
                             torch.tensor([tuple(t.shape[:2]) for t in tensors], dtype=torch.long, device=dev),
                             torch.tensor([((h - 1) / 2, (w - 1) / 2) for h, w in shapes], dtype=torch.float32,
                                          device=dev), dtype, channels, float(scale))
        if tabled:
            sizes = [t.shape[0] * t.shape[1] for t in tensors]
            table = torch.empty(sum(sizes) + 1, channels, dtype=dtype, device=dev)
            start = 0
            for t, n in zip(tensors, sizes):
                table[start:start + n] = t.reshape(n, channels)
                start += n
            if scale != 1.0:
                table.mul_(scale)
            table[-1] = 0
            layer.table = table
            layer.offsets = torch.tensor(np.cumsum([0] + sizes[:-1]), dtype=torch.long, device=dev)[:, None]
        else:
            layer.windows = [t.to(dev) for t in tensors]
        self._layers[name] = layer

    @property
    def layer_names(self) -> list[str]:
        return list(self._layers)

    def layer_channels(self, name: str) -> int:
        return self._layers[name].channels

    # -- evaluation ---------------------------------------------------------------------------------------
    def _project(self, pts: torch.Tensor):
        """pts (n, 3) world metres → camera z (K, n) metres; the grid gx, gy (K, n) = u/(W−1)·2−1,
        v/(H−1)·2−1 (−1 and 1 at the corner pixels' centres; meaningful only where inside, see
        `_grid_inside`); the in-image mask (K, n); the flat index (K, n) of the nearest depth pixel (0 where
        outside)."""
        cam = torch.einsum("kij,nj->kni", self._rot, pts) + self._trans[:, None, :]
        z = cam[..., 2]
        in_front = z >= 1e-4
        z_safe = torch.where(in_front, z, torch.ones_like(z))
        k = self._intr
        x = cam[..., 0] / z_safe
        y = cam[..., 1] / z_safe
        u = k[:, 0, 0, None] * x + k[:, 0, 1, None] * y + k[:, 0, 2, None]
        v = k[:, 1, 1, None] * y + k[:, 1, 2, None]
        # The original's grid, then grid_sample's un-normalisation and nearest rounding (half to even), op for
        # op in float32: whether a point at exactly half a pixel off the image is kept depends on the rounding
        # error of that round trip, so it is reproduced rather than simplified to round(u).
        if self._grid_by_reciprocal:
            gx = u * self._img_hw_inv[:, 1, None] * 2 - 1
            gy = v * self._img_hw_inv[:, 0, None] * 2 - 1
        else:
            gx = u / self._img_hw_m1[:, 1, None] * 2 - 1
            gy = v / self._img_hw_m1[:, 0, None] * 2 - 1
        half_w = self._img_hw_half[:, 1, None]
        half_h = self._img_hw_half[:, 0, None]
        col = torch.round((gx + 1) * half_w)
        row = torch.round((gy + 1) * half_h)
        # 0 ≤ col ≤ W − 1 as |col − (W−1)/2| ≤ (W−1)/2: exact for these integers, and false for NaN.
        inside = in_front & ((col - half_w).abs() <= half_w) & ((row - half_h).abs() <= half_h)
        if self._flat_in_float:
            flat = torch.where(inside, row * self._img_hw[:, 1, None] + col, 0.0).long()
        else:
            flat = (torch.where(inside, row, 0.0).long() * self._img_w_long[:, None]
                    + torch.where(inside, col, 0.0).long())
        return z, gx, gy, inside, flat + self._depth_offsets[:, None]

    @staticmethod
    def _grid_inside(gx, gy, inside):
        """The grid (K, n) with points outside the image moved to its centre: their layer taps, weighted 0,
        must still index the tables."""
        return torch.where(inside, gx, 0.0), torch.where(inside, gy, 0.0)

    def _chunk(self, pts: torch.Tensor, layers: Sequence[str], want_details: bool):
        z, gx, gy, inside, idx = self._project(pts)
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
            gx, gy = self._grid_inside(gx, gy, inside)
            for name in layers:
                out[name] = self._sample_layer(self._layers[name], gx, gy, coef)
        return dist, valid, out, details

    def _sample_layer(self, layer, gx, gy, coef) -> torch.Tensor:
        """Bilinear samples of `layer` on the grid gx, gy (K, n) (see `_project`), weighted per view by
        coef (K, n) and summed over views: (n, C). Like grid_sample(align_corners=True, padding_mode="zeros")."""
        if isinstance(layer, _WindowLayer):
            return self._sample_windows(layer, gx, gy, coef)
        # Map coordinates as grid_sample un-normalises them, shifted by the border into the bordered map. Worked
        # point-major ((n, K) views of the (K, n) inputs): the (n, K, 4) taps come out in the layout embedding_bag
        # reads, with no transposing copy.
        gx, gy, coef = gx.T, gy.T, coef.T
        x = (gx + 1) * layer.half[:, 1] + layer.border[:, 0]
        y = (gy + 1) * layer.half[:, 0] + layer.border[:, 0]
        x0 = torch.floor(x)
        y0 = torch.floor(y)
        fx = x - x0
        fy = y - y0
        row = layer.stride[:, 0]
        i00 = layer.offsets[:, 0] + y0.long() * row + x0.long()
        idx = torch.stack([i00, i00 + 1, i00 + row, i00 + row + 1], dim=-1)  # (n, K, 4)
        ax = fx * coef
        bx = coef - ax
        ry = 1 - fy
        wts = torch.stack([bx * ry, ax * ry, bx * fy, ax * fy], dim=-1)
        n = gx.shape[0]
        idx = idx.view(n, -1)
        wts = wts.view(n, -1).to(layer.table.dtype)
        return F.embedding_bag(idx, layer.table, per_sample_weights=wts, mode="sum")

    @staticmethod
    def _sample_windows(layer: _WindowLayer, gx, gy, coef) -> torch.Tensor:
        """`_sample_layer` for a window layer: the four taps of every view weighted as `_sample_layer` weights
        them; taps outside a window read 0 (the map is zero there, and outside the map). Worked point-major
        ((n, K) views of the (K, n) inputs), so the (n, K, 4) taps are built in the layout the gather reads."""
        gx, gy, coef = gx.T, gy.T, coef.T
        x = (gx + 1) * layer.half[:, 1]
        y = (gy + 1) * layer.half[:, 0]
        x0 = torch.floor(x)
        y0 = torch.floor(y)
        fx = x - x0
        fy = y - y0
        ax = fx * coef
        bx = coef - ax
        ry = 1 - fy
        wts = torch.stack([bx * ry, ax * ry, bx * fy, ax * fy], dim=-1)  # (n, K, 4)
        col = x0.long() - layer.origins[:, 1]
        row = y0.long() - layer.origins[:, 0]
        h, w = layer.size[:, 0, None], layer.size[:, 1, None]
        cols = torch.stack([col, col + 1, col, col + 1], dim=-1)
        rows = torch.stack([row, row, row + 1, row + 1], dim=-1)
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        local = rows * w + cols
        n = gx.shape[0]
        if layer.table is not None:
            idx = torch.where(ok, local + layer.offsets.view(1, -1, 1),
                              layer.table.shape[0] - 1)
            return F.embedding_bag(idx.view(n, -1), layer.table, per_sample_weights=wts.view(n, -1).to(
                layer.table.dtype), mode="sum")
        out = torch.zeros(n, layer.channels, dtype=torch.float32, device=gx.device)
        wts = torch.where(ok, wts, 0.0)
        for k, win in enumerate(layer.windows):
            flat = win.reshape(-1, layer.channels)
            taps = flat[torch.where(ok[:, k], local[:, k], 0).reshape(-1)].to(torch.float32).view(n, 4, layer.channels)
            out += (taps * wts[:, k, :, None]).sum(1)
        if layer.scale != 1.0:
            out *= layer.scale
        return out.to(layer.dtype)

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
        out = {name: torch.empty(n, self.layer_channels(name), dtype=self._layers[name].dtype, device=dev)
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
            z, _, _, inside, idx = self._project(p)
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
        out = torch.empty(pts.shape[0], layer.channels, dtype=layer.dtype, device=self.device)
        step = max(1, self.chunk_points)
        for s in range(0, pts.shape[0], step):
            _, gx, gy, inside, _ = self._project(pts[s:s + step])
            gx, gy = self._grid_inside(gx, gy, inside)
            coef = F.one_hot(views[s:s + step], self.num_views).T.to(gx.dtype) * inside.to(gx.dtype)
            out[s:s + step] = self._sample_layer(layer, gx, gy, coef)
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
    # One comparison per channel into a zeroed array: about half the time of gathering rows of an identity.
    out = np.zeros(lm.shape + (num_instances + 1,), np.float32)
    for k in range(num_instances + 1):
        out[..., k] = lm == k
    return out
