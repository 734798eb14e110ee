"""The pipeline over Zenoh: camera → dispatcher → extractor workers → features → fusion → tracker, as real
service processes fed and timed by this process (throughput, per-stage latency split, transport share)."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from shared.apps.bench.common import PIPELINE_RIG, _status_kb
from shared.apps.bench.fusion_set import bench_fusion_set


# -- the pipeline over Zenoh: camera → dispatcher → extractor workers → features → fusion → tracker ----------------


# What each pipeline variant runs differently: the tracker's descriptors and the workers' DAISY stride (image
# pixels between map cells). `tracker-bus` is deploy/sim.yaml's configuration.
PIPELINE_VARIANTS = {
    "tracker-daisy": {"tracker": ["features={type: daisy}"], "stride": 4,
                      "about": "the tracker computes DAISY of every frame itself (as deploy/sim.yaml)"},
    "tracker-bus": {"tracker": ["features=bus"], "stride": 4,
                    "about": "the tracker takes the pool's FeatureMaps"},
    "tracker-daisy-stride8": {"tracker": ["features={type: daisy, stride: 8}"], "stride": 8,
                              "about": "as tracker-daisy, DAISY maps every 8 pixels (a quarter of the cells)"},
    "tracker-bus-stride8": {"tracker": ["features=bus"], "stride": 8,
                            "about": "as tracker-bus, DAISY maps every 8 pixels"},
}


# `--quick`: the deployment's configuration and the cheapest one, in the same run.
PIPELINE_QUICK_VARIANTS = ["tracker-daisy", "tracker-bus-stride8"]


# Figures the deployment aims at; printed beside the measured ones, never asserted.
PIPELINE_TARGETS = {"sets_per_s": 2.0, "tracks_median_ms": 500.0, "transport_share": 0.05}


def _proc_sample(pid: int) -> tuple[float, float] | None:
    """(CPU seconds used so far, resident MiB) of a process, from /proc; None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        rss = next(int(ln.split()[1]) for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if ln.startswith("VmRSS:")) / 1024
        return cpu, rss
    except (OSError, StopIteration, IndexError, ValueError):
        return None


def _start_service(name: str, port: int, sets: list[str], log_dir: Path):
    """`d3f service NAME` with its deploy config, joined to the bench's session on `port`, started as `d3f up`
    starts its processes (`deployment.Supervised`: it dies with the bench); its thread budget comes from that
    config (`threads`), as under `d3f up`."""
    from shared.apps.deployment import Supervised

    repo = Path(__file__).resolve().parents[3]
    args = [sys.executable, "-m", "shared.cli", "service", name, "--config", f"deploy/services/{name}.yaml",
            "--set", f"rig={PIPELINE_RIG}", "--set", f"bus.connect=[tcp/127.0.0.1:{port}]"]
    for s in sets:
        args += ["--set", s]
    log = log_dir / f"{name}-{len(list(log_dir.iterdir()))}.log"
    proc = Supervised(name, args, log, dict(os.environ, PYTHONPATH=str(repo)), cwd=repo)
    proc.start()
    return proc


def _stop(procs: dict, name: str) -> None:
    procs.pop(name).stop()


class _PipelineProbe:
    """The bench's own session: it plays the cameras (publishes frame sets with a fresh capture stamp, and
    sim-oracle InstanceMasks for fusion) and the consumer: FeatureMaps with the dispatcher's timing
    attachment, KeypointSets and Tracks with fusion's and the tracker's (see their services)."""

    def __init__(self, port: int, views, segs):
        import json

        import zenoh

        from shared import keys
        from shared.bus import Bus
        from shared.codec import decode
        from shared.config import BusConfig
        from shared.messages import PoolStats

        self.keys, self.json = keys, json
        self.bus = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), PIPELINE_RIG, "bench")
        self.views, self.segs = views, segs
        self.lock = threading.Lock()
        self.frames: dict[tuple, dict] = {}  # (camera, seq) → timings
        self.sets: dict[int, dict] = {}  # seq → {stamp_ns, masks_encode_start_ns, masks_sent_ns}
        self.keypoints: dict[int, dict] = {}  # capture stamp → timings of the KeypointSet of that capture
        self.tracks: dict[int, dict] = {}  # capture stamp → timings of the Track of that capture
        self.stats = None
        self.seq = 0

        def on_features(sample):
            t_recv = time.time_ns()
            msg = decode(sample.payload.to_bytes())
            t_dec = time.time_ns()
            timing = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
            with self.lock:
                rec = self.frames.get((msg.camera_id, msg.frame_seq))
                if rec is not None:
                    rec.update(timing, consumer_recv_ns=t_recv, consumer_decoded_ns=t_dec,
                               bytes=len(sample.payload), count=rec.get("count", 0) + 1)

        def on_output(store):
            def callback(sample):
                t_recv = time.time_ns()
                msg = decode(sample.payload.to_bytes())
                t_dec = time.time_ns()
                timing = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
                with self.lock:
                    store.setdefault(msg.stamp_ns, dict(timing, recv_ns=t_recv, decoded_ns=t_dec,
                                                        bytes=len(sample.payload), points=int(msg.points.shape[0])))
            return callback

        s = self.bus.session
        self._subs = [s.declare_subscriber(keys.all_features(PIPELINE_RIG), on_features),
                      s.declare_subscriber(keys.keypoints(PIPELINE_RIG), on_output(self.keypoints)),
                      s.declare_subscriber(keys.tracks(PIPELINE_RIG), on_output(self.tracks))]
        self.bus.subscribe(keys.pool_stats(PIPELINE_RIG, "features"), lambda k, m: setattr(self, "stats", m),
                           expected=PoolStats)
        self._pubs = {v.camera_id: s.declare_publisher(keys.rgbd(PIPELINE_RIG, v.camera_id),
                                                       congestion_control=zenoh.CongestionControl.BLOCK)
                      for v in views}
        self._mask_pubs = {v.camera_id: s.declare_publisher(keys.masks(PIPELINE_RIG, v.camera_id),
                                                            congestion_control=zenoh.CongestionControl.BLOCK)
                           for v in views}

    def publish_set(self, with_masks: bool = True) -> int:
        """One frame set (and, `with_masks`, its sim-oracle InstanceMasks) with a fresh capture stamp."""
        from shared.codec import encode
        from shared.messages import InstanceMasks, RgbdFrame

        self.seq += 1
        stamp = time.time_ns()
        with self.lock:
            self.sets[self.seq] = {"stamp_ns": stamp}
        for v in self.views:
            t0 = time.time_ns()
            blob = encode(RgbdFrame(rig=PIPELINE_RIG, seq=self.seq, stamp_ns=stamp, camera_id=v.camera_id,
                                    color=v.color, depth=v.depth_m, intrinsics=v.intrinsics,
                                    world_to_camera=v.world_to_camera))
            t1 = time.time_ns()
            with self.lock:
                self.frames[(v.camera_id, self.seq)] = {"stamp_ns": stamp, "encode_start_ns": t0, "sent_ns": t1,
                                                        "frame_bytes": len(blob)}
            self._pubs[v.camera_id].put(blob)
        if with_masks:
            t0 = time.time_ns()
            for v, seg in zip(self.views, self.segs):
                ids = np.unique(seg[seg > 0]).astype(np.int32)
                self._mask_pubs[v.camera_id].put(encode(InstanceMasks(
                    rig=PIPELINE_RIG, seq=self.seq, stamp_ns=stamp, camera_id=v.camera_id, frame_seq=self.seq,
                    backend="sim-oracle", labels=[f"object_{i}" for i in ids], label_map=seg.astype(np.int32),
                    scores=np.ones(len(ids), np.float32), instance_ids=ids)))
            with self.lock:
                self.sets[self.seq].update(masks_encode_start_ns=t0, masks_sent_ns=time.time_ns())
        return self.seq

    def set_done(self, seq: int) -> bool:
        with self.lock:
            return all("consumer_decoded_ns" in self.frames.get((v.camera_id, seq), {}) for v in self.views)

    def newest_track_stamp(self) -> int:
        with self.lock:
            return max(self.tracks, default=0)

    def close(self):
        for s in self._subs + list(self._pubs.values()) + list(self._mask_pubs.values()):
            s.undeclare()
        self.bus.close()


# The hops of one frame through the pool up to the dispatcher's publish (the consumer's own hop excluded).
_POOL_PARTS = {"camera_encode": ("encode_start_ns", "sent_ns"),
               "camera_to_dispatcher (send, receive, decode)": ("sent_ns", "received_ns"),
               "dispatcher_to_worker (send, receive)": ("dispatched_ns", "recv_ns"),
               "worker_decode": ("recv_ns", "decoded_ns"),
               "worker_encode": ("computed_ns", "encoded_ns"),
               "worker_to_dispatcher (reply)": ("encoded_ns", "reply_ns"),
               "dispatcher_check_and_publish": ("reply_ns", "published_ns")}


def _stage_latency(probe: _PipelineProbe, seqs: range, store: dict, inputs: tuple, wall: float) -> dict:
    """capture → a stage's output at the consumer (KeypointSets or Tracks of the captures `seqs`), split along
    the critical path: the stage's input that was sent last (a camera frame, masks, or a FeatureMap with its
    pool hops), that input's hop into the stage (sent → the set complete there: send, receive, decode), the
    stage's wait and compute, and its output's hop to the consumer (encode, send, receive, decode)."""
    with probe.lock:
        rows = []
        for s in seqs:
            st = probe.sets.get(s, {})
            out = store.get(st.get("stamp_ns"))
            if out is None:
                continue
            stamp = st["stamp_ns"]
            cand = []  # (sent ns, what, transport before it was sent, ms)
            for v in probe.views:
                fr = probe.frames.get((v.camera_id, s), {})
                if "rgbd" in inputs and "sent_ns" in fr:
                    cand.append((fr["sent_ns"], "camera frame", (fr["sent_ns"] - fr["encode_start_ns"]) * 1e-6))
                if "features" in inputs:
                    if "published_ns" not in fr:
                        cand.append((None, "feature map the consumer missed", None))
                    else:
                        cand.append((fr["published_ns"], "feature map",
                                     sum(fr[b] - fr[a] for a, b in _POOL_PARTS.values()) * 1e-6))
            if "masks" in inputs and "masks_sent_ns" in st:
                cand.append((st["masks_sent_ns"], "masks", (st["masks_sent_ns"] - st["masks_encode_start_ns"]) * 1e-6))
            row = {"e2e": (out["decoded_ns"] - stamp) * 1e-6}
            if "complete_ns" in out and cand and all(c[0] is not None for c in cand):
                sent, what, before = max(cand, key=lambda c: c[0])
                hop_in = (out["complete_ns"] - sent) * 1e-6
                hop_out = (out["decoded_ns"] - out["publish_ns"]) * 1e-6
                row.update(last_input=what, upstream=before, hop_in=hop_in, hop_out=hop_out,
                           wait=(out["start_ns"] - out["complete_ns"]) * 1e-6,
                           compute=(out["done_ns"] - out["start_ns"]) * 1e-6,
                           transport=before + hop_in + hop_out)
            rows.append(row)
    res = {"count": len(rows), "per_s": len(rows) / wall}
    if not rows:
        return res
    e2e = np.array([r["e2e"] for r in rows])
    res.update(median_ms=float(np.median(e2e)), p95_ms=float(np.percentile(e2e, 95)))
    split = [r for r in rows if "transport" in r]
    if split:
        med = lambda k: float(np.median([r[k] for r in split]))  # noqa: E731
        res.update(split_sets=len(split), transport_median_ms=med("transport"),
                   transport_share=float(np.median([r["transport"] / r["e2e"] for r in split])),
                   parts_median_ms={"input transport before the stage (last input)": med("upstream"),
                                    "last input → stage (send, receive, decode)": med("hop_in"),
                                    "stage waiting": med("wait"), "stage compute": med("compute"),
                                    "stage → consumer (encode, send, receive, decode)": med("hop_out")},
                   last_input={w: sum(r["last_input"] == w for r in split) for w in {r["last_input"] for r in split}})
    return res


def _pipeline_phase(probe: _PipelineProbe, procs: dict, seconds: float, rate_hz: float | None,
                    window: int = 2, tracker_inputs: tuple = ("rgbd",)) -> dict:
    """Frame sets for `seconds`: at `rate_hz` (open loop, like cameras), or with None as fast as the pool
    finishes them with at most `window` sets outstanding. Returns sets/s, latency to the features, keypoints
    and tracks with their split, CPU/memory per process."""
    first = probe.seq + 1
    before = {name: _proc_sample(p.pid) for name, p in procs.items()}
    me0, t0 = time.process_time(), time.monotonic()
    outstanding: list[int] = []
    while time.monotonic() - t0 < seconds:
        if rate_hz is not None:
            probe.publish_set()
            time.sleep(max(0.0, 1.0 / rate_hz - (time.monotonic() - t0) % (1.0 / rate_hz)))
            continue
        outstanding = [s for s in outstanding if not probe.set_done(s)]
        if len(outstanding) < window:
            outstanding.append(probe.publish_set())
        else:
            time.sleep(0.002)
    last = probe.seq
    # Rates count over the time frames were sent (the sets still in the pool then finish during the drain);
    # the drain ends when every set is done or the dispatcher reports nothing waiting or in flight, and then
    # gives the tracker up to 3 s for the last capture.
    wall = time.monotonic() - t0
    deadline, idle_since = time.monotonic() + 15, None
    while time.monotonic() < deadline and not all(probe.set_done(s) for s in range(first, last + 1)):
        st = probe.stats
        idle = st is not None and st.stamp_ns > time.time_ns() - int(1.5e9) and st.pending == 0 and st.busy_workers == 0
        idle_since = (idle_since or time.monotonic()) if idle else None
        if idle_since is not None and time.monotonic() - idle_since > 1.2:
            break
        time.sleep(0.01)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and probe.newest_track_stamp() < probe.sets[last]["stamp_ns"]:
        time.sleep(0.02)
    after = {name: _proc_sample(p.pid) for name, p in procs.items()}
    me1 = time.process_time()
    with probe.lock:
        recs = [probe.frames[(v.camera_id, s)] for s in range(first, last + 1) for v in probe.views]
    done = [r for r in recs if "consumer_decoded_ns" in r]
    complete = sum(probe.set_done(s) for s in range(first, last + 1))
    ms = lambda a, b: np.array([(r[b] - r[a]) * 1e-6 for r in done])  # noqa: E731
    out = {"sets_sent": last - first + 1, "sets_complete": int(complete), "frames_done": len(done),
           "frames_sent": len(recs), "duplicates": int(sum(r.get("count", 1) - 1 for r in done)),
           "wall_s": wall, "sets_per_s": complete / wall, "frames_per_s": len(done) / wall}
    seqs = range(first, last + 1)
    out["keypoints"] = _stage_latency(probe, seqs, probe.keypoints, ("rgbd", "masks", "features"), wall)
    out["tracks"] = _stage_latency(probe, seqs, probe.tracks, tracker_inputs, wall)
    if done:
        e2e = ms("stamp_ns", "consumer_decoded_ns")
        compute = ms("decoded_ns", "computed_ns")
        queue_wait = ms("received_ns", "dispatched_ns")
        parts = {k: ms(a, b) for k, (a, b) in _POOL_PARTS.items()}
        parts["dispatcher_to_consumer (send, receive, decode)"] = ms("published_ns", "consumer_decoded_ns")
        transport = sum(parts.values())
        out.update(latency_median_ms=float(np.median(e2e)), latency_p95_ms=float(np.percentile(e2e, 95)),
                   compute_median_ms=float(np.median(compute)), queue_median_ms=float(np.median(queue_wait)),
                   transport_median_ms=float(np.median(transport)),
                   transport_share=float(np.median(transport / e2e)),
                   transport_parts_median_ms={k: float(np.median(v)) for k, v in parts.items()},
                   frame_mib=done[0]["frame_bytes"] / 2 ** 20, features_mib=done[0]["bytes"] / 2 ** 20,
                   workers_used=sorted({r["worker"] for r in done}))
    per = {}
    for name in procs:
        if before.get(name) and after.get(name):
            cpu_s = after[name][0] - before[name][0]
            per[name] = {"cpu_percent": 100 * cpu_s / wall, "rss_mib": after[name][1]}
            # CPU per unit of output: per frame for the pool, per KeypointSet / Track for fusion / the tracker.
            if name.startswith("extractor "):
                n_out = sum(r.get("worker") == name.split(" ", 1)[1] for r in done)
            else:
                n_out = {"dispatcher": len(done), "fusion": out["keypoints"]["count"],
                         "tracker": out["tracks"]["count"]}.get(name, 0)
            if n_out:
                per[name]["cpu_ms_per_output"] = 1e3 * cpu_s / n_out
    per["bench (cameras + consumer)"] = {"cpu_percent": 100 * (me1 - me0) / wall,
                                         "rss_mib": (_status_kb("VmRSS") or 0) / 1024}
    out["processes"] = per
    if probe.stats is not None:
        out["dispatcher_dropped_stale_total"] = int(probe.stats.dropped_stale)
    out["load_average_1min_at_end"] = os.getloadavg()[0]
    return out


def _stage_costs(views, segs, strides=(4, 8), repeats: int = 2) -> dict:
    """CPU time (this thread, one torch thread, as the services run) of each stage's library call for one
    4-camera frame set, per DAISY stride: the backend per image, FeatureMap (float16) and RgbdFrame encode and
    decode, fusion of the set (features and masks from messages, 40 keypoints per instance) and one tracker
    step (descriptors from the maps, and computed in the tracker). Medians of `repeats`, ms."""
    from shared.codec import decode, encode
    from shared.messages import FeatureMap, InstanceMasks, KeypointSet, RgbdFrame
    from shared.perception.features import make_feature_backend
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig
    from shared.pipeline.tracker import TrackerServiceConfig, TrackerStage

    def cpu_ms(fn):
        times, out = [], None
        for _ in range(repeats):
            t0 = time.thread_time()
            out = fn()
            times.append(1e3 * (time.thread_time() - t0))
        return float(np.median(times)), out

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cams = [v.camera_id for v in views]
    res = {}
    try:
        for stride in strides:
            spec = {"type": "daisy", "stride": stride}
            backend = make_feature_backend(spec)
            r = res[stride] = {}
            entry = {}
            for v, seg in zip(views, segs):
                f = backend.extract(v.color)
                fm = FeatureMap(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1,
                                backend="daisy", scale=f.scale, feats=f.feats.astype(np.float16))
                rgbd = RgbdFrame(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, color=v.color,
                                 depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
                ids = np.unique(seg[seg > 0]).astype(np.int32)
                masks = InstanceMasks(rig=PIPELINE_RIG, seq=1, stamp_ns=1, camera_id=v.camera_id, frame_seq=1,
                                      backend="sim-oracle", labels=[f"object_{i}" for i in ids],
                                      label_map=seg.astype(np.int32), scores=np.ones(len(ids), np.float32),
                                      instance_ids=ids)
                for part, msg in (("features", fm), ("rgbd", rgbd), ("masks", masks)):
                    entry[(v.camera_id, part)] = decode(encode(msg))
            r["daisy_per_image"], fr = cpu_ms(lambda: backend.extract(views[0].color))  # after 4 warm calls
            r["map_cells"] = list(fr.feats.shape)
            fm_blob = encode(entry[(cams[0], "features")])
            r["feature_map_mib"] = len(fm_blob) / 2 ** 20
            r["feature_map_encode"], _ = cpu_ms(lambda: encode(entry[(cams[0], "features")]))
            r["feature_map_decode"], _ = cpu_ms(lambda: decode(fm_blob))
            rgbd_blob = encode(entry[(cams[0], "rgbd")])
            r["frame_encode"], _ = cpu_ms(lambda: encode(entry[(cams[0], "rgbd")]))
            r["frame_decode"], _ = cpu_ms(lambda: decode(rgbd_blob))
            fuser = FrameSetFuser(FusionServiceConfig(rig=PIPELINE_RIG, cameras=cams, features="bus", masks="bus",
                                                      per_instance=40))
            r["fusion_per_set"], fused = cpu_ms(lambda: fuser(entry))
            kp = fused.keypoints
            ks = KeypointSet(rig=PIPELINE_RIG, seq=1, stamp_ns=1, labels=fused.labels, points=kp.points,
                             instance=kp.instance.astype(np.int32), feats=kp.feats.astype(np.float32),
                             instance_ids=fused.instance_ids)
            for name, feats in (("tracker_bus_per_set", "bus"), ("tracker_daisy_per_set", spec)):
                stage = TrackerStage(TrackerServiceConfig(rig=PIPELINE_RIG, cameras=cams, features=feats))
                stage.offer_keypoints(ks)
                stage.step(1, entry)  # the reference, from this very capture
                step = iter(range(2, 2 + repeats))
                r[name], out = cpu_ms(lambda: stage.step(next(step), entry))
                r[name.replace("per_set", "lost")] = bool(out.lost)
    finally:
        torch.set_num_threads(threads)
    return res


def bench_pipeline(quick: bool = False, worker_counts=(1, 2), camera_rate_hz: float = 2.0,
                   feature_dtype: str = "float16", variants: list[str] | None = None) -> dict:
    """The closed loop's perception as real processes: `d3f service dispatcher`, N × `d3f service extractor`
    (the weight-free DAISY backend), `d3f service fusion` (features: bus, masks: bus, 40 keypoints per
    instance) and `d3f service tracker` (reinit_after_s 5 as deploy/sim.yaml, descriptors per variant), fed
    4-camera 480×640 frame sets of the synthetic scene and its sim-oracle masks by this process, which also
    receives the FeatureMaps, KeypointSets and Tracks. First the CPU of each stage's library call in this
    process (`_stage_costs`). Then per variant (`PIPELINE_VARIANTS`; `PIPELINE_QUICK_VARIANTS` with `quick`,
    all without) and worker count: capacity (sets/s with 2 sets outstanding; not with `quick`) and the cameras'
    rate, with latency capture → features / keypoints / tracks (median, p95), its split into compute, waiting
    and transport (encode + send + receive + decode of every hop on the critical path), CPU and memory per
    process. Before all that, one frame set of the simulator through the fusion stage, box path against
    surface-seeded path, stage by stage (`bench_fusion_set`)."""
    import tempfile

    from shared.core.synth import SynthScene

    variants = list(variants or (PIPELINE_QUICK_VARIANTS if quick else list(PIPELINE_VARIANTS)))
    unknown = set(variants) - set(PIPELINE_VARIANTS)
    if unknown:
        raise ValueError(f"unknown pipeline variants {sorted(unknown)} (known: {sorted(PIPELINE_VARIANTS)})")
    scene = SynthScene.random(seed=0, num_objects=3)
    views, segs = scene.views()
    seconds = 4.0 if quick else 10.0
    strides = sorted({PIPELINE_VARIANTS[v]["stride"] for v in variants})
    fusion_set = bench_fusion_set(quick)
    stage_costs = _stage_costs(views, segs, strides, repeats=1 if quick else 3)
    log_dir = Path(tempfile.mkdtemp(prefix="d3f-bench-pipeline-"))
    port = _free_port()
    probe = _PipelineProbe(port, views, segs)
    procs: dict = {}  # name → deployment.Supervised
    out = {"cameras": len(views), "image": list(views[0].color.shape[:2]), "backend": "daisy",
           "feature_dtype": feature_dtype, "camera_rate_hz": camera_rate_hz, "logs": str(log_dir),
           "targets": PIPELINE_TARGETS, "variants": {}, "load_average_1min_at_start": os.getloadavg()[0],
           "stage_cpu_ms": stage_costs, "fusion_set": fusion_set}
    running = {"stride": None, "tracker": None}
    started = 0
    try:
        procs["dispatcher"] = _start_service("dispatcher", port, [], log_dir)
        procs["fusion"] = _start_service("fusion", port, ["features=bus", "masks=bus", "per_instance=40"], log_dir)
        for name in variants:
            var = PIPELINE_VARIANTS[name]
            res = out["variants"][name] = {"about": var["about"], "stride": var["stride"],
                                           "tracker": var["tracker"], "workers": {}}
            tracker_sets = var["tracker"] + ["reinit_after_s=5"]
            tracker_inputs = ("rgbd", "features") if "features=bus" in var["tracker"] else ("rgbd",)
            for n in worker_counts:
                workers = sorted(k for k in procs if k.startswith("extractor "))
                for k in workers if running["stride"] != var["stride"] else workers[n:]:
                    _stop(procs, k)
                running["stride"] = var["stride"]
                while sum(k.startswith("extractor ") for k in procs) < n:
                    started += 1
                    procs[f"extractor bench-{started}"] = _start_service(
                        "extractor", port, [f"worker_id=bench-{started}", f"feature_dtype={feature_dtype}",
                                            f"features={{type: daisy, stride: {var['stride']}}}"], log_dir)
                if running["tracker"] != tracker_sets:
                    if "tracker" in procs:
                        _stop(procs, "tracker")
                    procs["tracker"] = _start_service("tracker", port, tracker_sets, log_dir)
                    running["tracker"] = tracker_sets
                deadline = time.monotonic() + 90
                while time.monotonic() < deadline and not (probe.stats is not None and len(probe.stats.workers) == n):
                    if any(p.exited() for p in procs.values()):
                        raise RuntimeError(f"a pipeline service exited early; logs in {log_dir}")
                    time.sleep(0.1)
                if probe.stats is None or len(probe.stats.workers) != n:
                    raise RuntimeError(f"the dispatcher did not see {n} workers within 90 s; logs in {log_dir}")
                # Warm-up at the cameras' rate until the tracker (new or restarted) publishes a track of a capture
                # from now on: first-call costs of every process, fusion's first keypoints, the tracker's reference.
                since, deadline = time.time_ns(), time.monotonic() + 60
                while time.monotonic() < deadline and probe.newest_track_stamp() < since:
                    if any(p.exited() for p in procs.values()):
                        raise RuntimeError(f"a pipeline service exited early; logs in {log_dir}")
                    probe.publish_set()
                    time.sleep(1.0 / camera_rate_hz)
                warm_s = 60 - (deadline - time.monotonic())
                time.sleep(1.0)
                res["workers"][n] = {"warm_up_s": warm_s}
                if not quick:  # --quick: the cameras' rate only (whether the pipeline keeps up is what it tells)
                    res["workers"][n]["capacity"] = _pipeline_phase(probe, procs, seconds, None,
                                                                    tracker_inputs=tracker_inputs)
                res["workers"][n][f"at_{camera_rate_hz:g}_hz"] = _pipeline_phase(
                    probe, procs, seconds, camera_rate_hz, tracker_inputs=tracker_inputs)
    finally:
        for p in procs.values():
            p.signal(signal.SIGTERM)
        for p in procs.values():
            p.stop()
        probe.close()
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
