"""The camera interface every backend implements (`CameraBackend` yielding `CameraFrame` sets) and what the
hardware backends share: their error for an absent camera, the lazy import of a vendor SDK, and the check of
their `cameras` list. Imports no backend, so backends and the registry (shared/drivers/camera.py) both import
it without importing each other."""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np


@dataclass
class CameraFrame:
    """color (H, W, 3) uint8 RGB; depth_m (H, W) float32 metres (0 = none); intrinsics (3, 3);
    world_to_camera (4, 4); seg (H, W) instance ids or None (ground truth, simulated sources only)."""

    camera_id: str
    color: np.ndarray
    depth_m: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    seg: np.ndarray | None = None


class CameraBackend(abc.ABC):
    @abc.abstractmethod
    def frame_sets(self) -> Iterator[list[CameraFrame]]:
        """Frame sets, one CameraFrame per camera captured together, until the source ends."""

    def close(self) -> None:
        pass


class CameraUnavailable(RuntimeError):
    """The camera asked for is not connected, not readable, or stopped sending."""


def import_sdk(name: str, hint: str):
    """The vendor module `name`, or ImportError carrying `hint` (the package and the pip command)."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ImportError(f"{hint} (import {name} failed: {exc})") from exc


def check_cameras(cameras) -> list[dict]:
    """The `cameras` list of a hardware backend's config, checked: ids unique, a calibration each."""
    if not isinstance(cameras, (list, tuple)) or not cameras:
        raise ValueError("cameras must be a non-empty list of {id, serial | bag, calibration}")
    out, seen = [], set()
    for i, cam in enumerate(cameras):
        if not isinstance(cam, dict):
            raise ValueError(f"cameras[{i}] must be a mapping, got {cam!r}")
        unknown = set(cam) - {"id", "serial", "mxid", "bag", "calibration"}
        if unknown:
            raise ValueError(f"cameras[{i}]: unknown keys {sorted(unknown)}")
        cid = str(cam.get("id", i))
        if not cid or cid in seen:
            raise ValueError(f"cameras[{i}]: id {cid!r} empty or repeated")
        seen.add(cid)
        if not cam.get("calibration"):
            raise ValueError(f"camera {cid!r}: calibration (a world→camera file) is required")
        out.append({**cam, "id": cid})
    return out
