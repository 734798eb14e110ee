"""Foxglove views: a recorded episode exported with Foxglove's schemas and read back with the mcap reader and
the schemas' own protobuf decoders (from the file), the recorder writing them as it records, and the live
WebSocket view (read-only) fed from the bus."""

from __future__ import annotations

import base64
import json
import struct
import threading
import time

import cv2
import numpy as np
import pytest

from shared import keys
from shared.codec import decode, encode
from shared.messages import ArmState, KeypointSet, RgbdFrame
from shared.recording.mcapio import RecordingWriter, WriterConfig, read_recording

pytest.importorskip("foxglove", reason="foxglove-sdk is part of the project's dependencies")
pytest.importorskip("google.protobuf", reason="protobuf decodes Foxglove's schemas (the test extra)")


class Decoders:
    """Protobuf message classes built from the schemas a file or a server carries (FileDescriptorSet bytes)."""

    def __init__(self):
        from google.protobuf import descriptor_pool

        self.pool = descriptor_pool.DescriptorPool()
        self.classes: dict[str, type] = {}

    def decode(self, schema_name: str, schema_data: bytes, data: bytes):
        from google.protobuf import descriptor_pb2, message_factory

        cls = self.classes.get(schema_name)
        if cls is None:
            for f in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
                try:
                    self.pool.FindFileByName(f.name)
                except KeyError:
                    self.pool.Add(f)
            cls = self.classes[schema_name] = message_factory.GetMessageClass(
                self.pool.FindMessageTypeByName(schema_name))
        return cls.FromString(data)


def foxglove_messages(path) -> dict[str, list]:
    """topic → [(log_time_ns, schema name, decoded message)] for every protobuf channel of an MCAP file."""
    from mcap.reader import make_reader

    dec = Decoders()
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding != "protobuf":
                continue
            assert schema.encoding == "protobuf" and schema.name.startswith("foxglove."), schema.name
            out.setdefault(channel.topic, []).append((msg.log_time, schema.name,
                                                      dec.decode(schema.name, schema.data, msg.data)))
    return out


def stamp_ns(m) -> int:
    return m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos


def tf_tree(entries) -> dict[tuple[int, str], tuple[str, np.ndarray]]:
    """(log time, child frame) → (parent frame, child's pose in the parent (4, 4))."""
    out = {}
    for t, _, m in entries:
        for tr in m.transforms:
            q = np.array([tr.rotation.w, tr.rotation.x, tr.rotation.y, tr.rotation.z])
            from shared.core.rigid import matrix_from_quat

            pose = np.eye(4)
            pose[:3, :3] = matrix_from_quat(q)
            pose[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
            assert stamp_ns(tr) == t
            out[(t, tr.child_frame_id)] = (tr.parent_frame_id, pose)
    return out


def in_world(tree, t: int, frame: str) -> np.ndarray:
    pose = np.eye(4)
    while frame != "world":
        parent, rel = tree[(t, frame)]
        pose = rel @ pose
        frame = parent
    return pose


def cloud(m) -> np.ndarray:
    names = [f.name for f in m.fields]
    assert names[:3] == ["x", "y", "z"] and m.point_stride == 16 and m.frame_id == "world"
    rec = np.frombuffer(m.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (names[3], "<u4")])
    return rec


def test_an_exported_episode_has_every_frame_keypoint_set_and_joint_state_in_foxglove_schemas(
        recorded_push_episode, tmp_path):
    from shared.recording.foxglove_view import export
    from shared.recording.replay import count, recorded_keys
    from shared.robot.kinematics import Gen3Kinematics
    from shared.robot.mount import ArmMount
    from shared.robot import description as gen3

    res, recorded = recorded_push_episode
    assert res.actions >= 1
    samples = list(read_recording(recorded))  # the project's channels only
    msgs = [(s, decode(s.payload)) for s in samples]
    frames = [m for _, m in msgs if isinstance(m, RgbdFrame)]
    keypoint_sets = [m for _, m in msgs if isinstance(m, KeypointSet)]
    states = [m for _, m in msgs if isinstance(m, ArmState)]
    assert len(frames) >= 8 and len({f.camera_id for f in frames}) == 4 and keypoint_sets and len(states) >= 3

    # A recording without views (as the recorder writes by default), exported.
    plain = tmp_path / "plain.mcap"
    w = RecordingWriter(plain, WriterConfig(fsync=False))
    for s in samples:
        w.write(s.key, s.payload, s.log_time_ns)
    w.close()
    view = tmp_path / "view.mcap"
    counts = export(plain, view)
    assert counts["project"] == len(samples) and "undecodable" not in counts
    # Every project sample is still there byte for byte, with its times: replay and queries read the export as
    # they read the recording, and pass over the Foxglove channels.
    assert list(read_recording(view)) == samples
    assert count(view) == len(samples) and recorded_keys(view) == {s.key for s in samples}

    fx = foxglove_messages(view)
    tree = tf_tree(fx["/tf"])
    for f in frames:
        cam = f"/cameras/{f.camera_id}"
        t = f.stamp_ns
        color = [m for lt, _, m in fx[f"{cam}/color"] if lt == t]
        depth = [m for lt, _, m in fx[f"{cam}/depth"] if lt == t]
        calib = [m for lt, _, m in fx[f"{cam}/calibration"] if lt == t]
        assert len(color) == len(depth) == len(calib) == 1, (cam, t)
        c, d, k = color[0], depth[0], calib[0]
        assert {c.frame_id, d.frame_id, k.frame_id} == {f"camera_{f.camera_id}"}
        assert stamp_ns(c) == stamp_ns(d) == stamp_ns(k) == t
        assert c.format == "jpeg"
        rgb = cv2.imdecode(np.frombuffer(c.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert rgb.shape == f.color.shape and np.abs(rgb.astype(int) - f.color).mean() < 4.0
        # Depth in the camera's own unit: millimetres as 16UC1 when it sends them, else metres as 32FC1.
        h, w_ = f.depth.shape
        assert (d.width, d.height) == (w_, h)
        if d.encoding == "16UC1":
            got = np.frombuffer(d.data, "<u2").reshape(h, w_).astype(np.float32) * 1e-3
        else:
            assert d.encoding == "32FC1" and d.step == 4 * w_
            got = np.frombuffer(d.data, "<f4").reshape(h, w_)
        np.testing.assert_allclose(got, f.depth_m(), atol=1e-6)
        assert (k.width, k.height) == (w_, h)
        np.testing.assert_allclose(np.reshape(k.K, (3, 3)), f.intrinsics, atol=1e-9)
        # The camera's pose in the world: the inverse of the frame's world→camera.
        np.testing.assert_allclose(in_world(tree, t, f"camera_{f.camera_id}") @ f.world_to_camera, np.eye(4),
                                   atol=1e-6)
    for kp in keypoint_sets:
        got = [m for lt, _, m in fx["/keypoints"] if lt == kp.stamp_ns]
        assert len(got) == 1
        pts = cloud(got[0])
        np.testing.assert_allclose(np.c_[pts["x"], pts["y"], pts["z"]], kp.points, atol=1e-6)  # metres
        np.testing.assert_array_equal(pts["instance"], kp.instance)
    kin = Gen3Kinematics(mount=ArmMount(gen3.DEFAULT_BASE_XYZ_M, gen3.DEFAULT_BASE_RPY_RAD))
    assert len(fx["/arm/joint_states"]) == len(states)
    for st in states:  # (the loop may read the state twice at one instant: then two alike)
        js = [m for lt, _, m in fx["/arm/joint_states"] if lt == st.stamp_ns]
        assert js and all(stamp_ns(m) == st.stamp_ns for m in js)
        assert all([j.name for j in m.joints] == gen3.JOINT_NAMES for m in js)
        assert any(np.allclose([j.position for j in m.joints], st.joint_positions, atol=1e-12) and  # rad
                   np.allclose([j.velocity for j in m.joints], st.joint_velocities, atol=1e-12) for m in js)
        # The links' transforms compose, URDF parent by parent, to the arm's own forward kinematics.
        np.testing.assert_allclose(in_world(tree, st.stamp_ns, gen3.TCP_LINK), kin.fk(st.joint_positions), atol=1e-6)
        assert tree[(st.stamp_ns, "base_link")][0] == "world"
        assert tree[(st.stamp_ns, "shoulder_link")][0] == "base_link"
    assert len(fx["/goal/image"]) == 1 and fx["/goal/image"][0][2].frame_id == "camera_goal"
    assert len(fx.get("/tracks", [])) == len([m for _, m in msgs if m.TYPE == "track"])
    plans = [m for _, m in msgs if m.TYPE == "plan" and m.predicted_points is not None and len(m.predicted_points)]
    assert len(fx.get("/plan/predicted", [])) == len(plans)

    # The recording made by the episode itself (`d3f eval --record`) already holds the same views.
    inline = foxglove_messages(recorded)
    assert {t: len(v) for t, v in inline.items()} == {t: len(v) for t, v in fx.items()}
    assert [lt for lt, _, _ in inline["/arm/joint_states"]] == [lt for lt, _, _ in fx["/arm/joint_states"]]


def test_errors_and_safety_events_become_logs_and_bad_input_is_refused(tmp_path):
    from shared.messages import ErrorReport, SafetyEvent
    from shared.recording.foxglove_view import FoxgloveConverter, export

    conv, dec = FoxgloveConverter(), Decoders()

    def as_log(msg):
        (topic, m), = conv.convert(msg)
        s = m.get_schema()
        out = dec.decode(s.name, bytes(s.data), m.encode())
        return topic, out, out.DESCRIPTOR.fields_by_name["level"].enum_type.values_by_number[out.level].name

    topic, err, level = as_log(ErrorReport(stamp_ns=5_000_000_001, source="fusion", key="k", message="bad"))
    assert (topic, level, err.name) == ("/errors", "WARNING", "fusion") and "on k: bad" in err.message
    assert stamp_ns(err) == 5_000_000_001
    topic, ev, level = as_log(SafetyEvent(stamp_ns=7, event="estop_engaged", source="operator", reason="test"))
    assert (topic, level) == ("/safety", "ERROR") and "estop_engaged: test" in ev.message
    topic, ev, level = as_log(SafetyEvent(stamp_ns=8, event="estop_cleared", source="operator", reason="ok"))
    assert (topic, level) == ("/safety", "INFO")
    rec = tmp_path / "r.mcap"
    RecordingWriter(rec, WriterConfig(fsync=False)).close()
    with pytest.raises(ValueError, match="must go to a new file"):
        export(rec, rec)


def test_d3f_export_on_the_command_line_counts_what_it_wrote(tmp_path, capsys):
    from shared.cli import main
    from tests.test_viewer import messages

    t0 = 1_800_000_000_000_000_000
    w = RecordingWriter(tmp_path / "all.mcap", WriterConfig(fsync=False))
    sent = list(messages(t0))
    for i, (key, msg) in enumerate(sent):
        w.write(key, encode(msg), t0 + i * 1_000_000)
    w.write(keys.rgbd("view", "9"), b"not a message", t0 + 2 * 10**9)
    w.close()
    assert main(["export", str(tmp_path / "all.mcap"), "--foxglove", "--out", str(tmp_path / "v.mcap")]) == 0
    out = capsys.readouterr().out
    assert f"{len(sent) + 1} samples of" in out and "/cameras/0/color 3" in out and "undecodable 1" in out, out
    fx = foxglove_messages(tmp_path / "v.mcap")
    assert len(fx["/cameras/odd/depth"]) == 1 and len(fx["/cameras/0/masks"]) == 3  # every camera, masks too
    assert main(["view"]) == 2  # neither a recording nor --foxglove: a clear refusal
    assert "give a recording, or --foxglove" in capsys.readouterr().err


def test_the_recorder_writes_foxglove_views_as_it_records_and_answers_queries_from_its_own_channels(tmp_path):
    from shared.bus import Bus
    from shared.config import BusConfig
    from shared.recording.recorder import Recorder
    from shared.recording.foxglove_view import McapView
    from tests.conftest import free_port, wait_for, wait_subscribed
    from tests.test_viewer import RIG, messages

    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "hub")
    rec_bus = Bus(BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]), RIG, "rec")
    writer = RecordingWriter(tmp_path / "live.mcap", WriterConfig(fsync=False, flush_period_s=0.2))
    recorder = Recorder(rec_bus.session, [keys.everything(RIG)], writer, view=McapView(writer))
    try:
        assert wait_subscribed(hub.session, keys.rgbd(RIG, "0"))
        sent = [(k, m) for k, m in messages(time.time_ns(), sets=2)]
        for k, m in sent:
            hub.session.put(k, encode(m))
        hub.session.put(keys.rgbd(RIG, "0"), b"D3FM junk")  # recorded as it came, nothing to show
        assert wait_for(lambda: recorder.stats.written == len(sent) + 1, 10), recorder.stats
        # A storage query sees the bus samples only, never a view channel's.
        replies = [r for r in hub.session.get(f"{keys.keypoints(RIG)}?_time=[now(-1h)..]", timeout=5.0) if r.ok]
        assert len(replies) == 2 and all(decode(r.ok.payload.to_bytes()).TYPE == "keypoint_set" for r in replies)
    finally:
        recorder.close()
        rec_bus.close()
        hub.close()
    assert len(list(read_recording(tmp_path / "live.mcap"))) == len(sent) + 1
    fx = foxglove_messages(tmp_path / "live.mcap")
    assert len(fx["/cameras/0/color"]) == 2 and len(fx["/keypoints"]) == 2 and len(fx["/arm/joint_states"]) == 2
    assert recorder.stats.view_errors == 0


def _recv_json(ws, op: str, timeout_s: float = 10.0) -> list[dict]:
    """Text frames until one with `op` arrives (binary frames in between are skipped)."""
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            m = ws.recv(timeout=max(0.05, deadline - time.monotonic()))
        except TimeoutError:
            break
        if isinstance(m, str):
            d = json.loads(m)
            seen.append(d)
            if d.get("op") == op:
                return seen
    raise AssertionError(f"no {op!r} within {timeout_s} s: {[d.get('op') for d in seen]}")


def test_the_live_foxglove_view_serves_the_bus_read_only_on_loopback(tmp_path):
    from websockets.sync.client import connect

    from services.viewer.service import run
    from shared.bus import Bus
    from shared.config import BusConfig
    from shared.apps.viewer import ViewerServiceConfig
    from tests.conftest import free_port, wait_subscribed
    from tests.test_viewer import RIG, messages

    port, ws_port = free_port(), free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "hub")
    cfg = ViewerServiceConfig(rig=RIG, foxglove=True, foxglove_port=ws_port, rrd="",
                       bus=BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]))
    stop = threading.Event()
    done = []
    th = threading.Thread(target=lambda: done.append(run(cfg, stop)), daemon=True)
    th.start()
    seen_on_bus = []
    try:
        assert wait_subscribed(hub.session, keys.keypoints(RIG)), "the viewer did not subscribe"
        with connect(f"ws://127.0.0.1:{ws_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            info = _recv_json(ws, "serverInfo")[-1]
            # Read-only: no publishing, parameters or services for clients.
            assert not {"clientPublish", "parameters", "services"} & set(info["capabilities"]), info
            sent = [(k, m) for k, m in messages(time.time_ns(), sets=1) if isinstance(m, KeypointSet)]
            hub.publish(*sent[0])
            ads = [c for d in _recv_json(ws, "advertise") if d["op"] == "advertise" for c in d["channels"]]
            ch = next(c for c in ads if c["topic"] == "/keypoints")
            assert ch["schemaName"] == "foxglove.PointCloud" and ch["encoding"] == "protobuf"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
            # A client trying to publish onto the bus through the viewer gets nowhere.
            hub.subscribe(keys.everything(RIG), lambda k, m: seen_on_bus.append(k))
            ws.send(json.dumps({"op": "advertise", "channels": [{"id": 1, "topic": keys.arm_command(RIG),
                                                                 "encoding": "json", "schemaName": "x"}]}))
            ws.send(b"\x01" + struct.pack("<I", 1) + b'{"kind": "estop"}')
            kp = KeypointSet(rig=RIG, seq=5, stamp_ns=time.time_ns(), labels=["a"],
                             points=np.array([[0.1, 0.2, 0.03]], np.float32), instance=np.array([1], np.int32))
            payload = None
            deadline = time.monotonic() + 10
            while payload is None and time.monotonic() < deadline:
                hub.publish(keys.keypoints(RIG), kp)  # until the subscription is in place
                try:
                    m = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01 and struct.unpack_from("<I", m, 1)[0] == 7:
                    log_time, payload = struct.unpack_from("<Q", m, 5)[0], m[13:]
            assert payload is not None, "no keypoints reached the Foxglove client"
            pc = Decoders().decode(ch["schemaName"], base64.b64decode(ch["schema"]), payload)
            pts = cloud(pc)
            np.testing.assert_allclose(np.c_[pts["x"], pts["y"], pts["z"]], kp.points, atol=1e-7)
            assert log_time == kp.stamp_ns == stamp_ns(pc)
    finally:
        stop.set()
        th.join(10)
        hub.close()
    assert done and done[0] >= 2
    assert keys.arm_command(RIG) not in seen_on_bus
