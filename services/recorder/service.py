"""Recorder service: every sample on the configured keys into MCAP files, and a queryable answering Zenoh
storage selectors (latest value per key, or `_time=[a..b]` ranges) from them."""

from __future__ import annotations

import threading

from shared.bus import Bus
from shared.node import service_main
from shared.recording.stage import RecorderServiceConfig, run_recorder


def run(cfg: RecorderServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    return run_recorder(cfg, stop, bus).written


def main(argv: list[str] | None = None) -> int:
    return service_main("recorder", RecorderServiceConfig, run, argv)
