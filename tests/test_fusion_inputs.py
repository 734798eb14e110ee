"""The fusion service against bad and unusual inputs, over real Zenoh sessions on loopback: every rejected
frame set is reported on the errors key, the service keeps going, and memory follows its configuration."""

import dataclasses
import itertools
import threading
import time

import numpy as np
import pytest

from shared.pipeline.fusion import FusionServiceConfig
from services.fusion.service import run as run_fusion
from shared import codec, keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.core.synth import SynthScene
from shared.messages import ErrorReport, Heartbeat, InstanceMasks, KeypointSet, RgbdFrame
from tests.conftest import Lossless, free_port, wait_for, wait_subscribed

RIG = "inputs"
# The synthetic scene's instances 1, 2, 3 travel under these producer ids: sparse, and one far beyond the
# instance count, as a tracker that never reuses ids would send them.
IDS = {1: 5, 2: 17, 3: 3000}


@pytest.fixture(scope="module")
def service():
    scene = SynthScene.random(seed=2, num_objects=3)
    views, segs = scene.views()
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    peer = BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    got, errors, beats = [], [], []
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    hub.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    hub.subscribe(keys.heartbeat(RIG, "fusion"), lambda k, m: beats.append(m), expected=Heartbeat)
    stop = threading.Event()
    h, w = views[0].depth_m.shape
    cfg = FusionServiceConfig(rig=RIG, per_instance=20, max_instances=3, max_depth_m=3.0,
                              max_image_pixels=h * w, bus=peer)
    thread = threading.Thread(target=run_fusion, args=(cfg, stop), daemon=True)
    thread.start()
    assert wait_for(lambda: beats, 15), "fusion service did not come up"
    # It beats while it starts, before it subscribes: its subscriptions are waited for themselves.
    assert wait_subscribed(hub.session, keys.rgbd(RIG, views[0].camera_id), keys.masks(RIG, views[0].camera_id))
    yield dict(hub=hub, got=got, errors=errors, scene=scene, views=views, segs=segs, seq=itertools.count(1),
               thread=thread, last_stamp=[0])
    stop.set()
    thread.join(10)
    hub.close()
    assert not thread.is_alive()


def _frame(v, seq, depth=None, stamp_ns=None):
    return RgbdFrame(rig=RIG, seq=seq, stamp_ns=stamp_ns or time.time_ns(), camera_id=v.camera_id, color=v.color,
                     depth=v.depth_m if depth is None else depth, intrinsics=v.intrinsics,
                     world_to_camera=v.world_to_camera)


def _masks(v, seg, seq, ids=IDS, stamp_ns=None):
    table = np.zeros(int(seg.max()) + 1, np.int32)
    for inst, pid in ids.items():
        if inst < len(table):
            table[inst] = pid
    label_map = table[seg]
    present = np.unique(label_map[label_map > 0]).astype(np.int32)
    return InstanceMasks(rig=RIG, seq=seq, stamp_ns=stamp_ns or time.time_ns(), camera_id=v.camera_id, frame_seq=seq,
                         backend="test", labels=[f"object_{i}" for i in present], label_map=label_map,
                         scores=np.ones(len(present), np.float32), instance_ids=present)


def _publish_set(s, seq, masks=None, depth=None):
    """One frame set, every part with the same capture stamp (sets are told apart by capture time; the
    stamp is returned); `masks`: camera id → InstanceMasks or raw payload bytes to send instead."""
    import zenoh

    # Blocking puts: each test waits for what its one set leads to, and a loaded link drops droppable puts.
    hub = Lossless(s["hub"])
    # Distinct captures: further apart than the fusion's set tolerance (50 ms), however fast tests follow.
    stamp = s["last_stamp"][0] = max(time.time_ns(), s["last_stamp"][0] + 200_000_000)
    for v, seg in zip(s["views"], s["segs"]):
        hub.publish(keys.rgbd(RIG, v.camera_id), _frame(v, seq, None if depth is None else depth(v), stamp))
        m = (masks or {}).get(v.camera_id, _masks(v, seg, seq, stamp_ns=stamp))
        if isinstance(m, bytes):
            hub.session.put(keys.masks(RIG, v.camera_id), m, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            hub.publish(keys.masks(RIG, v.camera_id), dataclasses.replace(m, stamp_ns=stamp))
    return stamp


def _error_with(s, *words, timeout_s=30.0):
    """The first fusion error report whose message holds every word, waiting up to timeout_s."""
    def find():
        return next((e for e in list(s["errors"])
                     if e.source == "fusion" and all(w in e.message for w in words)), None)
    wait_for(lambda: find() is not None, timeout_s)
    return find()


def test_label_without_an_instance_is_rejected_at_once_and_reported(service, monkeypatch):
    s = service
    seq = next(s["seq"])
    v, seg = s["views"][0], s["segs"][0]
    bad = _masks(v, seg, seq, ids={1: 5, 2: 17})  # instance 3 is not described...
    bad.label_map = bad.label_map.copy()
    bad.label_map[seg == 3] = 3000  # ...yet its pixels say 3000: one pixel once cost minutes and gigabytes
    with monkeypatch.context() as m:  # a producer that skips the checks
        m.setattr(InstanceMasks, "validate", lambda self: None)
        payload = codec.encode(bad)
    t0 = time.monotonic()
    _publish_set(s, seq, masks={"0": payload})
    err = _error_with(s, "label_map", "labels without an instance", "3000")
    assert err is not None, [e.message for e in s["errors"]]
    assert time.monotonic() - t0 < 5.0
    assert err.key == keys.masks(RIG, "0")
    assert s["thread"].is_alive()


def test_more_instances_than_configured_is_reported(service):
    s = service
    seq = next(s["seq"])
    v, seg = s["views"][0], s["segs"][0]
    # Camera 0 names instance 3 differently: the union over cameras has 4 ids for max_instances = 3.
    other = _masks(v, seg, seq, ids={1: 5, 2: 17, 3: 99})
    _publish_set(s, seq, masks={"0": other})
    err = _error_with(s, f"(frames {seq})", "instance_ids", "max_instances=3")
    assert err is not None, [e.message for e in s["errors"]]
    assert s["thread"].is_alive()


def test_sparse_instance_ids_fuse_to_the_right_objects(service):
    s = service
    seq = next(s["seq"])
    before = len(s["got"])
    stamp = _publish_set(s, seq)
    assert wait_for(lambda: any(k.stamp_ns == stamp for k in s["got"][before:]), 30), (stamp, [k.stamp_ns for k in s["got"]], [e.message for e in s["errors"]])
    kp = next(k for k in s["got"] if k.stamp_ns == stamp)
    assert kp.instance_ids.tolist() == [5, 17, 3000]
    assert kp.labels == ["object_5", "object_17", "object_3000"]
    assert np.bincount(kp.instance, minlength=4).tolist() == [0, 20, 20, 20]
    by_instance = {p.instance: p for p in s["scene"].primitives}
    for k, pid in enumerate(kp.instance_ids.tolist(), start=1):
        inst = next(i for i, p in IDS.items() if p == pid)
        pts = kp.points[kp.instance == k]
        assert np.abs(by_instance[inst].sdf(pts)).max() < 3e-3, pid  # on its own object's surface


@pytest.mark.parametrize("depth, why", [(lambda v: np.zeros_like(v.depth_m), "all zero"),
                                        (lambda v: np.full_like(v.depth_m, 4.0), "beyond max_depth_m")])
def test_frame_set_without_usable_depth_is_reported(service, depth, why):
    s = service
    seq = next(s["seq"])
    before = len(s["got"])
    stamp = _publish_set(s, seq, depth=depth)
    err = _error_with(s, f"(frames {seq})", "no depth", "'0', '1', '2', '3'")
    assert err is not None, (why, [e.message for e in s["errors"]][-3:])
    assert not any(k.stamp_ns == stamp for k in s["got"][before:])  # no empty KeypointSet in its place


def test_one_blind_camera_is_named_and_the_others_fused(service):
    s = service
    seq = next(s["seq"])
    before = len(s["got"])
    stamp = _publish_set(s, seq, depth=lambda v: np.zeros_like(v.depth_m) if v.camera_id == "2" else v.depth_m)
    err = _error_with(s, f"(frames {seq})", "cameras ['2']", "no depth")
    assert err is not None, [e.message for e in s["errors"]]
    assert wait_for(lambda: any(k.stamp_ns == stamp for k in s["got"][before:]), 30)


def test_probability_masks_share_dense_indices_across_cameras():
    """Channel k of each camera's probs is its instance_ids[k-1], in any order; the frame set's union of ids,
    sorted, gives the indices every view shares."""
    from shared.pipeline.fusion import _bus_masks

    h, w = 3, 4
    a = np.zeros((3, h, w), np.float32)
    a[0], a[1], a[2] = 0.2, 0.5, 0.3  # background, id 17, id 5
    b = np.zeros((2, h, w), np.float32)
    b[0], b[1] = 0.4, 0.6  # background, id 5
    entry = {("a", "masks"): InstanceMasks(camera_id="a", labels=["mug", "fork"], probs=a,
                                           scores=np.ones(2, np.float32), instance_ids=np.array([17, 5], np.int32)),
             ("b", "masks"): InstanceMasks(camera_id="b", labels=["fork"], probs=b,
                                           scores=np.ones(1, np.float32), instance_ids=np.array([5], np.int32))}
    cfg = FusionServiceConfig(cameras=["a", "b"], max_instances=2)
    probs, labels, ids = _bus_masks(cfg, entry, [(h, w), (h, w)])
    assert ids.tolist() == [5, 17] and labels == ["fork", "mug"]
    np.testing.assert_allclose(probs[0][0, 0], [0.2, 0.3, 0.5])
    np.testing.assert_allclose(probs[1][0, 0], [0.4, 0.6, 0.0])
    with pytest.raises(ValueError, match="max_instances=1"):
        _bus_masks(FusionServiceConfig(cameras=["a", "b"], max_instances=1), entry, [(h, w), (h, w)])


def test_new_limits_are_validated():
    from shared.config import load

    with pytest.raises(ValueError, match="max_instances"):
        load(FusionServiceConfig, None, ["max_instances=0"])
    with pytest.raises(ValueError, match="max_depth_m"):
        load(FusionServiceConfig, None, ["max_depth_m=-1"])
    assert load(FusionServiceConfig, "deploy/services/fusion.yaml").max_instances == 64


def test_an_image_larger_than_configured_is_refused_before_it_is_stored(service):
    s = service
    v = s["views"][0]
    seq = next(s["seq"])
    big = RgbdFrame(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id=v.camera_id,
                    color=np.zeros((v.color.shape[0], v.color.shape[1] + 1, 3), np.uint8),
                    depth=np.ones((v.color.shape[0], v.color.shape[1] + 1), np.float32),
                    intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
    s["hub"].publish(keys.rgbd(RIG, v.camera_id), big)
    assert wait_for(lambda: any("exceed max_image_pixels" in e.message and f"frame {seq}" in e.message
                                for e in s["errors"]), 10), [e.message for e in s["errors"]]


def test_the_filing_callbacks_refuse_each_part_above_the_limit_and_file_the_rest():
    """fusion's and the tracker's one input path (shared/pipeline/inputs.py): frames, masks and feature grids
    larger than max_image_pixels are reported on their own key and never held; the rest make a complete set;
    a set given up is reported on the worker's key by next_frame_set."""
    from shared.messages import FeatureMap
    from shared.pipeline.frameset import FrameSetAssembler
    from shared.pipeline.inputs import filing_callback, next_frame_set

    reports = []
    asm = FrameSetAssembler(["0"], ("rgbd", "masks", "features"), tolerance_ns=10)
    on = {part: filing_callback(asm, part, 40 * 30, lambda k, t: reports.append((k, t)))
          for part in ("rgbd", "masks", "features")}
    with pytest.raises(ValueError, match="unknown frame-set part 'depth'"):
        filing_callback(asm, "depth", 1, print)

    def frame(stamp, h, w):
        return RgbdFrame(rig="r", seq=stamp, stamp_ns=stamp, camera_id="0", color=np.zeros((h, w, 3), np.uint8),
                         depth=np.ones((h, w), np.float32), intrinsics=np.eye(3), world_to_camera=np.eye(4))

    def masks(stamp, h, w):
        return InstanceMasks(rig="r", seq=stamp, stamp_ns=stamp, camera_id="0", frame_seq=stamp,
                             label_map=np.zeros((h, w), np.int32), labels=[])

    def feats(stamp, h, w):
        return FeatureMap(rig="r", seq=stamp, stamp_ns=stamp, camera_id="0", frame_seq=stamp, backend="daisy",
                          scale=1.0, feats=np.zeros((h, w, 4), np.float32))

    on["rgbd"]("k/rgbd", frame(100, 41, 30))
    on["masks"]("k/masks", masks(100, 30, 41))
    on["features"]("k/features", feats(100, 31, 40))
    assert [k for k, _ in reports] == ["k/rgbd", "k/masks", "k/features"]
    assert reports[0][1] == "camera 0 frame 100: 41×30 = 1230 pixels exceed max_image_pixels=1200; refused"
    assert reports[1][1].startswith("camera 0 masks 100: 30×41 = 1230 pixels exceed")
    assert reports[2][1].startswith("camera 0 features 100: 31×40 = 1240 cells exceed")
    assert next_frame_set(asm, lambda k, t: reports.append((k, t)), "k/all", timeout_s=0.01) is None
    on["rgbd"]("k/rgbd", frame(200, 40, 30))  # at the limit: filed; its set never completes
    for part, make in (("rgbd", frame), ("masks", masks), ("features", feats)):
        on[part](f"k/{part}", make(300, 40, 30))
    stamp, entry, _ = next_frame_set(asm, lambda k, t: reports.append((k, t)), "k/all", timeout_s=1.0)
    assert stamp == 300 and set(entry) == {("0", "rgbd"), ("0", "masks"), ("0", "features")}
    assert reports[3:] == [("k/all", "frame set captured at 200 ns incomplete: missing 0/features, 0/masks")]
