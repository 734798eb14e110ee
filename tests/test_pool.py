"""The extraction pool over real Zenoh sessions on loopback: workers dying, stalling, joining; overload;
malformed input; the extractor's config; fusion reading features from the bus."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.codec import encode
from shared.config import BusConfig, load
from shared.messages import ErrorReport, FeatureMap, InstanceMasks, PoolStats, RgbdFrame
from shared.perception.features import DaisyFeatures
from shared.perception.masks import ImageMaskBackend
from shared.perception.views import MaskResult
from shared.pipeline.dispatch import Dispatcher, DispatcherServiceConfig
from shared.pipeline.extraction import PER_VIEW, ExtractionWorker, Extractor, ExtractorServiceConfig
from tests.conftest import free_port, wait_for, wait_subscribed

REPO = Path(__file__).resolve().parents[1]
RIG = "pool"


def frame(cam: str, seq: int, h: int = 48, w: int = 64, seed: int = 0) -> RgbdFrame:
    rng = np.random.default_rng(seed * 1000 + seq)
    return RgbdFrame(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id=cam,
                     color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                     depth=rng.uniform(0.5, 1.5, (h, w)).astype(np.float32),
                     intrinsics=np.array([[50.0, 0, (w - 1) / 2], [0, 50.0, (h - 1) / 2], [0, 0, 1]]),
                     world_to_camera=np.eye(4))


class SlowDaisy(DaisyFeatures):
    """DAISY after a fixed delay, or after `gate` opens: a worker that is slow or stalls on demand."""

    def __init__(self, delay_s: float = 0.0, gate: threading.Event | None = None):
        super().__init__(stride=8, radius=12.0)
        self.delay_s, self.gate = delay_s, gate
        self.started = threading.Event()

    def extract(self, rgb):
        self.started.set()
        if self.gate is not None:
            self.gate.wait(20)
        time.sleep(self.delay_s)
        return super().extract(rgb)


class Pool:
    """A hub session (publishes frames, collects results, errors and stats), a dispatcher and in-process
    workers, each on its own session like separate processes."""

    def __init__(self, **dispatcher_kw):
        self.port = free_port()
        self.hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{self.port}"]), RIG, "test")
        self.results: list[FeatureMap] = []
        self.errors: list[ErrorReport] = []
        self.stats: list[PoolStats] = []
        self.hub.subscribe(keys.all_features(RIG), lambda k, m: self.results.append(m), expected=FeatureMap)
        self.hub.subscribe(keys.all_errors(RIG), lambda k, m: self.errors.append(m), expected=ErrorReport)
        self.hub.subscribe(keys.pool_stats(RIG, "features"), lambda k, m: self.stats.append(m), expected=PoolStats)
        self.buses: list[Bus] = []
        self.workers: dict[str, ExtractionWorker] = {}
        cfg = DispatcherServiceConfig(rig=RIG, bus=self.peer(), stats_period_s=0.2, **dispatcher_kw)
        self.dispatcher = Dispatcher(cfg, self._bus("dispatcher"))

    def peer(self) -> BusConfig:
        return BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{self.port}"])

    def _bus(self, service: str) -> Bus:
        bus = Bus(self.peer(), RIG, service)
        self.buses.append(bus)
        return bus

    def add_worker(self, wid: str, backend) -> ExtractionWorker:
        cfg = ExtractorServiceConfig(rig=RIG, worker_id=wid)
        w = ExtractionWorker(cfg, self._bus("extractor"), Extractor(cfg, backend))
        self.workers[wid] = w
        assert wait_for(lambda: wid in self.dispatcher.workers(), 10), f"worker {wid} not seen by the dispatcher"
        return w

    def publish(self, msg: RgbdFrame) -> None:
        self.hub.publish(keys.rgbd(RIG, msg.camera_id), msg)

    def published_once(self) -> Counter:
        return Counter((m.camera_id, m.frame_seq) for m in list(self.results))

    def close(self) -> None:
        self.dispatcher.close()
        for w in self.workers.values():
            w.close()
        for b in self.buses:
            try:
                b.close()
            except Exception:
                pass
        self.hub.close()


@pytest.fixture
def pool_factory():
    made = []

    def make(**kw):
        p = Pool(**kw)
        made.append(p)
        # The hub's subscriptions reach the dispatcher's session, the dispatcher's the hub's.
        assert wait_subscribed(p.buses[0].session, keys.features(RIG, "0"), keys.pool_stats(RIG, "features"),
                               keys.errors(RIG, "dispatcher"))
        assert wait_subscribed(p.hub.session, keys.rgbd(RIG, "0"))
        return p

    yield make
    for p in made:
        p.close()


WORKER_SCRIPT = textwrap.dedent("""
    import sys, threading, time
    from shared.bus import Bus
    from shared.config import BusConfig
    from shared.perception.features import DaisyFeatures
    from shared.pipeline.extraction import PER_VIEW, ExtractionWorker, Extractor, ExtractorServiceConfig

    class Slow(DaisyFeatures):
        def extract(self, rgb):
            time.sleep(0.3)
            return super().extract(rgb)

    port = int(sys.argv[1])
    cfg = ExtractorServiceConfig(rig="pool", worker_id="doomed")
    bus = Bus(BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]), "pool", "extractor")
    worker = ExtractionWorker(cfg, bus, Extractor(cfg, Slow(stride=8, radius=12.0)))
    print("ready", flush=True)
    time.sleep(60)
""")


def test_killed_worker_loses_no_frame_and_a_new_worker_gets_work(pool_factory):
    """Two workers, one in a subprocess killed with SIGKILL while it holds a job: every frame's result is
    published exactly once (its job re-sent to the survivor); a third worker added afterwards takes jobs."""
    pool = pool_factory(max_pending_per_camera=100, job_timeout_s=10.0)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", WORKER_SCRIPT, str(pool.port)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        pool.add_worker("steady", SlowDaisy(delay_s=0.02))
        assert wait_for(lambda: "doomed" in pool.dispatcher.workers(), 30), "subprocess worker never joined"
        sent = []
        killed = False
        for seq in range(1, 13):
            for cam in ("0", "1"):
                pool.publish(frame(cam, seq))
                sent.append((cam, seq))
            time.sleep(0.05)
            doomed = pool.dispatcher._workers.get("doomed")
            if not killed and seq >= 4 and doomed is not None and doomed.attempt is not None:
                proc.send_signal(signal.SIGKILL)  # mid-job: it holds an attempt right now
                killed = True
        assert killed, "the subprocess worker never held a job"
        late = pool.add_worker("late", SlowDaisy(delay_s=0.02))
        for seq in range(13, 19):
            for cam in ("0", "1"):
                pool.publish(frame(cam, seq))
                sent.append((cam, seq))
            time.sleep(0.05)
        assert wait_for(lambda: sum(pool.published_once().values()) >= len(sent), 40)
        time.sleep(0.3)  # a duplicate, if any, would arrive now
        got = pool.published_once()
        assert set(got) == set(sent) and set(got.values()) == {1}, got
        c = pool.dispatcher.counts
        assert c["workers_lost"] >= 1 and c["resent"] >= 1, c
        assert c["completed"] == len(sent) and c["dropped_stale"] == 0 and c["failed"] == 0, c
        assert late.jobs_done >= 1, "the worker added while running got no work"
        assert "doomed" not in pool.dispatcher.workers()
    finally:
        proc.kill()
        proc.wait(5)


def test_stalled_workers_job_is_resent_after_the_timeout(pool_factory):
    pool = pool_factory(job_timeout_s=0.6)
    gate = threading.Event()
    stuck = SlowDaisy(gate=gate)
    pool.add_worker("stuck", stuck)
    pool.publish(frame("0", 1))
    assert stuck.started.wait(10), "the job never reached the only worker"
    fast = pool.add_worker("fast", SlowDaisy())
    try:
        assert wait_for(lambda: pool.published_once()[("0", 1)] == 1, 10)
        assert fast.jobs_done == 1
        c = pool.dispatcher.counts
        assert c["timeouts"] == 1 and c["resent"] == 1 and c["completed"] == 1, c
    finally:
        gate.set()
    # The stalled worker finishes late: its answer goes to a query that has ended, nothing is published twice.
    assert wait_for(lambda: pool.workers["stuck"].jobs_done == 1, 10)
    pool.publish(frame("0", 2))
    assert wait_for(lambda: pool.published_once()[("0", 2)] == 1, 10)
    time.sleep(0.3)
    assert pool.published_once()[("0", 1)] == 1


def test_overload_drops_stale_frames_latest_wins_and_counts_them(pool_factory):
    pool = pool_factory()
    pool.add_worker("slow", SlowDaisy(delay_s=0.3))
    n = 12
    for seq in range(1, n + 1):
        pool.publish(frame("0", seq))
        time.sleep(0.03)
    assert wait_for(lambda: pool.dispatcher.counts["completed"] + pool.dispatcher.counts["dropped_stale"] == n, 15)
    time.sleep(0.4)
    got = pool.published_once()
    c = pool.dispatcher.counts
    assert set(got.values()) == {1}
    assert ("0", n) in got, "latest wins: the newest frame is processed"
    assert c["dropped_stale"] >= n // 2 and c["dropped_stale"] + len(got) == n, (c, got)
    assert pool.dispatcher.health()[0] == "degraded" and "overloaded" in pool.dispatcher.health()[1]
    assert wait_for(lambda: any(s.dropped_stale == c["dropped_stale"] for s in pool.stats), 5)
    last = pool.stats[-1]
    assert last.cameras == ["0"] and last.dropped_per_camera.tolist() == [c["dropped_stale"]]
    assert last.workers == ["slow"] and last.completed == len(got)


def test_overload_finishes_the_frame_set_it_started(pool_factory):
    """Latest wins, but the rest of a capture already being worked on is kept: sets 1 and 3 complete, set 2
    (replaced while waiting) is dropped on both cameras."""
    pool = pool_factory()
    gate = threading.Event()
    backend = SlowDaisy(gate=gate)
    pool.add_worker("only", backend)
    stamps = {}
    for seq in (1, 2, 3):
        stamps[seq] = time.time_ns()
        for cam in ("0", "1"):
            f = frame(cam, seq)
            f.stamp_ns = stamps[seq]
            pool.publish(f)
        if seq == 1:
            assert backend.started.wait(10)
        time.sleep(0.2)
    gate.set()
    assert wait_for(lambda: len(pool.published_once()) == 4, 15), pool.published_once()
    time.sleep(0.3)
    assert pool.published_once() == Counter({("0", 1): 1, ("1", 1): 1, ("0", 3): 1, ("1", 3): 1})
    assert pool.dispatcher.counts["dropped_stale"] == 2
    assert pool.dispatcher.dropped_per_camera == {"0": 1, "1": 1}


def test_malformed_frames_are_reported_and_the_pool_keeps_going(pool_factory):
    pool = pool_factory()
    pool.add_worker("w", SlowDaisy())
    pool.hub.session.put(keys.rgbd(RIG, "0"), b"D3FM\x05\x00\x00\x00junk!")
    pool.publish(frame("0", 1, h=8, w=8))  # a valid message the backend refuses (DAISY needs 16×16)
    assert wait_for(lambda: pool.dispatcher.counts["failed"] == 1 and pool.dispatcher.counts["rejected"] == 1, 10)
    pool.publish(frame("0", 2))
    assert wait_for(lambda: pool.published_once()[("0", 2)] == 1, 10)
    assert wait_for(lambda: len({e.source for e in pool.errors}) >= 2, 5)
    by_source = {e.source: e.message for e in pool.errors}
    assert "malformed" in by_source["dispatcher"] or any("malformed" in e.message for e in pool.errors
                                                         if e.source == "dispatcher")
    assert any("too small" in e.message for e in pool.errors if e.source == "dispatcher")
    assert any("too small" in e.message for e in pool.errors if e.source == "extractor")
    assert ("0", 1) not in pool.published_once()


def test_a_recorder_of_everything_beside_the_pool_takes_no_job(pool_factory, tmp_path):
    """A storage answering queries on d3f/** (the recorder) must not be preferred over the worker a job is for."""
    from shared.recording.mcapio import RecordingWriter, WriterConfig
    from shared.recording.recorder import Recorder

    pool = pool_factory()
    rec_bus = pool._bus("recorder")
    recorder = Recorder(rec_bus.session, [keys.everything(RIG)],
                        RecordingWriter(tmp_path / "r.mcap", WriterConfig(flush_period_s=0.2, fsync=False)))
    try:
        time.sleep(0.3)
        pool.add_worker("w", SlowDaisy())
        for seq in (1, 2, 3):
            pool.publish(frame("0", seq))
            assert wait_for(lambda: pool.published_once()[("0", seq)] == 1, 10), f"frame {seq} not extracted"
        assert pool.dispatcher.counts["failed"] == 0 and pool.dispatcher.counts["resent"] == 0
    finally:
        recorder.close()


def test_results_not_matching_the_job_are_refused(pool_factory):
    """A worker answering with another frame's map (a bug, or a stale cache) is reported, not published."""

    class Wrong(Extractor):
        def __call__(self, f):
            out = super().__call__(f)
            out[0].frame_seq += 1
            return out

    pool = pool_factory()
    cfg = ExtractorServiceConfig(rig=RIG, worker_id="wrong")
    pool.workers["wrong"] = ExtractionWorker(cfg, pool._bus("extractor"), Wrong(cfg, SlowDaisy()))
    assert wait_for(lambda: "wrong" in pool.dispatcher.workers(), 10)
    pool.publish(frame("0", 1))
    assert wait_for(lambda: any("bad result" in e.message for e in pool.errors), 10)
    assert not pool.results and pool.dispatcher.counts["failed"] == 1


class BrightMasks(ImageMaskBackend):
    """A per-image mask backend for tests: one instance, the pixels brighter than the image's mean."""

    name = "bright"

    def segment(self, rgb, queries):
        grey = np.asarray(rgb, np.float32).mean(2)
        lm = (grey > grey.mean()).astype(np.int32)
        return MaskResult(lm, ["bright"], np.array([0.9], np.float32), None, self.name)


def test_workers_with_a_mask_backend_publish_masks_once(pool_factory):
    pool = pool_factory(results=["features", "masks"])
    masks = []
    pool.hub.subscribe(keys.all_masks(RIG), lambda k, m: masks.append(m), expected=InstanceMasks)
    time.sleep(0.2)
    cfg = ExtractorServiceConfig(rig=RIG, worker_id="m", queries=["thing"])
    pool.workers["m"] = ExtractionWorker(cfg, pool._bus("extractor"), Extractor(cfg, SlowDaisy(), BrightMasks()))
    assert wait_for(lambda: "m" in pool.dispatcher.workers(), 10)
    f = frame("0", 1)
    pool.publish(f)
    assert wait_for(lambda: masks and pool.results, 10)
    time.sleep(0.3)
    assert len(masks) == 1 and len(pool.results) == 1
    m = masks[0]
    assert m.backend == "bright" + PER_VIEW and m.labels == ["bright"] and m.frame_seq == 1
    grey = f.color.astype(np.float32).mean(2)
    np.testing.assert_array_equal(m.label_map, (grey > grey.mean()).astype(np.int32))
    # A worker without masks in this pool: reported as misconfigured, not re-sent round the pool.
    cfg2 = ExtractorServiceConfig(rig=RIG, worker_id="plain")
    pool.workers["m"].close()
    pool.workers["plain"] = ExtractionWorker(cfg2, pool._bus("extractor"), Extractor(cfg2, SlowDaisy()))
    assert wait_for(lambda: pool.dispatcher.workers() == ["plain"], 10)
    pool.publish(frame("0", 2))
    assert wait_for(lambda: any("no masks in the answer" in e.message for e in pool.errors), 10)
    assert pool.dispatcher.counts["resent"] == 0 and len(pool.results) == 1


def test_extractor_config_accepts_dinov2_for_gpus_and_says_what_is_missing(tmp_path):
    import torch

    cfg = load(ExtractorServiceConfig, REPO / "deploy/services/extractor.yaml",
               ["features={type: dinov2, weights: /nonexistent/dinov2, device: cuda, dtype: float16}"])
    assert cfg.features == {"type": "dinov2", "weights": "/nonexistent/dinov2", "device": "cuda", "dtype": "float16"}
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            Extractor(cfg)
    with pytest.raises(FileNotFoundError, match="weights"):
        Extractor(load(ExtractorServiceConfig, None, ["features={type: dinov2, device: cpu}"]))
    with pytest.raises(ValueError, match="unknown parameters"):
        load(ExtractorServiceConfig, None, ["features={type: dinov2, weight: /x}"])
    with pytest.raises(ValueError, match="dtype"):
        load(ExtractorServiceConfig, None, ["features={type: dinov2, dtype: int8}"])
    with pytest.raises(ValueError, match="unknown"):
        load(ExtractorServiceConfig, None, ["features={type: resnet}"])
    sam = load(ExtractorServiceConfig, None, ["masks={type: grounded-sam, grounding_dino: /g, sam: /s}"]).masks["sam"]
    assert sam == "/s"
    with pytest.raises(ValueError, match="needs every view"):
        load(ExtractorServiceConfig, None, ["masks={type: geometry}"])
    d = load(DispatcherServiceConfig, REPO / "deploy/services/dispatcher.yaml")
    assert d.max_pending_per_camera == 1 and d.results == ["features"]


@pytest.mark.slow  # one fusion of a 4-view 480×640 set: ~15 s of CPU
def test_fusion_from_bus_features_equals_local_features(synth_scene):
    """features: bus (FeatureMaps as the extractor makes them, through the codec) gives the keypoints and
    descriptors of computing the same backend inside fusion."""
    from shared.codec import decode
    import torch

    from shared.core.fusion import DescriptorField
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig, assembly_parts

    scene, views, segs = synth_scene
    entry = {}
    ex = Extractor(ExtractorServiceConfig(features={"type": "daisy", "stride": 8}))
    from shared.messages import InstanceMasks
    for v, seg in zip(views, segs):
        f = RgbdFrame(rig=RIG, seq=1, stamp_ns=5, camera_id=v.camera_id, color=v.color, depth=v.depth_m,
                      intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
        entry[(v.camera_id, "rgbd")] = f
        entry[(v.camera_id, "features")] = decode(encode(ex(f)[0]))
        ids = np.unique(seg[seg > 0]).astype(np.int32)
        entry[(v.camera_id, "masks")] = InstanceMasks(camera_id=v.camera_id, labels=[f"o{i}" for i in ids],
                                                      label_map=seg.astype(np.int32),
                                                      scores=np.ones(len(ids), np.float32), instance_ids=ids)
    cams = [v.camera_id for v in views]
    # A box around one object only: the keypoint search costs by the surface it covers, not the images.
    c = np.asarray(scene.primitives[1].center)
    box = [c[0] - 0.08, c[0] + 0.08, c[1] - 0.08, c[1] + 0.08, 0.0, 0.15]
    bus_cfg = FusionServiceConfig(cameras=cams, per_instance=10, features="bus", bounds=box)
    assert assembly_parts(bus_cfg) == ("rgbd", "masks", "features")
    via_bus = FrameSetFuser(bus_cfg)(entry)
    kp = via_bus.keypoints
    assert kp.feats.shape[1] == 202 and len(kp.points) >= 10
    # The same backend computed here, fused at the same keypoints (one fusion run is enough: the keypoint
    # search does not depend on the feature layer).
    local = DescriptorField(views)
    local.add_layer("feats", [DaisyFeatures(stride=8).extract(v.color).feats for v in views])
    expected = local.evaluate(torch.as_tensor(kp.points), layers=["feats"]).layers["feats"].numpy()
    np.testing.assert_allclose(kp.feats, expected, atol=1e-5)
    bad = dict(entry)
    m = entry[(cams[1], "features")]
    bad[(cams[1], "features")] = FeatureMap(camera_id=m.camera_id, backend="dinov2", scale=m.scale, feats=m.feats)
    with pytest.raises(ValueError, match="differ in backend"):
        FrameSetFuser(bus_cfg)(bad)
    with pytest.raises(ValueError, match="features must be"):
        FusionServiceConfig(features="daisy").validate()
    # Per-image masks (a worker's: ids of its own image, here numbered differently in every view) are made
    # consistent across views before fusion: the object in the box still gets its keypoints, all one instance.
    per_view = dict(entry)
    rng = np.random.default_rng(0)
    for v, seg in zip(views, segs):
        ids = np.unique(seg[seg > 0]).astype(np.int32)
        perm = rng.permutation(len(ids)) + 1
        relabel = np.zeros(seg.max() + 1, np.int32)
        relabel[ids] = perm
        per_view[(v.camera_id, "masks")] = InstanceMasks(
            camera_id=v.camera_id, backend="test" + PER_VIEW, labels=["object"] * len(ids),
            label_map=relabel[seg].astype(np.int32), scores=np.ones(len(ids), np.float32),
            instance_ids=np.arange(1, len(ids) + 1, dtype=np.int32))
    merged = FrameSetFuser(FusionServiceConfig(cameras=cams, per_instance=10, bounds=box))(per_view)
    assert len(merged.labels) == 3 and len(merged.keypoints.points) >= 10
    assert len(np.unique(merged.keypoints.instance)) == 1


@pytest.mark.slow  # camera + dispatcher + 2 extractors + a fusion of 4 × 480×640 views: ~30 s on 2 busy cores
def test_services_from_deploy_configs_camera_to_keypoints_with_pool_features(tmp_path):
    """The processes' run() functions with the deploy configs, each on its own session: the camera's frames go
    through the dispatcher to two extractors, and fusion (features: bus) fuses their maps into keypoints."""
    from shared.drivers.camera import CameraServiceConfig
    from services.camera.service import run as run_camera
    from services.dispatcher.service import run as run_dispatcher
    from services.extractor.service import run as run_extractor
    from services.fusion.service import run as run_fusion
    from shared.core.synth import SynthScene
    from shared.messages import KeypointSet
    from shared.pipeline.fusion import FusionServiceConfig

    SynthScene.random(seed=2, num_objects=3).write(tmp_path / "scene")
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    got, stats = [], []
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    hub.subscribe(keys.pool_stats(RIG, "features"), lambda k, m: stats.append(m), expected=PoolStats)
    common = [f"rig={RIG}", f"bus.connect=[tcp/127.0.0.1:{port}]"]
    stop = threading.Event()
    threads = [
        (run_dispatcher, load(DispatcherServiceConfig, REPO / "deploy/services/dispatcher.yaml", common)),
        (run_extractor, load(ExtractorServiceConfig, REPO / "deploy/services/extractor.yaml",
                             common + ["worker_id=e1"])),
        (run_extractor, load(ExtractorServiceConfig, REPO / "deploy/services/extractor.yaml",
                             common + ["worker_id=e2"])),
        (run_fusion, load(FusionServiceConfig, REPO / "deploy/services/fusion.yaml",
                          common + ["features=bus", "per_instance=20", "max_sets=1"])),
    ]
    threads = [threading.Thread(target=f, args=(c, stop), daemon=True) for f, c in threads]
    for t in threads:
        t.start()
    try:
        assert wait_for(lambda: stats and len(stats[-1].workers) == 2, 30), "the pool never had its two workers"
        cam = load(CameraServiceConfig, REPO / "deploy/services/camera.yaml",
                   common + [f"backend={{type: dataset, path: {tmp_path / 'scene'}, loop: true}}", "max_frame_sets=20"])
        camera = threading.Thread(target=run_camera, args=(cam, stop), daemon=True)
        camera.start()
        threads.append(camera)
        assert wait_for(lambda: bool(got), 120), "no keypoints arrived"
        kp = got[0]
        assert kp.feats.shape == (60, 202) and np.bincount(kp.instance).tolist() == [0, 20, 20, 20]
        assert wait_for(lambda: stats[-1].completed >= 4, 10)
        assert stats[-1].failed == 0 and stats[-1].rejected == 0
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        hub.close()
    assert not any(t.is_alive() for t in threads)


def test_dispatcher_service_heartbeat_says_what_is_missing():
    """The dispatcher process on the Node base: `degraded` without workers, `ok` once one serves the frames."""
    from services.dispatcher.service import run as run_dispatcher
    from shared.messages import Heartbeat

    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    beats: list[Heartbeat] = []
    hub.subscribe(keys.heartbeat(RIG, "dispatcher"), lambda k, m: beats.append(m), expected=Heartbeat)
    peer = BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    stop = threading.Event()
    out = {}
    t = threading.Thread(target=lambda: out.update(run_dispatcher(DispatcherServiceConfig(rig=RIG, bus=peer), stop)),
                         daemon=True)
    t.start()
    worker_bus = None
    try:
        assert wait_for(lambda: any("no live workers" in b.detail for b in beats), 10), [b.detail for b in beats]
        assert beats[-1].status == "degraded"
        worker_bus = Bus(peer, RIG, "extractor")
        cfg = ExtractorServiceConfig(rig=RIG, worker_id="w")
        worker = ExtractionWorker(cfg, worker_bus, Extractor(cfg, SlowDaisy()))
        n = len(beats)
        seq = 0
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(b.status == "ok" for b in beats[n:]):
            seq += 1
            hub.publish(keys.rgbd(RIG, "0"), frame("0", seq))
            time.sleep(0.2)
        assert any(b.status == "ok" for b in beats[n:]), [(b.status, b.detail) for b in beats]
        worker.close()
    finally:
        stop.set()
        t.join(5)
        if worker_bus is not None:
            worker_bus.close()
        hub.close()
    assert not t.is_alive() and out["completed"] >= 1


def test_bench_pipeline_is_a_suite_of_the_command_line():
    from shared.cli import build_parser
    from shared.apps.manifests import manifests

    assert build_parser().parse_args(["bench", "pipeline", "--quick"]).suite == "pipeline"
    assert {"dispatcher", "extractor"} <= set(manifests())


def test_bench_pipeline_splits_a_stage_latency_along_its_last_input():
    """`_stage_latency` (what `d3f bench pipeline` prints for keypoints and tracks): end to end from the capture
    stamp, transport = the last-sent input's own hops + its hop into the stage + the output's hop out; a set
    whose feature map the consumer missed is counted but not split."""
    import types

    from shared.apps.bench.pipeline import _POOL_PARTS, _stage_latency

    ms = 1_000_000
    views = [types.SimpleNamespace(camera_id=c) for c in ("0", "1")]
    frames, sets, tracks = {}, {}, {}
    for s in (1, 2):
        stamp = s * 1000 * ms
        sets[s] = {"stamp_ns": stamp}
        for i, v in enumerate(views):
            t = dict.fromkeys([a for a, _ in _POOL_PARTS.values()] + [b for _, b in _POOL_PARTS.values()], stamp)
            t.update(encode_start_ns=stamp, sent_ns=stamp + 2 * ms, received_ns=stamp + 5 * ms,
                     dispatched_ns=stamp + 5 * ms, recv_ns=stamp + 6 * ms, decoded_ns=stamp + 7 * ms,
                     computed_ns=stamp + 107 * ms, encoded_ns=stamp + 110 * ms, reply_ns=stamp + 112 * ms,
                     published_ns=stamp + (115 + 50 * i) * ms)  # camera 1's map is published last
            frames[(v.camera_id, s)] = t
        tracks[stamp] = {"complete_ns": stamp + 170 * ms, "start_ns": stamp + 180 * ms, "done_ns": stamp + 280 * ms,
                         "publish_ns": stamp + 281 * ms, "decoded_ns": stamp + 290 * ms}
    del frames[("0", 2)]["published_ns"]  # set 2: a map the consumer never saw
    probe = types.SimpleNamespace(lock=threading.Lock(), views=views, frames=frames, sets=sets)
    r = _stage_latency(probe, range(1, 4), tracks, ("rgbd", "features"), wall=2.0)
    assert r["count"] == 2 and r["per_s"] == 1.0 and r["median_ms"] == 290 and r["split_sets"] == 1
    p = r["parts_median_ms"]
    # camera 1's map: encode 2, → dispatcher 3, → worker 1, decode 1, encode 3, reply 2, check 53 (up to 165 ms)
    assert p["input transport before the stage (last input)"] == pytest.approx(65)
    assert p["last input → stage (send, receive, decode)"] == pytest.approx(5)
    assert p["stage waiting"] == pytest.approx(10) and p["stage compute"] == pytest.approx(100)
    assert p["stage → consumer (encode, send, receive, decode)"] == pytest.approx(9)
    assert r["transport_median_ms"] == pytest.approx(79) and r["transport_share"] == pytest.approx(79 / 290)
    assert r["last_input"] == {"feature map": 1}
    # Without the maps among the inputs, the last camera frame is the critical one.
    r = _stage_latency(probe, range(1, 2), tracks, ("rgbd",), wall=1.0)
    assert r["last_input"] == {"camera frame": 1}
    assert r["parts_median_ms"]["last input → stage (send, receive, decode)"] == pytest.approx(168)
