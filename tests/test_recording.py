"""Recording, storage queries, crash safety, quota and rotation, replay, inspection and import."""

from __future__ import annotations

import errno
import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared import keys
from shared.bus import Bus
from shared.codec import decode, encode
from shared.config import BusConfig
from shared.messages import ErrorReport, Heartbeat, KeypointSet, RgbdFrame
from shared.recording.mcapio import (RecordingError, RecordingWriter, WriterConfig, is_complete, read_chunk,
                                     read_file, read_recording, recording_files, retarget)
from shared.recording.recorder import Recorder
from shared.recording.replay import count, inspect, remap_key, replay, select
from shared.recording.timerange import TimeRangeError, format_instant, parse_time_range
from tests.conftest import Lossless, free_port, wait_for, wait_meshed, wait_queryable, wait_subscribed

REPO = Path(__file__).resolve().parents[1]
RIG = "rec"


def beat(i: int, rig: str = RIG, service: str = "x") -> Heartbeat:
    return Heartbeat(rig=rig, seq=i, stamp_ns=1_000 + i, service=service, detail=f"sample {i}")


# -- time ranges -------------------------------------------------------------------------------------------
def test_time_range_forms():
    now = 1_800_000_000_000_000_000
    r = parse_time_range("[now(-5m)..now()]", now)
    assert (r.start_ns, r.end_ns) == (now - 300 * 10**9, now) and r.start_inclusive and r.end_inclusive
    r = parse_time_range("]2027-01-15T08:00:00.123456789Z..2027-01-15T08:00:01Z[", now)
    t0 = parse_time_range("[2027-01-15T08:00:00Z..]", now).start_ns
    assert r.start_ns == t0 + 123_456_789 and r.end_ns == t0 + 10**9
    assert not r.contains(r.start_ns) and r.contains(r.start_ns + 1) and not r.contains(r.end_ns)
    assert r.contains(r.end_ns - 1)
    r = parse_time_range("[now(-1.5s);500ms]", now)
    assert (r.start_ns, r.end_ns) == (now - 1_500_000_000, now - 1_000_000_000)
    r = parse_time_range("[..now(-2h)]", now)
    assert r.start_ns is None and r.contains(0) and not r.contains(now)
    assert parse_time_range("[2027-01-15T09:00:00+01:00..]", now).start_ns == t0
    t = 1_768_464_000_123_456_789
    assert parse_time_range(f"[{format_instant(t)}..]", now).start_ns == t
    for bad, why in (("now(-5m)..", "must be enclosed in brackets"),
                     ("[now(-5q)..]", "duration '-5q' must be <number><unit>"),
                     ("[yesterday..]", "instant 'yesterday' is neither RFC 3339"),
                     ("[now();]", "duration '' must be <number><unit>"),
                     ("[2027-01-02T00:00:00Z..2027-01-01T00:00:00Z]", "the end lies before the start")):
        with pytest.raises(TimeRangeError, match=why):
            parse_time_range(bad, now)


# -- recording a running publisher, and storage queries ------------------------------------------------------
@pytest.fixture
def hub():
    port = free_port()
    bus = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "hub")
    yield bus, BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    bus.close()


def hub_endpoint(hub) -> str:
    return hub[1].connect[0]


def test_record_publisher_then_query_ranges_and_latest(tmp_path, hub):
    hub_bus, peer = hub
    writer = RecordingWriter(tmp_path / "run.mcap", WriterConfig(flush_period_s=0.1, fsync=False))
    rec = Recorder(hub_bus.session, [keys.everything(RIG)], writer)
    pub = Bus(peer, RIG, "pub")
    client = Bus(peer, RIG, "client")
    try:
        # The recorder's subscription reaches the publisher, its queryable the client.
        assert wait_subscribed(pub.session, keys.heartbeat(RIG, "a"), keys.rgbd(RIG, "0"))
        assert wait_queryable(client.session, keys.everything(RIG))
        published = {"a": 0, "b": 0}
        frame = RgbdFrame(rig=RIG, camera_id="0", color=np.full((24, 32, 3), 7, np.uint8),
                          depth=np.ones((24, 32), np.float32), intrinsics=np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]),
                          world_to_camera=np.eye(4))
        # Blocking puts: the recorder must write all it receives, and a loaded link may drop a droppable put.
        lossless = Lossless(pub)
        for i in range(120):
            lossless.publish(keys.heartbeat(RIG, "a"), beat(i, service="a"))
            published["a"] += 1
            if i % 3 == 0:
                frame.seq, frame.stamp_ns = i, 10_000 + i
                lossless.publish(keys.rgbd(RIG, "0"), frame)
                published["b"] += 1
            time.sleep(0.004)
        total = sum(published.values())
        assert wait_for(lambda: rec.stats.written == total, 10), (rec.stats, published)
        chunks, pending = writer.snapshot()
        assert len(chunks) >= 2  # part of the answer comes from disk, maybe part from memory

        # Latest value per key: the last sample of each key, on its own key.
        replies = [r.ok for r in client.session.get(keys.everything(RIG), timeout=5)]
        latest = {str(s.key_expr): decode(s.payload.to_bytes()) for s in replies}
        assert set(latest) == {keys.heartbeat(RIG, "a"), keys.rgbd(RIG, "0")}
        assert latest[keys.heartbeat(RIG, "a")].seq == 119 and latest[keys.rgbd(RIG, "0")].seq == 117

        # A range: exactly the samples whose arrival time lies in it, in order, with their timestamps.
        chunks, pending = writer.snapshot()
        times = sorted(s.log_time_ns for c in chunks for s in read_chunk(c)) + [s.log_time_ns for s in pending]
        a, b = times[20], times[90]
        for sel, lo_ok, hi_ok in ((f"[{format_instant(a)}..{format_instant(b)}]", True, True),
                                  (f"]{format_instant(a)}..{format_instant(b)}[", False, False)):
            got = [r.ok for r in client.session.get(f"{keys.everything(RIG)}?_time={sel}", timeout=5)]
            expect = [t for t in times if (a < t or (lo_ok and t == a)) and (t < b or (hi_ok and t == b))]
            got_t = [int(s.timestamp.get_time_as_ntp64().as_nanos()) for s in got]
            assert len(got) == len(expect)
            # NTP64 keeps 2^-32 s steps: a timestamp round-trips to within a nanosecond.
            assert np.abs(np.array(got_t) - np.array(expect)).max() <= 1
        only_frames = [r.ok for r in client.session.get(f"d3f/{RIG}/camera/*/rgbd?_time=[now(-1h)..]", timeout=5)]
        assert [decode(s.payload.to_bytes()).seq for s in only_frames] == list(range(0, 120, 3))
        bad = list(client.session.get(f"{keys.everything(RIG)}?_time=[later..]", timeout=5))
        assert bad and bad[0].err is not None and "later" in bad[0].err.payload.to_string()
    finally:
        client.close()
        pub.close()
        rec.close()
    # Every published sample is in the file, exactly as published.
    samples = list(read_recording(tmp_path / "run.mcap"))
    assert is_complete(tmp_path / "run.mcap")
    assert {k: sum(s.key.endswith("heartbeat") == (k == "a") for s in samples) for k in published} == published
    assert [decode(s.payload).seq for s in samples if s.type == "heartbeat"] == list(range(120))
    assert all(s.publish_time_ns == decode(s.payload).stamp_ns for s in samples)


# -- crash safety ---------------------------------------------------------------------------------------------
def test_kill_9_keeps_everything_up_to_the_last_flush(tmp_path):
    port = free_port()
    out = tmp_path / "crash.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "record", "--rig", RIG, "--out", str(out),
                             "--flush", "0.2", "--listen", f"tcp/127.0.0.1:{port}"], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    pub = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), RIG, "pub")
    sent_at = []
    try:
        # The recorder is ready once its queryable answers with something it recorded (its own heartbeat).
        assert wait_for(lambda: proc.poll() is None and len(list(pub.session.get(keys.everything(RIG), timeout=0.5))),
                        60, 0.2), proc.stderr.read().decode()[-2000:] if proc.poll() is not None else "not ready"
        lossless = Lossless(pub)  # a prefix of what was sent must be there: no put may be dropped on the way
        for i in range(300):
            lossless.publish(keys.heartbeat(RIG, "a"), beat(i))
            sent_at.append(time.monotonic())
            time.sleep(0.005)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        pub.close()
    assert not is_complete(out)  # no summary: the process never finished the file
    samples = list(read_file(out))
    assert {s.key for s in samples} == {keys.heartbeat(RIG, "a"), keys.heartbeat(RIG, "recorder")}
    seqs = [decode(s.payload).seq for s in samples if s.key == keys.heartbeat(RIG, "a")]
    assert seqs == list(range(len(seqs)))  # a prefix, in order, nothing damaged
    # Everything older than a flush period (plus the writer's wake-up and delivery slack) is on disk.
    must_have = sum(t < killed_at - 0.2 - 0.3 for t in sent_at)
    assert must_have > 100 and len(seqs) >= must_have, (len(seqs), must_have)
    from shared.cli import main

    assert main(["inspect", str(out), "--repair", str(tmp_path / "fixed.mcap")]) == 0
    assert is_complete(tmp_path / "fixed.mcap")
    from mcap.reader import make_reader

    with open(tmp_path / "fixed.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == len(samples)


class FullDisk(io.BufferedWriter):
    """A file that fails like a full disk once `limit` bytes were written."""

    def __init__(self, path, limit):
        super().__init__(io.FileIO(path, "wb"))
        self.limit = limit

    def write(self, b):
        if self.tell() + len(b) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(b)


def test_full_disk_stops_without_damage_and_quota_stops_cleanly(tmp_path):
    w = RecordingWriter(tmp_path / "full.mcap", WriterConfig(chunk_bytes=2000, compression="none", fsync=False),
                        opener=lambda p: FullDisk(p, 20_000))
    written = []
    with pytest.raises(RecordingError, match="disk full"):
        for i in range(10_000):
            w.write(keys.heartbeat(RIG, "a"), encode(beat(i)), 10**18 + i)
            written.append(i)
    with pytest.raises(RecordingError, match=r"^disk full after \d+ samples; recording stopped"):
        w.write(keys.heartbeat(RIG, "a"), encode(beat(0)))
    flushed = [s for c in w.chunks for s in read_chunk(c)]
    got = [decode(s.payload).seq for s in read_file(tmp_path / "full.mcap")]
    assert got == [decode(s.payload).seq for s in flushed] and got == list(range(len(got))) and len(got) > 20

    q = RecordingWriter(tmp_path / "quota.mcap", WriterConfig(max_total_bytes=30_000, fsync=False))
    n = 0
    with pytest.raises(RecordingError, match="quota"):
        for i in range(10_000):
            q.write(keys.heartbeat(RIG, "a"), encode(beat(i)), 10**18 + i)
            n += 1
    assert is_complete(tmp_path / "quota.mcap")  # stopped cleanly: summary written
    assert [decode(s.payload).seq for s in read_file(tmp_path / "quota.mcap")] == list(range(n))
    assert os.path.getsize(tmp_path / "quota.mcap") <= 30_000 + 4096  # the summary on top of the data


def test_rotation_by_size_and_duration(tmp_path):
    w = RecordingWriter(tmp_path / "r.mcap", WriterConfig(max_file_bytes=6000, chunk_bytes=1500, fsync=False))
    for i in range(400):
        w.write(keys.heartbeat(RIG, "a"), encode(beat(i)), 10**18 + i * 10**6)
    w.close()
    files = recording_files(tmp_path / "r.mcap")
    assert len(files) > 2 and files[1].name == "r.1.mcap" and all(is_complete(f) for f in files)
    assert [decode(s.payload).seq for s in read_recording(tmp_path / "r.mcap")] == list(range(400))
    assert count(tmp_path / "r.mcap") == 400
    d = RecordingWriter(tmp_path / "d.mcap", WriterConfig(max_file_s=1.0, fsync=False))
    for i in range(50):
        d.write(keys.heartbeat(RIG, "a"), encode(beat(i)), 10**18 + i * 100_000_000)  # 10 Hz for 5 s
    d.close()
    assert [sum(1 for _ in read_file(f)) for f in recording_files(tmp_path / "d.mcap")] == [10, 10, 10, 10, 10]


# -- replay ---------------------------------------------------------------------------------------------------
def _synthetic_recording(path, n=30, period_ns=20_000_000):
    w = RecordingWriter(path, WriterConfig(fsync=False))
    for i in range(n):
        w.write(keys.heartbeat(RIG, "a" if i % 2 else "b"), encode(beat(i)), 10**18 + i * period_ns)
    w.close()


def test_replay_timing_keys_remap_and_inspect(tmp_path):
    path = tmp_path / "s.mcap"
    _synthetic_recording(path)
    got = []
    st = replay(select(path), lambda k, p: got.append((time.monotonic(), k, p)), speed=2.0)
    assert st.published == 30 and abs(st.recorded_s - 29 * 0.02) < 1e-9
    gaps = np.diff([t for t, _, _ in got])
    assert gaps.sum() >= 29 * 0.01 * 0.95  # never ahead of the recorded timing scaled by 2
    only_a = list(select(path, [keys.heartbeat(RIG, "a")]))
    assert len(only_a) == 15 and count(path, [keys.heartbeat(RIG, "a")]) == 15
    moved = []
    replay(only_a, lambda k, p: moved.append((k, p)), speed=0, rig="lab2")
    assert all(k == keys.heartbeat("lab2", "a") for k, _ in moved)
    assert [decode(p).rig for _, p in moved] == ["lab2"] * 15 and decode(moved[0][1]).detail == "sample 1"
    assert remap_key("d3f/x/camera/0/rgbd", "y") == "d3f/y/camera/0/rgbd"
    with pytest.raises(ValueError, match="^key 'other/x' is not under d3f/<rig>/: it cannot move to rig 'y'$"):
        remap_key("other/x", "y")
    report = inspect(path)
    a = report["keys"][keys.heartbeat(RIG, "a")]
    assert report["messages"] == 30 and a["count"] == 15 and a["type"] == "heartbeat"
    assert a["rate_hz"] == pytest.approx(25.0) and report["duration_s"] == pytest.approx(0.58)


def test_retarget_keeps_arrays_bit_for_bit():
    f = RgbdFrame(rig="a", seq=3, stamp_ns=9, camera_id="0", color=np.arange(48, dtype=np.uint8).reshape(4, 4, 3),
                  depth=np.ones((4, 4), np.float32), intrinsics=np.array([[3.0, 0, 1.5], [0, 3, 1.5], [0, 0, 1]]),
                  world_to_camera=np.eye(4))
    g = decode(retarget(encode(f), "b"))
    assert g.rig == "b" and g.seq == 3 and np.array_equal(g.color, f.color) and encode(g) == retarget(encode(f), "b")


def small(views, segs, f: int = 4):
    """Every f-th pixel of each view (intrinsics scaled to match: pixel i' is old pixel f·i')."""
    from shared.core.fusion import View

    s = np.diag([1.0 / f, 1.0 / f, 1.0])
    return ([View(v.depth_m[::f, ::f].copy(), s @ v.intrinsics, v.world_to_camera, v.color[::f, ::f].copy(),
                  camera_id=v.camera_id) for v in views], [g[::f, ::f].copy() for g in segs])


@pytest.mark.slow
def test_replay_feeds_fusion_the_same_outputs_as_live(tmp_path, hub, synth_scene):
    """Fusion fed live, recorded; fusion fed from the replay (under another rig) gives bit-identical keypoints."""
    from services.fusion.service import run as run_fusion
    from shared.node import publish_frame
    from shared.pipeline.fusion import FusionServiceConfig

    import torch

    hub_bus, peer = hub
    views, segs = small(*synth_scene[1:])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two fusions side by side on a shared machine: oversubscribed threads crawl
    writer = RecordingWriter(tmp_path / "live.mcap", WriterConfig(flush_period_s=0.2, fsync=False))
    rec = None
    outputs = {RIG: [], "again": []}
    errors: list = []
    for rig in outputs:
        hub_bus.subscribe(keys.keypoints(rig), lambda k, m, rig=rig: outputs[rig].append(m), expected=KeypointSet)
        hub_bus.subscribe(keys.all_errors(rig), lambda k, m: errors.append((m.rig, m.message)), expected=ErrorReport)
    stop = threading.Event()
    fusions = [threading.Thread(target=run_fusion, args=(FusionServiceConfig(rig=rig, per_instance=10, bus=peer), stop),
                                daemon=True) for rig in outputs]
    for t in fusions:
        t.start()
    pub = Bus(peer, RIG, "camera")
    player = Bus(peer, "again", "replay")  # joins the mesh now, long before it replays
    try:
        # The camera's session has its links to the fusions and the live fusion's subscriptions (nothing else
        # subscribes to its frames yet); then the recorder's, seen on a key only the recorder takes. The
        # fusion's session hears of the recorder from the hub as the camera's does, long before its keypoints.
        assert wait_meshed(pub.session, hub_bus.session)
        assert wait_subscribed(pub.session, keys.rgbd(RIG, views[0].camera_id), keys.masks(RIG, views[0].camera_id))
        rec = Recorder(hub_bus.session, [keys.everything(RIG)], writer)
        assert wait_subscribed(pub.session, keys.heartbeat(RIG, "nobody-else"))
        rng = np.random.default_rng(0)
        # Three frame sets a second apart in capture time (sets are told apart by capture time), each sent once
        # the previous one is fused (no set skipped).
        for k in range(3):
            for v, seg in zip(views, segs):
                depth = np.where(rng.random(v.depth_m.shape) < 0.02, 0, v.depth_m).astype(np.float32)
                publish_frame(Lossless(pub), RIG, k + 1, 5_000_000_000 + k * 1_000_000_000, v.camera_id, v.color, depth, v.intrinsics,
                              v.world_to_camera, seg)
            assert wait_for(lambda: len(outputs[RIG]) == k + 1, 60, 0.05), (f"no keypoints for set {k + 1}", errors)
        assert wait_for(lambda: rec.stats.written >= 3 * 8 + 3, 10)
        rec.close()
        inputs = [keys.all_rgbd(RIG), keys.all_masks(RIG)]
        assert wait_meshed(player.session, hub_bus.session)
        assert wait_subscribed(player.session, keys.rgbd("again", views[0].camera_id),
                               keys.masks("again", views[0].camera_id))

        def next_set(n, frame):  # step mode: the next set once the previous one came out
            return wait_for(lambda: len(outputs["again"]) == n - 1, 60, 0.05)

        # Each set goes out at once: the puts block rather than drop when the link is busy (a replay in step
        # mode sends every sample of the set it steps to).
        st = replay(select(tmp_path / "live.mcap", inputs),
                    lambda k, p: player.session.put(k, p, congestion_control=zenoh.CongestionControl.BLOCK),
                    step=next_set,
                    rig="again")
        assert st.steps == 3 and st.published == 24, (st, errors)
        assert wait_for(lambda: len(outputs["again"]) == 3, 60, 0.05), errors
    finally:
        stop.set()
        for t in fusions:
            t.join(10)
        pub.close()
        player.close()
        torch.set_num_threads(threads)
    recorded_live = [decode(s.payload) for s in read_recording(tmp_path / "live.mcap") if s.type == "keypoint_set"]
    assert [m.seq for m in recorded_live] == [1, 2, 3]
    for live, again, stored in zip(outputs[RIG], outputs["again"], recorded_live):
        assert again.rig == "again" and live.seq == again.seq == stored.seq and live.stamp_ns == again.stamp_ns
        assert live.labels == again.labels and len(live.points) == 30
        for name in ("points", "instance", "feats", "instance_ids"):
            assert np.array_equal(getattr(live, name), getattr(again, name)), name
            assert np.array_equal(getattr(live, name), getattr(stored, name)), name


# -- import ---------------------------------------------------------------------------------------------------
def test_import_a_d3fields_dataset(tmp_path, synth_scene):
    from shared.core.datasets import load_d3fields_frame, write_d3fields_frame
    from shared.recording.importer import import_d3fields

    views, segs = small(*synth_scene[1:], f=2)
    for t in range(2):
        write_d3fields_frame(tmp_path / "data", t, views, segs)
    c = import_d3fields(tmp_path / "data", tmp_path / "imp.mcap", rig="lab", rate_hz=5.0)
    assert c["frame_sets"] == 2 and c["frames"] == 8 and c["masks"] == 8
    report = inspect(tmp_path / "imp.mcap")
    assert report["keys"][keys.rgbd("lab", "0")]["count"] == 2 and report["duration_s"] == pytest.approx(0.2)
    views, segs = load_d3fields_frame(tmp_path / "data", 1, with_seg=True)
    frames = [decode(s.payload) for s in read_recording(tmp_path / "imp.mcap") if s.type == "rgbd_frame"]
    f = [m for m in frames if m.seq == 1 and m.camera_id == views[2].camera_id][0]
    assert f.depth.dtype == np.uint16 and np.array_equal(f.depth, np.round(views[2].depth_m * 1000))
    assert np.allclose(f.depth_m(), views[2].depth_m, atol=1e-6) and np.array_equal(f.color, views[2].color)
    masks = [decode(s.payload) for s in read_recording(tmp_path / "imp.mcap") if s.type == "instance_masks"]
    assert np.array_equal(masks[-1].label_map, segs[-1]) and masks[-1].labels == ["instance_1", "instance_2",
                                                                                   "instance_3"]


# -- the service and the command line ---------------------------------------------------------------------------
def test_recorder_service_reports_a_full_quota_and_keeps_answering(tmp_path, hub):
    from services.recorder.service import run
    from shared.config import load
    from shared.messages import ErrorReport
    from shared.recording.stage import RecorderServiceConfig

    hub_bus, peer = hub
    cfg = load(RecorderServiceConfig, REPO / "deploy/services/recorder.yaml",
               [f"rig={RIG}", f"out={tmp_path / 'q.mcap'}", "writer.max_total_bytes=20000", "writer.fsync=false", "writer.compression=none",
                "writer.flush_period_s=0.1"])
    cfg.bus = peer
    errors, beats = [], []
    hub_bus.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    hub_bus.subscribe(keys.heartbeat(RIG, "recorder"), lambda k, m: beats.append(m), expected=Heartbeat)
    stop = threading.Event()
    done = []
    th = threading.Thread(target=lambda: done.append(run(cfg, stop)), daemon=True)
    th.start()
    try:
        assert wait_subscribed(hub_bus.session, keys.heartbeat(RIG, "a")), "the recorder did not subscribe"
        for i in range(400):
            hub_bus.publish(keys.heartbeat(RIG, "a"), beat(i))
            time.sleep(0.002)
        assert wait_for(lambda: any("quota" in e.message and e.source == "recorder" for e in errors), 10)
        assert wait_for(lambda: beats and beats[-1].status == "error" and "quota" in beats[-1].detail, 5)
        latest = [r.ok for r in hub_bus.session.get(keys.heartbeat(RIG, "a"), timeout=5)]
        assert len(latest) == 1 and 0 < decode(latest[0].payload.to_bytes()).seq < 399  # the last one it kept
    finally:
        stop.set()
        th.join(10)
    assert is_complete(tmp_path / "q.mcap") and 0 < done[0] < 400


def test_cli_import_inspect_view_and_replay(tmp_path, hub, synth_scene, capsys):
    from shared.cli import main
    from shared.core.datasets import write_d3fields_frame

    hub_bus, _ = hub
    views, segs = small(*synth_scene[1:], f=4)
    for t in range(3):
        write_d3fields_frame(tmp_path / "data", t, views, segs)
    assert main(["import", "--from", "d3fields", str(tmp_path / "data"), "--out", str(tmp_path / "d.mcap"),
                 "--rig", RIG, "--rate", "20"]) == 0
    assert main(["inspect", str(tmp_path / "d.mcap")]) == 0
    out = capsys.readouterr().out
    assert "24 messages" in out and keys.rgbd(RIG, "3") in out and "rgbd_frame" in out and "20.00" in out
    assert main(["view", str(tmp_path / "d.mcap"), "--out", str(tmp_path / "d.rrd")]) == 0
    assert (tmp_path / "d.rrd").stat().st_size > 10_000
    got = []
    hub_bus.session.declare_subscriber("d3f/moved/**", lambda s: got.append(str(s.key_expr)))
    assert main(["replay", str(tmp_path / "d.mcap"), "--speed", "0", "--rig", "moved", "--keys",
                 keys.all_rgbd(RIG), "--connect", hub_endpoint(hub)]) == 0
    assert wait_for(lambda: len(got) == 12, 10) and set(got) == {keys.rgbd("moved", str(c)) for c in range(4)}
    assert main(["inspect", str(tmp_path / "missing.mcap")]) == 2


def test_import_a_simulated_episode_with_its_goal(tmp_path):
    from shared.recording.importer import import_d3fields
    from shared.sim.episode import render_episode

    out = render_episode("push", 0, 1, tmp_path / "ep", step_s=0.2)
    c = import_d3fields(out, tmp_path / "ep.mcap", rig="sim")
    assert c["goal"] == 1 and c["frame_sets"] == 1 and c["masks"] == c["frames"] == 4
    samples = list(read_recording(tmp_path / "ep.mcap"))
    goal = decode([s for s in samples if s.type == "goal"][0].payload)
    masks = [decode(s.payload) for s in samples if s.type == "instance_masks"]
    import json

    names = {o["category"] for o in json.loads((out / "task.json").read_text())["objects"]}
    assert goal.image.shape[2] == 3 and set(goal.labels) == names
    assert {name for m in masks for name in m.labels} <= names and any(m.labels for m in masks)
