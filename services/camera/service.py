"""Camera service: config → session → capture → publish RgbdFrame per camera (+ ground-truth masks)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time

import numpy as np

from services.camera.backends import make_backend
from services.common import Heartbeats, stop_on_signals
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig, load
from shared.messages import InstanceMasks, RgbdFrame

log = logging.getLogger("d3f.camera")


@dataclasses.dataclass
class CameraServiceConfig:
    rig: str = "default"
    backend: dict = dataclasses.field(default_factory=lambda: {"type": "synth"})
    rate_hz: float = 2.0
    max_frame_sets: int = 0  # 0 = run until stopped
    publish_masks: bool = True  # ground-truth segmentation of simulated sources, labelled sim-oracle
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")


def run(cfg: CameraServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    """Publish frame sets until `stop` is set or max_frame_sets are out; returns how many were sent."""
    backend = make_backend(cfg.backend)
    own_bus = bus is None
    bus = bus or Bus(cfg.bus, cfg.rig, "camera")
    beats = Heartbeats(bus, "camera")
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
                bus.publish(keys.rgbd(cfg.rig, f.camera_id),
                            RgbdFrame(rig=cfg.rig, seq=sent, stamp_ns=stamp, camera_id=f.camera_id,
                                      color=f.color, depth=f.depth_m.astype(np.float32),
                                      intrinsics=f.intrinsics, world_to_camera=f.world_to_camera))
                if cfg.publish_masks and f.seg is not None:
                    ids = np.unique(f.seg[f.seg > 0]).astype(np.int32)
                    bus.publish(keys.masks(cfg.rig, f.camera_id),
                                InstanceMasks(rig=cfg.rig, seq=sent, stamp_ns=stamp, camera_id=f.camera_id,
                                              frame_seq=sent, backend="sim-oracle",
                                              labels=[f"instance_{i}" for i in ids],
                                              label_map=f.seg.astype(np.int32),
                                              scores=np.ones(len(ids), np.float32), instance_ids=ids))
            if cfg.max_frame_sets and sent >= cfg.max_frame_sets:
                break
            stop.wait(max(0.0, period - (time.monotonic() - t0)))
    finally:
        beats.stop()
        backend.close()
        if own_bus:
            bus.close()
    log.info("camera: %d frame sets published", sent)
    return sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="d3f service camera")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    cfg = load(CameraServiceConfig, args.config, args.set)
    run(cfg, stop_on_signals())
    return 0
