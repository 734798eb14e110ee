"""Viewer service: everything on the rig's keys streamed to rerun, to a running viewer (`url`) or into an
.rrd file (`rrd`), with the default layout of `shared.viewer`."""

from __future__ import annotations

import logging
import threading

from shared.bus import Bus
from shared.node import Node, service_main
from shared.viewer import LiveViewer, RerunLogger, ViewerConfig, open_stream

log = logging.getLogger("d3f.viewer")


def run(cfg: ViewerConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    node = Node("viewer", cfg.rig, cfg.bus, bus=bus)
    rec = open_stream(None if cfg.url else cfg.rrd, cfg.url or None, [str(c) for c in cfg.cameras])
    viewer = LiveViewer(node.bus, cfg.keys.replace("{rig}", cfg.rig), rec, cfg.capacity,
                        RerunLogger(rec, cfg.arm_base_xyz_m, cfg.arm_base_rpy_rad))
    log.info("viewer: %s → %s", cfg.keys.replace("{rig}", cfg.rig), cfg.url or cfg.rrd)
    node.ready()
    try:
        stop.wait()
    finally:
        viewer.close()
        rec.disconnect()
        node.close()
    log.info("viewer: %d messages shown", viewer.logged)
    return viewer.logged


def main(argv: list[str] | None = None) -> int:
    return service_main("viewer", ViewerConfig, run, argv)
