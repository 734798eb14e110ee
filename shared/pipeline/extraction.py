"""The extraction stage: one camera frame (RgbdFrame) → its dense descriptors (FeatureMap) and, optionally, its
instance masks (InstanceMasks), and the pool worker that runs it for a dispatcher (`shared.pipeline.dispatch`).

A worker holds a liveliness token on `keys.worker_token(rig, pool, id)` while it can take work and a queryable
on `keys.worker_jobs(rig, pool, id)`. A job is a `get` whose payload is the encoded frame; the worker answers
it with one reply per result message (the FeatureMap, then the masks), or an error reply: `busy` when a job is already
running (it takes one at a time), otherwise `refused: ` and the reason the frame cannot be processed. Results travel back to
the dispatcher, never straight onto the features key: only the dispatcher knows whether the frame's result
has already been published by another worker it re-sent the job to, so only it can publish exactly once.

Each reply's attachment is a small JSON object of when the worker received, decoded, computed and encoded the
job (`time.time_ns()`, comparable across processes of one host), which the dispatcher and the pipeline
benchmark use to split latency into compute and transport.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import queue
import threading
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.config import BusConfig
from shared.messages import FeatureMap, InstanceMasks, Message, MessageError, RgbdFrame
from shared.pipeline.inputs import image_too_big

log = logging.getLogger("d3f.extractor")

BUSY = b"busy"
# Error answers a worker gives start with this; other error replies a query may get come from Zenoh itself
# (e.g. "Timeout") and mean no answer.
REFUSED = "refused: "
# Masks a worker computes from one image have ids of that image only; their `backend` ends with this, and
# fusion makes them consistent across the views of a set (cross-view consensus) before it fuses them.
PER_VIEW = "+per-view"
FEATURE_DTYPES = ("float32", "float16")
TORCH_DTYPES = ("float32", "float16", "bfloat16")


@dataclasses.dataclass
class ExtractorServiceConfig:
    """One extraction worker. `features`: a feature backend spec, {type: daisy} (weight-free, the default) or
    {type: dinov2, weights: DIR, device: cuda, dtype: float16} for a GPU machine. `feature_dtype`: what the
    FeatureMap carries (float16 halves the bytes that travel and that fusion reads; DAISY's unit vectors lose
    nothing that matters at 1e-3). `pool`: which dispatcher's pool it joins. `worker_id`: "" → pid + random."""

    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    pool: str = "features"  # which dispatcher's pool it joins
    features: object = dataclasses.field(default_factory=lambda: {"type": "daisy"})  # the feature backend spec
    feature_dtype: str = "float32"  # of the published maps: float32 or float16 (half the bytes)
    # Instance masks too (optional): a per-image mask backend, e.g. {type: grounded-sam, grounding_dino: DIR,
    # sam: DIR, device: cuda}, asked for the text `queries`. Its ids are per image (see PER_VIEW); the
    # dispatcher of such a pool takes `results: [features, masks]`.
    masks: object = None
    queries: list = dataclasses.field(default_factory=list)
    # Largest frame (H·W pixels) a job may carry; larger ones are refused before any work (default 1080p).
    max_image_pixels: int = 1920 * 1080
    worker_id: str = ""  # its name in the pool; "": pid + random
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        check_feature_spec(self.features)
        if self.masks is not None:
            check_mask_spec(self.masks)
        if self.feature_dtype not in FEATURE_DTYPES:
            raise ValueError(f"feature_dtype must be one of {FEATURE_DTYPES}, got {self.feature_dtype!r}")
        if self.max_image_pixels < 1:
            raise ValueError(f"max_image_pixels must be at least 1, got {self.max_image_pixels}")
        keys.worker_token(self.rig, self.pool, self.worker_id or "x")  # raises on characters a key cannot hold


def check_feature_spec(spec) -> None:
    """Config-time check of a feature backend spec (no model is loaded): a known type and parameters its
    backend takes; for dinov2 a dtype it knows. Raises ValueError naming what is wrong."""
    from shared.perception.features import FEATURE_BACKENDS

    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict):
        raise ValueError(f"features must be a backend type or a mapping {{type: ..., ...}}, got {spec!r}")
    kind = spec.get("type", "daisy")
    if kind not in FEATURE_BACKENDS:
        raise ValueError(f"features.type {kind!r} unknown; available: {sorted(FEATURE_BACKENDS)}")
    params = inspect.signature(FEATURE_BACKENDS[kind].__init__).parameters
    unknown = sorted(set(spec) - {"type"} - set(params))
    if unknown:
        raise ValueError(f"features ({kind}): unknown parameters {unknown}; it takes "
                         f"{sorted(p for p in params if p != 'self')}")
    if kind == "dinov2" and spec.get("dtype", "float16") not in TORCH_DTYPES:
        raise ValueError(f"features.dtype must be one of {TORCH_DTYPES}, got {spec.get('dtype')!r}")


def check_mask_spec(spec) -> None:
    """Config-time check of a worker's mask backend: known, per image (a worker sees one frame, so backends
    that need every view of a set — geometry, sim-oracle — belong in fusion), with parameters it takes."""
    from shared.perception.masks import MASK_BACKENDS, ImageMaskBackend

    spec = {"type": spec} if isinstance(spec, str) else spec
    if not isinstance(spec, dict) or spec.get("type") not in MASK_BACKENDS:
        raise ValueError(f"masks must be a mask backend mapping {{type: ...}} with type one of {sorted(MASK_BACKENDS)}, "
                         f"got {spec!r}")
    cls = MASK_BACKENDS[spec["type"]]
    if not issubclass(cls, ImageMaskBackend):
        raise ValueError(f"masks.type {spec['type']!r} needs every view of a frame set, and a worker sees one frame; "
                         f"run it in fusion (masks: {{type: {spec['type']}}}) or pick a per-image backend")
    params = inspect.signature(cls.__init__).parameters
    unknown = sorted(set(spec) - {"type"} - set(params))
    if unknown:
        raise ValueError(f"masks ({spec['type']}): unknown parameters {unknown}; it takes "
                         f"{sorted(p for p in params if p != 'self')}")


def check_device(device: str) -> None:
    """A torch device that exists here; 'cuda[:N]' on a machine without CUDA is a clear error, not a stack
    trace from deep inside the model's first `.to()`."""
    import torch

    dev = torch.device(device)  # raises on nonsense such as "gpu"
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"features.device {device!r}: no CUDA device is available on this machine (torch "
                               f"{torch.__version__}, built {'with' if torch.version.cuda else 'without'} CUDA); "
                               f"run this extractor on a GPU host or set features.device: cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise RuntimeError(f"features.device {device!r}: only {torch.cuda.device_count()} CUDA devices here")


def make_backend(spec):
    """The feature backend of a spec, after the checks that can fail before any model loads."""
    from shared.perception.features import make_feature_backend

    check_feature_spec(spec)
    spec = {"type": spec} if isinstance(spec, str) else dict(spec)
    if "device" in spec:
        check_device(str(spec["device"]))
    return make_feature_backend(spec)


class Extractor:
    """The stage without transport: a frame → [FeatureMap] or, with a mask backend, [FeatureMap, InstanceMasks],
    each with the frame's header (capture `stamp_ns`, `seq`) and `frame_seq` = the frame's seq, so fusion files
    them with the frame whichever identity it uses. feats (h, w, C) in `feature_dtype`, the backend's map
    contract (corners aligned, `scale` image pixels per cell); masks a label map (H, W), ids 1..M of this image."""

    def __init__(self, cfg: ExtractorServiceConfig, backend=None, mask_backend=None):
        self.cfg = cfg
        self.backend = backend if backend is not None else make_backend(cfg.features)
        self.mask_backend = mask_backend
        if mask_backend is None and cfg.masks is not None:
            from shared.perception.masks import make_mask_backend

            check_mask_spec(cfg.masks)
            spec = {"type": cfg.masks} if isinstance(cfg.masks, str) else dict(cfg.masks)
            if "device" in spec:
                check_device(str(spec["device"]))
            self.mask_backend = make_mask_backend(spec)

    def __call__(self, frame: RgbdFrame) -> list[Message]:
        problem = image_too_big(f"camera {frame.camera_id} frame {frame.seq}", frame.color.shape,
                                self.cfg.max_image_pixels)
        if problem:
            raise ValueError(problem)
        res = self.backend.extract(np.asarray(frame.color))
        feats = np.ascontiguousarray(res.feats, dtype=self.cfg.feature_dtype)
        out: list[Message] = [FeatureMap(rig=frame.rig, seq=frame.seq, stamp_ns=frame.stamp_ns,
                                         camera_id=frame.camera_id, frame_seq=frame.seq, backend=res.backend,
                                         scale=float(res.scale), feats=feats)]
        if self.mask_backend is not None:
            m = self.mask_backend.segment(np.asarray(frame.color), list(self.cfg.queries))
            n = m.num_instances
            out.append(InstanceMasks(rig=frame.rig, seq=frame.seq, stamp_ns=frame.stamp_ns, camera_id=frame.camera_id,
                                     frame_seq=frame.seq, backend=(m.backend or self.mask_backend.name) + PER_VIEW,
                                     labels=[str(x) for x in m.labels], label_map=np.asarray(m.label_map, np.int32),
                                     scores=np.asarray(m.scores, np.float32).reshape(n),
                                     instance_ids=np.arange(1, n + 1, dtype=np.int32)))
        return out


class ExtractionWorker:
    """A pool worker on a bus: token + jobs queryable + one thread that computes.

    The queryable's callback only queues (a job that arrives while one runs is answered `busy` at once), so a
    slow model never blocks the session. `close()` withdraws the token and the queryable; a job still
    running is abandoned (its get ends without a reply and the dispatcher re-sends it)."""

    def __init__(self, cfg: ExtractorServiceConfig, bus, extractor: Extractor | None = None,
                 worker_id: str | None = None, on_error=None):
        self.cfg = cfg
        self.bus = bus
        self.extractor = extractor or Extractor(cfg)
        self.id = worker_id or cfg.worker_id or f"w{bus.session.zid()}"[:40]
        self.jobs_done = 0
        self.jobs_failed = 0
        self._on_error = on_error
        self._jobs: queue.Queue = queue.Queue()
        self._busy = threading.Lock()  # held while a job is queued or running
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"extractor-{self.id}", daemon=True)
        self._thread.start()
        self._queryable = bus.session.declare_queryable(keys.worker_jobs(cfg.rig, cfg.pool, self.id), self._on_query)
        self._token = bus.session.liveliness().declare_token(keys.worker_token(cfg.rig, cfg.pool, self.id))
        log.info("worker %s joined pool %s", self.id, cfg.pool)

    def _on_query(self, query) -> None:
        if not self._busy.acquire(blocking=False):
            query.reply_err(BUSY)
            query.drop()
            return
        self._jobs.put((time.time_ns(), query))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                t_recv, query = self._jobs.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._work(t_recv, query)
            except Exception as exc:  # one failed job (a reply on a closing link) must not end the worker
                log.exception("job %s failed", query.key_expr)
                self.bus.report_error(str(query.key_expr), f"job failed: {type(exc).__name__}: {exc}")
            finally:
                try:
                    query.drop()  # sends the final reply: the dispatcher learns this job is answered
                except Exception:
                    log.exception("could not end job %s", query.key_expr)
                self._busy.release()

    def _work(self, t_recv: int, query) -> None:
        where = str(query.key_expr)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            frame = decode(payload)
            if not isinstance(frame, RgbdFrame):
                raise MessageError("type", f"a job carries an rgbd_frame, got {frame.TYPE}")
            t_decoded = time.time_ns()
            results = self.extractor(frame)
            t_computed = time.time_ns()
            encoded = [encode(m) for m in results]
            t_encoded = time.time_ns()
        except (MessageError, ValueError) as exc:
            self._fail(query, where, f"{type(exc).__name__}: {exc}" if not isinstance(exc, MessageError)
                       else f"malformed frame: {exc}")
            return
        except Exception as exc:  # a backend failure must not end the worker
            log.exception("job failed")
            self._fail(query, where, f"extraction failed: {type(exc).__name__}: {exc}")
            return
        timing = json.dumps({"worker": self.id, "recv_ns": t_recv, "decoded_ns": t_decoded,
                             "computed_ns": t_computed, "encoded_ns": t_encoded}).encode()
        if self._stop.is_set():
            return  # closing: the dispatcher re-sends it
        for blob in encoded:
            query.reply(query.key_expr, blob, attachment=timing)
        self.jobs_done += 1

    def _fail(self, query, where: str, message: str) -> None:
        self.jobs_failed += 1
        self.bus.report_error(where, message)
        if self._on_error is not None:
            self._on_error(message)
        try:
            query.reply_err((REFUSED + message).encode()[:4000])
        except Exception:
            log.exception("could not answer the job")

    def close(self) -> None:
        self._stop.set()
        for thing in (self._token, self._queryable):
            try:
                thing.undeclare()
            except Exception:  # the session may already be closed
                pass
        self._thread.join(timeout=2)


def parse_timing(attachment) -> dict:
    """A reply's timing attachment (see the module doc) as a dict; {} when absent or not ours."""
    if attachment is None:
        return {}
    try:
        out = json.loads(attachment.to_bytes())
        return out if isinstance(out, dict) else {}
    except (ValueError, UnicodeDecodeError):
        return {}

