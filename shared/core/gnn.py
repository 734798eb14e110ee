"""A learned particle dynamics model: a graph neural network over keypoints and the pusher (paper Sec. 3.4).

One step: keypoints P (N, 3) world metres with instance indices (N,), and the pusher (one particle, the TCP
position, world metres) moving from a_t to a_{t+1} → the keypoints' displacement (N, 3) over that step.

Graph. Nodes are the keypoints, one root per instance (at its keypoints' centroid) and the pusher.
Keypoints within `radius_m` of each other are connected both ways (across instances too: pieces of debris
push each other); every keypoint is connected both ways with its instance's root (a hierarchy, as in the
particle-dynamics line the paper follows, so that an instance moves as one); the pusher sends to every
keypoint within `pusher_radius_m` of it (horizontal distance; the pusher is a vertical paddle) and to every
root. Node inputs: [is pusher, is root, pusher displacement a_{t+1} − a_t (zero elsewhere), height above
the pusher]; edge inputs: [sender − receiver position, its horizontal distance, same instance, from the
pusher, root edge]. Positions enter only as differences, so the model is translation invariant, and every
scene is turned so that the pusher moves along +x (rotation invariance about the vertical; predictions are
turned back).
`layers` rounds of message passing (edge MLP on [h_receiver, h_sender, e], pooled per receiver and edge type, residual
node MLP), then an MLP decodes each keypoint's displacement (in `scale_m` units, outputs of order 1).

`rigid` (the default at inference): per instance, the rigid motion that best fits the predicted
displacements (Kabsch) replaces them, because rigid objects keep their shape over long rollouts where free
per-point errors would accumulate.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn


@contextlib.contextmanager
def single_thread():
    """Graphs of a few hundred nodes run several times faster on one thread than on several: the per-op
    work is too small to split and the threads' synchronisation dominates (40× slower measured with two
    threads on a busy 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class GnnConfig:
    hidden: int = 64
    layers: int = 3
    radius_m: float = 0.03
    pusher_radius_m: float = 0.05
    scale_m: float = 0.01
    max_neighbours: int = 16  # per keypoint, the nearest within the radius (bounds the edge count)


def _mlp(i, h, o):
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o))


class ParticleGnn(nn.Module):
    NODE_IN = 6
    EDGE_IN = 7
    # Edge types and how a receiver pools each: keypoint → keypoint (mean over the neighbours), keypoint →
    # root (max: "is any of my keypoints touched" must not be diluted by the untouched ones), root → keypoint
    # and pusher → node (one sender each: sum).
    EDGE_TYPES = 4

    def __init__(self, config: GnnConfig | None = None):
        super().__init__()
        self.cfg = config or GnnConfig()
        h = self.cfg.hidden
        self.node_enc = _mlp(self.NODE_IN, h, h)
        self.edge_enc = _mlp(self.EDGE_IN, h, h)
        self.msg = nn.ModuleList([_mlp(3 * h, h, h) for _ in range(self.cfg.layers)])
        self.upd = nn.ModuleList([_mlp((1 + self.EDGE_TYPES) * h, h, h) for _ in range(self.cfg.layers)])
        self.dec = _mlp(h, h, 3)

    # -- graph construction ------------------------------------------------------------------------------------
    def build_graph(self, points: torch.Tensor, instance: torch.Tensor, pusher: torch.Tensor,
                    pusher_next: torch.Tensor):
        """A batch of B scenes of the same N keypoints (M instances) as one graph. points (B, N, 3),
        instance (N,), pusher and pusher_next (B, 3), world metres. Scene b's nodes are b·S + [0, N) its
        keypoints, b·S + N + [0, M) its instance roots (at each instance's centroid, linked both ways with all
        of its keypoints, so that an instance moves as a whole however far its keypoints are from the pusher),
        b·S + N + M its pusher, S = N + M + 1. Returns node inputs (B·S, 6), edge inputs (E, 7), senders (E,),
        receivers (E,) and edge types (E,) (see EDGE_TYPES)."""
        cfg = self.cfg
        b, n, _ = points.shape
        ids, inst_idx = torch.unique(instance, return_inverse=True)
        mi = len(ids)
        s = n + mi + 1
        pusher_node = n + mi
        roots = torch.zeros(b, mi, 3, dtype=points.dtype, device=points.device)
        roots.index_add_(1, inst_idx, points)
        roots = roots / torch.bincount(inst_idx, minlength=mi).to(points.dtype)[None, :, None]
        pos = torch.cat([points, roots, pusher[:, None]], 1)  # (B, S, 3)
        nxt = torch.cat([points, roots, pusher_next[:, None]], 1)
        node = torch.zeros(b, s, self.NODE_IN, dtype=points.dtype, device=points.device)
        node[:, pusher_node, 0] = 1.0
        node[:, n:pusher_node, 1] = 1.0
        node[:, pusher_node, 2:5] = (pusher_next - pusher) / cfg.scale_m
        node[:, :, 5] = pos[:, :, 2] / 0.1
        with torch.no_grad():
            # Keypoint–keypoint: the nearest max_neighbours within the radius (not itself).
            d = torch.cdist(points, points)
            d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
            k = min(cfg.max_neighbours, max(n - 1, 1))
            near_d, near_i = d.topk(k, dim=2, largest=False)
            bb, rr, kk = torch.nonzero(near_d <= cfg.radius_m, as_tuple=True)
            kp_s, kp_r = near_i[bb, rr, kk] + bb * s, rr + bb * s
            # Keypoint ↔ its root.
            off = (torch.arange(b) * s)[:, None]
            kp = (torch.arange(n)[None] + off).reshape(-1)
            rt = (inst_idx[None] + n + off).reshape(-1)
            # Pusher → keypoints within the pusher radius, horizontally, where the pusher is going.
            dh = torch.linalg.norm(points[..., :2] - pusher_next[:, None, :2], dim=-1)
            pb, pr = torch.nonzero(dh <= cfg.pusher_radius_m, as_tuple=True)
            # … and to every root: an instance learns where the pusher is relative to it as a whole.
            rb = torch.arange(b).repeat_interleave(mi)
            pu_s = torch.cat([pb * s + pusher_node, rb * s + pusher_node])
            pu_r = torch.cat([pr + pb * s, rb * s + n + torch.arange(mi).repeat(b)])
        senders = torch.cat([kp_s, kp, rt, pu_s])
        receivers = torch.cat([kp_r, rt, kp, pu_r])
        kind = torch.cat([torch.zeros(len(kp_s) + 2 * len(kp)), torch.ones(len(pu_s))]).to(points.dtype)
        is_root = torch.cat([torch.zeros(len(kp_s)), torch.ones(2 * len(kp)), torch.zeros(len(pu_s))]).to(points.dtype)
        flat, flat_next = pos.reshape(-1, 3), nxt.reshape(-1, 3)
        # The pusher's edges see where it is going, so that its displacement and its contact agree.
        src = torch.where(kind[:, None] > 0, flat_next[senders], flat[senders])
        rel = src - flat[receivers]
        inst_full = torch.cat([inst_idx, torch.arange(mi), inst_idx.new_full((1,), -1)]).repeat(b)
        same = (inst_full[senders] == inst_full[receivers]).to(points.dtype)
        edge = torch.cat([rel / cfg.radius_m, torch.linalg.norm(rel[:, :2], dim=1, keepdim=True) / cfg.radius_m,
                          same[:, None], kind[:, None], is_root[:, None]], 1)
        etype = torch.cat([torch.zeros(len(kp_s)), torch.ones(len(kp)), torch.full((len(kp),), 2.0),
                           torch.full((len(pu_s),), 3.0)]).long()
        return node.reshape(-1, self.NODE_IN), edge, senders, receivers, etype

    def forward(self, points, instance, pusher, pusher_next) -> torch.Tensor:
        """points (B, N, 3), instance (N,), pusher/pusher_next (B, 3) → displacements (B, N, 3) in metres.

        Each scene is first turned about the vertical axis so that the pusher moves along +x (the table is
        the same in every direction, so the dynamics are too), and the predicted displacements are turned
        back: the network never has to learn the same push in every direction."""
        b, n, _ = points.shape
        disp = pusher_next[:, :2] - pusher[:, :2]
        ang = torch.atan2(disp[:, 1], disp[:, 0])
        ang = torch.where(torch.linalg.norm(disp, dim=1) > 1e-6, ang, torch.zeros_like(ang))
        c, s_ = torch.cos(ang), torch.sin(ang)
        rot = torch.zeros(b, 3, 3, dtype=points.dtype, device=points.device)  # world → canonical
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, s_, -s_, c, 1.0
        centre = pusher[:, None]
        canon = lambda x: (x - centre) @ rot.transpose(1, 2)  # noqa: E731
        out = self._forward(canon(points), instance, canon(pusher[:, None])[:, 0], canon(pusher_next[:, None])[:, 0])
        return out @ rot  # canonical → world (rot is orthonormal: its inverse is its transpose)

    def _forward(self, points, instance, pusher, pusher_next) -> torch.Tensor:
        b, n, _ = points.shape
        node, edge, snd, rcv, etype = self.build_graph(points, instance, pusher, pusher_next)
        h = self.node_enc(node)
        e = self.edge_enc(edge)
        groups = [(etype == t).nonzero()[:, 0] for t in range(self.EDGE_TYPES)]
        deg0 = torch.bincount(rcv[groups[0]], minlength=len(h)).clamp_min(1).to(h.dtype)[:, None]
        for msg, upd in zip(self.msg, self.upd):
            m = msg(torch.cat([h[rcv], h[snd], e], 1))
            pooled = []
            for t, idx in enumerate(groups):
                if t == 1:
                    pooled.append(torch.zeros_like(h).scatter_reduce(0, rcv[idx, None].expand(-1, h.shape[1]), m[idx],
                                                                     "amax", include_self=False))
                else:
                    agg = torch.zeros_like(h).index_add_(0, rcv[idx], m[idx])
                    pooled.append(agg / deg0 if t == 0 else agg)
            h = h + upd(torch.cat([h, *pooled], 1))
        s = node.shape[0] // b
        return self.dec(h).reshape(b, s, 3)[:, :n] * self.cfg.scale_m

    def config_dict(self) -> dict:
        return asdict(self.cfg)


def rigid_fit(before: torch.Tensor, after: torch.Tensor, instance: torch.Tensor) -> torch.Tensor:
    """Per scene and instance, `before` (B, N, 3) moved by the rigid motion that best fits `after` (B, N, 3)
    (Kabsch, in 3D); instances of fewer than 3 keypoints keep `after`."""
    out = after.clone()
    for k in torch.unique(instance):
        sel = instance == k
        if int(sel.sum()) < 3:
            continue
        p, q = before[:, sel], after[:, sel]
        mp, mq = p.mean(1, keepdim=True), q.mean(1, keepdim=True)
        cov = (q - mq).transpose(1, 2) @ (p - mp)  # (B, 3, 3)
        u, _, vt = torch.linalg.svd(cov)
        det = torch.det(u @ vt)
        fix = torch.diag_embed(torch.stack([torch.ones_like(det), torch.ones_like(det), torch.sign(det)], 1))
        rot = u @ fix @ vt
        out[:, sel] = (p - mp) @ rot.transpose(1, 2) + mq
    return out


class LearnedPush:
    """A `ParticleGnn` as a push model with `RigidPush`'s interface, for the planner: the stroke from start to
    end (B, 2, world xy) at `height_m` is cut into steps of at most `step_m` (as the model was trained) and
    rolled out. `landed` comes from the rigid model's geometry (does the pusher come down on an instance)."""

    def __init__(self, model: ParticleGnn, step_m: float = 0.01, height_m: float = 0.025, rigid: bool = True):
        from shared.core.dynamics import RigidPush

        self.model = model.eval()
        self.step_m = step_m
        self.height_m = height_m
        self.rigid = rigid
        self._geometry = RigidPush()
        self.cfg = self._geometry.cfg
        self.landed: np.ndarray | None = None

    def predict(self, points, instance, start_xy, end_xy) -> np.ndarray:
        start, end = np.asarray(start_xy, float), np.asarray(end_xy, float)
        b = len(start)
        pts = np.asarray(points, float)
        pts = np.broadcast_to(pts, (b, *pts.shape)) if pts.ndim == 2 else pts
        self._geometry.predict(pts, instance, start, start + (end - start) * 1e-3)
        self.landed = self._geometry.landed
        steps = max(1, int(np.ceil(np.linalg.norm(end - start, axis=1).max() / self.step_m)))
        z = np.full((b, 1), self.height_m)
        path = [np.c_[start + (end - start) * (i / steps), z] for i in range(steps + 1)]
        out = rollout(self.model, pts, instance, np.stack(path, 1), self.rigid)
        return out[:, -1]


@torch.no_grad()
def rollout(model: ParticleGnn, points: np.ndarray, instance: np.ndarray, pusher_path: np.ndarray,
            rigid: bool = True) -> np.ndarray:
    """points (B, N, 3) or (N, 3), instance (N,), pusher_path (B, T+1, 3) or (T+1, 3) world metres →
    keypoints (B, T+1, N, 3) (or (T+1, N, 3)) after each step, the first being `points`."""
    single = np.asarray(points).ndim == 2
    p = torch.as_tensor(np.asarray(points, np.float32))
    a = torch.as_tensor(np.asarray(pusher_path, np.float32))
    if single:
        p, a = p[None], a[None]
    inst = torch.as_tensor(np.asarray(instance, np.int64))
    states = [p]
    with single_thread():
        for t in range(a.shape[1] - 1):
            nxt = p + model(p, inst, a[:, t], a[:, t + 1])
            if rigid:
                nxt = rigid_fit(p, nxt, inst)
            p = nxt
            states.append(p)
    out = torch.stack(states, 1).double().numpy()
    return out[0] if single else out


def save_checkpoint(model, path, meta: dict | None = None) -> Path:
    """Weights and config in one file, written atomically."""
    from shared.files import save_torch

    return save_torch(path, {"state_dict": model.state_dict(), "config": model.config_dict(), "meta": meta or {}})


def load_checkpoint(path):
    """(ParticleGnn in eval mode, meta) from `save_checkpoint`'s file."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    model = ParticleGnn(GnnConfig(**ck["config"]))
    model.load_state_dict(ck["state_dict"])
    return model.eval(), ck.get("meta", {})
