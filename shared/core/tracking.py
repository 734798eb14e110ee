"""Keypoint tracking in the fused descriptor field (paper Eq. 8), pure torch.

Problem. Keypoints s⁰ (N, 3), world metres, of M instances, and their fused features f⁰ (N, C) at the
first frame. In a later frame, per instance m, the rigid motion T_m (world → world, x = T_m s⁰) that keeps
the fused features of its points equal to the initial ones, minimising the original implementation's loss

    E_m(T) = 1/P_m Σ_n v_n ρ(‖F_f(x_n) − f⁰_n‖)                 feature term (ρ(r) = r: the original)
           + w_free / P_m Σ_n v_n max(F_d(x_n) − margin, 0)      free space: in front of an observed surface
           + w_reg (‖t − t̂‖ + r_m ‖log(R R̂ᵀ)‖)                   motion regulariser, metres

over its P_m points, v_n = 1 where some camera sees x_n (the field is valid there), F_d the fused truncated
distance (> 0 in front of the surface a camera saw), (R̂, t̂) the predicted motion: the previous frame's
(the original: every frame starts from the previous points, motion 0) or, with `warm_start`, the constant
velocity prediction T̂ = T_{k−1} T_{k−2}⁻¹ T_{k−1}. Rotations act about the instance's centroid c_m (so an
object's turn and shift are decoupled; the original rotates about the world origin): x_n = R (s⁰_n − c_m) +
c_m + t, and the reported world transform is [R | c_m + t − R c_m]. Three departures from the original, each
because it measured better here: the turn in the regulariser is weighed by the instance's RMS radius r_m,
so both parts are metres of point motion (the original adds radians to metres, which pulls a 5° turn back
as hard as a 9 cm shift); points less than `margin` (5 mm) in front of the surface go free, so depth noise
and pixel-quantised silhouettes do not push whole instances behind the surface (on 7-Scenes without it,
static keypoints drift 9 mm); robust losses other than the original's are scaled to its slope (≤ 1).

Solver. Levenberg–Marquardt on a 6-dof twist per instance (left update about the current centroid), with
iteratively reweighted least squares for the norms (a norm ‖r‖ is the least-squares term ‖r‖²/‖r̄‖ at the
current r̄, so every term becomes a weighted square), all instances batched in one field evaluation per
iteration. The point Jacobians ∂F_f/∂x (C × 3) and ∂F_d/∂x come from central differences of the field:
the field is piecewise bilinear in the image and piecewise constant in depth (nearest sampling), so its
autograd derivative is exact but blind to the depth's slope and jumps at every map cell, while a difference
over a few millimetres sees the surface and the feature map as they vary. The step starts wide (a smoothed
objective, a wider basin) and halves each iteration to `fd_step_m[1]`. A step is kept for an instance only
when it lowers that instance's true cost E_m; instances stop independently.

Non-rigid mode: after the rigid solve, per-point displacements δ_n (world metres) on top of the rigid
motion, x_n = T_m s⁰_n + δ_n, regularised by Σ_edges ‖δ_i − δ_j‖² over a k-nearest-neighbour graph of the
instance's s⁰ (smooth deformation) and ‖δ − δ̂‖² (the prediction), solved by the same LM as one dense
3P × 3P system per instance. For cloth, dough, granular piles, where one rigid motion cannot follow.

`original_adam_tracking` is the original implementation's loop (Adam, lr 0.01, 100 iterations, its own
field evaluation), kept to benchmark against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from shared.core.constants import DEFAULT_MU_M
from shared.core.fusion import DescriptorField, View

LOSSES = ("norm", "huber", "cauchy", "squared")


# -- SO(3) -----------------------------------------------------------------------------------------------------
def _hat(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) → (..., 3, 3) cross-product matrices: hat(a) b = a × b."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1),
                        torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) radians → rotation matrices (..., 3, 3) (Rodrigues; series near 0)."""
    theta2 = (w * w).sum(-1)
    theta = theta2.sqrt()
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    k = _hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) → rotation vectors (..., 3) radians, angle in [0, π]."""
    vee = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1) / 2
    cos = ((r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1) / 2).clamp(-1, 1)
    sin = vee.norm(dim=-1)
    theta = torch.atan2(sin, cos)
    small = sin < 1e-7
    scale = torch.where(small, 1 + theta * theta / 6, theta / torch.where(small, torch.ones_like(sin), sin))
    out = vee * scale[..., None]
    # Near π the antisymmetric part vanishes: the axis is the column of R + I with the largest norm.
    near_pi = (cos < -0.999) & small
    if near_pi.any():
        b = r[near_pi] + torch.eye(3, dtype=r.dtype, device=r.device)
        col = b.norm(dim=-2).argmax(-1)
        axis = b[torch.arange(b.shape[0]), :, col]
        out[near_pi] = axis / axis.norm(dim=-1, keepdim=True) * theta[near_pi][:, None]
    return out


def rigid_transform(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotations and (…, 3) translations → (…, 4, 4) homogeneous transforms."""
    rot, trans = np.asarray(rot), np.asarray(trans)
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1
    return out


# -- configuration and results -----------------------------------------------------------------------------
@dataclass
class TrackerConfig:
    """feature_layer: the field layer compared (any: DINOv2 features, the classical descriptor, colour).
    loss ρ on the per-point feature distance r: "norm" ρ = r (the original's), "huber" (quadratic below
    loss_scale k, then linear), "cauchy" (k log(1 + r²/k²): redescending), "squared" r²/2k; loss_scale is in
    the layer's units; every ρ has slope ≤ 1, as the original's.
    free_space_weight, reg_weight: the original's 100 and 1; free_space_margin_m: how far in front of the
    observed surface a point may sit unpenalised (depth noise); see the module docstring for the terms.
    max_iters: LM iterations (Jacobian evaluations) per frame; an instance stops earlier when a step moves
    its points (shift, and turn × radius) less than tol_m. fd_step_m: (first, last) central difference step,
    metres. warm_start: predict each frame by constant velocity (else: the previous
    pose). nonrigid: add per-point displacements (knn neighbours, smooth_weight, temporal_weight relative to
    the data term's curvature, nonrigid_iters LM iterations)."""

    feature_layer: str = "feats"
    loss: str = "norm"
    loss_scale: float = 0.1
    free_space_weight: float = 100.0
    free_space_margin_m: float = 0.005
    reg_weight: float = 1.0
    max_iters: int = 15
    tol_m: float = 1e-4
    fd_step_m: tuple = (0.008, 0.002)
    warm_start: bool = True
    nonrigid: bool = False
    knn: int = 8
    smooth_weight: float = 0.05
    temporal_weight: float = 0.01
    nonrigid_iters: int = 8

    def check(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; one of {LOSSES}")
        if self.max_iters < 1 or self.nonrigid_iters < 0:
            raise ValueError("max_iters must be ≥ 1 and nonrigid_iters ≥ 0")
        if not (len(self.fd_step_m) == 2 and 0 < self.fd_step_m[1] <= self.fd_step_m[0]):
            raise ValueError(f"fd_step_m must be (first, last) with 0 < last ≤ first, got {self.fd_step_m}")
        for name in ("loss_scale", "tol_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        for name in ("free_space_weight", "free_space_margin_m", "reg_weight", "smooth_weight", "temporal_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be ≥ 0")
        if self.knn < 1:
            raise ValueError("knn must be ≥ 1")


@dataclass
class TrackResult:
    """points (N, 3) world metres now; instance (N,) the input labels; instance_ids (M,) sorted labels, row
    m of `transforms` (M, 4, 4) (world → world, x = T s⁰, relative to the first frame) and of `cost` (M,)
    belongs to label instance_ids[m] (cost: E_m at the result; in the non-rigid mode that stage's objective);
    displacements (N, 3) metres on top of the rigid motion (non-rigid mode, else None); feature_dist (N,)
    ‖F_f(x) − f⁰‖; valid (N,) some camera sees the point; iterations: LM iterations (Jacobian evaluations)
    of the instance that needed most, both stages together; evaluated_points: field evaluations this frame,
    all points of all stencils and trial steps."""

    points: np.ndarray
    instance: np.ndarray
    instance_ids: np.ndarray
    transforms: np.ndarray
    cost: np.ndarray
    feature_dist: np.ndarray
    valid: np.ndarray
    iterations: int
    evaluated_points: int
    displacements: np.ndarray | None = None


# -- the solver ----------------------------------------------------------------------------------------------
def _as_2d(name: str, a, cols: int | None) -> np.ndarray:
    arr = np.asarray(a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a)
    if arr.ndim != 2 or (cols is not None and arr.shape[1] != cols):
        want = f"(N, {cols})" if cols is not None else "(N, C)"
        raise ValueError(f"{name} must be {want}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite numbers")
    return arr


@dataclass
class _Terms:
    """Per-point terms at one evaluation: feature residual res (N, C), its norm r (N,), cost (N,) (robust
    feature term + free-space term), IRLS weights w_f (N,) of the feature term, hinge (N,) metres in free
    space and its IRLS weight w_d (N,), valid (N,)."""

    res: torch.Tensor
    r: torch.Tensor
    cost: torch.Tensor
    w_f: torch.Tensor
    hinge: torch.Tensor
    w_d: torch.Tensor
    valid: torch.Tensor

    def where(self, keep: torch.Tensor, other: "_Terms") -> "_Terms":
        """Rows of `other` where keep (N,), else these."""
        pick = {}
        for name in self.__dataclass_fields__:
            a, b = getattr(self, name), getattr(other, name)
            pick[name] = torch.where(keep.view(-1, *[1] * (a.dim() - 1)), b, a)
        return _Terms(**pick)


class _Problem:
    """One frame's problem: reference points, instances and target features against one field."""

    def __init__(self, fld: DescriptorField, ref_points, instance, ref_feats, cfg: TrackerConfig):
        cfg.check()
        if not isinstance(fld, DescriptorField):
            raise TypeError(f"field must be a DescriptorField, got {type(fld).__name__}")
        if cfg.feature_layer not in fld.layer_names:
            raise KeyError(f"the field has no layer {cfg.feature_layer!r}; it has {fld.layer_names}")
        s0 = _as_2d("ref_points", ref_points, 3)
        feats = _as_2d("ref_feats", ref_feats, None)
        inst = np.asarray(instance)
        if inst.shape != (s0.shape[0],) or not np.issubdtype(inst.dtype, np.integer):
            raise ValueError(f"instance must be ({s0.shape[0]},) integers, got {inst.dtype} {inst.shape}")
        if feats.shape[0] != s0.shape[0]:
            raise ValueError(f"ref_feats has {feats.shape[0]} rows for {s0.shape[0]} points")
        if s0.shape[0] == 0:
            raise ValueError("no keypoints to track")
        channels = fld.layer_channels(cfg.feature_layer)
        if feats.shape[1] != channels:
            raise ValueError(f"ref_feats has {feats.shape[1]} channels, layer {cfg.feature_layer!r} has {channels}")
        self.field, self.cfg = fld, cfg
        self.ids, idx = np.unique(inst, return_inverse=True)
        self.m = len(self.ids)
        self.idx = torch.from_numpy(idx.astype(np.int64))
        self.s0 = torch.from_numpy(s0.astype(np.float64))
        self.f0 = torch.from_numpy(feats.astype(np.float32))
        self.counts = torch.bincount(self.idx, minlength=self.m).to(torch.float64)
        # Mean over each instance's points as one product (M, N): fewer small kernels than index_add per term.
        self.mean_op = torch.nn.functional.one_hot(self.idx, self.m).T.to(torch.float64) / self.counts[:, None]
        self.centroid = torch.zeros(self.m, 3, dtype=torch.float64).index_add_(0, self.idx, self.s0) / self.counts[:, None]
        spread = ((self.s0 - self.centroid[self.idx]) ** 2).sum(1)
        # RMS distance of an instance's points from its centroid, metres (≥ 1 cm: single points turn too).
        self.radius = (torch.zeros(self.m, dtype=torch.float64).index_add_(0, self.idx, spread) / self.counts).sqrt().clamp(min=0.01)
        self.evaluated = 0

    # -- evaluation
    def sample(self, pts: torch.Tensor):
        """Field at pts (n, 3) float64 world metres: feats (n, C) float32, dist (n,) float64 metres, valid (n,)."""
        self.evaluated += pts.shape[0]
        with torch.no_grad():
            s = self.field.evaluate(pts.to(torch.float32), layers=(self.cfg.feature_layer,))
        return s.layers[self.cfg.feature_layer].float(), s.dist.double(), s.valid

    def points(self, rot, trans, disp=None) -> torch.Tensor:
        """x_n = R_m (s⁰_n − c_m) + c_m + t_m (+ δ_n): (N, 3) float64."""
        i = self.idx
        local = self.s0 - self.centroid[i]
        x = torch.einsum("nij,nj->ni", rot[i], local) + self.centroid[i] + trans[i]
        return x if disp is None else x + disp

    def rho(self, r: torch.Tensor):
        """The robust loss of feature distances r (N,) ≥ 0 and its IRLS weight ψ(r)/r. Every loss has slope
        at most 1, the slope of the original's ρ(r) = r, so that the free-space and motion weights mean the
        same whichever loss is chosen; k = loss_scale is where the slope reaches 1."""
        k, loss = self.cfg.loss_scale, self.cfg.loss
        if loss == "norm":
            return r, 1 / r.clamp(min=1e-3)
        if loss == "squared":
            return r * r / (2 * k), torch.full_like(r, 1 / k)
        if loss == "huber":
            quad = r <= k
            return torch.where(quad, r * r / (2 * k), r - k / 2), torch.where(quad, 1 / k, 1 / r.clamp(min=1e-12))
        q = (r / k) ** 2  # Cauchy: redescending, points far off count for little
        return k * torch.log1p(q), 2 / (k * (1 + q))

    def point_costs(self, feats, dist, valid) -> "_Terms":
        """Per-point terms at one evaluation; invalid points cost nothing (the original masks them)."""
        res = feats - self.f0
        r = res.norm(dim=1).double()
        v = valid.double()
        cost_f, w_f = self.rho(r)
        hinge = (dist - self.cfg.free_space_margin_m).clamp(min=0) * v
        w_d = torch.where(hinge > 0, self.cfg.free_space_weight / hinge.clamp(min=1e-3), 0.0)
        return _Terms(res, r, cost_f * v + self.cfg.free_space_weight * hinge, w_f * v, hinge, w_d, valid)

    def per_instance(self, values: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Mean over each instance's points of values (N, ...) float64 → (M, ...); with rows (n,), values
        are those rows' and the others count as 0."""
        op = self.mean_op if rows is None else self.mean_op[:, rows]
        return (op @ values.reshape(values.shape[0], -1)).view((self.m,) + values.shape[1:])

    def jacobians(self, x: torch.Tensor, step: torch.Tensor, rows: torch.Tensor):
        """Central differences at points x[rows] with per-point steps (n,) metres: ∂F_f/∂x (n, C, 3),
        ∂F_d/∂x (n, 3), and a mask (n,) of points whose whole stencil is seen (else the difference straddles
        a change of visibility and means nothing)."""
        p = x[rows]
        h = step[rows]
        n = p.shape[0]
        offs = torch.eye(3, dtype=p.dtype)[:, None, :] * h[None, :, None]  # (3, n, 3)
        stencil = torch.cat([p[None] + offs, p[None] - offs]).reshape(-1, 3)
        feats, dist, valid = self.sample(stencil)
        feats = feats.view(2, 3, n, -1)
        dist = dist.view(2, 3, n)
        ok = valid.view(6, n).all(0)
        jf = ((feats[0] - feats[1]).permute(1, 2, 0) / (2 * h[:, None, None]).float())  # (n, C, 3)
        jd = ((dist[0] - dist[1]).T / (2 * h[:, None]))  # (n, 3)
        return jf, jd, ok


def _point_blocks(pb: _Problem, x: torch.Tensor, terms: _Terms, step: torch.Tensor, rows: torch.Tensor):
    """IRLS normal-equation blocks per point at x[rows]: G (n, 3, 3) = Σ w Jᵀ J and b (n, 3) = Σ w Jᵀ r over
    the feature and free-space terms, J the central-difference point Jacobians."""
    jf, jd, ok = pb.jacobians(x, step, rows)
    w_f = terms.w_f[rows] * ok
    w_d = terms.w_d[rows] * ok
    # Channel sums in float32 (C terms of order 1), the rest in float64.
    jtj = torch.einsum("nci,ncj->nij", jf, jf).double()
    jtr = torch.einsum("nci,nc->ni", jf, terms.res[rows]).double()
    g3 = w_f[:, None, None] * jtj + w_d[:, None, None] * jd[:, :, None] * jd[:, None, :]
    b3 = w_f[:, None] * jtr + (w_d * terms.hinge[rows])[:, None] * jd
    return g3, b3


def _solve_rigid(pb: _Problem, rot, trans, prior_rot, prior_trans, disp):
    """LM over per-instance twists. rot (M, 3, 3), trans (M, 3) float64: the start; prior_*: the
    regulariser's centre; disp (N, 3) fixed displacements or None. Returns rot, trans, cost (M,),
    iterations (M,), the points (N, 3) and their terms."""
    cfg, m = pb.cfg, pb.m
    h0, h_min = (float(v) for v in cfg.fd_step_m)
    eye3 = torch.eye(3, dtype=torch.float64)
    radius = pb.radius

    def reg_terms(r_, t_):
        # The turn is weighed by the instance's radius: both terms are metres of point motion.
        e_r = so3_log(r_ @ prior_rot.transpose(1, 2)) * radius[:, None]
        e_t = t_ - prior_trans
        return e_r, e_t, cfg.reg_weight * (e_r.norm(dim=1) + e_t.norm(dim=1))

    def evaluate(r_, t_):
        x_ = pb.points(r_, t_, disp)
        terms_ = pb.point_costs(*pb.sample(x_))
        return x_, terms_, pb.per_instance(terms_.cost) + reg_terms(r_, t_)[2]

    x, terms, cost = evaluate(rot, trans)
    active = torch.ones(m, dtype=torch.bool)
    dirty = torch.ones(m, dtype=torch.bool)  # the Jacobian must be rebuilt at the current motion
    lam = torch.full((m,), 1e-3, dtype=torch.float64)
    level = torch.zeros(m, dtype=torch.float64)  # halvings of the difference step so far
    iters = torch.zeros(m, dtype=torch.long)
    hess = torch.zeros(m, 6, 6, dtype=torch.float64)
    grad = torch.zeros(m, 6, dtype=torch.float64)
    for _ in range(cfg.max_iters * 4):  # a rejected step re-solves with more damping, no new Jacobian
        if not active.any():
            break
        rebuild = dirty & active
        if rebuild.any():
            rows = torch.nonzero(rebuild[pb.idx]).squeeze(1)
            step = (h0 * 0.5 ** level).clamp(min=h_min)[pb.idx]
            g3, b3 = _point_blocks(pb, x, terms, step, rows)
            # Point Jacobian → twist (ω, v) about the current centroid: ∂x/∂(ω, v) = [−[x − c]×, I].
            arm = x[rows] - (pb.centroid + trans)[pb.idx[rows]]
            a = torch.cat([-_hat(arm), eye3.expand(arm.shape[0], 3, 3)], dim=2)  # (n, 3, 6)
            at = a.transpose(1, 2)
            hs = pb.per_instance(at @ g3 @ a, rows)
            gs = pb.per_instance((at @ b3[:, :, None])[:, :, 0], rows)
            e_r, e_t, _ = reg_terms(rot, trans)
            w_r = cfg.reg_weight / e_r.norm(dim=1).clamp(min=1e-4)
            w_t = cfg.reg_weight / e_t.norm(dim=1).clamp(min=1e-4)
            hs[:, :3, :3] += (w_r * radius * radius)[:, None, None] * eye3
            hs[:, 3:, 3:] += w_t[:, None, None] * eye3
            gs[:, :3] += (w_r * radius)[:, None] * e_r
            gs[:, 3:] += w_t[:, None] * e_t
            sel = rebuild.nonzero().squeeze(1)
            hess[sel], grad[sel] = hs[sel], gs[sel]
            iters[sel] += 1
            level[sel] += 1
            dirty[sel] = False
        diag = torch.diagonal(hess, dim1=1, dim2=2).clamp(min=1e-9)
        damped = hess + (lam[:, None] * diag + 1e-12).diag_embed()
        delta = -torch.linalg.solve(damped, grad[:, :, None])[:, :, 0]
        delta[~active] = 0
        cand_rot = so3_exp(delta[:, :3]) @ rot
        cand_trans = trans + delta[:, 3:]
        x_new, terms_new, cost_new = evaluate(cand_rot, cand_trans)
        better = active & (cost_new < cost - 1e-12 * cost.abs())
        keep = better[pb.idx]
        x = torch.where(keep[:, None], x_new, x)
        terms = terms.where(keep, terms_new)
        rot = torch.where(better[:, None, None], cand_rot, rot)
        trans = torch.where(better[:, None], cand_trans, trans)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, (lam / 3).clamp(min=1e-7), lam * 5)
        finest = h0 * 0.5 ** (level - 1) <= h_min * 1.0001
        # A direction from a wide difference can disagree with the cost's local slope: rather than damp it
        # to nothing, look again with a finer difference.
        refine = ~better & (lam > 1.0) & ~finest
        lam = torch.where(refine, torch.full_like(lam, 1e-3), lam)
        dirty |= better | refine
        # Converged: a small step at the finest difference, kept or not (a small step that does not lower the
        # cost: the minimum at that resolution). Stalled: the damping keeps growing. Out of iterations: a kept
        # step would need another Jacobian.
        turn = delta[:, :3].norm(dim=1) * radius
        small = (delta[:, 3:].norm(dim=1) < cfg.tol_m) & (turn < cfg.tol_m)
        done = (small & finest) | (lam > 1e6) | ((iters >= cfg.max_iters) & (better | refine))
        active &= ~done
    return rot, trans, cost, iters, x, terms


def _knn_laplacian(pts: torch.Tensor, k: int) -> torch.Tensor:
    """Graph Laplacian (P, P) float64 of the symmetric k-nearest-neighbour graph of pts (P, 3)."""
    p = pts.shape[0]
    k = min(k, p - 1)
    if k < 1:
        return torch.zeros(p, p, dtype=torch.float64)
    d = torch.cdist(pts, pts)
    d.fill_diagonal_(float("inf"))
    w = torch.zeros(p, p, dtype=torch.float64).scatter_(1, d.topk(k, largest=False).indices, 1.0)
    w = torch.maximum(w, w.T)
    return torch.diag(w.sum(1)) - w


def _solve_nonrigid(pb: _Problem, rot, trans, disp, disp_prior):
    """LM over per-point displacements (N, 3) float64 with the rigid motion fixed: one dense (3P, 3P) system
    per instance. Returns disp, cost (M,), iterations, the points and their terms."""
    cfg, m = pb.cfg, pb.m
    base = pb.points(rot, trans)
    members = [torch.nonzero(pb.idx == k).squeeze(1) for k in range(m)]
    laps = [torch.kron(_knn_laplacian(pb.s0[r], cfg.knn), torch.eye(3, dtype=torch.float64)) for r in members]
    h0, h_min = (float(v) for v in cfg.fd_step_m)
    all_rows = torch.arange(base.shape[0])

    def step(k: int) -> torch.Tensor:
        return torch.full((base.shape[0],), max(h_min, h0 * 0.5 ** k), dtype=torch.float64)

    scale = torch.ones(m, dtype=torch.float64)

    def reg_cost(d_):
        out = torch.zeros(m, dtype=torch.float64)
        for k, rows in enumerate(members):
            dk, pk = d_[rows].reshape(-1), disp_prior[rows].reshape(-1)
            out[k] = scale[k] * (cfg.smooth_weight * dk @ laps[k] @ dk
                                 + cfg.temporal_weight * ((dk - pk) ** 2).sum()) / rows.numel()
        return out

    def evaluate(d_):
        x_ = base + d_
        terms_ = pb.point_costs(*pb.sample(x_))
        return x_, terms_

    x, terms = evaluate(disp)
    g3, b3 = _point_blocks(pb, x, terms, step(0), all_rows)
    # The regularisers are weighed against the data term's curvature per point and axis, so that their
    # weights do not depend on the feature layer's scale.
    tr = torch.diagonal(g3, dim1=1, dim2=2).sum(1) / 3
    scale = torch.stack([tr[r].median().clamp(min=1e-6) for r in members])
    cost = pb.per_instance(terms.cost) + reg_cost(disp)
    lam = torch.full((m,), 1e-3, dtype=torch.float64)
    active = torch.ones(m, dtype=torch.bool)
    iters = 1
    for _ in range(cfg.nonrigid_iters * 4):
        if not active.any():
            break
        cand = disp.clone()
        for k, rows in enumerate(members):
            if not active[k]:
                continue
            p = rows.numel()
            # The data term's blocks are per point: (3P, 3P) block diagonal, x y z of a point adjacent.
            reg = scale[k] * (2 * cfg.smooth_weight * laps[k]
                              + 2 * cfg.temporal_weight * torch.eye(3 * p, dtype=torch.float64))
            dk = disp[rows].reshape(-1)
            gk = b3[rows].reshape(-1) + reg @ dk - 2 * scale[k] * cfg.temporal_weight * disp_prior[rows].reshape(-1)
            a = torch.block_diag(*g3[rows]) + reg
            a = a + torch.diag(lam[k] * torch.diagonal(a).clamp(min=1e-12))
            cand[rows] = disp[rows] - torch.linalg.solve(a, gk).view(p, 3)
        x_new, terms_new = evaluate(cand)
        cost_new = pb.per_instance(terms_new.cost) + reg_cost(cand)
        better = active & (cost_new < cost - 1e-12 * cost.abs())
        keep = better[pb.idx]
        moved = (cand - disp).norm(dim=1)
        disp = torch.where(keep[:, None], cand, disp)
        x = torch.where(keep[:, None], x_new, x)
        terms = terms.where(keep, terms_new)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, (lam / 3).clamp(min=1e-7), lam * 5)
        small = torch.stack([moved[r].max() for r in members]) < cfg.tol_m
        active &= ~((small & (h0 * 0.5 ** (iters - 1) <= h_min * 1.0001)) | (lam > 1e6))
        if better.any():
            if iters >= cfg.nonrigid_iters:
                break
            g3n, b3n = _point_blocks(pb, x, terms, step(iters), all_rows)
            g3 = torch.where(keep[:, None, None], g3n, g3)
            b3 = torch.where(keep[:, None], b3n, b3)
            iters += 1
    return disp, cost, iters, x, terms


def track_frame(fld: DescriptorField, ref_points, instance, ref_feats, init=None, prior=None,
                config: TrackerConfig | None = None, displacements=None, displacement_prior=None) -> TrackResult:
    """Track keypoints into one frame's field.

    ref_points (N, 3) world metres and ref_feats (N, C) from the first frame; instance (N,) integer labels
    (any, e.g. 1..M). init, prior: (M, 4, 4) world transforms x = T s⁰ per label in sorted order, the start
    of the solve and the regulariser's centre (default identity; prior defaults to init). displacements,
    displacement_prior: (N, 3) metres, the non-rigid mode's start and prediction (default 0). Raises
    ValueError / KeyError / TypeError on malformed input.
    """
    cfg = config or TrackerConfig()
    pb = _Problem(fld, ref_points, instance, ref_feats, cfg)
    rot, trans = _motion_from_transforms(pb, init, "init")
    prot, ptrans = (rot.clone(), trans.clone()) if prior is None else _motion_from_transforms(pb, prior, "prior")
    n = pb.s0.shape[0]
    disp = disp_prior = None
    if cfg.nonrigid:
        disp = torch.zeros(n, 3, dtype=torch.float64) if displacements is None else \
            torch.from_numpy(_as_2d("displacements", displacements, 3).astype(np.float64))
        disp_prior = disp.clone() if displacement_prior is None else \
            torch.from_numpy(_as_2d("displacement_prior", displacement_prior, 3).astype(np.float64))
        if disp.shape[0] != n or disp_prior.shape[0] != n:
            raise ValueError(f"displacements must be ({n}, 3)")
    rot, trans, cost, iters, x, terms = _solve_rigid(pb, rot, trans, prot, ptrans, disp)
    iterations = int(iters.max())
    if cfg.nonrigid and cfg.nonrigid_iters > 0:
        disp, cost, nr_iters, x, terms = _solve_nonrigid(pb, rot, trans, disp, disp_prior)
        iterations += nr_iters
    world_t = pb.centroid + trans - torch.einsum("mij,mj->mi", rot, pb.centroid)
    return TrackResult(x.numpy().astype(np.float32), np.asarray(instance), pb.ids,
                       rigid_transform(rot.numpy(), world_t.numpy()), cost.numpy(),
                       terms.r.numpy().astype(np.float32), terms.valid.numpy(), iterations, pb.evaluated,
                       None if disp is None else disp.numpy().astype(np.float32))


def _motion_from_transforms(pb: _Problem, transforms, name: str):
    """(M, 4, 4) world transforms → the centroid parametrisation R (M, 3, 3), t (M, 3) float64."""
    if transforms is None:
        return torch.eye(3, dtype=torch.float64).repeat(pb.m, 1, 1), torch.zeros(pb.m, 3, dtype=torch.float64)
    tf = np.asarray(transforms, dtype=np.float64)
    if tf.shape != (pb.m, 4, 4):
        raise ValueError(f"{name} must be ({pb.m}, 4, 4), one per instance label {pb.ids.tolist()}, got {tf.shape}")
    if not np.isfinite(tf).all():
        raise ValueError(f"{name} contains NaN or inf")
    rot = tf[:, :3, :3]
    if not np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-4) or (np.linalg.det(rot) < 0).any():
        raise ValueError(f"{name}: rotation parts must be orthonormal with determinant +1")
    # Re-orthonormalise (the tolerance above lets rounding through).
    u, _, vt = np.linalg.svd(rot)
    rot = torch.from_numpy(u @ vt)
    c = pb.centroid
    trans = torch.from_numpy(tf[:, :3, 3]) + torch.einsum("mij,mj->mi", rot, c) - c
    return rot, trans


class KeypointTracker:
    """Tracks keypoints frame after frame: `step(field)` per frame, the state (last two motions, the
    displacements) kept between calls for the constant-velocity warm start.

    ref_points (N, 3) world metres, instance (N,) integer labels, ref_feats (N, C): the first frame's
    keypoints (shared.core.keypoints.extract_keypoints gives all three).
    """

    def __init__(self, ref_points, instance, ref_feats, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        self.config.check()
        self.ref_points = _as_2d("ref_points", ref_points, 3).astype(np.float32)
        self.ref_feats = _as_2d("ref_feats", ref_feats, None).astype(np.float32)
        self.instance = np.asarray(instance)
        if self.instance.shape != (self.ref_points.shape[0],) or not np.issubdtype(self.instance.dtype, np.integer):
            raise ValueError(f"instance must be ({self.ref_points.shape[0]},) integers")
        self.instance_ids = np.unique(self.instance)
        self.reset()

    def reset(self) -> None:
        m = len(self.instance_ids)
        self.history = [np.repeat(np.eye(4)[None], m, 0)]
        self.disp_history = [np.zeros_like(self.ref_points, dtype=np.float64)]
        self.last: TrackResult | None = None

    def prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """The next frame's predicted transforms (M, 4, 4) and displacements (N, 3)."""
        t1, d1 = self.history[-1], self.disp_history[-1]
        if not self.config.warm_start or len(self.history) < 2:
            return t1, d1
        t0, d0 = self.history[-2], self.disp_history[-2]
        # Constant velocity: the last frame-to-frame motion D = T₁ T₀⁻¹ applied once more.
        return t1 @ np.linalg.inv(t0) @ t1, 2 * d1 - d0

    def step(self, fld: DescriptorField) -> TrackResult:
        """Track into the next frame's field: solve from the prediction, then `update` with the result."""
        pred, disp_pred = self.prediction()
        res = track_frame(fld, self.ref_points, self.instance, self.ref_feats, init=pred, prior=pred,
                          config=self.config, displacements=disp_pred, displacement_prior=disp_pred)
        self.update(res)
        return res

    def update(self, res: TrackResult) -> None:
        """Take `res` (a track_frame result for these keypoints) as the newest frame's motion."""
        if res.transforms.shape != self.history[-1].shape or res.points.shape != self.ref_points.shape:
            raise ValueError("the result is not for these keypoints")
        self.history = (self.history + [res.transforms])[-2:]
        disp = self.disp_history[-1] if res.displacements is None else res.displacements.astype(np.float64)
        self.disp_history = (self.disp_history + [disp])[-2:]
        self.last = res


# -- the original's loop, for comparison ------------------------------------------------------------------------
class OriginalField:
    """The original implementation's field evaluation (its `eval`), kept to benchmark against.

    depth (K, H, W) metres, pose (K, 3, 4) world→camera, intrinsics (K, 3, 3), feats (K, h, w, C) channel
    last as the original stores DINOv2 patch tokens. `eval(pts)` → dist (N,), valid (N,), feats (N, C):
    per view projection through K·[R|t] in homogeneous coordinates, grid_sample of every view's depth
    (nearest) and features (bilinear) with align_corners=True on u/(W−1)·2−1 and zero padding, all views'
    (K, N, C) samples kept before the weighted sum; invalid points get distance 1e3 and zero features.
    """

    def __init__(self, views: Sequence[View], feats_hwc, mu: float = DEFAULT_MU_M):
        self.mu = mu
        self.depth = torch.from_numpy(np.stack([v.depth_m for v in views]).astype(np.float32))
        self.pose = torch.from_numpy(np.stack([v.world_to_camera[:3] for v in views]).astype(np.float32))
        self.k = torch.from_numpy(np.stack([v.intrinsics for v in views]).astype(np.float32))
        self.feats = torch.as_tensor(feats_hwc)
        _, self.h, self.w = self.depth.shape

    @staticmethod
    def _project(pts, rt, k):
        pn = pts.shape[0]
        hpts = torch.cat([pts, torch.ones([pn, 1], dtype=pts.dtype)], 1)
        krt = k @ rt
        last = torch.zeros([rt.shape[0], 1, 4], dtype=pts.dtype)
        last[:, :, 3] = 1.0
        hom = torch.cat([krt, last], 1)
        cam = (hom[:, None, :, :] @ hpts[None, :, :, None])[:, :, :3, 0]
        depth = cam[:, :, 2:]
        invalid = torch.abs(depth) < 1e-4
        depth[invalid] = 1e-3
        return cam[:, :, :2] / depth, ~(invalid[..., 0]), depth

    def _interp(self, maps, pts2d, mode):
        x = pts2d[:, :, 0] / (self.w - 1) * 2 - 1
        y = pts2d[:, :, 1] / (self.h - 1) * 2 - 1
        grid = torch.stack([x, y], -1).unsqueeze(1)
        return F.grid_sample(maps, grid, mode=mode, padding_mode="zeros", align_corners=True).squeeze(2).permute(0, 2, 1)

    def eval(self, pts):
        pts2d, ok, z = self._project(pts, self.pose, self.k)
        z = z[..., 0]
        r = self._interp(self.depth.unsqueeze(1), pts2d, "nearest")[..., 0]
        d = r - z
        vis = (r > 0.0) & ok & (d > -self.mu)
        w = torch.exp(torch.clamp(self.mu - torch.abs(d), max=0) / self.mu)
        d = torch.clamp(d, min=-self.mu, max=self.mu)
        dist = (d * vis.float()).sum(0) / (vis.float().sum(0) + 1e-6)
        none = vis.float().sum(0) == 0
        dist[none] = 1e3
        inter = self._interp(self.feats.permute(0, 3, 1, 2), pts2d, "bilinear")
        val = (inter * vis.float().unsqueeze(-1) * w.unsqueeze(-1)).sum(0) / (vis.float().sum(0).unsqueeze(-1) + 1e-6)
        val[none] = 0.0
        return dist, ~none, val


def _so3_exp_original(log_rot, eps: float = 1e-4):
    """Rotation vectors (M, 3) → (M, 3, 3) as the original's so3 exponential map computes them."""
    nrms = (log_rot * log_rot).sum(1)
    angles = torch.clamp(nrms, eps).sqrt()
    inv = 1.0 / angles
    fac1 = inv * angles.sin()
    fac2 = inv * inv * (1.0 - angles.cos())
    skews = _hat(log_rot)
    return fac1[:, None, None] * skews + fac2[:, None, None] * torch.bmm(skews, skews) + torch.eye(3, dtype=log_rot.dtype)[None]


def original_adam_tracking(field: OriginalField, src_feats, last_points, iters: int = 100, lr: float = 0.01,
                           reg_w: float = 1.0, dist_w: float = 100.0) -> np.ndarray:
    """The original's per-frame rigid tracking loop: rotation vector and translation per instance from 0,
    applied to the previous frame's points (M, P, 3) world metres as p·R + t (row vectors, rotation about the
    world origin); loss = mean_n v_n ‖f_n − f⁰_n‖ + 100 · mean_n max(v_n d_n, 0) + (‖t‖ + ‖ω‖) over all
    instances together; Adam (lr 0.01, betas 0.9, 0.999), 100 iterations; the points of the last forward
    pass are returned, (M, P, 3). src_feats (M·P, C) the first frame's features, instance-major."""
    last = torch.as_tensor(np.asarray(last_points), dtype=torch.float32)
    m = last.shape[0]
    src = torch.as_tensor(src_feats, dtype=torch.float32)
    t_params = torch.zeros(m, 3, requires_grad=True)
    log_r = torch.zeros(m, 3, requires_grad=True)
    opt = torch.optim.Adam([t_params, log_r], lr=lr, betas=(0.9, 0.999))
    curr = last.reshape(-1, 3)
    for _ in range(iters):
        rot = _so3_exp_original(log_r)
        curr = (torch.bmm(last, rot) + t_params[:, None, :]).reshape(-1, 3)
        dist, valid, feats = field.eval(curr)
        d = dist * valid
        feat_loss = (torch.norm(feats - src, dim=-1) * valid).mean()
        dist_loss = dist_w * torch.clamp(d, min=0).mean()
        reg_loss = reg_w * (torch.norm(t_params) + torch.norm(log_r))
        loss = feat_loss + dist_loss + reg_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    return curr.detach().reshape(m, -1, 3).numpy()
