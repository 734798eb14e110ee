"""The pool's dispatcher gives a frame up after `max_attempts` sends: a worker that never completes a job (it
stalls on every query, or drops each one unanswered) gets the frame exactly that many times, then the frame is
reported on the errors key and counted as failed, and it is never sent again. Real Zenoh sessions on loopback:
a hub, the dispatcher and a scripted worker (a queryable and a liveliness token, like a pool worker)."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.codec import decode
from shared.messages import ErrorReport, PoolStats, RgbdFrame
from shared.pipeline.dispatch import Dispatcher, DispatcherServiceConfig
from tests.conftest import wait_for
from tests.test_loop import Hub

RIG, POOL, WORKER = "giveup", "features", "silent"


def _frame(seq: int) -> RgbdFrame:
    rng = np.random.default_rng(seq)
    return RgbdFrame(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id="0",
                     color=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                     depth=rng.uniform(0.5, 1.5, (24, 32)).astype(np.float32),
                     intrinsics=np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]), world_to_camera=np.eye(4))


class NeverCompletes:
    """A pool worker that takes every job and completes none: `stall` holds each query open until it times out
    at the dispatcher; `drop` ends each at once without an answer. Counts the sends of each frame."""

    def __init__(self, bus: Bus, how: str):
        self.how = how
        self.sends: Counter = Counter()
        self._held: list = []
        self._lock = threading.Lock()
        self._queryable = bus.session.declare_queryable(keys.worker_jobs(RIG, POOL, WORKER), self._on_query)
        self._token = bus.session.liveliness().declare_token(keys.worker_token(RIG, POOL, WORKER))

    def _on_query(self, query) -> None:
        f = decode(query.payload.to_bytes())
        with self._lock:
            self.sends[(f.camera_id, f.seq)] += 1
            if self.how == "stall":
                self._held.append(query)  # kept alive, never answered
        if self.how == "drop":
            query.drop()

    def close(self) -> None:
        with self._lock:
            held, self._held = self._held, []
        for q in held:
            q.drop()
        self._token.undeclare()
        self._queryable.undeclare()


@pytest.fixture
def pool():
    made = []

    def make(how: str, **cfg):
        hub = Hub(RIG)
        stats = hub.record(keys.pool_stats(RIG, POOL), PoolStats)
        dcfg = DispatcherServiceConfig(rig=RIG, pool=POOL, stats_period_s=0.2, bus=hub.peer(), **cfg)
        dbus, wbus = Bus(dcfg.bus, RIG, "dispatcher"), Bus(hub.peer(), RIG, "extractor")
        dispatcher = Dispatcher(dcfg, dbus)
        worker = NeverCompletes(wbus, how)
        made.append((hub, dbus, wbus, dispatcher, worker))
        assert wait_for(lambda: WORKER in dispatcher.workers(), 10), "the worker's token was not seen"
        assert wait_for(lambda: len(stats) > 0, 10), "no pool stats reached the hub"  # both ways live
        return hub, dispatcher, worker, stats

    yield make
    for hub, dbus, wbus, dispatcher, worker in made:
        dispatcher.close()
        worker.close()
        for b in (wbus, dbus, hub.bus):
            b.close()


def _deliver(hub: Hub, dispatcher: Dispatcher, msg: RgbdFrame) -> None:
    """Publish until the dispatcher has it (the same frame again is one job: its copies are ignored)."""
    before = dispatcher.counts["received"]

    def got():
        hub.bus.publish(keys.rgbd(RIG, msg.camera_id), msg)
        return dispatcher.counts["received"] > before

    assert wait_for(got, 10, poll_s=0.05), "the frame never reached the dispatcher"


def _gave_up(hub: Hub, seq: int) -> list[ErrorReport]:
    return [e for e in list(hub.errors) if e.source == "dispatcher" and f"frame {seq}: given up" in e.message]


# (how the worker fails, max_attempts, job_timeout_s, the reason reported). A dropped query ends at once; its
# timeout is long so that a loaded machine cannot make the end look like a timeout.
@pytest.mark.parametrize("how,max_attempts,timeout_s,why", [
    ("stall", 3, 0.15, f"no answer from worker {WORKER} within 0.15 s"),
    ("drop", 2, 5.0, f"worker {WORKER} went away"),
])
def test_a_frame_no_worker_completes_is_sent_max_attempts_times_then_given_up(pool, how, max_attempts, timeout_s,
                                                                               why):
    hub, dispatcher, worker, stats = pool(how, job_timeout_s=timeout_s, max_attempts=max_attempts)
    _deliver(hub, dispatcher, _frame(1))
    assert wait_for(lambda: _gave_up(hub, 1), 15), (hub.errors, dispatcher.counts)
    report = _gave_up(hub, 1)
    assert [e.message for e in report] == [f"camera 0 frame 1: given up after {max_attempts} sends ({why})"]
    assert report[0].key == keys.rgbd(RIG, "0")
    assert worker.sends[("0", 1)] == max_attempts
    # Never again: a later frame reaches the same worker (after its back-off), the given-up one does not.
    _deliver(hub, dispatcher, _frame(2))
    assert wait_for(lambda: worker.sends[("0", 2)] >= 1, 15), worker.sends
    assert worker.sends[("0", 1)] == max_attempts
    c = dispatcher.counts
    lost = "timeouts" if how == "stall" else "workers_lost"
    assert c[lost] >= max_attempts and c["resent"] >= max_attempts - 1 and c["completed"] == 0, c
    assert wait_for(lambda: stats[-1].failed >= 1, 10)  # the pool's own stats say so too
    assert len(_gave_up(hub, 1)) == 1  # reported once
