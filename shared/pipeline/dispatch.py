"""The extraction pool's dispatcher: camera frames → exactly one live worker each → results published once.

Zenoh has no work queue (every subscriber gets every sample; a `get` goes to the same queryable every time), so
the pool is built from two primitives it has:

- discovery by liveliness: each worker holds a token on `keys.worker_token(rig, pool, id)`; the dispatcher's
  liveliness subscriber (with history) hears joins and leaves, a crash included (its session's links close);
- jobs as queries: to hand frame F to worker W the dispatcher sends `get(keys.worker_jobs(rig, pool, W),
  payload=F, timeout=job_timeout_s)`; the replies are W's results. A query ends (its final callback runs) when
  W has answered, when the timeout passes, or at once when W's session goes away, so a job is never left
  waiting on a dead worker.

State, all in this process and under one lock: per camera a queue of frames waiting (at most
`max_pending_per_camera`, 1 = latest wins: a newer frame replaces the waiting one, which is counted as dropped;
one more is kept when it belongs to a capture some of whose frames are already out, so that set can finish)
and a queue of jobs to re-send (never dropped: a frame a worker already took is finished or given up, not
lost); per worker at most one job in flight. Re-sends go first; then frames of a capture (stamp) of which some
frames are already out, then the oldest capture, so that under overload frame sets get finished. Each result is published by this process only, from the first
attempt that brings it; a later result of the same frame (a stalled worker that recovered before its query
timed out, or one re-sent after a worker left) is counted as a duplicate and discarded.

Frames are re-sent when their worker leaves (liveliness), when its query ends without an answer (its
session closed), or when it has not answered within `job_timeout_s` (stalled); after `max_attempts` sends the
frame is given up and reported. A stalled worker is kept from new jobs for a back-off that doubles with each
further timeout; one that answers `busy` (still on an earlier job) for `busy_backoff_s`. A worker's error
answer (the frame cannot be processed) is final: it is reported, not re-sent, so a poison frame cannot go
round the pool.

Each published result carries an attachment: JSON of the worker's timing (see `shared.pipeline.extraction`)
plus `received_ns` (frame accepted here), `dispatched_ns` (this attempt sent), `reply_ns` (answer received),
`published_ns`, `attempts` and `worker`, all `time.time_ns()`: what `d3f bench pipeline` splits latency by.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from collections import OrderedDict, deque

import numpy as np
import zenoh

from shared import keys
from shared.codec import decode
from shared.config import BusConfig
from shared.messages import FeatureMap, InstanceMasks, MessageError, PoolStats, RgbdFrame
from shared.pipeline.extraction import BUSY, REFUSED, parse_timing
from shared.pipeline.inputs import image_too_big

log = logging.getLogger("d3f.dispatcher")

RESULT_TYPES = {"features": FeatureMap, "masks": InstanceMasks}
MAX_BACKOFF_S = 60.0


@dataclasses.dataclass
class DispatcherServiceConfig:
    rig: str = "default"
    pool: str = "features"  # the pool's name: its workers join it under d3f/<rig>/jobs/<pool>/…
    cameras: list = dataclasses.field(default_factory=list)  # empty: every camera of the rig
    # What every job's replies must hold, one message each: "features" (FeatureMap), "masks" (InstanceMasks).
    results: list = dataclasses.field(default_factory=lambda: ["features"])
    job_timeout_s: float = 5.0  # no answer by then: the worker is stalled and the job goes to another
    max_attempts: int = 3  # workers a frame is tried on before it is given up (and reported)
    max_pending_per_camera: int = 1  # frames waiting for a worker per camera; 1 = latest wins
    busy_backoff_s: float = 0.2  # a worker that answered busy is not asked again for this long
    max_image_pixels: int = 1920 * 1080  # larger frames are refused before they are held
    stats_period_s: float = 1.0  # PoolStats every this many seconds
    rgbd_stale_after_s: float = 2.0  # no camera frame for this long makes the heartbeat `degraded`
    latency_window: int = 200  # jobs the PoolStats latency percentiles are taken over
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if not self.results or any(r not in RESULT_TYPES for r in self.results) or len(set(self.results)) != len(self.results):
            raise ValueError(f"results must be distinct entries of {sorted(RESULT_TYPES)}, got {self.results}")
        for name in ("job_timeout_s", "busy_backoff_s", "stats_period_s", "rgbd_stale_after_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if self.max_attempts < 1 or self.max_pending_per_camera < 1 or self.latency_window < 1:
            raise ValueError("max_attempts, max_pending_per_camera and latency_window must be at least 1")
        for cam in self.cameras:
            keys.rgbd(self.rig, str(cam))


@dataclasses.dataclass(eq=False)
class Job:
    """One frame: its identity (camera, capture stamp, seq), the encoded frame as received, and its fate."""

    camera: str
    seq: int
    stamp_ns: int
    raw: bytes
    received_ns: int
    attempts: int = 0
    done: bool = False
    dispatched_ns: int = 0  # first send

    @property
    def key(self) -> tuple:
        return self.camera, self.stamp_ns, self.seq


@dataclasses.dataclass(eq=False)
class Attempt:
    job: Job
    worker: str
    sent_ns: int
    sent_mono: float
    replies: list = dataclasses.field(default_factory=list)  # (payload bytes, timing dict, received_ns)
    errors: list = dataclasses.field(default_factory=list)
    settled: bool = False


@dataclasses.dataclass(eq=False)
class WorkerState:
    attempt: Attempt | None = None
    cooldown_until: float = 0.0
    last_free: float = 0.0
    timeouts_in_a_row: int = 0
    jobs: int = 0


class Dispatcher:
    """The pool on one bus. `on_result(job, attempt, published_ns)` (optional) hears every published result."""

    def __init__(self, cfg: DispatcherServiceConfig, bus, node=None, on_result=None):
        self.cfg = cfg
        self.bus = bus
        self.node = node
        self.on_result = on_result
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._workers: dict[str, WorkerState] = {}
        self._fresh: dict[str, deque] = {}
        self._retry: deque = deque()
        self._seen: OrderedDict = OrderedDict()  # frame keys accepted recently (bounded): duplicates ignored
        self._set_progress: OrderedDict = OrderedDict()  # capture stamp → frames of it sent to workers
        self._results: queue.Queue = queue.Queue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._latency_ms: deque = deque(maxlen=cfg.latency_window)
        self._drop_times: deque = deque(maxlen=10_000)
        self.counts = dict(received=0, dispatched=0, completed=0, dropped_stale=0, resent=0, timeouts=0,
                           workers_lost=0, failed=0, duplicates=0, rejected=0)
        self.dropped_per_camera: dict[str, int] = {str(c): 0 for c in cfg.cameras}
        self._stats_seq = 0
        self._stop = threading.Event()
        if node is not None:
            node.watch_input("rgbd", cfg.rgbd_stale_after_s)
            node.set_status_hook(self.health)
        s = bus.session
        self._closables = [
            s.liveliness().declare_subscriber(keys.all_workers(cfg.rig, cfg.pool), self._on_liveliness, history=True),
            s.declare_subscriber(keys.all_rgbd(cfg.rig), self._on_frame),
        ]
        self._threads = [threading.Thread(target=self._dispatch_loop, name="dispatch", daemon=True),
                         threading.Thread(target=self._publish_loop, name="dispatch-publish", daemon=True)]
        for t in self._threads:
            t.start()

    # -- intake -------------------------------------------------------------------------------------------
    def _on_frame(self, sample) -> None:
        key = str(sample.key_expr)
        raw = sample.payload.to_bytes()
        try:
            frame = decode(raw)
            if not isinstance(frame, RgbdFrame):
                raise MessageError("type", f"expected rgbd_frame, got {frame.TYPE}")
        except MessageError as exc:
            self._reject(key, f"malformed message: {exc}")
            return
        problem = image_too_big(f"camera {frame.camera_id} frame {frame.seq}", frame.color.shape,
                                self.cfg.max_image_pixels)
        if problem:
            self._reject(key, problem)
            return
        if self.cfg.cameras and frame.camera_id not in self.cfg.cameras:
            return
        if self.node is not None:
            self.node.saw("rgbd")
        job = Job(frame.camera_id, int(frame.seq), int(frame.stamp_ns), raw, time.time_ns())
        with self._lock:
            if job.key in self._seen:
                return  # the same frame twice (a republishing source): one job
            self._seen[job.key] = True
            while len(self._seen) > 4096:
                self._seen.popitem(last=False)
            waiting = self._fresh.setdefault(job.camera, deque())
            waiting.append(job)
            # Latest wins, except for one frame per camera: the oldest waiting frame of a capture some of whose
            # frames are already out. Without that exception an overloaded pool computes parts of many frame
            # sets and completes none (the frames it has not reached yet are always replaced by a newer capture).
            kept = next((j for j in waiting if self._set_progress.get(j.stamp_ns, 0) > 0), None)
            while len(waiting) - (kept is not None) > self.cfg.max_pending_per_camera:
                old = next(j for j in waiting if j is not kept)
                waiting.remove(old)
                self.counts["dropped_stale"] += 1
                self.dropped_per_camera[old.camera] = self.dropped_per_camera.get(old.camera, 0) + 1
                self._drop_times.append(time.monotonic())
            self.counts["received"] += 1
            self._wake.notify_all()

    def _reject(self, key: str, message: str) -> None:
        with self._lock:
            self.counts["rejected"] += 1
        self.bus.report_error(key, message)

    # -- workers ------------------------------------------------------------------------------------------
    def _on_liveliness(self, sample) -> None:
        wid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._workers.setdefault(wid, WorkerState(last_free=time.monotonic()))
                self._wake.notify_all()
            log.info("worker %s joined pool %s", wid, self.cfg.pool)
            return
        with self._lock:
            state = self._workers.pop(wid, None)
        log.info("worker %s left pool %s", wid, self.cfg.pool)
        if state is not None and state.attempt is not None:
            self._settle(state.attempt, left=True)

    def workers(self) -> list[str]:
        with self._lock:
            return sorted(self._workers)

    # -- dispatch -----------------------------------------------------------------------------------------
    def _next_pair(self, now: float):
        """(job, worker id) to send next, or None. Re-sends first, then the oldest waiting frame of any camera;
        the free worker that has waited longest (so a worker that joins gets the next job)."""
        free = [(st.last_free, wid) for wid, st in self._workers.items()
                if st.attempt is None and st.cooldown_until <= now]
        if not free:
            return None
        while self._retry and self._retry[0].done:
            self._retry.popleft()
        if self._retry:
            job = self._retry.popleft()
        else:
            # Frames of a capture some of whose frames are already out go first, then the oldest capture: under
            # overload this finishes frame sets instead of spreading the work over sets none of which completes.
            heads = [(-self._set_progress.get(j.stamp_ns, 0), j.stamp_ns, j.received_ns, cam, j)
                     for cam, q in self._fresh.items() for j in q]
            if not heads:
                return None
            job = min(heads, key=lambda h: h[:4])[4]
            self._fresh[job.camera].remove(job)
            self._set_progress[job.stamp_ns] = self._set_progress.get(job.stamp_ns, 0) + 1
            while len(self._set_progress) > 256:
                self._set_progress.popitem(last=False)
        return job, min(free)[1]

    def _dispatch_loop(self) -> None:
        next_stats = time.monotonic() + self.cfg.stats_period_s
        while not self._stop.is_set():
            sends = []
            with self._lock:
                now = time.monotonic()
                while (pair := self._next_pair(now)) is not None:
                    job, wid = pair
                    att = Attempt(job, wid, time.time_ns(), now)
                    job.attempts += 1
                    job.dispatched_ns = job.dispatched_ns or att.sent_ns
                    st = self._workers[wid]
                    st.attempt = att
                    st.jobs += 1
                    self.counts["dispatched"] += 1
                    sends.append(att)
                if not sends:
                    self._wake.wait(0.02)
            for att in sends:
                self._send(att)
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + self.cfg.stats_period_s
                try:
                    self.bus.publish(keys.pool_stats(self.cfg.rig, self.cfg.pool), self.stats())
                except Exception:
                    log.exception("could not publish pool stats")

    def _send(self, att: Attempt) -> None:
        def on_reply(reply):
            if reply.ok is not None:
                att.replies.append((reply.ok.payload.to_bytes(), parse_timing(reply.ok.attachment), time.time_ns()))
            else:
                text = reply.err.payload.to_bytes().decode("utf-8", "replace")
                if text == BUSY.decode() or text.startswith(REFUSED):
                    att.errors.append(text.removeprefix(REFUSED))
                # anything else is Zenoh's own (a timeout): no answer from the worker

        try:
            self.bus.session.get(keys.worker_jobs(self.cfg.rig, self.cfg.pool, att.worker),
                                 zenoh.handlers.Callback(on_reply, lambda: self._settle(att)),
                                 payload=att.job.raw, timeout=self.cfg.job_timeout_s,
                                 # Only the chosen worker's queryable is on this key; ALL keeps a broader
                                 # queryable (a storage on d3f/**) from being preferred as a "best match".
                                 target=zenoh.QueryTarget.ALL,
                                 # Every reply counts: by default Zenoh keeps only the last reply per key.
                                 consolidation=zenoh.ConsolidationMode.NONE)
        except Exception as exc:  # a closing session: treat like a worker that did not answer
            log.warning("job to %s not sent: %s", att.worker, exc)
            self._settle(att)

    def _settle(self, att: Attempt, left: bool = False) -> None:
        """An attempt is over: its query ended (`left` False) or its worker left before it did."""
        report = None
        with self._lock:
            first = not att.settled
            att.settled = True
            now = time.monotonic()
            st = self._workers.get(att.worker)
            if st is not None and st.attempt is att:
                st.attempt = None
                st.last_free = now
            job = att.job
            # An answer that ended normally is checked whole (a worker answering with fewer results than the
            # pool expects is misconfigured, and re-sending would not help); one cut short by a leave is re-sent.
            complete = bool(att.replies) and not left
            if complete:
                if st is not None:
                    st.timeouts_in_a_row = 0
                if job.done:
                    self.counts["duplicates"] += 1
                else:
                    job.done = True
                    self._results.put(att)
            elif first and att.errors and all(e == BUSY.decode() for e in att.errors):
                job.attempts -= 1  # not tried: the worker was still on an earlier job
                if st is not None:
                    st.cooldown_until = now + self.cfg.busy_backoff_s
                if not job.done:
                    self._retry.appendleft(job)
            elif first and att.errors and not job.done:
                job.done = True
                self.counts["failed"] += 1
                report = f"camera {job.camera} frame {job.seq}: worker {att.worker}: {att.errors[0]}"
            elif first and not job.done:
                if not left and now - att.sent_mono >= 0.9 * self.cfg.job_timeout_s:
                    self.counts["timeouts"] += 1
                    if st is not None:
                        st.timeouts_in_a_row += 1
                        st.cooldown_until = now + min(MAX_BACKOFF_S, self.cfg.job_timeout_s
                                                      * 2 ** (st.timeouts_in_a_row - 1))
                    why = f"no answer from worker {att.worker} within {self.cfg.job_timeout_s} s"
                else:
                    self.counts["workers_lost"] += 1
                    if st is not None:
                        st.cooldown_until = now + 0.5
                    why = f"worker {att.worker} went away"
                if job.attempts >= self.cfg.max_attempts:
                    job.done = True
                    self.counts["failed"] += 1
                    report = f"camera {job.camera} frame {job.seq}: given up after {job.attempts} sends ({why})"
                else:
                    self.counts["resent"] += 1
                    self._retry.append(job)
                    log.info("camera %s frame %d: %s; re-sending", job.camera, job.seq, why)
            self._wake.notify_all()
        if report:
            self.bus.report_error(keys.rgbd(self.cfg.rig, job.camera), report)

    # -- results ------------------------------------------------------------------------------------------
    def _publisher(self, key: str):
        pub = self._publishers.get(key)
        if pub is None:
            # Block, not drop, under congestion: a result cost a model run and is published only once.
            pub = self._publishers[key] = self.bus.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        return pub

    def _check_result(self, att: Attempt) -> list[tuple[str, bytes]]:
        job, out, seen = att.job, [], set()
        for blob, _, _ in att.replies:
            msg = decode(blob)
            part = next((p for p, t in RESULT_TYPES.items() if isinstance(msg, t)), None)
            if part not in self.cfg.results or part in seen:
                raise MessageError("type", f"unexpected {msg.TYPE} in the results (expected {self.cfg.results})")
            if (msg.camera_id, msg.frame_seq, msg.stamp_ns) != (job.camera, job.seq, job.stamp_ns):
                raise MessageError("frame_seq", f"result of camera {msg.camera_id} frame {msg.frame_seq} at "
                                                f"{msg.stamp_ns} answers camera {job.camera} frame {job.seq} at {job.stamp_ns}")
            seen.add(part)
            key = keys.features(self.cfg.rig, job.camera) if part == "features" else keys.masks(self.cfg.rig, job.camera)
            out.append((key, blob))
        missing = [p for p in self.cfg.results if p not in seen]
        if missing:
            raise MessageError("results", f"no {', '.join(missing)} in the answer: pool {self.cfg.pool} expects "
                                          f"{self.cfg.results} from every worker (extractor `masks`, dispatcher `results`)")
        return out

    def _publish_loop(self) -> None:
        while not self._stop.is_set():
            try:
                att = self._results.get(timeout=0.1)
            except queue.Empty:
                continue
            job = att.job
            try:
                outputs = self._check_result(att)
            except MessageError as exc:
                with self._lock:
                    self.counts["failed"] += 1
                self.bus.report_error(keys.worker_jobs(self.cfg.rig, self.cfg.pool, att.worker),
                                      f"camera {job.camera} frame {job.seq}: bad result from worker {att.worker}: {exc}")
                continue
            try:
                self._publish_result(att, outputs)
            except Exception as exc:  # this thread publishes every result: it must outlive one failure
                log.exception("result of camera %s frame %s not published", job.camera, job.seq)
                with self._lock:
                    self.counts["failed"] += 1
                self.bus.report_error(keys.worker_jobs(self.cfg.rig, self.cfg.pool, att.worker),
                                      f"camera {job.camera} frame {job.seq}: result not published: "
                                      f"{type(exc).__name__}: {exc}")

    def _publish_result(self, att, outputs) -> None:
        """Put each checked result once, with the job's timing as attachment."""
        job = att.job
        published = time.time_ns()
        timing = json.dumps({**att.replies[-1][1], "received_ns": job.received_ns, "dispatched_ns": att.sent_ns,
                             "reply_ns": att.replies[-1][2], "published_ns": published, "attempts": job.attempts,
                             "worker": att.worker}).encode()
        for key, blob in outputs:
            self._publisher(key).put(blob, attachment=timing)
        with self._lock:
            self.counts["completed"] += 1
            self._latency_ms.append((published - job.stamp_ns) * 1e-6)
        if self.on_result is not None:
            try:
                self.on_result(job, att, published)
            except Exception:
                log.exception("on_result hook failed")

    # -- status -------------------------------------------------------------------------------------------
    def stats(self) -> PoolStats:
        with self._lock:
            lat = np.asarray(self._latency_ms, dtype=float)
            cams = sorted(set(self.dropped_per_camera) | set(self._fresh))
            self._stats_seq += 1
            return PoolStats(rig=self.cfg.rig, seq=self._stats_seq, stamp_ns=time.time_ns(),
                             pool=self.cfg.pool, workers=sorted(self._workers),
                             busy_workers=sum(st.attempt is not None for st in self._workers.values()),
                             pending=sum(len(q) for q in self._fresh.values()) + len(self._retry),
                             latency_window=len(lat),
                             latency_median_ms=float(np.median(lat)) if len(lat) else 0.0,
                             latency_p95_ms=float(np.percentile(lat, 95)) if len(lat) else 0.0,
                             cameras=cams, dropped_per_camera=np.array([self.dropped_per_camera.get(c, 0) for c in cams],
                                                                       np.int64),
                             **self.counts)

    def health(self):
        """For the Node's heartbeat: degraded without workers, or while dropping frames (overloaded)."""
        with self._lock:
            workers = len(self._workers)
            now = time.monotonic()
            recent = sum(1 for t in self._drop_times if now - t < 5.0)
        if not workers:
            return "degraded", f"no live workers in pool {self.cfg.pool}"
        if recent:
            return "degraded", (f"overloaded: {recent} stale frames dropped in the last 5 s with {workers} workers "
                                f"({self.counts['dropped_stale']} in all)")
        return None

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._wake.notify_all()
        for t in self._threads:
            t.join(timeout=2)
        for c in self._closables + list(self._publishers.values()):
            try:
                c.undeclare()
            except Exception:
                pass
        self._publishers.clear()
