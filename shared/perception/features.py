"""Dense image descriptors: `extract(rgb) -> FeatureResult`, backends keyed by `type`.

- `classical` (default, no weights): colour in CIE Lab plus multi-scale oriented-gradient energy and
  blob (difference-of-Gaussians) responses, each pixel's vector L2-normalised. It describes local
  appearance and texture; it is NOT semantic and will not match a part across different instances
  (a mug handle on another mug) the way DINOv2 features do.
- `dinov2`: transformers' Dinov2Model from a local Hugging Face-format directory.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass
class FeatureResult:
    """feats (h, w, C) (float32, or the model dtype as float16); scale = image pixels per map cell
    (the map samples the image with corners aligned, as the fusion core expects)."""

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


class FeatureBackend(abc.ABC):
    name = "base"

    @abc.abstractmethod
    def extract(self, rgb: np.ndarray) -> FeatureResult:
        """Descriptors of one RGB uint8 image (H, W, 3)."""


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
        # Sample on the grid whose corner cells sit on the image's corner pixels (align_corners).
        rows = np.linspace(0, h - 1, (h - 1) // self.stride + 1).round().astype(int)
        cols = np.linspace(0, w - 1, (w - 1) // self.stride + 1).round().astype(int)
        feats = feats[rows][:, cols]
        feats /= np.linalg.norm(feats, axis=2, keepdims=True) + 1e-6
        return FeatureResult(np.ascontiguousarray(feats, dtype=np.float32), (w - 1) / (len(cols) - 1), self.name)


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


FEATURE_BACKENDS = {"classical": ClassicalFeatures, "dinov2": Dinov2Features}


def make_feature_backend(spec: dict | str) -> FeatureBackend:
    from shared.config import build_backend

    return build_backend(FEATURE_BACKENDS, spec, "feature", "classical")
