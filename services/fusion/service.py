"""Fusion service: config → session → subscribe (rgbd, masks) → fuse + keypoints → publish KeypointSet.

Zenoh callbacks only file messages into the assembler; the fusion itself runs in this service's worker
thread on the newest complete frame set, so a slow fusion never stalls the session.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np

from services.common import Heartbeats, service_main
from services.fusion.assembler import FrameSetAssembler
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.core.fusion import DescriptorField, View, labels_to_probs
from shared.core.keypoints import extract_keypoints
from shared.messages import InstanceMasks, KeypointSet, RgbdFrame

log = logging.getLogger("d3f.fusion")


@dataclasses.dataclass
class FusionServiceConfig:
    rig: str = "default"
    cameras: list = dataclasses.field(default_factory=lambda: ["0", "1", "2", "3"])
    bounds: list = dataclasses.field(default_factory=lambda: [-0.4, 0.4, -0.35, 0.35, 0.0, 0.2])  # world m
    per_instance: int = 100
    mu: float = 0.02
    device: str = "cpu"
    # Where instance masks come from: "bus" (InstanceMasks messages: extraction workers or the sim), or a
    # mask backend computed here from the frames, e.g. {"type": "geometry"}.
    masks: object = "bus"
    # Keypoint descriptors: "color" (fused RGB) or a feature backend, e.g. {"type": "classical"}.
    features: object = "color"
    max_sets: int = 0  # 0 = run until stopped
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        b = np.asarray(self.bounds, dtype=float)
        if b.shape != (6,) or not (b[1::2] > b[0::2]).all():
            raise ValueError(f"bounds must be [x0, x1, y0, y1, z0, z1] with x0 < x1 etc., got {self.bounds}")
        if self.per_instance < 1:
            raise ValueError("per_instance must be at least 1")


def _bus_masks(cfg: FusionServiceConfig, entry: dict, shapes: list) -> tuple[list[np.ndarray], dict]:
    """Per-view probabilities (H, W, M+1) from InstanceMasks messages, over one shared id range."""
    labels, num = {}, 0
    for cam in cfg.cameras:
        m: InstanceMasks = entry[(cam, "masks")]
        if m.label_map is not None:
            num = max(num, int(m.label_map.max(initial=0)))
        else:
            num = max(num, m.probs.shape[0] - 1)
        for i, name in zip(m.instance_ids.tolist(), m.labels):
            labels[int(i)] = name
    out = []
    for cam, shape in zip(cfg.cameras, shapes):
        m = entry[(cam, "masks")]
        if m.label_map is not None:
            if m.label_map.shape != shape:
                raise ValueError(f"camera {cam}: mask {m.label_map.shape} and depth {shape} differ")
            out.append(labels_to_probs(m.label_map.astype(np.int64), num))
        else:
            probs = np.moveaxis(np.asarray(m.probs, dtype=np.float32), 0, -1)
            if probs.shape[-1] != num + 1:
                raise ValueError(f"camera {cam}: {probs.shape[-1] - 1} instances, others have {num}")
            out.append(probs)
    return out, labels


class FrameSetFuser:
    """The core work of the service for one complete frame set, with the configured backends."""

    def __init__(self, cfg: FusionServiceConfig):
        from shared.perception.features import make_feature_backend
        from shared.perception.masks import make_mask_backend

        self.cfg = cfg
        self.mask_backend = None if cfg.masks == "bus" else make_mask_backend(cfg.masks)
        self.feature_backend = None if cfg.features == "color" else make_feature_backend(cfg.features)

    def __call__(self, entry: dict):
        cfg = self.cfg
        views = []
        for cam in cfg.cameras:
            f: RgbdFrame = entry[(cam, "rgbd")]
            views.append(View(f.depth_m(), f.intrinsics, f.world_to_camera, np.asarray(f.color), camera_id=cam))
        if self.mask_backend is None:
            masks, labels = _bus_masks(cfg, entry, [v.depth_m.shape for v in views])
        else:
            results = self.mask_backend.segment_views(views)
            num = results[0].num_instances if results else 0
            masks = [labels_to_probs(r.label_map, num) for r in results]
            labels = {i: name for i, name in enumerate(results[0].labels, start=1)} if results else {}
        field = DescriptorField(views, mu=cfg.mu, device=cfg.device)
        layer = "color"
        if self.feature_backend is not None:
            field.add_layer("feats", [self.feature_backend.extract(v.color).feats for v in views])
            layer = "feats"
        res = extract_keypoints(field, np.asarray(cfg.bounds).reshape(3, 2), cfg.per_instance, masks=masks,
                                feature_layer=layer)
        return res, [labels.get(i, f"instance_{i}") for i in range(1, masks[0].shape[-1])]


def fuse_frame_set(cfg: FusionServiceConfig, entry: dict):
    """Views (and masks) of every camera → KeypointResult and instance labels."""
    return FrameSetFuser(cfg)(entry)


def run(cfg: FusionServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    own_bus = bus is None
    bus = bus or Bus(cfg.bus, cfg.rig, "fusion")
    fuser = FrameSetFuser(cfg)
    assembler = FrameSetAssembler(cfg.cameras, ("rgbd", "masks") if cfg.masks == "bus" else ("rgbd",))

    def on_rgbd(key, msg: RgbdFrame):
        assembler.add(msg.seq, msg.camera_id, "rgbd", msg)

    def on_masks(key, msg: InstanceMasks):
        assembler.add(msg.frame_seq, msg.camera_id, "masks", msg)

    bus.subscribe(keys.all_rgbd(cfg.rig), on_rgbd, expected=RgbdFrame)
    bus.subscribe(keys.all_masks(cfg.rig), on_masks, expected=InstanceMasks)
    beats = Heartbeats(bus, "fusion")
    done = 0
    try:
        while not stop.is_set():
            item = assembler.take(timeout_s=0.2)
            if item is None:
                continue
            seq, entry = item
            t0 = time.perf_counter()
            try:
                res, labels = fuser(entry)
            except Exception as exc:  # bad data in one set must not stop the service
                log.exception("frame set %d failed", seq)
                bus.report_error(keys.all_rgbd(cfg.rig), f"frame set {seq}: {type(exc).__name__}: {exc}")
                continue
            stamp = entry[(cfg.cameras[0], "rgbd")].stamp_ns
            bus.publish(keys.keypoints(cfg.rig),
                        KeypointSet(rig=cfg.rig, seq=seq, stamp_ns=stamp, labels=labels,
                                    points=res.points.astype(np.float32), instance=res.instance.astype(np.int32),
                                    feats=None if res.feats is None else res.feats.astype(np.float32)))
            done += 1
            log.info("frame set %d: %d keypoints in %.2f s", seq, len(res.points), time.perf_counter() - t0)
            if cfg.max_sets and done >= cfg.max_sets:
                break
    finally:
        beats.stop()
        if own_bus:
            bus.close()
    return done


def main(argv: list[str] | None = None) -> int:
    return service_main("fusion", FusionServiceConfig, run, argv)
