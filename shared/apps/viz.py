"""Rerun recordings of fused scenes: cameras, images, points coloured by instance and by fused colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.files import atomic_write


def write_recording(path: str | Path, views, layers: dict[str, tuple[np.ndarray, np.ndarray]],
                    keypoints: tuple[np.ndarray, np.ndarray] | None = None, app_id: str = "d3fields") -> Path:
    """Save an .rrd file. `layers`: entity name → (points (N, 3) world metres, colours (N, 3) uint8).
    Cameras are logged with camera→world transforms (the inverse of each view's world→camera)."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        _record(rr, tmp, views, layers, keypoints, app_id)
    return path


def _record(rr, path: Path, views, layers, keypoints, app_id: str) -> None:
    rec = rr.RecordingStream(app_id)
    rec.save(str(path))
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for view in views:
            c2w = np.linalg.inv(view.world_to_camera)
            ent = f"world/camera_{view.camera_id}"
            rec.log(ent, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=True)
            h, w = view.depth_m.shape
            rec.log(f"{ent}/image", rr.Pinhole(image_from_camera=view.intrinsics, width=w, height=h), static=True)
            if view.color is not None:
                rec.log(f"{ent}/image/rgb", rr.Image(view.color), static=True)
            rec.log(f"{ent}/image/depth", rr.DepthImage(view.depth_m, meter=1.0), static=True)
        for name, (pts, cols) in layers.items():
            rec.log(f"world/{name}", rr.Points3D(np.asarray(pts, np.float32), colors=np.asarray(cols, np.uint8),
                                                radii=0.002), static=True)
        if keypoints is not None:
            from shared.core.mesh import instance_colors

            pts, inst = keypoints
            rec.log("world/keypoints", rr.Points3D(pts, colors=instance_colors(inst), radii=0.006), static=True)
    finally:
        # flush blocks until the file sink has written everything: only then may the file be renamed (or,
        # after an error, deleted without the sink still writing to it).
        rec.flush()
        try:
            rec.disconnect()
        except Exception:
            pass
