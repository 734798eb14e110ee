"""What every service shares: logging set-up, heartbeats, a stop event wired to SIGINT/SIGTERM."""

from __future__ import annotations

import logging
import signal
import threading
import time

from shared import keys
from shared.bus import Bus
from shared.messages import Heartbeat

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
