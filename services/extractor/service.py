"""Extractor service: one pool worker. It joins its pool (liveliness token + jobs queryable), computes the
configured feature backend on each frame a dispatcher sends it and answers with the FeatureMap; any number
run at once, on this host or others, and may come and go while the pipeline runs."""

from __future__ import annotations

import logging
import threading

from shared.node import Node, service_main
from shared.pipeline.extraction import ExtractionWorker, Extractor, ExtractorServiceConfig

log = logging.getLogger("d3f.extractor")


def run(cfg: ExtractorServiceConfig, stop: threading.Event, bus=None) -> int:
    """Serve jobs until `stop`; returns how many were answered with results."""
    node = Node("extractor", cfg.rig, cfg.bus, bus=bus)
    kind = cfg.features.get("type") if isinstance(cfg.features, dict) else cfg.features
    node.starting(f"loading the {kind} feature backend")
    worker = None
    try:
        extractor = Extractor(cfg)  # loads the model before joining the pool: no job waits on a cold start
        worker = ExtractionWorker(cfg, node.bus, extractor, worker_id=cfg.worker_id or node.instance)
        log.info("extractor %s: %s features, pool %s", worker.id, extractor.backend.name, cfg.pool)
        node.ready()
        stop.wait()
    finally:
        if worker is not None:
            worker.close()
        node.close()
    return worker.jobs_done if worker is not None else 0


def main(argv: list[str] | None = None) -> int:
    return service_main("extractor", ExtractorServiceConfig, run, argv)
