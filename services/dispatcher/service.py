"""Dispatcher service: the extraction pool's front. Takes camera frames (latest wins per camera), sends each
to exactly one live worker, re-sends when a worker dies or stalls, publishes every result once on the
features key and the pool's counters (drops included) on its stats key."""

from __future__ import annotations

import logging
import threading

from shared.node import Node, service_main
from shared.pipeline.dispatch import Dispatcher, DispatcherServiceConfig

log = logging.getLogger("d3f.dispatcher")


def run(cfg: DispatcherServiceConfig, stop: threading.Event, bus=None) -> dict:
    """Dispatch until `stop`; returns the final counters."""
    node = Node("dispatcher", cfg.rig, cfg.bus, bus=bus)
    dispatcher = None
    try:
        dispatcher = Dispatcher(cfg, node.bus, node=node)
        node.ready()
        stop.wait()
    finally:
        if dispatcher is not None:
            dispatcher.close()
            log.info("dispatcher: %s", dispatcher.counts)
        node.close()
    return dict(dispatcher.counts) if dispatcher is not None else {}


def main(argv: list[str] | None = None) -> int:
    return service_main("dispatcher", DispatcherServiceConfig, run, argv)
