"""Readers and writers for RGB-D datasets.

D³Fields layout (one folder per camera):
    camera_<i>/color/<t>.png          8-bit colour (BGR on disk, returned as RGB)
    camera_<i>/depth/<t>.png          uint16 depth in millimetres, 0 = none
    camera_<i>/camera_extrinsics.npy  (4, 4) world→camera
    camera_<i>/camera_params.npy      (4,) fx, fy, cx, cy
    camera_<i>/seg/<t>.png            optional instance ids (0 = background), written by the simulators

7-Scenes layout: frame-XXXXXX.color.jpg, frame-XXXXXX.depth.png (uint16 mm, 0 and 65535 = none),
frame-XXXXXX.pose.txt (4, 4) camera→world, camera-intrinsics.txt (3, 3). Poses are inverted on load so
every View carries world→camera extrinsics.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from shared.core.fusion import View
from shared.files import save_npy, write_image


class DatasetError(ValueError):
    """Unreadable or inconsistent dataset content; the message names the file."""


def _read_image(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    return img


def _read_npy(path: Path, shape: tuple) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise DatasetError(f"{path}: not a readable .npy file ({exc})") from None
    if arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: expected numbers, got dtype {arr.dtype}")
    if arr.shape != shape:
        raise DatasetError(f"{path}: expected shape {shape}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise DatasetError(f"{path}: contains NaN or inf")
    return arr


def _read_txt_matrix(path: Path, shape: tuple) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        mat = np.loadtxt(path)
    except ValueError as exc:
        raise DatasetError(f"{path}: unreadable ({exc})") from None
    if mat.shape != shape or not np.isfinite(mat).all():
        raise DatasetError(f"{path}: not a finite {shape[0]}×{shape[1]} matrix")
    return mat


def _read_depth_mm(path: Path, colour_shape: tuple) -> np.ndarray:
    """uint16 millimetre depth PNG of the same size as its colour image."""
    depth = _read_image(path, cv2.IMREAD_UNCHANGED)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise DatasetError(f"{path}: depth must be single-channel uint16 millimetres, "
                           f"got {depth.dtype} with shape {depth.shape}")
    if depth.shape != colour_shape[:2]:
        raise DatasetError(f"{path}: size {depth.shape[::-1]} differs from colour {colour_shape[1::-1]}")
    return depth


def _check_pose(path: Path, mat: np.ndarray) -> None:
    rot = mat[:3, :3]
    if not np.allclose(mat[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3):
        raise DatasetError(f"{path}: not a rigid 4×4 transform")


def camera_dirs(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder not found")
    dirs = [p for p in root.iterdir() if p.is_dir() and re.fullmatch(r"camera_\d+", p.name)]
    if not dirs:
        raise DatasetError(f"{root}: no camera_<i> folders")
    return sorted(dirs, key=lambda p: int(p.name.split("_")[1]))


def list_times(root: str | Path) -> list[int]:
    color_dir = camera_dirs(root)[0] / "color"
    return sorted(int(p.stem) for p in color_dir.glob("*.png") if p.stem.isdigit())


def load_d3fields_frame(root: str | Path, time_index: int, with_seg: bool = False):
    """Load time `time_index` of every camera. Returns views, plus seg maps (or None each) with_seg."""
    views, segs = [], []
    for cam in camera_dirs(root):
        color_path = cam / "color" / f"{time_index}.png"
        depth_path = cam / "depth" / f"{time_index}.png"
        bgr = _read_image(color_path, cv2.IMREAD_COLOR)
        depth = _read_depth_mm(depth_path, bgr.shape)
        ext_path = cam / "camera_extrinsics.npy"
        w2c = _read_npy(ext_path, (4, 4))
        _check_pose(ext_path, w2c)
        fx, fy, cx, cy = _read_npy(cam / "camera_params.npy", (4,))
        if fx <= 0 or fy <= 0:
            raise DatasetError(f"{cam / 'camera_params.npy'}: focal lengths must be positive")
        intr = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        views.append(View(depth.astype(np.float32) / 1000.0, intr, w2c, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                          camera_id=cam.name.split("_")[1]))
        if with_seg:
            seg_path = cam / "seg" / f"{time_index}.png"
            if seg_path.is_file():
                seg = _read_image(seg_path, cv2.IMREAD_UNCHANGED)
                if seg.shape != depth.shape:
                    raise DatasetError(f"{seg_path}: size differs from depth")
                segs.append(seg.astype(np.int32))
            else:
                segs.append(None)
    return (views, segs) if with_seg else views


def write_d3fields_frame(root: str | Path, time_index: int, views: list[View], segs=None) -> None:
    root = Path(root)
    for i, view in enumerate(views):
        cam = root / f"camera_{i}"
        for sub in ("color", "depth") + (("seg",) if segs is not None else ()):
            (cam / sub).mkdir(parents=True, exist_ok=True)
        if view.color is None:
            raise ValueError(f"view {i} has no colour to write")
        write_image(cam / "color" / f"{time_index}.png", cv2.cvtColor(view.color, cv2.COLOR_RGB2BGR))
        depth_mm = np.clip(np.round(view.depth_m * 1000.0), 0, 65535).astype(np.uint16)
        write_image(cam / "depth" / f"{time_index}.png", depth_mm)
        save_npy(cam / "camera_extrinsics.npy", np.asarray(view.world_to_camera, dtype=np.float64))
        k = view.intrinsics
        save_npy(cam / "camera_params.npy", np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], dtype=np.float64))
        if segs is not None and segs[i] is not None:
            write_image(cam / "seg" / f"{time_index}.png", segs[i].astype(np.uint16 if segs[i].max() > 255
                                                                          else np.uint8))


def load_7scenes_frames(root: str | Path, frame_ids: list[int]) -> list[View]:
    """Load 7-Scenes frames; pose.txt is camera→world and is inverted to world→camera here."""
    root = Path(root)
    intr = _read_txt_matrix(root / "camera-intrinsics.txt", (3, 3))
    views = []
    for fid in frame_ids:
        stem = root / f"frame-{fid:06d}"
        bgr = _read_image(Path(f"{stem}.color.jpg"), cv2.IMREAD_COLOR)
        depth = _read_depth_mm(Path(f"{stem}.depth.png"), bgr.shape)
        pose_path = Path(f"{stem}.pose.txt")
        c2w = _read_txt_matrix(pose_path, (4, 4))
        _check_pose(pose_path, c2w)
        depth_m = depth.astype(np.float32) / 1000.0
        depth_m[depth == 65535] = 0.0
        views.append(View(depth_m, intr, np.linalg.inv(c2w), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                          camera_id=f"{fid:06d}"))
    return views
