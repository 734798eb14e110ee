"""PCA of descriptors to RGB, fitted once and reusable (saved as .npz)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.files import save_npz


@dataclass
class FeaturePCA:
    """Projection of C-dim features onto 3 principal components, scaled to [0, 1] by the fit's 1–99 %
    percentiles. mean (C,), components (3, C), lo/hi (3,)."""

    mean: np.ndarray
    components: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, feats: np.ndarray, max_samples: int = 100_000, seed: int = 0) -> "FeaturePCA":
        x = np.asarray(feats, dtype=np.float64).reshape(-1, np.shape(feats)[-1])
        x = x[np.isfinite(x).all(1)]
        if x.shape[0] < 3:
            raise ValueError("PCA needs at least 3 finite feature vectors")
        if x.shape[0] > max_samples:
            x = x[np.random.default_rng(seed).choice(x.shape[0], max_samples, replace=False)]
        mean = x.mean(0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        comps = np.zeros((3, x.shape[1]))
        comps[: min(3, vt.shape[0])] = vt[:3]
        # Fix each component's sign so that refits on similar data give similar colours.
        signs = np.sign(comps[np.arange(3), np.abs(comps).argmax(1)])
        comps *= np.where(signs == 0, 1, signs)[:, None]
        proj = (x - mean) @ comps.T
        lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
        return cls(mean, comps, lo, np.where(hi - lo < 1e-12, lo + 1, hi))

    def transform(self, feats: np.ndarray) -> np.ndarray:
        """feats (..., C) → RGB (..., 3) float in [0, 1]."""
        x = np.asarray(feats, dtype=np.float64)
        if x.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"features have {x.shape[-1]} channels, the PCA was fitted on {self.mean.shape[0]}")
        proj = (x - self.mean) @ self.components.T
        return np.clip((proj - self.lo) / (self.hi - self.lo), 0, 1)

    def save(self, path: str | Path) -> Path:
        """Write the fit as .npz (atomically; ".npz" appended when missing); returns the path written."""
        return save_npz(path, mean=self.mean, components=self.components, lo=self.lo, hi=self.hi)

    @classmethod
    def load(cls, path: str | Path) -> "FeaturePCA":
        with np.load(path, allow_pickle=False) as z:
            return cls(z["mean"], z["components"], z["lo"], z["hi"])
