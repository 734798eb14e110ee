"""Router service: a Zenoh router (the Python session in router mode) that the other services of a
deployment connect to, with a heartbeat and a liveliness token like every service."""

from __future__ import annotations

import logging
import threading

import zenoh

from shared.bus import Bus, RouterServiceConfig, router_session_config
from shared.config import BusConfig
from shared.node import Node, service_main

log = logging.getLogger("d3f.router")


def run(cfg: RouterServiceConfig, stop: threading.Event, bus: Bus | None = None) -> None:
    session = zenoh.open(router_session_config(cfg))
    log.info("router listening on %s", ", ".join(cfg.listen))
    bus = Bus(BusConfig(), cfg.rig, "router", session=session)
    # Clients connect to the router, so it has no peer to find: only its own clients count.
    node = Node("router", cfg.rig, bus=bus, peer_wait_s=float("inf"))
    node.ready()
    try:
        stop.wait()
    finally:
        node.close()
        bus.close()
        session.close()


def main(argv: list[str] | None = None) -> int:
    return service_main("router", RouterServiceConfig, run, argv)
