"""The viewer: a recording of every message kind → .rrd, read back with rerun's own reader."""

from __future__ import annotations

import threading
import time

import numpy as np

from shared import keys
from shared.codec import encode
from shared.messages import (ArmCommand, ArmState, ErrorReport, Goal, Heartbeat, InstanceMasks, KeypointSet, Plan,
                             RgbdFrame, Track)
from shared.recording.mcapio import RecordingWriter, WriterConfig

RIG = "view"
K = np.array([[40.0, 0, 15.5], [0, 40, 11.5], [0, 0, 1]])
W2C = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]])


def messages(t0: int, sets: int = 3):
    rng = np.random.default_rng(0)
    yield keys.goal(RIG), Goal(rig=RIG, stamp_ns=t0, image=np.zeros((24, 32, 3), np.uint8), intrinsics=K,
                               world_to_camera=W2C, labels=["a", "b"])
    for k in range(sets):
        t = t0 + (k + 1) * 100_000_000
        for cam in ("0", "1"):
            yield keys.rgbd(RIG, cam), RgbdFrame(rig=RIG, seq=k, stamp_ns=t, camera_id=cam,
                                                 color=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                                                 depth=np.full((24, 32), 0.8, np.float32), intrinsics=K,
                                                 world_to_camera=W2C)
            seg = np.zeros((24, 32), np.int32)
            seg[5:10, 5:12], seg[12:20, 15:25] = 3, 7
            yield keys.masks(RIG, cam), InstanceMasks(rig=RIG, seq=k, stamp_ns=t, camera_id=cam, frame_seq=k,
                                                      labels=["a", "b"], label_map=seg, scores=np.ones(2, np.float32),
                                                      instance_ids=np.array([3, 7], np.int32))
        pts = rng.normal(0, 0.05, (20, 3))
        inst = np.repeat(np.array([1, 2], np.int32), 10)
        # float32 arrays after headers of three lengths: some sit at offsets not a multiple of 4 in the payload
        yield keys.keypoints(RIG), KeypointSet(rig=RIG, seq=k, stamp_ns=t, labels=["a", "b" + "x" * k],
                                               points=pts.astype(np.float32),
                                               instance=inst, feats=rng.normal(size=(20, 8)).astype(np.float32),
                                               instance_ids=np.array([3, 7], np.int32))
        yield keys.tracks(RIG), Track(rig=RIG, seq=k, stamp_ns=t, points=pts + 0.01 * k, instance=inst,
                                      transforms=np.stack([np.eye(4)] * 2), instance_ids=np.array([1, 2], np.int32))
        yield keys.plan(RIG), Plan(rig=RIG, seq=k, stamp_ns=t, action_type="push", cost=1.0 / (k + 1),
                                   actions=np.zeros((4, 4)), predicted_points=np.stack([pts] * 5))
        yield keys.arm_state(RIG), ArmState(rig=RIG, seq=k, stamp_ns=t, mode="sim",
                                            joint_positions=np.full(7, 0.1 * k), joint_velocities=np.zeros(7),
                                            tcp_pose=np.eye(4))
        yield keys.arm_command(RIG), ArmCommand(rig=RIG, seq=k, stamp_ns=t, kind="joint_position", source="test",
                                                joint_positions=np.zeros(7))
        yield keys.heartbeat(RIG, "fusion"), Heartbeat(rig=RIG, seq=k, stamp_ns=t, service="fusion",
                                                       status="ok" if k < 2 else "degraded", detail="")
    # Odd sizes put the arrays at unaligned offsets of the payload (rerun must still get what it can take).
    yield keys.rgbd(RIG, "odd"), RgbdFrame(rig=RIG, seq=9, stamp_ns=t0 + 5, camera_id="odd",
                                           color=np.full((23, 31, 3), 9, np.uint8), depth=np.full((23, 31), 0.5, np.float32),
                                           intrinsics=K, world_to_camera=W2C)
    yield keys.errors(RIG, "fusion"), ErrorReport(rig=RIG, stamp_ns=t0 + 10**9, source="fusion", key="k", message="m")


def entity_rows(path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_view_recording_writes_an_rrd_with_every_kind(tmp_path):
    from shared.apps.viewer import view_recording

    t0 = 1_800_000_000_000_000_000
    w = RecordingWriter(tmp_path / "all.mcap", WriterConfig(fsync=False))
    for i, (key, msg) in enumerate(messages(t0)):
        w.write(key, encode(msg), t0 + i * 1_000_000)
    w.write(keys.rgbd(RIG, "9"), b"not a message", t0 + 2 * 10**9)
    w.close()
    counts = view_recording(tmp_path / "all.mcap", tmp_path / "all.rrd")
    assert counts["rgbd_frame"] == 7 and counts["keypoint_set"] == 3 and counts["undecodable"] == 1
    rows = entity_rows(tmp_path / "all.rrd")
    for cam in ("0", "1"):
        for sub in ("rgb", "depth", "masks"):
            assert rows[f"/world/cameras/{cam}/{sub}"] == 3, (cam, sub, rows.get(f"/world/cameras/{cam}/{sub}"))
        assert rows[f"/world/cameras/{cam}"] >= 3  # transform and pinhole per frame
    for path in ("/world/keypoints/instance", "/world/keypoints/descriptor", "/world/tracks/points",
                 "/world/plan/predicted", "/plan/cost", "/world/arm/tcp", "/goal/image/keypoints",
                 "/goal/image/predicted", "/arm/commands"):
        assert rows.get(path, 0) >= 3, (path, rows.get(path))
    assert rows["/world/tracks/paths"] == 2 and rows["/world/arm/tcp_path"] == 2  # from the second one on
    assert rows["/goal/image"] == 1 and rows["/errors"] == 1 and rows["/world/cameras/odd/depth"] == 1
    assert rows["/health/fusion"] == 2  # ok, then degraded: only changes are logged
    assert all(rows[f"/world/arm/joints/joint_{j}"] == 3 for j in range(1, 8))
    assert any(p.startswith("/world/kinova_gen3/visual_geometries/") for p in rows)  # the URDF model
    assert rows["/timings/camera"] == 7 and rows["/timings/fusion"] == 3
    from rerun.chunk import RrdReader

    assert RrdReader(tmp_path / "all.rrd").blueprints()  # the default layout travels with the data


def test_live_viewer_service_logs_bus_traffic(tmp_path):
    from services.viewer.service import run
    from shared.apps.viewer import ViewerServiceConfig
    from shared.bus import Bus
    from shared.config import BusConfig
    from tests.conftest import free_port, wait_for, wait_subscribed

    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "hub")
    cfg = ViewerServiceConfig(rig=RIG, rrd=str(tmp_path / "live.rrd"),
                       bus=BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]))
    stop = threading.Event()
    done = []
    th = threading.Thread(target=lambda: done.append(run(cfg, stop)), daemon=True)
    th.start()
    errors = []
    hub.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    try:
        assert wait_subscribed(hub.session, keys.rgbd(RIG, "0"), keys.keypoints(RIG)), "the viewer did not subscribe"
        sent = 0
        for key, msg in messages(time.time_ns(), sets=2):
            if isinstance(msg, (RgbdFrame, KeypointSet)):
                hub.publish(key, msg)
                sent += 1
                time.sleep(0.05)
        # Junk last: the viewer takes the samples of this one link in the order they were sent, on one thread,
        # so its report on the junk comes after it showed every message before it.
        hub.session.put(keys.rgbd(RIG, "0"), b"D3FM junk")
        assert wait_for(lambda: any("malformed" in e.message for e in errors), 10), errors
    finally:
        stop.set()
        th.join(10)
        hub.close()
    assert done and done[0] >= sent  # plus heartbeats and error reports, which it shows too
    rows = entity_rows(tmp_path / "live.rrd")
    assert rows["/world/cameras/0/rgb"] == 2 and rows["/world/keypoints/instance"] == 2
