"""Surface mesh of the fused field: marching cubes at d = 0 over a box, coloured, written as PLY."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from shared.core.fusion import DescriptorField
from shared.files import atomic_write

# Instance colours (RGB uint8); index 0 = background.
INSTANCE_PALETTE = np.array([[128, 128, 128], [230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48],
                             [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
                             [0, 128, 128], [170, 110, 40]], dtype=np.uint8)


def instance_colors(labels: np.ndarray) -> np.ndarray:
    """Instance ids (N,) → RGB uint8 (N, 3); ids past the palette wrap around (skipping background)."""
    lab = np.asarray(labels, dtype=np.int64)
    idx = np.where(lab <= 0, 0, (lab - 1) % (len(INSTANCE_PALETTE) - 1) + 1)
    return INSTANCE_PALETTE[idx]


def field_volume(field: DescriptorField, bounds, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance on a grid of cell centres over bounds ((x0, x1), (y0, y1), (z0, z1)): (X, Y, Z) float32 and
    the origin (3,) of cell (0, 0, 0). Unseen space counts as empty (+μ), space hidden more than μ behind an
    observed surface as inside (−μ)."""
    b = np.asarray(bounds, dtype=np.float64).reshape(3, 2)
    axes = [np.arange(b[i, 0] + voxel_m / 2, b[i, 1], voxel_m) for i in range(3)]
    if any(len(a) < 2 for a in axes):
        raise ValueError(f"bounds {b.tolist()} are smaller than two voxels of {voxel_m} m")
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    s = field.evaluate(torch.from_numpy(grid.astype(np.float32)), details=True)
    vol = torch.where(s.valid, s.dist, torch.where(s.occluded, -field.mu, field.mu))
    shape = tuple(len(a) for a in axes)
    return vol.numpy().reshape(shape), np.array([a[0] for a in axes])


def extract_mesh(field: DescriptorField, bounds, voxel_m: float = 0.004):
    """Marching cubes at d = 0: vertices (V, 3) world metres float32, faces (F, 3) int32."""
    from skimage.measure import marching_cubes

    vol, origin = field_volume(field, bounds, voxel_m)
    if not (vol.min() < 0 < vol.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel_m,) * 3)
    return (verts + origin).astype(np.float32), faces.astype(np.int32)


def vertex_colors(field: DescriptorField, verts: np.ndarray, mode: str, pca=None,
                  feature_layer: str = "feats") -> np.ndarray:
    """RGB uint8 (V, 3) for vertices: mode "instance" (argmax of the masks layer), "color" (fused colour)
    or "pca" (3-component PCA of the fused features; fitted on these vertices unless `pca` is given)."""
    if len(verts) == 0:
        return np.zeros((0, 3), np.uint8)
    if mode == "instance":
        probs = field.evaluate(verts, layers=("masks",)).layers["masks"].float().numpy()
        return instance_colors(probs.argmax(1))
    if mode == "color":
        rgb = field.evaluate(verts, layers=("color",)).layers["color"].float().numpy()
        return (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
    if mode == "pca":
        from shared.core.pca import FeaturePCA

        feats = field.evaluate(verts, layers=(feature_layer,)).layers[feature_layer].float().numpy()
        pca = pca or FeaturePCA.fit(feats)
        return (pca.transform(feats) * 255).round().astype(np.uint8)
    raise ValueError(f"unknown colour mode {mode!r}: instance, color or pca")


def write_ply(path: str | Path, verts: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with float vertices, optional uchar RGB, int32 triangle lists."""
    verts = np.asarray(verts, dtype="<f4")
    faces = np.asarray(faces, dtype="<i4")
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}",
              "property float x", "property float y", "property float z"]
    fields = [("xyz", "<f4", (3,))]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("rgb", "u1", (3,)))
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    vrec = np.empty(len(verts), dtype=fields)
    vrec["xyz"] = verts
    if colors is not None:
        vrec["rgb"] = np.asarray(colors, dtype=np.uint8)
    frec = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    frec["n"] = 3
    frec["idx"] = faces
    with atomic_write(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())


def read_ply(path: str | Path):
    """Read what write_ply writes: vertices (V, 3), faces (F, 3), colours (V, 3) or None."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if header[0] != "ply" or "binary_little_endian" not in header[1]:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in header if h.startswith("element face")).split()[-1])
    has_rgb = any(h.endswith(" red") for h in header)
    vdt = [("xyz", "<f4", (3,))] + ([("rgb", "u1", (3,))] if has_rgb else [])
    v = np.frombuffer(data, dtype=vdt, count=nv, offset=end)
    f = np.frombuffer(data, dtype=[("n", "u1"), ("idx", "<i4", (3,))], count=nf, offset=end + v.nbytes)
    return v["xyz"].copy(), f["idx"].copy(), (v["rgb"].copy() if has_rgb else None)
