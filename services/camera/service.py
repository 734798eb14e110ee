"""Camera service: config → session → capture → publish RgbdFrame per camera (+ ground-truth masks)."""

from __future__ import annotations

import logging
import threading
import time

from shared.bus import Bus
from shared.drivers.camera import CameraServiceConfig, make_backend
from shared.node import Node, publish_frame, service_main

log = logging.getLogger("d3f.camera")


def run(cfg: CameraServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    """Publish frame sets until `stop` is set or max_frame_sets are out; returns how many were sent."""
    backend = make_backend(cfg.backend)
    node = Node("camera", cfg.rig, cfg.bus, bus=bus)
    bus = node.bus
    node.ready()  # no inputs; the backend is open
    sent = 0
    period = 1.0 / cfg.rate_hz
    try:
        for frame_set in backend.frame_sets():
            if stop.is_set():
                break
            t0 = time.monotonic()
            stamp = time.time_ns()
            sent += 1
            for f in frame_set:
                publish_frame(bus, cfg.rig, sent, stamp, f.camera_id, f.color, f.depth_m, f.intrinsics,
                              f.world_to_camera, f.seg if cfg.publish_masks else None)
            if cfg.max_frame_sets and sent >= cfg.max_frame_sets:
                break
            stop.wait(max(0.0, period - (time.monotonic() - t0)))
    except Exception as exc:
        node.fail(f"capture failed: {type(exc).__name__}: {exc}")
        raise
    finally:
        node.close()
        backend.close()
    log.info("camera: %d frame sets published", sent)
    return sent


def main(argv: list[str] | None = None) -> int:
    return service_main("camera", CameraServiceConfig, run, argv)
