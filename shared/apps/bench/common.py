"""What every benchmark shares: time and peak memory of a step (`measure`: the rise of the process's resident
high-water mark, VmHWM, reset through /proc/self/clear_refs, above its resident size before the step), the
synthetic scene and its query points, and the original's way of evaluating fused features (the baseline)."""

from __future__ import annotations

import gc
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from shared.core.constants import DEFAULT_MU_M
from shared.core.fusion import View


log = logging.getLogger(__name__)

PIPELINE_RIG = "bench"  # the rig of every message the benchmarks publish


# -- memory ------------------------------------------------------------------------------------------------
def _status_kb(field_name: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def measure(fn, repeats: int = 3):
    """Run fn `repeats` times: (best seconds, peak extra resident MiB of one run or None, last result)."""
    best, peak, result = float("inf"), None, None
    for _ in range(repeats):
        result = None
        gc.collect()
        reset = False
        try:
            Path("/proc/self/clear_refs").write_text("5")
            reset = True
        except OSError:
            pass
        before = _status_kb("VmRSS")
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
        hwm = _status_kb("VmHWM")
        if reset and before is not None and hwm is not None:
            extra = max(0, hwm - before) / 1024
            peak = extra if peak is None else max(peak, extra)
    return best, peak, result


# -- the original's way of evaluating features ---------------------------------------------------------------
def baseline_fused_features(points: torch.Tensor, views: list[View], feats_chw: list[torch.Tensor],
                            mu: float = DEFAULT_MU_M, delta: float = 1e-6):
    """Eq. 3–7 as the original evaluates them: per view, `grid_sample` on u/(W−1)·2−1 with align_corners=True
    and zero padding (depth nearest, so a view counts where the rounded pixel is in the image; a (1, C, h, w)
    fp32 map bilinear), every view's (N, C) result stacked before the weighted sum. Points (N, 3) world
    metres; feats_chw per view (C, h, w). Returns dist (N,) metres, valid (N,), feats (N, C)."""
    dists, vis, wts, sampled = [], [], [], []
    for view, fmap in zip(views, feats_chw):
        w2c = torch.as_tensor(view.world_to_camera, dtype=torch.float32)
        k = torch.as_tensor(view.intrinsics, dtype=torch.float32)
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        # The original's guard against dividing by ~0; points behind the camera are dropped below (the
        # original keeps them, point-mirrored onto the image), as DESIGN.md states and the project does.
        uvw = cam @ k.T
        z_div = torch.where(z.abs() < 1e-4, torch.full_like(z, 1e-3), z)
        u = uvw[:, 0] / z_div
        v = uvw[:, 1] / z_div
        hgt, wid = view.depth_m.shape
        grid = torch.stack([u / (wid - 1) * 2 - 1, v / (hgt - 1) * 2 - 1], dim=-1)[None, None]
        depth = torch.as_tensor(view.depth_m, dtype=torch.float32)[None, None]
        # Off the image the zero padding reads depth 0, so no separate in-image test is needed.
        r = F.grid_sample(depth, grid, mode="nearest", padding_mode="zeros", align_corners=True)[0, 0, 0]
        d = r - z
        ok = (z >= 1e-4) & (r > 0) & (d > -mu)
        dists.append(d.clamp(-mu, mu))
        vis.append(ok.float())
        wts.append(torch.exp(torch.clamp(mu - d.abs(), max=0) / mu))
        sampled.append(F.grid_sample(fmap[None], grid, mode="bilinear", padding_mode="zeros",
                                     align_corners=True)[0, :, 0].T)
    vis_t = torch.stack(vis)
    denom = delta + vis_t.sum(0)
    dist = (torch.stack(dists) * vis_t).sum(0) / denom
    stacked = torch.stack(sampled)  # (K, N, C): the intermediate the project's path avoids
    feats = (stacked * (vis_t * torch.stack(wts))[..., None]).sum(0) / denom[:, None]
    return dist, vis_t.sum(0) > 0, feats


# -- scenes --------------------------------------------------------------------------------------------------
def bench_scene(seed: int = 0):
    from shared.core.synth import SynthScene

    scene = SynthScene.random(seed, 3)
    views, segs = scene.views()
    return scene, views, segs


def query_points(views: list[View], n: int, seed: int = 0) -> torch.Tensor:
    """n points near observed surfaces (surface samples plus up to ±3 cm noise), world metres."""
    from shared.apps.workflows import surface_points

    rng = np.random.default_rng(seed)
    surf = surface_points(views, stride=2)
    pts = surf[rng.choice(len(surf), n)] + rng.uniform(-0.03, 0.03, (n, 3)).astype(np.float32)
    return torch.from_numpy(pts.astype(np.float32))
