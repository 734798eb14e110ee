"""Fusion service: config → session → subscribe (rgbd, masks) → the fusion stage → publish KeypointSet.

Zenoh callbacks only file messages into the assembler; the fusion itself runs in this service's worker
thread on the newest complete frame set, so a slow fusion never stalls the session. Each KeypointSet goes
out with an attachment, JSON of `time.time_ns()` stamps: `complete_ns` (the set's last input filed, after
its receive and decode), `start_ns` (fusion began), `done_ns` (fused), `publish_ns` (before encode and put).
"""

from __future__ import annotations

import json
import logging
import threading
import time

from shared import keys
from shared.bus import Bus
from shared.core.fusion import Cancelled
from shared.messages import FeatureMap, InstanceMasks, RgbdFrame
from shared.node import Node, service_main
from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig, assembly_parts, keypoint_message
from shared.pipeline.frameset import FrameSetAssembler
from shared.pipeline.inputs import filing_callback, next_frame_set

log = logging.getLogger("d3f.fusion")


def run(cfg: FusionServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    node = Node("fusion", cfg.rig, cfg.bus, bus=bus)
    bus = node.bus
    fuser = FrameSetFuser(cfg)
    assembler = FrameSetAssembler(cfg.cameras, assembly_parts(cfg), tolerance_ns=int(cfg.set_tolerance_s * 1e9))

    def filing(part):  # oversized inputs are refused before they are held
        return filing_callback(assembler, part, cfg.max_image_pixels, bus.report_error)

    node.subscribe(keys.all_rgbd(cfg.rig), filing("rgbd"), expected=RgbdFrame, input="rgbd",
                   stale_after_s=cfg.stale_after_s)
    if cfg.masks == "bus":
        node.subscribe(keys.all_masks(cfg.rig), filing("masks"), expected=InstanceMasks, input="masks",
                       stale_after_s=cfg.stale_after_s)
    if cfg.features == "bus":
        node.subscribe(keys.all_features(cfg.rig), filing("features"), expected=FeatureMap, input="features",
                       stale_after_s=cfg.stale_after_s)
    node.ready()
    done = seq = 0
    try:
        while not stop.is_set():
            item = next_frame_set(assembler, bus.report_error, keys.all_rgbd(cfg.rig))
            if item is None:
                continue
            stamp, entry, complete_ns = item
            seq += 1
            t0, start_ns = time.perf_counter(), time.time_ns()
            where = keys.all_rgbd(cfg.rig)
            # Named by this service's own count and the first camera's frame seq, which users see on the bus.
            name = f"frame set {seq} (frames {entry[(cfg.cameras[0], 'rgbd')].seq})"
            log.info("%s: fusing", name)
            try:
                fused = fuser(entry, warn=lambda text: bus.report_error(where, f"{name}: {text}"),
                              should_stop=stop.is_set)
            except Cancelled:
                log.info("%s: cancelled after %.2f s, stopping", name, time.perf_counter() - t0)
                break
            except ValueError as exc:  # bad data in one set must not stop the service
                bus.report_error(where, f"{name}: {exc}")
                continue
            except Exception as exc:
                log.exception("%s failed", name)
                bus.report_error(where, f"{name}: {type(exc).__name__}: {exc}")
                continue
            res = fused.keypoints
            done_ns = time.time_ns()
            timing = {"complete_ns": complete_ns, "start_ns": start_ns, "done_ns": done_ns, "publish_ns": time.time_ns()}
            bus.publish(keys.keypoints(cfg.rig),
                        keypoint_message(cfg.rig, seq, stamp, fused),
                        attachment=json.dumps(timing).encode())
            done += 1
            log.info("%s: %d keypoints in %.2f s", name, len(res.points), time.perf_counter() - t0)
            if cfg.max_sets and done >= cfg.max_sets:
                break
    finally:
        node.close()
    return done


def main(argv: list[str] | None = None) -> int:
    return service_main("fusion", FusionServiceConfig, run, argv)
