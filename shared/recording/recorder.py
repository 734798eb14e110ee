"""The recorder: a Zenoh subscriber persisting every sample to MCAP, and a queryable answering Zenoh storage
selectors from what it recorded.

Queries: `<keyexpr>` → the latest recorded sample of every matching key; `<keyexpr>?_time=[a..b]` → every
matching sample whose arrival time lies in the range, in arrival order. Replies carry the original key and
payload and a Zenoh timestamp equal to the sample's arrival time. A `_time` that does not parse is answered
with an error reply naming the problem.

Threads: Zenoh callbacks only stamp the arrival time and queue the bytes; one writer thread writes them and
flushes every flush period; one query thread answers queries, so neither disk nor a large query stalls the
session's other callbacks.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from shared.codec import decode
from shared.messages import MessageError
from shared.recording.mcapio import RecordedSample, RecordingError, RecordingWriter, read_chunk
from shared.recording.timerange import TimeRange, TimeRangeError, parse_time_range

log = logging.getLogger(__name__)


class KeyMatcher:
    """Cached `intersects` between a query's key expression and recorded keys."""

    def __init__(self, key_expr: str):
        self._ke = zenoh.KeyExpr(key_expr)
        self._cache: dict[str, bool] = {}

    def __call__(self, key: str) -> bool:
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = self._ke.intersects(zenoh.KeyExpr(key))
        return hit


class SampleStore:
    """What a live recording can answer: the latest sample per key and samples in a time range (flushed
    chunks read back from disk, plus those still in memory)."""

    def __init__(self, writer: RecordingWriter):
        self.writer = writer
        self._latest: dict[str, RecordedSample] = {}
        self._lock = threading.Lock()

    def note(self, sample: RecordedSample) -> None:
        with self._lock:
            self._latest[sample.key] = sample

    def latest(self, key_expr: str) -> list[RecordedSample]:
        match = KeyMatcher(key_expr)
        with self._lock:
            return sorted((s for k, s in self._latest.items() if match(k)), key=lambda s: s.log_time_ns)

    def in_range(self, key_expr: str, tr: TimeRange) -> list[RecordedSample]:
        match = KeyMatcher(key_expr)
        lo, hi = tr.first_ns(), tr.last_ns()
        chunks, pending = self.writer.snapshot()
        out = []
        for ref in chunks:
            if (lo is not None and ref.end_ns < lo) or (hi is not None and ref.start_ns > hi):
                continue
            if not any(match(k) for k in ref.keys):
                continue
            out += [s for s in read_chunk(ref) if match(s.key) and tr.contains(s.log_time_ns)]
        out += [s for s in pending if match(s.key) and tr.contains(s.log_time_ns)]
        out.sort(key=lambda s: s.log_time_ns)  # stable: equal arrival times keep their recorded order
        return out


def zenoh_timestamp(t_ns: int, ident) -> zenoh.Timestamp:
    sec, nanos = divmod(int(t_ns), 1_000_000_000)
    return zenoh.Timestamp(zenoh.NTP64(sec, nanos), ident)


def answer(query, store: SampleStore, ident) -> int:
    """Reply to one storage query; returns the number of samples sent."""
    key_expr = str(query.key_expr)
    text = query.parameters.get("_time")
    try:
        samples = store.latest(key_expr) if text is None else store.in_range(key_expr, parse_time_range(text))
    except TimeRangeError as exc:
        query.reply_err(str(exc))
        return 0
    for s in samples:
        query.reply(s.key, s.payload, timestamp=zenoh_timestamp(s.log_time_ns, ident))
    return len(samples)


@dataclass
class RecorderStats:
    received: int = 0
    written: int = 0
    dropped: int = 0  # refused because the queue was full (the writer could not keep up)
    queries: int = 0
    replies: int = 0
    failed: str = ""  # why recording stopped early, if it did
    max_queued_bytes: int = 0  # the most that ever waited for the writer
    view_errors: int = 0  # samples recorded without their Foxglove view (it could not be made)


class Recorder:
    """Records `key_exprs` on `session` into `writer` and answers storage queries on them.

    max_queue_bytes bounds what waits for the writer thread; beyond it samples are dropped and counted,
    never buffered without limit. `on_error(text)` hears about a recording that had to stop (quota, disk).
    """

    def __init__(self, session: zenoh.Session, key_exprs: list[str], writer: RecordingWriter,
                 queryable: bool = True, max_queue_bytes: int = 512 << 20, on_error=None, view=None):
        if not key_exprs:
            raise ValueError("the recorder needs at least one key expression to record")
        self.session, self.writer = session, writer
        # `view` (a shared.recording.foxglove_view.McapView) adds each sample's Foxglove topics to the file.
        self.view = view
        self.store = SampleStore(writer)
        self.stats = RecorderStats()
        self.on_error = on_error or (lambda text: log.error("%s", text))
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._max_queue_bytes = max_queue_bytes
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._ident = session.new_timestamp().get_id()
        self._subs = [session.declare_subscriber(ke, self._on_sample) for ke in key_exprs]
        self._queries = None
        if queryable:
            # Not `complete`: a query routed by best match (the pool's jobs, on keys under d3f/**) must still reach
            # the queryable made for it rather than this storage.
            self._queries = [session.declare_queryable(ke, zenoh.handlers.FifoChannel(256), complete=False)
                             for ke in key_exprs]
        self._threads = [threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)]
        if queryable:
            self._threads.append(threading.Thread(target=self._query_loop, name="recorder-queries", daemon=True))
        for t in self._threads:
            t.start()

    @property
    def failed(self) -> str:
        return self.writer.error if self.writer.error != "closed" else ""

    def _on_sample(self, sample) -> None:
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        with self._lock:
            self.stats.received += 1
            if self._queued_bytes + len(payload) > self._max_queue_bytes:
                self.stats.dropped += 1
                return
            # Stamped under the lock that orders the queue, so arrival times never go backwards in the file.
            self._queue.append((key, payload, time.time_ns()))
            self._queued_bytes += len(payload)
            self.stats.max_queued_bytes = max(self.stats.max_queued_bytes, self._queued_bytes)
        self._wake.set()

    def _write_loop(self) -> None:
        while True:
            self._wake.wait(min(0.05, self.writer.cfg.flush_period_s / 4))
            self._wake.clear()
            while True:
                with self._lock:
                    if not self._queue:
                        break
                    key, payload, t = self._queue.popleft()
                    self._queued_bytes -= len(payload)
                if self.writer.error:
                    continue  # stopped: the rest is discarded (already reported)
                try:
                    self.store.note(self.writer.write(key, payload, t))
                    self.stats.written += 1
                    if self.view is not None:
                        self._write_view(key, payload, t)
                except RecordingError as exc:
                    self.on_error(str(exc))
            if self.writer.due():
                try:
                    self.writer.flush()
                except RecordingError as exc:
                    self.on_error(str(exc))
            if self._stop.is_set():
                with self._lock:
                    if not self._queue:
                        return

    def _write_view(self, key: str, payload: bytes, t: int) -> None:
        """The sample's Foxglove topics; one that cannot be shown is still recorded as it came."""
        try:
            msg = decode(payload)
        except MessageError:
            return  # recorded byte for byte above; a malformed payload has nothing to show
        try:
            self.view.write(msg, t)
        except RecordingError:
            raise
        except Exception as exc:  # one odd message must not end the recording
            self.stats.view_errors += 1
            if self.stats.view_errors == 1:
                log.warning("%s: no Foxglove view of this sample: %s: %s", key, type(exc).__name__, exc)

    def _query_loop(self) -> None:
        while not self._stop.is_set():
            busy = False
            for q in self._queries:
                try:
                    query = q.try_recv()
                except Exception:  # the session closed under us: nothing more will come
                    return
                if query is None:
                    continue
                busy = True
                try:
                    with query:  # leaving the block sends the final reply
                        self.stats.queries += 1
                        self.stats.replies += answer(query, self.store, self._ident)
                except Exception:
                    log.exception("query %s failed", query.selector)
            if not busy:
                time.sleep(0.002)

    def close(self) -> None:
        """Stop receiving, write what is queued, close the file (with its summary)."""
        for s in self._subs:
            s.undeclare()
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=30)
        for q in self._queries or []:
            q.undeclare()
        self.writer.close()
