"""The recorder as a node: config → session → Recorder on the configured keys → heartbeats until stopped,
the duration is over, or recording had to stop. Used by the recorder service and by `d3f record`."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

from shared.bus import Bus
from shared.config import BusConfig
from shared.node import Node
from shared.recording.mcapio import RecordingWriter, WriterConfig
from shared.recording.recorder import Recorder, RecorderStats
from shared.robot import description as gen3

log = logging.getLogger("d3f.recorder")


@dataclasses.dataclass
class RecorderServiceConfig:
    """keys: key expressions to record, `{rig}` replaced by the rig. out: the first file (rotation adds
    .1, .2, … before the suffix). duration_s: stop after this long (0: until stopped). queryable: answer
    storage queries on the recorded keys."""

    rig: str = "default"
    keys: list = dataclasses.field(default_factory=lambda: ["d3f/{rig}/**"])  # key expressions to record
    out: str = "recordings/session.mcap"  # the first file; rotation adds .1, .2, … before the suffix
    duration_s: float = 0.0  # stop after this long; 0: until stopped
    queryable: bool = True  # answer storage queries on the recorded keys
    max_queue_mb: float = 512.0  # samples waiting for the writer; beyond, new ones are dropped (counted)
    # Also write Foxglove's well-known schemas (shared.recording.foxglove_view) beside the project's channels,
    # so Foxglove shows the file as it is; the arm's links are drawn on the mount below.
    foxglove: bool = False
    arm_base_xyz_m: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_XYZ_M))
    arm_base_rpy_rad: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_RPY_RAD))
    writer: WriterConfig = dataclasses.field(default_factory=WriterConfig)  # flushing, rotation, quota of the files
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if not self.keys:
            raise ValueError("keys: at least one key expression to record")
        if self.duration_s < 0 or self.max_queue_mb <= 0:
            raise ValueError("duration_s must be ≥ 0 and max_queue_mb positive")
        self.writer.validate()

    def key_exprs(self) -> list[str]:
        return [k.replace("{rig}", self.rig) for k in self.keys]


def run_recorder(cfg: RecorderServiceConfig, stop: threading.Event, bus: Bus | None = None,
                 ready: threading.Event | None = None, end_on_failure: bool = False) -> RecorderStats:
    """Record until `stop` or `duration_s`; returns the recorder's counts. When recording has to stop (quota,
    full disk) the error goes to the errors key and the heartbeat; the node then keeps answering queries
    from what it has, unless `end_on_failure` (the command line's choice)."""
    node = Node("recorder", cfg.rig, cfg.bus, bus=bus)
    where = cfg.key_exprs()[0]

    def on_error(text: str) -> None:
        node.fail(text)
        node.bus.report_error(where, text)

    writer = RecordingWriter(cfg.out, cfg.writer)
    view = None
    if cfg.foxglove:
        from shared.recording.foxglove_view import FoxgloveConverter, McapView

        view = McapView(writer, FoxgloveConverter(cfg.arm_base_xyz_m, cfg.arm_base_rpy_rad))
    rec = Recorder(node.bus.session, cfg.key_exprs(), writer, queryable=cfg.queryable,
                   max_queue_bytes=int(cfg.max_queue_mb * (1 << 20)), on_error=on_error, view=view)
    log.info("recording %s to %s%s", cfg.key_exprs(), cfg.out, " with Foxglove's schemas" if view else "")
    node.ready()
    if ready is not None:
        ready.set()
    t0 = time.monotonic()
    reported_drops = 0
    try:
        while not stop.wait(0.1):
            if cfg.duration_s and time.monotonic() - t0 >= cfg.duration_s:
                break
            if end_on_failure and rec.failed:
                break
            if rec.stats.dropped > reported_drops:  # the disk or the writer cannot keep up
                node.bus.report_error(where, f"{rec.stats.dropped - reported_drops} samples dropped: the "
                                             f"writer queue is full ({cfg.max_queue_mb} MB)")
                reported_drops = rec.stats.dropped
    finally:
        rec.close()
        node.close()
    s = rec.stats
    s.failed = rec.failed
    log.info("recorded %d of %d samples (%d dropped) into %s", s.written, s.received, s.dropped,
             ", ".join(str(p) for p in writer.files))
    return s

