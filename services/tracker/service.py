"""Tracker service: config → session → subscribe (keypoints, rgbd) → the tracker stage → publish Track.

Zenoh callbacks only file messages (keypoints as the next reference, frames — and with features: bus the
extraction pool's FeatureMaps — into the capture-time assembler); tracking runs in this service's worker
thread on the newest complete frame set. Each Track goes out with an attachment, JSON of `time.time_ns()`
stamps: `complete_ns` (the set's last input filed, after its receive and decode), `start_ns` (tracking
began), `done_ns` (tracked), `publish_ns` (before encode and put)."""

from __future__ import annotations

import json
import logging
import threading
import time

from shared import keys
from shared.bus import Bus
from shared.messages import FeatureMap, KeypointSet, RgbdFrame
from shared.node import Node, service_main
from shared.pipeline.frameset import FrameSetAssembler
from shared.pipeline.inputs import filing_callback, next_frame_set
from shared.pipeline.tracker import TrackerServiceConfig, TrackerStage, check_keypoints

log = logging.getLogger("d3f.tracker")


def run(cfg: TrackerServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    """Track until `stop`; returns how many Track messages were published."""
    node = Node("tracker", cfg.rig, cfg.bus, bus=bus)
    stage = TrackerStage(cfg)
    assembler = FrameSetAssembler(cfg.cameras, cfg.parts(), tolerance_ns=int(cfg.set_tolerance_s * 1e9))

    def on_keypoints(key, msg: KeypointSet):
        problem = check_keypoints(cfg, msg)
        if problem:
            node.bus.report_error(key, problem)
            return
        stage.offer_keypoints(msg)

    def filing(part):  # oversized inputs are refused before they are held
        return filing_callback(assembler, part, cfg.max_image_pixels, node.bus.report_error)

    node.subscribe(keys.keypoints(cfg.rig), on_keypoints, expected=KeypointSet, input="keypoints",
                   stale_after_s=max(cfg.stale_after_s, 10.0))  # fusion is the slowest stage
    node.subscribe(keys.all_rgbd(cfg.rig), filing("rgbd"), expected=RgbdFrame, input="rgbd",
                   stale_after_s=cfg.stale_after_s)
    if cfg.features == "bus":
        node.subscribe(keys.all_features(cfg.rig), filing("features"), expected=FeatureMap, input="features",
                       stale_after_s=cfg.stale_after_s)

    def lost():
        if stage.tracker is not None or stage.lost_at_ns is None:
            return None
        stale = "".join(f"; {n} stale {age:.1f} s" for n, age in node.stale_inputs())
        return "degraded", f"track lost: waiting for keypoints captured after the loss{stale}"

    node.set_status_hook(lost)
    node.ready()
    sent = 0
    where = keys.all_rgbd(cfg.rig)
    last_note = ""
    try:
        while not stop.is_set():
            item = next_frame_set(assembler, node.bus.report_error, where)
            if item is None:
                continue
            stamp, entry, complete_ns = item
            t0, start_ns = time.perf_counter(), time.time_ns()
            try:
                out = stage.step(stamp, entry)
                done_ns = time.time_ns()
            except (ValueError, KeyError) as exc:
                node.bus.report_error(where, f"frame set captured at {stamp} ns: {exc}")
                continue
            except Exception as exc:  # one bad set must not end the service
                log.exception("tracking failed")
                node.bus.report_error(where, f"frame set captured at {stamp} ns: {type(exc).__name__}: {exc}")
                continue
            if out.lost:
                node.bus.report_error(keys.tracks(cfg.rig), out.note)
            elif out.note and out.note != last_note:
                log.info("%s", out.note)
            last_note = out.note
            if out.track is not None:
                timing = {"complete_ns": complete_ns, "start_ns": start_ns, "done_ns": done_ns,
                          "publish_ns": time.time_ns()}
                node.bus.publish(keys.tracks(cfg.rig), out.track, attachment=json.dumps(timing).encode())
                sent += 1
                log.debug("track %d (keypoints %d) in %.2f s", out.track.seq, out.track.source_seq,
                          time.perf_counter() - t0)
    finally:
        node.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    return service_main("tracker", TrackerServiceConfig, run, argv)
