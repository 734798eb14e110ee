"""Viewer service: everything on the rig's keys streamed to rerun, to a running viewer (`url`) or into an
.rrd file (`rrd`), with the default layout of `shared.apps.viewer`; or, with `foxglove: true`, served to Foxglove
over its WebSocket protocol (`d3f view --foxglove`)."""

from __future__ import annotations

import logging
import threading

from shared.bus import Bus
from shared.node import Node, service_main
from shared.apps.viewer import LiveViewer, RerunLogger, ViewerServiceConfig, open_stream

log = logging.getLogger("d3f.viewer")


def run(cfg: ViewerServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    node = Node("viewer", cfg.rig, cfg.bus, bus=bus)
    keys = cfg.keys.replace("{rig}", cfg.rig)
    if cfg.foxglove:
        from shared.recording.foxglove_view import FoxgloveConverter, LiveView

        rec = None
        live = LiveView(cfg.foxglove_host, cfg.foxglove_port, FoxgloveConverter(cfg.arm_base_xyz_m, cfg.arm_base_rpy_rad))
        viewer = LiveViewer(node.bus, keys, None, cfg.capacity, live)
        where = f"Foxglove at ws://{cfg.foxglove_host}:{live.port} (read-only)"
        if cfg.foxglove_host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("viewer: the Foxglove server listens on %s, beyond this host; it has no access control "
                        "of its own", cfg.foxglove_host)
    else:
        live = None
        rec = open_stream(None if cfg.url else cfg.rrd, cfg.url or None, [str(c) for c in cfg.cameras])
        viewer = LiveViewer(node.bus, keys, rec, cfg.capacity, RerunLogger(rec, cfg.arm_base_xyz_m, cfg.arm_base_rpy_rad))
        where = cfg.url or cfg.rrd
    log.info("viewer: %s → %s", keys, where)
    node.ready()
    try:
        stop.wait()
    finally:
        viewer.close()
        if rec is not None:
            rec.disconnect()
        if live is not None:
            live.close()
        node.close()
    log.info("viewer: %d messages shown", viewer.logged)
    return viewer.logged


def main(argv: list[str] | None = None) -> int:
    return service_main("viewer", ViewerServiceConfig, run, argv)
