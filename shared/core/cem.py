"""The cross-entropy method: the sampling optimiser of the MPC (paper Sec. 3.5)."""

from __future__ import annotations

import numpy as np


def cem(cost_fn, mean: np.ndarray, std: np.ndarray, samples: int = 64, iterations: int = 4,
        elite_fraction: float = 0.15, lower: np.ndarray | None = None, upper: np.ndarray | None = None,
        rng: np.random.Generator | None = None, extra: np.ndarray | None = None):
    """Cross-entropy method: Gaussian samples (samples, D) around mean (D,) with std (D,), clipped to
    [lower, upper]; the elite fraction refits the Gaussian, each iteration. cost_fn maps (B, D) → (B,).
    `extra` (E, D) candidates are evaluated in the first iteration too (e.g. an analytic initialisation),
    and the best candidate ever seen is kept. Returns (best x (D,), best cost, every candidate (K, D) and
    its cost (K,), sorted by cost)."""
    rng = rng or np.random.default_rng(0)
    mean, std = np.asarray(mean, float).copy(), np.asarray(std, float).copy()
    n_elite = max(2, int(round(samples * elite_fraction)))
    seen_x, seen_c = [], []
    for it in range(iterations):
        x = mean + rng.standard_normal((samples, len(mean))) * std
        x[0] = mean  # the current mean is always a candidate
        if it == 0 and extra is not None:
            x = np.vstack([np.atleast_2d(extra), x])
        if lower is not None or upper is not None:
            x = np.clip(x, lower, upper)
        c = np.asarray(cost_fn(x), float)
        seen_x.append(x)
        seen_c.append(c)
        elite = x[np.argsort(c)[:n_elite]]
        mean = elite.mean(0)
        std = np.maximum(elite.std(0), 1e-6)  # a floor keeps sampling alive where elites agree
    allx, allc = np.vstack(seen_x), np.concatenate(seen_c)
    order = np.argsort(allc, kind="stable")
    return allx[order[0]], float(allc[order[0]]), allx[order], allc[order]
