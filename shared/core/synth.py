"""Synthetic tabletop scenes with exact depth by ray casting and an analytic signed distance.

A scene is a table (a flat box whose top is the plane z = 0, world frame z up, metres) with spheres and
yaw-rotated boxes on it, seen by cameras on a ring around the workspace looking at its centre. Depth is
the exact camera-frame z of the first hit; colour is a per-object base colour with Lambert shading and a
mild stripe texture; segmentation holds instance ids (0 = table / nothing).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from shared.core.fusion import View


@dataclass
class Primitive:
    kind: str  # "sphere" | "box"
    center: list  # (3,) metres, world
    size: list  # sphere: [radius]; box: half extents (3,)
    yaw_rad: float = 0.0
    color: list = field(default_factory=lambda: [200, 200, 200])  # RGB uint8
    instance: int = 0  # 0 = background (table)

    def _to_local(self, p: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # local → world
        return (p - np.asarray(self.center)) @ rot

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (N,) metres of world points p (N, 3); negative inside."""
        if self.kind == "sphere":
            return np.linalg.norm(p - np.asarray(self.center), axis=-1) - self.size[0]
        q = np.abs(self._to_local(p)) - np.asarray(self.size)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside

    def intersect(self, origin: np.ndarray, dirs: np.ndarray):
        """Ray hits: origin (3,), dirs (N, 3) not normalised. Returns t (N,) (inf = miss) and normals (N, 3)."""
        n = dirs.shape[0]
        normals = np.zeros((n, 3))
        if self.kind == "sphere":
            oc = origin - np.asarray(self.center)
            a = (dirs * dirs).sum(1)
            b = 2 * dirs @ oc
            c = oc @ oc - self.size[0] ** 2
            disc = b * b - 4 * a * c
            hit = disc >= 0
            t = np.full(n, np.inf)
            sq = np.sqrt(np.where(hit, disc, 0))
            t0 = (-b - sq) / (2 * a)
            ok = hit & (t0 > 1e-6)
            t[ok] = t0[ok]
            p = origin + dirs * np.where(np.isfinite(t), t, 0)[:, None]
            normals = (p - np.asarray(self.center)) / self.size[0]
            return t, normals
        cy, sy = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        rot = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
        o = (origin - np.asarray(self.center)) @ rot
        d = dirs @ rot
        half = np.asarray(self.size)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-half - o) * inv
            t2 = (half - o) * inv
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        tnear = np.nanmax(tmin, axis=1)
        tfar = np.nanmin(tmax, axis=1)
        hit = (tnear <= tfar) & (tnear > 1e-6)
        t = np.where(hit, tnear, np.inf)
        axis = np.nanargmax(tmin, axis=1)
        local_n = np.zeros((n, 3))
        local_n[np.arange(n), axis] = -np.sign(d[np.arange(n), axis])
        normals = local_n @ rot.T
        return t, normals


@dataclass
class Camera:
    intrinsics: np.ndarray  # (3, 3)
    world_to_camera: np.ndarray  # (4, 4)
    width: int = 640
    height: int = 480


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World→camera (4, 4) for a camera at `eye` looking at `target` (OpenCV axes: x right, y down, z fwd)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: camera axes in world → world→camera rotation
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ eye
    return out


def ring_cameras(num: int = 4, radius_m: float = 0.85, height_m: float = 0.65, target=(0.0, 0.0, 0.05),
                 fx: float = 600.0, width: int = 640, height: int = 480, phase_rad: float = np.pi / 4):
    intr = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])
    cams = []
    for i in range(num):
        a = phase_rad + 2 * np.pi * i / num
        eye = (radius_m * np.cos(a), radius_m * np.sin(a), height_m)
        cams.append(Camera(intr.copy(), look_at(eye, target), width, height))
    return cams


TABLE = Primitive("box", [0.0, 0.0, -0.025], [0.6, 0.5, 0.025], 0.0, [150, 120, 90], 0)
PALETTE = [[220, 60, 50], [60, 170, 80], [60, 90, 220], [230, 190, 40], [180, 80, 200], [40, 190, 200]]


@dataclass
class SynthScene:
    primitives: list
    cameras: list

    @classmethod
    def random(cls, seed: int = 0, num_objects: int = 3, num_cameras: int = 4) -> "SynthScene":
        """A table with `num_objects` spheres and boxes that do not overlap, inside x, y ∈ [−0.3, 0.3]."""
        rng = np.random.default_rng(seed)
        prims = [TABLE]
        placed: list[tuple[np.ndarray, float]] = []
        inst = 1
        while inst <= num_objects:
            xy = rng.uniform(-0.25, 0.25, 2)
            if rng.random() < 0.5:
                r = rng.uniform(0.035, 0.06)
                center, extent = np.array([*xy, r]), r
                prim = Primitive("sphere", center.tolist(), [r])
            else:
                half = rng.uniform([0.03, 0.03, 0.025], [0.07, 0.05, 0.06])
                center, extent = np.array([*xy, half[2]]), float(np.linalg.norm(half[:2]))
                prim = Primitive("box", center.tolist(), half.tolist(), float(rng.uniform(-np.pi, np.pi)))
            if any(np.linalg.norm(center[:2] - c[:2]) < extent + e + 0.02 for c, e in placed):
                continue
            prim.color = PALETTE[(inst - 1) % len(PALETTE)]
            prim.instance = inst
            placed.append((center, extent))
            prims.append(prim)
            inst += 1
        return cls(prims, ring_cameras(num_cameras))

    @property
    def num_instances(self) -> int:
        return max(p.instance for p in self.primitives)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """True signed distance (N,) of world points (N, 3) to the union of all geometry."""
        pts = np.asarray(points, dtype=np.float64)
        return np.min(np.stack([p.sdf(pts) for p in self.primitives]), axis=0)

    def instance_sdf(self, points: np.ndarray, instance: int) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        return np.min(np.stack([p.sdf(pts) for p in self.primitives if p.instance == instance]), axis=0)

    def render(self, cam: Camera):
        """Ray-cast one camera: color (H, W, 3) uint8, depth_m (H, W) float32 (0 = miss), seg (H, W) uint8."""
        h, w = cam.height, cam.width
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)], axis=1)
        rays_cam = pix @ np.linalg.inv(cam.intrinsics).T  # z = 1, so t along these rays is the depth
        c2w = np.linalg.inv(cam.world_to_camera)
        origin = c2w[:3, 3]
        dirs = rays_cam @ c2w[:3, :3].T
        best_t = np.full(h * w, np.inf)
        best_n = np.zeros((h * w, 3))
        best_i = np.full(h * w, -1)
        for i, prim in enumerate(self.primitives):
            t, nrm = prim.intersect(origin, dirs)
            closer = t < best_t
            best_t[closer] = t[closer]
            best_n[closer] = nrm[closer]
            best_i[closer] = i
        hit = np.isfinite(best_t)
        depth = np.where(hit, best_t, 0.0).astype(np.float32)
        light = np.array([0.3, -0.2, 1.0])
        light /= np.linalg.norm(light)
        shade = 0.45 + 0.55 * np.clip(best_n @ light, 0, 1)
        pts = origin + dirs * np.where(hit, best_t, 0)[:, None]
        stripes = 0.9 + 0.1 * np.sin(pts[:, 0] * 150.0) * np.sin(pts[:, 1] * 150.0 + pts[:, 2] * 90.0)
        base = np.array([p.color for p in self.primitives] + [[0, 0, 0]], dtype=np.float64)[best_i]
        color = np.clip(base * (shade * stripes)[:, None], 0, 255)
        color[~hit] = 0
        inst = np.array([p.instance for p in self.primitives] + [0])[best_i]
        inst[~hit] = 0
        return (color.reshape(h, w, 3).astype(np.uint8), depth.reshape(h, w),
                inst.reshape(h, w).astype(np.uint8))

    def views(self) -> tuple[list[View], list[np.ndarray]]:
        """Render every camera: Views (world→camera extrinsics) and per-view segmentation maps."""
        views, segs = [], []
        for i, cam in enumerate(self.cameras):
            color, depth, seg = self.render(cam)
            views.append(View(depth, cam.intrinsics, cam.world_to_camera, color, camera_id=str(i)))
            segs.append(seg)
        return views, segs

    def to_json(self) -> str:
        return json.dumps({"primitives": [asdict(p) for p in self.primitives],
                           "cameras": [{"intrinsics": c.intrinsics.tolist(),
                                        "world_to_camera": c.world_to_camera.tolist(),
                                        "width": c.width, "height": c.height} for c in self.cameras]}, indent=1)

    @classmethod
    def from_json(cls, text: str) -> "SynthScene":
        data = json.loads(text)
        prims = [Primitive(**p) for p in data["primitives"]]
        cams = [Camera(np.array(c["intrinsics"]), np.array(c["world_to_camera"]), c["width"], c["height"])
                for c in data["cameras"]]
        return cls(prims, cams)

    def write(self, out_dir: str | Path, time_index: int = 0) -> list[View]:
        """Write the scene in the D³Fields layout plus `camera_<i>/seg/<t>.png` and `scene.json` (ground truth)."""
        from shared.core.datasets import write_d3fields_frame
        from shared.files import write_text

        views, segs = self.views()
        out = Path(out_dir)
        write_d3fields_frame(out, time_index, views, segs)
        write_text(out / "scene.json", self.to_json())
        return views
