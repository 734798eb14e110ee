"""Camera and fusion services wired over real Zenoh sessions on loopback."""

import threading
import time

import numpy as np
import pytest

from shared.drivers.camera import CameraServiceConfig
from services.camera.service import run as run_camera
from shared.pipeline.frameset import FrameSetAssembler
from shared.pipeline.fusion import FusionServiceConfig
from services.fusion.service import run as run_fusion
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig, load
from shared.core.synth import SynthScene
from shared.messages import ErrorReport, KeypointSet, RgbdFrame
from tests.conftest import free_port, wait_for, wait_subscribed

RIG = "svc"


def test_assembler_completes_and_bounds_memory():
    sec = 1_000_000_000  # sets are identified by capture time (ns), within a tolerance
    a = FrameSetAssembler(["0", "1"], max_pending=2, tolerance_ns=sec // 20)
    assert not a.add(1 * sec, "0", "rgbd", "r0")
    assert not a.add(1 * sec, "0", "masks", "m0")
    assert not a.add(1 * sec + 10_000_000, "1", "rgbd", "r1")  # 10 ms later: the same capture
    assert not a.add(1 * sec, "9", "rgbd", "x")  # unknown camera ignored
    assert a.add(1 * sec, "1", "masks", "m1")
    stamp, entry = a.take(0.1)
    assert stamp == 1 * sec and entry[("1", "masks")] == "m1" and entry[("1", "rgbd")] == "r1"
    assert a.take(0.05) is None  # taken once
    for s in range(2, 8):
        a.add(s * sec, "0", "rgbd", "r")
    assert len(a._pending) == 2 and a.dropped >= 4
    gone = a.pop_incomplete()
    assert gone and ("1", "rgbd") in gone[0].missing and "missing" in gone[0].describe()
    assert not a.add(1 * sec, "0", "rgbd", "late") and a.late == 1  # older than a completed set


def test_assembler_survives_a_camera_restarting_its_counter():
    """Counters are per process: a camera that restarts from seq 1 still completes sets, and the set the
    silent camera left behind is reported as incomplete."""
    sec = 1_000_000_000
    a = FrameSetAssembler(["0", "1"], parts=("rgbd",), tolerance_ns=sec // 20)
    for t in (10, 11):
        a.add(t * sec, "0", "rgbd", ("cam0", t))
        assert a.add(t * sec + 1000, "1", "rgbd", ("cam1", t))
        assert a.take(0.1)[0] == t * sec
    a.add(12 * sec, "0", "rgbd", ("cam0", 12))  # camera 1 restarts here: seq 1 again, stamps move on
    assert a.add(13 * sec, "0", "rgbd", ("cam0", 13)) is False
    assert a.add(13 * sec + 5, "1", "rgbd", ("cam1 restarted", 1))
    stamp, entry = a.take(0.1)
    assert stamp == 13 * sec and entry[("1", "rgbd")] == ("cam1 restarted", 1)
    assert [g.stamp_ns for g in a.pop_incomplete()] == [12 * sec]


def test_every_deploy_config_loads():
    from shared.pipeline.arm import ArmServiceConfig
    from shared.sim.service_config import SimServiceConfig

    assert load(SimServiceConfig, "deploy/services/sim.yaml").task == "rearrange"
    arm = load(ArmServiceConfig, "deploy/services/arm.yaml")
    assert arm.backend["type"] == "sim" and arm.limits["table_z_m"] == 0.0
    with pytest.raises(ValueError, match="bogus"):
        load(ArmServiceConfig, "deploy/services/arm.yaml", ["limits.bogus=1"])


def test_configs_load_from_deploy():
    cam = load(CameraServiceConfig, "deploy/services/camera.yaml", ["backend.seed=5"])
    assert cam.backend == {"type": "synth", "seed": 5, "objects": 3}
    fus = load(FusionServiceConfig, "deploy/services/fusion.yaml", ["per_instance=20"])
    assert fus.per_instance == 20 and fus.bus.multicast_scouting is False
    with pytest.raises(ValueError, match="bounds"):
        load(FusionServiceConfig, None, ["bounds=[1, 0, 0, 1, 0, 1]"])


def test_camera_to_fusion_keypoints_over_zenoh(tmp_path):
    scene = SynthScene.random(seed=2, num_objects=3)
    scene.write(tmp_path / "scene")
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    peer = BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    got, errors = [], []
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    hub.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    stop = threading.Event()
    fusion_cfg = FusionServiceConfig(rig=RIG, per_instance=30, max_sets=1, bus=peer)
    fusion = threading.Thread(target=run_fusion, args=(fusion_cfg, stop), daemon=True)
    fusion.start()
    assert wait_subscribed(hub.session, keys.rgbd(RIG, "0"), keys.masks(RIG, "0")), "fusion did not subscribe"
    # A malformed frame first: reported on the errors key, and the service keeps going.
    hub.session.put(keys.rgbd(RIG, "0"), b"D3FM\x05\x00\x00\x00junk!")
    cam_cfg = CameraServiceConfig(rig=RIG, backend={"type": "dataset", "path": str(tmp_path / "scene"),
                                                     "loop": True},
                                  rate_hz=2.0, max_frame_sets=6, bus=peer)
    camera = threading.Thread(target=run_camera, args=(cam_cfg, stop), daemon=True)
    camera.start()
    try:
        deadline = time.monotonic() + 40
        while not got and time.monotonic() < deadline:
            time.sleep(0.1)
        assert got, "no keypoints arrived"
        kp = got[0]
        assert np.bincount(kp.instance).tolist() == [0, 30, 30, 30]
        assert np.abs(scene.sdf(kp.points)).max() < 3e-3
        assert kp.feats.shape == (90, 3)
        # The report travels on the errors key, not in order with the keypoints: waited for.
        assert wait_for(lambda: any("malformed" in e.message and e.source == "fusion" for e in errors), 5), errors
    finally:
        stop.set()
        fusion.join(10)
        camera.join(10)
        hub.close()
    assert not fusion.is_alive() and not camera.is_alive()


def test_fusion_reports_inconsistent_sets(tmp_path):
    """A frame set whose mask and depth sizes disagree is reported, not fatal."""
    from shared.pipeline.fusion import fuse_frame_set
    from shared.messages import InstanceMasks

    f = RgbdFrame(camera_id="0", color=np.zeros((4, 4, 3), np.uint8), depth=np.ones((4, 4), np.float32),
                  intrinsics=np.eye(3), world_to_camera=np.eye(4))
    m = InstanceMasks(camera_id="0", labels=[], label_map=np.zeros((5, 5), np.int32),
                      scores=np.zeros(0, np.float32), instance_ids=np.zeros(0, np.int32))
    with pytest.raises(ValueError, match="camera 0"):
        fuse_frame_set(FusionServiceConfig(cameras=["0"]), {("0", "rgbd"): f, ("0", "masks"): m})


def test_fusion_with_its_own_mask_and_feature_backends(tmp_path):
    """masks: geometry and features: daisy (the weight-free default), from frames alone (no InstanceMasks on the bus)."""
    from shared.pipeline.fusion import FrameSetFuser

    scene = SynthScene.random(seed=6, num_objects=3)
    views, _ = scene.views()
    entry = {(v.camera_id, "rgbd"): RgbdFrame(camera_id=v.camera_id, color=v.color, depth=v.depth_m,
                                               intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
             for v in views}
    cfg = FusionServiceConfig(per_instance=20, masks={"type": "geometry", "bounds": [[-0.5, 0.5], [-0.5, 0.5],
                                                                                    [-0.06, 0.3]]},
                              features={"type": "daisy"})
    fused = FrameSetFuser(cfg)(entry)
    res, labels = fused.keypoints, fused.labels
    assert len(labels) == 3 and set(labels) == {"object"} and fused.instance_ids.tolist() == [1, 2, 3]
    assert np.bincount(res.instance).tolist() == [0, 20, 20, 20]
    assert res.feats.shape == (60, 202)
    assert np.abs(scene.sdf(res.points)).max() < 3e-3
