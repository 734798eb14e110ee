"""What every service shares: logging set-up, heartbeats, a stop event wired to SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time

import numpy as np

from shared import keys
from shared.bus import Bus
from shared.config import load
from shared.messages import Heartbeat, InstanceMasks, RgbdFrame

log = logging.getLogger(__name__)


class Heartbeats:
    """Publishes a Heartbeat for `service` every `period_s` from a daemon thread until stopped."""

    def __init__(self, bus: Bus, service: str, period_s: float = 1.0, status=lambda: "ok"):
        self._bus, self._service, self._period, self._status = bus, service, period_s, status
        self._stop = threading.Event()
        self._start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"{service}-heartbeat", daemon=True)
        self._thread.start()

    def _run(self):
        seq = 0
        while not self._stop.wait(self._period):
            seq += 1
            try:
                self._bus.publish(keys.heartbeat(self._bus.rig, self._service),
                                  Heartbeat(rig=self._bus.rig, seq=seq, stamp_ns=time.time_ns(),
                                            service=self._service, status=self._status(),
                                            uptime_s=time.monotonic() - self._start))
            except Exception:
                log.exception("heartbeat failed")

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2)


def stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop


def publish_frame(bus: Bus, rig: str, seq: int, stamp_ns: int, camera_id: str, color, depth_m, intrinsics,
                  world_to_camera, seg=None, labels: dict | None = None) -> None:
    """One camera's RgbdFrame and, for simulated sources with ground truth, its segmentation as
    InstanceMasks labelled sim-oracle (labels: instance id → name)."""
    bus.publish(keys.rgbd(rig, camera_id),
                RgbdFrame(rig=rig, seq=seq, stamp_ns=stamp_ns, camera_id=camera_id, color=color,
                          depth=np.asarray(depth_m, dtype=np.float32), intrinsics=intrinsics,
                          world_to_camera=world_to_camera))
    if seg is None:
        return
    ids = np.unique(seg[seg > 0]).astype(np.int32)
    bus.publish(keys.masks(rig, camera_id),
                InstanceMasks(rig=rig, seq=seq, stamp_ns=stamp_ns, camera_id=camera_id, frame_seq=seq,
                              backend="sim-oracle", labels=[(labels or {}).get(int(i), f"instance_{i}") for i in ids],
                              label_map=np.asarray(seg, dtype=np.int32), scores=np.ones(len(ids), np.float32),
                              instance_ids=ids))


def service_main(name: str, config_cls, run, argv: list[str] | None = None) -> int:
    """`d3f service <name> [--config FILE] [--set key=value ...]`: load the typed config, run until signalled."""
    p = argparse.ArgumentParser(prog=f"d3f service {name}")
    p.add_argument("--config", default=None, help="YAML file under deploy/")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    args = p.parse_args(argv)
    run(load(config_cls, args.config, args.set), stop_on_signals())
    return 0
