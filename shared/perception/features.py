"""Dense image descriptors: `extract(rgb) -> FeatureResult`, backends keyed by `type`.

- `daisy` (default, no weights): DAISY-style descriptors (Tola, Lepetit & Fua, PAMI 2010): gradient
  orientation maps smoothed by Gaussians that grow with the distance from the centre, read on rings
  around each cell, normalised per histogram and overall, plus a little chroma. Built for dense
  matching between views; it finds the same surface point in another view of the same scene, but it is
  NOT semantic and will not match a part across different instances (a mug handle on another mug) the
  way DINOv2 features do.
- `classical` (no weights, superseded): CIE Lab colour plus oriented-gradient energy and
  difference-of-Gaussians at each pixel alone, 33 channels. It matches far worse than `daisy` and is
  slower; even a DAISY of its size (`orientations=4, rings=2, ring_points=4`: 38 channels) beats it
  (README, Perception). Registered only so that configurations and code that name it keep working.
- `dinov2`: transformers' Dinov2Model from a local Hugging Face-format directory.

Map contract (every backend): a map of h × w cells covers the image with corners aligned. Cell (i, j)
describes image pixel u = j·(W − 1)/(w − 1), v = i·(H − 1)/(h − 1) (pixel centres at integers, as the
fusion core and `shared.core.correspondence.cell_pixels` read it), and `scale` = (W − 1)/(w − 1).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch


@dataclass
class FeatureResult:
    """feats (h, w, C) (float32, or the model dtype as float16); scale = image pixels per map cell
    horizontally, (W − 1)/(w − 1): cell (i, j) describes pixel (j·(W − 1)/(w − 1), i·(H − 1)/(h − 1)),
    corners aligned, as the fusion core and `cell_pixels` expect."""

    feats: np.ndarray
    scale: float
    backend: str


def _check_rgb(rgb) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if rgb.shape[0] < 16 or rgb.shape[1] < 16:
        raise ValueError(f"image {rgb.shape[:2]} is too small (16×16 at least)")
    return rgb


def aligned_grid(h_img: int, w_img: int, stride: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of a corners-aligned map about `stride` pixels apart: columns (w,) from 0 to
    W − 1 and rows (h,) from 0 to H − 1, w = (W − 1) // stride + 1 (likewise h). The spacing is exactly
    (W − 1)/(w − 1), in general not an integer, so backends sample at these fractional positions rather
    than at rounded pixels (that rounding would misplace cells by up to half a pixel)."""
    cols = np.linspace(0.0, w_img - 1, int((w_img - 1) // stride) + 1)
    rows = np.linspace(0.0, h_img - 1, int((h_img - 1) // stride) + 1)
    return rows, cols


def _sample_at(img: np.ndarray, mx: np.ndarray, my: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Bilinear samples of img (H, W[, C]) float32 at pixel coordinates mx, my (same shape); off the image
    the nearest edge value. For DAISY's outer rings that matters: with zeros instead, a point near the edge
    of one view and well inside the other gets two different descriptors (−6 points of accuracy on
    7-Scenes, where a 40-pixel border band is 30 % of the image)."""
    return cv2.remap(img, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR, dst=out,
                     borderMode=cv2.BORDER_REPLICATE)


def _scale(w_img: int, w_map: int) -> float:
    """Image pixels per map cell along x with corners aligned (a one-column map: the image width)."""
    return (w_img - 1) / (w_map - 1) if w_map > 1 else float(w_img)


class FeatureBackend(abc.ABC):
    name = "base"

    @abc.abstractmethod
    def extract(self, rgb: np.ndarray) -> FeatureResult:
        """Descriptors of one RGB uint8 image (H, W, 3)."""

    # Descriptors that are not rotation invariant but rotate by a known rule say so here: turned(feats,
    # angle_rad) is what feats (..., C) become when the image content turns by angle_rad about each point
    # (image axes, from +u towards +v). None: no such rule (the registration then compares them as they are).
    turned = None


class ClassicalFeatures(FeatureBackend):
    """Weight-free descriptors on a grid `stride` pixels apart. Channels: Lab colour at two blurs (6),
    oriented gradient energy in `orientations` bins at each of `scales` (orientations × len(scales)), and
    difference-of-Gaussians at each scale (len(scales)); default 6 + 24 + 3 = 33 channels."""

    name = "classical"

    def __init__(self, stride: int = 4, scales=(2.0, 4.0, 8.0), orientations: int = 8,
                 colour_weight: float = 1.0, texture_weight: float = 1.0):
        if stride < 1:
            raise ValueError("stride must be ≥ 1")
        self.stride = int(stride)
        self.scales = tuple(float(s) for s in scales)
        self.orientations = int(orientations)
        self.colour_weight = colour_weight
        self.texture_weight = texture_weight

    @property
    def channels(self) -> int:
        return 6 + self.orientations * len(self.scales) + len(self.scales)

    def extract(self, rgb: np.ndarray) -> FeatureResult:
        rgb = _check_rgb(rgb)
        h, w = rgb.shape[:2]
        lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
        lab /= np.array([100.0, 128.0, 128.0], np.float32)  # L in 0..1, a/b in about −1..1
        gray = lab[..., 0]
        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
        mag = np.sqrt(gx * gx + gy * gy)
        ang = np.mod(np.arctan2(gy, gx), np.pi)  # unsigned orientation
        bins = np.minimum((ang / np.pi * self.orientations).astype(np.int32), self.orientations - 1)
        planes = [cv2.GaussianBlur(lab, (0, 0), 1.0), cv2.GaussianBlur(lab, (0, 0), 4.0)]
        colour = np.concatenate(planes, axis=2) * self.colour_weight
        tex = []
        for s in self.scales:
            for b in range(self.orientations):
                tex.append(cv2.GaussianBlur(np.where(bins == b, mag, 0).astype(np.float32), (0, 0), s))
        for s in self.scales:
            tex.append(cv2.GaussianBlur(gray, (0, 0), s) - cv2.GaussianBlur(gray, (0, 0), 2 * s))
        texture = np.stack(tex, axis=2) * self.texture_weight * 4.0
        feats = np.concatenate([colour, texture], axis=2)
        rows, cols = aligned_grid(h, w, self.stride)
        mx, my = np.meshgrid(cols, rows)
        feats = _sample_at(np.ascontiguousarray(feats), mx, my)
        feats /= np.linalg.norm(feats, axis=2, keepdims=True) + 1e-6
        return FeatureResult(np.ascontiguousarray(feats, dtype=np.float32), _scale(w, len(cols)), self.name)


class DaisyFeatures(FeatureBackend):
    """DAISY-style dense descriptors on a corners-aligned grid about `stride` pixels apart (weight-free).

    For each cell at pixel p (see `aligned_grid`):
      1. `orientations` maps G_o = max(∂I/∂o, 0), the positive part of the grey image's derivative along
         direction o (signed, o = 2πk/orientations), after a light blur of σ = `presmooth` pixels;
      2. each map smoothed by Gaussians σ_q = radius·q/(2·rings), q = 1..rings (pixels);
      3. histograms (one value per orientation) read bilinearly at p from σ_1, and at `ring_points`
         points on each ring of radius radius·q/rings around p from σ_q: the outer, coarser samples
         give context that survives viewpoint change, the inner ones locate;
      4. each histogram divided by its L2 norm, floored at `floor` × the image's mean histogram norm so
         that flat, textureless regions keep small histograms instead of amplified sensor noise (and a
         global change of contrast still cancels out);
      5. CIE Lab chroma (a, b, ≈ ±1) smoothed at σ_1 appended with weight `colour_weight` (it separates
         regions that gradients alone leave alike, e.g. red and black plain surfaces; chroma hardly moves
         with brightness), and the whole vector L2-normalised.

    Channels: orientations · (1 + rings · ring_points) + 2 = 202 by default, float32, unit norm, so
    feature distances lie in [0, 2] (`correspond` wants s of ~20–50 on them). The descriptor is not
    rotation invariant (rings are fixed in the image; cameras of a rig rarely roll far).

    Where the radius matters: on 7-Scenes pairs 30 frames apart, a radius of 15 pixels (DAISY's usual
    setting) finds 54 % of correspondences within 20 px, 30 pixels 64 %, 40 pixels 66 %, 60 pixels 66 %.

    Speed: after the σ = 2 presmoothing the orientation maps are built at half size, and each coarser
    smoothing runs on maps halved again while its σ stays ≥ 2 map pixels, so no step touches a
    full-size 8-channel array: ~30 ms for 480 × 640 on 2 idle CPU cores (`d3f bench descriptor`)."""

    name = "daisy"

    def __init__(self, stride: int = 4, radius: float = 40.0, rings: int = 3, ring_points: int = 8,
                 orientations: int = 8, presmooth: float = 2.0, floor: float = 0.5, colour_weight: float = 1.0):
        if stride < 1:
            raise ValueError("stride must be ≥ 1")
        if not radius > 0 or rings < 1 or ring_points < 1 or orientations < 2:
            raise ValueError("need radius > 0, rings ≥ 1, ring_points ≥ 1 and orientations ≥ 2")
        if presmooth < 0 or floor < 0 or colour_weight < 0:
            raise ValueError("presmooth, floor and colour_weight must be ≥ 0")
        self.stride = int(stride)
        self.radius = float(radius)
        self.rings = int(rings)
        self.ring_points = int(ring_points)
        self.orientations = int(orientations)
        self.presmooth = float(presmooth)
        self.floor = float(floor)
        self.colour_weight = float(colour_weight)

    @property
    def channels(self) -> int:
        return self.orientations * (1 + self.rings * self.ring_points) + 2

    def turned(self, feats: np.ndarray, angle_rad: float) -> np.ndarray:
        """feats (..., channels) as the image turned by angle_rad about each cell would give them, to the
        nearest step the layout can represent: each histogram's orientation bins shift by the turn in steps of
        2π/orientations, and each ring's points by the turn in steps of 2π/ring_points (the content at ring
        angle a moves to a + angle). Chroma and the norm do not change; exact for multiples of 45° with the
        default layout (8 orientations, 8 ring points), up to resampling."""
        feats = np.asarray(feats)
        if feats.shape[-1] != self.channels:
            raise ValueError(f"DAISY features have {self.channels} channels, got {feats.shape[-1]}")
        shift_o = int(round(angle_rad / (2 * np.pi / self.orientations))) % self.orientations
        shift_r = int(round(angle_rad / (2 * np.pi / self.ring_points))) % self.ring_points
        if not shift_o and not shift_r:
            return feats
        lead = feats.shape[:-1]
        hist = feats[..., :-2].reshape(*lead, 1 + self.rings * self.ring_points, self.orientations)
        hist = np.roll(hist, shift_o, axis=-1)
        centre, rings = hist[..., :1, :], hist[..., 1:, :].reshape(*lead, self.rings, self.ring_points,
                                                                   self.orientations)
        rings = np.roll(rings, shift_r, axis=-2).reshape(*lead, self.rings * self.ring_points, self.orientations)
        out = np.concatenate([centre, rings], axis=-2).reshape(*lead, -1)
        return np.concatenate([out, feats[..., -2:]], axis=-1)

    @property
    def sigmas(self) -> list[float]:
        """Gaussian σ (pixels) of the centre/first ring, second ring, …"""
        return [self.radius * q / (2 * self.rings) for q in range(1, self.rings + 1)]

    def _orientation_maps(self, rgb: np.ndarray) -> tuple[np.ndarray, int, float]:
        """Positive parts of the directional derivatives of the grey image (in [0, 1]) → (maps (h', w',
        orientations) float32, image pixels per map pixel (1 or 2), Gaussian variance already applied in
        image pixels²). A presmoothing of σ ≥ 2 leaves nothing a half-resolution image cannot hold
        (response e^-5 at its Nyquist frequency), so the maps are then built at half size: 4× less work on
        what is the largest array of the method."""
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * (1 / 255)
        var, factor = 0.0, 1
        if self.presmooth > 0:
            grey = cv2.GaussianBlur(grey, (0, 0), self.presmooth)
            var = self.presmooth ** 2
        if self.presmooth >= 2 and min(grey.shape) >= 32:
            grey = cv2.resize(grey, ((grey.shape[1] + 1) // 2, (grey.shape[0] + 1) // 2), interpolation=cv2.INTER_AREA)
            var += 2 ** 2 / 12  # the 2 × 2 box average
            factor = 2
        # Central differences: the presmoothing already is the derivative's regularisation.
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
        n = self.orientations
        theta = np.arange(n) * (2 * np.pi / n)
        cos, sin = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
        maps = np.empty(grey.shape + (n,), np.float32)
        half = n // 2 if n % 2 == 0 else 0
        if half:
            # Opposite directions are the same projection with the sign flipped: compute half of them.
            proj = gx[..., None] * cos[:half] + gy[..., None] * sin[:half]
            np.maximum(proj, 0, out=maps[..., :half])
            np.negative(proj, out=proj)
            np.maximum(proj, 0, out=maps[..., half:])
        else:
            np.maximum(gx[..., None] * cos + gy[..., None] * sin, 0, out=maps)
        return maps, factor, var

    def _smoothed_levels(self, maps: np.ndarray, factor: int, done_var: float,
                         image_hw: tuple[int, int]) -> list[tuple[np.ndarray, float, float]]:
        """Per σ_q: (maps smoothed to σ_q, x and y factors from image pixels to that map's pixels).
        `factor` and `done_var`: what `_orientation_maps` returned."""
        h, w = image_hw
        levels, cur = [], maps
        for sigma in self.sigmas:
            # Halve while σ stays ≥ 2 map pixels after it (its response at the new Nyquist frequency is
            # e^-20: nothing is lost) and the map keeps ≥ 16 pixels a side.
            while sigma / (2 * factor) >= 2 and min(cur.shape[:2]) >= 32:
                # A 2 × 2 box average at this factor adds variance (2·factor)²/12 in image pixels².
                cur = cv2.resize(cur, ((cur.shape[1] + 1) // 2, (cur.shape[0] + 1) // 2), interpolation=cv2.INTER_AREA)
                done_var += (2 * factor) ** 2 / 12
                factor *= 2
            add = np.sqrt(max(sigma * sigma - done_var, 0.0)) / factor
            if add > 0.1:
                cur = cv2.GaussianBlur(cur, (0, 0), add)
            done_var = max(done_var, sigma * sigma)
            levels.append((cur, cur.shape[1] / w, cur.shape[0] / h))
        return levels

    def extract(self, rgb: np.ndarray) -> FeatureResult:
        rgb = _check_rgb(rgb)
        h_img, w_img = rgb.shape[:2]
        rows, cols = aligned_grid(h_img, w_img, self.stride)
        h, w = len(rows), len(cols)
        px, py = np.meshgrid(cols, rows)  # (h, w) image pixel of every cell
        levels = self._smoothed_levels(*self._orientation_maps(rgb), (h_img, w_img))
        n_hist = 1 + self.rings * self.ring_points
        hists = np.empty((n_hist, h, w, self.orientations), np.float32)

        def read(k: int, level: int, dx: float, dy: float) -> None:
            img, fx, fy = levels[level]
            # Pixel centres: image pixel u lies at (u + 0.5)·f − 0.5 in a map of f map pixels per image pixel.
            _sample_at(img, (px + dx + 0.5) * fx - 0.5, (py + dy + 0.5) * fy - 0.5, out=hists[k])

        read(0, 0, 0.0, 0.0)
        angles = np.arange(self.ring_points) * (2 * np.pi / self.ring_points)
        for q in range(self.rings):
            r = self.radius * (q + 1) / self.rings
            for t, a in enumerate(angles):
                read(1 + q * self.ring_points + t, q, r * np.cos(a), r * np.sin(a))
        # The normalisations run in torch (views of the numpy arrays, no copies): vectorised and threaded.
        th = torch.from_numpy(hists)
        norms = torch.linalg.vector_norm(th, dim=3, keepdim=True)
        th.div_(norms.clamp_min(max(self.floor * float(norms.mean()), 1e-12)))
        feats = np.empty((h, w, self.channels), np.float32)
        tf = torch.from_numpy(feats)
        tf[..., :-2] = th.permute(1, 2, 0, 3).reshape(h, w, -1)
        # Chroma from a half-size image: at σ_1 (≥ 2 pixels for any radius ≥ 12) it holds the same.
        small = cv2.resize(rgb, ((w_img + 1) // 2, (h_img + 1) // 2), interpolation=cv2.INTER_AREA)
        lab = cv2.cvtColor(small.astype(np.float32) * (1 / 255), cv2.COLOR_RGB2LAB)[..., 1:] * (1 / 128)
        lab = cv2.GaussianBlur(np.ascontiguousarray(lab), (0, 0), max(self.sigmas[0] / 2, 0.5))
        fx, fy = small.shape[1] / w_img, small.shape[0] / h_img
        # Histograms have norm ≤ 1 each; chroma ≈ ±0.5 on strong colours, so weight 1 gives colour about
        # the pull of one histogram out of 25.
        feats[..., -2:] = self.colour_weight * _sample_at(lab, (px + 0.5) * fx - 0.5, (py + 0.5) * fy - 0.5)
        tf.div_(torch.linalg.vector_norm(tf, dim=2, keepdim=True).add_(1e-12))
        return FeatureResult(feats, _scale(w_img, w), self.name)


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DOWNLOAD_HINT = ("download it on a connected machine, e.g. `huggingface-cli download {repo} --local-dir DIR` "
                 "(or `AutoModel.from_pretrained('{repo}').save_pretrained(DIR)`), copy DIR here and pass it "
                 "as the weights directory")


def _require_weights(path, repo: str, what: str) -> Path:
    if not path:
        raise FileNotFoundError(f"{what} needs a local weights directory and none was given; "
                                + DOWNLOAD_HINT.format(repo=repo))
    p = Path(path)
    if not (p / "config.json").is_file():
        raise FileNotFoundError(f"{what} weights not found: no config.json in {p.resolve()}; "
                                + DOWNLOAD_HINT.format(repo=repo))
    return p


def _torch_dtype(name: str):
    import torch

    return {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[name]


class Dinov2Features(FeatureBackend):
    """DINOv2 patch tokens as the feature map (transformers' Dinov2Model, local weights only).

    Preprocessing as the original: RGB in [0, 1], ImageNet mean/std normalisation, the image resized so
    that the patch grid is (H / grid_divisor) × (W / grid_divisor) (default 48 × 64 for 480 × 640 at patch
    14: a 672 × 896 input). dtype float16/bfloat16 are for GPUs; on CPU float32 is used whatever is asked."""

    name = "dinov2"

    def __init__(self, weights: str | None = None, grid_divisor: int = 10, device: str = "cpu",
                 dtype: str = "float16", repo_hint: str = "facebook/dinov2-large"):
        import torch
        from transformers import Dinov2Model

        path = _require_weights(weights, repo_hint, "DINOv2")
        self.device = torch.device(device)
        self.dtype = _torch_dtype(dtype) if self.device.type == "cuda" else torch.float32
        self.model = Dinov2Model.from_pretrained(str(path), dtype=self.dtype).to(self.device).eval()
        self.patch = int(self.model.config.patch_size)
        self.grid_divisor = int(grid_divisor)
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    def grid(self, h: int, w: int) -> tuple[int, int]:
        return max(1, round(h / self.grid_divisor)), max(1, round(w / self.grid_divisor))

    def extract(self, rgb: np.ndarray) -> FeatureResult:
        import torch
        import torch.nn.functional as F

        rgb = _check_rgb(rgb)
        h, w = rgb.shape[:2]
        gh, gw = self.grid(h, w)
        x = torch.from_numpy(rgb).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        x = F.interpolate(x, size=(gh * self.patch, gw * self.patch), mode="bilinear", align_corners=False,
                          antialias=True)
        x = ((x - self._mean) / self._std).to(self.dtype)
        with torch.inference_mode():
            tokens = self.model(pixel_values=x).last_hidden_state  # (1, 1 + gh·gw, C): CLS first
        patches = tokens[0, 1:1 + gh * gw].reshape(gh, gw, -1)
        out = patches.float() if self.dtype == torch.float32 else patches.half()
        return FeatureResult(out.cpu().numpy(), (w - 1) / max(gw - 1, 1), self.name)


FEATURE_BACKENDS = {"daisy": DaisyFeatures, "classical": ClassicalFeatures, "dinov2": Dinov2Features}


def make_feature_backend(spec: dict | str) -> FeatureBackend:
    from shared.config import build_backend

    return build_backend(FEATURE_BACKENDS, spec, "feature", "daisy")
