"""Resilience of the services over real Zenoh sessions on loopback (random free ports, multicast off):
malformed input on every key each service's manifest declares as an input, and a pipeline of separate
processes that resumes when fusion, then a camera, is killed and restarted."""

from __future__ import annotations

import importlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared import keys, messages
from shared.apps.manifests import Port, manifests
from shared.messages import ArmCommand, FeatureMap, Goal, Heartbeat, KeypointSet, LoopStatus, RgbdFrame, Track
from shared.node import publish_frame
from tests.conftest import Lossless, put_blocking, wait_for, wait_queryable, wait_subscribed
from tests.test_loop import Hub, Services, _frames, _keypoints, services  # noqa: F401 (a fixture)

REPO = Path(__file__).resolve().parents[1]
JUNK = b"D3FM\x00\xff not a message at all"
CAM = "cam0"  # what a `*` or {camera} of a key template becomes

# Services with inputs that this file does not start, with the reason. Empty: every one is covered.
NOT_COVERED: dict[str, str] = {}


def _wrong_type(rig: str) -> Heartbeat:
    """A valid message of a type no service takes as input."""
    return Heartbeat(rig=rig, seq=1, stamp_ns=time.time_ns(), service="impostor", status="ok")


def fill(template: str, values: dict) -> str:
    """A manifest key template → one concrete key: placeholders from `values`, wildcards a camera id."""
    def sub(m):
        name = m.group(1)
        if name not in values:
            raise KeyError(f"no test value for placeholder {{{name}}} in {template}")
        return values[name]

    key = re.sub(r"\{([a-z_]+)\}", sub, template)
    return "/".join(CAM if chunk in ("*", "**") else chunk for chunk in key.split("/"))


def decoded_inputs(m) -> list[Port]:
    """The inputs a service decodes as one message type: subscriptions, the queries its queryable takes (the
    worker's jobs), the replies to its own queries (the dispatcher's results). Liveliness carries no message;
    `any` inputs (recorder, viewer) take whatever is there."""
    return [p for p in m.inputs if p.typed]


def services_with_inputs() -> dict:
    return {name: m for name, m in manifests().items() if decoded_inputs(m)}


# -- how each service is started in-process, and what a good message makes it do ------------------------------
class Rig:
    """One service under test: the hub session, the service's config and its run() in a thread."""

    def __init__(self, service: str, services: Services, tmp_path: Path, synth_scene):
        self.service, self.services, self.tmp_path = service, services, tmp_path
        self.rig = f"mal{service}"
        self.hub = Hub(self.rig)
        self.scene = synth_scene
        self.cameras = [v.camera_id for v in synth_scene[1]]
        self.cfg = getattr(self, f"_cfg_{service}")()
        self.values = {"rig": self.rig, "camera": CAM, "arm_id": getattr(self.cfg, "arm_id", "gen3"),
                       "pool": getattr(self.cfg, "pool", "features"), "worker": getattr(self.cfg, "worker_id", "")}
        self.fake_worker = None
        if service == "dispatcher":
            self.values["worker"] = "fake"
            self.fake_worker = FakeWorker(self.hub.bus.session, self.rig, self.cfg.pool, "fake")

    # Cheap settings that still declare every input of the manifest (conditional ones included).
    def _cfg_tracker(self):
        from shared.pipeline.tracker import TrackerServiceConfig
        # features: bus declares the feature-map input too; the maps given are the colour images (see below).
        return TrackerServiceConfig(rig=self.rig, cameras=self.cameras, tracking={"max_iters": 2}, features="bus",
                                    bus=self.hub.peer())

    def _cfg_planner(self):
        from shared.pipeline.planner import PlannerServiceConfig
        return PlannerServiceConfig(rig=self.rig, bus=self.hub.peer())

    def _cfg_fusion(self):
        from shared.pipeline.fusion import FusionServiceConfig
        scene = self.scene[0]
        c = np.asarray(scene.primitives[1].center)  # a box around one object: a quick keypoint search
        return FusionServiceConfig(rig=self.rig, cameras=self.cameras, per_instance=5, masks="bus",
                                   features="bus", bounds=[c[0] - 0.08, c[0] + 0.08, c[1] - 0.08, c[1] + 0.08,
                                                           0.0, 0.15], bus=self.hub.peer())

    def _cfg_dispatcher(self):
        from shared.pipeline.dispatch import DispatcherServiceConfig
        return DispatcherServiceConfig(rig=self.rig, job_timeout_s=5.0, max_pending_per_camera=4, bus=self.hub.peer())

    def _cfg_extractor(self):
        from shared.pipeline.extraction import ExtractorServiceConfig
        return ExtractorServiceConfig(rig=self.rig, worker_id="w1", features={"type": "daisy", "stride": 8},
                               bus=self.hub.peer())

    def _cfg_arm(self):
        from shared.pipeline.arm import ArmServiceConfig
        return ArmServiceConfig(rig=self.rig, operator_socket=str(self.tmp_path / "arm.sock"), bus=self.hub.peer())

    def _cfg_sim(self):
        from shared.sim.service_config import SimServiceConfig
        return SimServiceConfig(rig=self.rig, task="push", seed=1, camera_rate_hz=0, score_period_s=0,
                                bus=self.hub.peer())

    def start(self) -> None:
        if self.service == "arm":  # the sim backend's arm needs a simulated arm's state within 10 s of its start
            from services.sim.service import run as run_sim
            self.services.start("sim", run_sim, self._cfg_sim())
            assert wait_for(lambda: self.hub.beat("sim"), 30), "no heartbeat from the sim"
        m = manifests()[self.service]
        run = getattr(importlib.import_module(m.entry.split(":")[0]), "run")
        self.services.start(self.service, run, self.cfg)
        assert wait_for(lambda: self.hub.beat(self.service), 30), f"no heartbeat from {self.service}"
        if self.fake_worker is not None:
            assert wait_for(lambda: "fake" in self._dispatcher_workers(), 10), "the fake worker's token is not seen"
        # The service's subscriptions and queryables have reached the hub's session.
        ports = decoded_inputs(m)
        subs = [fill(p.key, self.values) for p in ports if p.kind in ("", "subscribe")]
        assert wait_subscribed(self.hub.bus.session, *subs), f"{self.service} did not subscribe to {subs}"
        for p in ports:
            if p.kind == "queryable":
                assert wait_queryable(self.hub.bus.session, fill(p.key, self.values)), p

    def _dispatcher_workers(self) -> list:
        # The pool's workers as liveliness sees them (the dispatcher subscribes to the same tokens).
        replies = self.hub.bus.session.liveliness().get(keys.all_workers(self.rig, self.cfg.pool), timeout=2)
        return [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None]

    # -- delivering one bad payload on one input -----------------------------------------------------------
    def deliver(self, port: Port, key: str, payload: bytes) -> None:
        if port.kind == "queryable":
            replies = list(self.hub.bus.session.get(key, payload=payload, timeout=10))
            errs = [r.err.payload.to_bytes() for r in replies if r.err is not None]
            assert errs and not any(r.ok for r in replies), f"{key}: a bad job was answered {replies}"
        elif port.kind == "replies":
            self.fake_worker.answer = payload
            self._seq = getattr(self, "_seq", 0) + 1
            v = self.scene[1][0]
            self.hub.bus.publish(keys.rgbd(self.rig, CAM), RgbdFrame(
                rig=self.rig, seq=self._seq, stamp_ns=time.time_ns(), camera_id=CAM, color=v.color,
                depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera))
        else:
            self.hub.bus.session.put(key, payload)

    def error_key(self, port: Port, key: str) -> str:
        if port.kind == "replies":
            return keys.worker_jobs(self.rig, self.cfg.pool, "fake")
        return key

    # -- a good message, processed ----------------------------------------------------------------------
    def good(self) -> None:
        getattr(self, f"_good_{self.service}")()

    def _good_tracker(self):
        scene, views, segs = self.scene
        tracks = self.hub.record(keys.tracks(self.rig), Track)
        stamp = time.time_ns()
        self.hub.bus.publish(keys.keypoints(self.rig), _keypoints(views, segs, stamp, self.rig))
        # A frame set, again with a fresh capture stamp until a track comes: on a loaded host the first set
        # can reach the tracker before the keypoints it is tracked from.
        deadline, seq = time.monotonic() + 20, 0
        while not tracks and time.monotonic() < deadline:
            seq += 1
            set_stamp = stamp if seq == 1 else time.time_ns()  # a new capture each time
            for msg in _frames(views, set_stamp, seq, self.rig).values():
                self.hub.bus.publish(keys.rgbd(self.rig, msg.camera_id), msg)
                # The pool's maps, here each image's colour at full resolution: what the keypoints carry.
                self.hub.bus.publish(keys.features(self.rig, msg.camera_id), FeatureMap(
                    rig=self.rig, seq=seq, stamp_ns=set_stamp, camera_id=msg.camera_id, frame_seq=seq,
                    backend="color", feats=(np.asarray(msg.color, np.float32) / 255.0).astype(np.float16)))
            wait_for(lambda: len(tracks) >= 1, 2)
        assert tracks, self.hub.errors_from("tracker")

    def _good_planner(self):
        statuses = self.hub.record(keys.loop_status(self.rig), LoopStatus, history=True)
        v = self.scene[1][0]
        self.hub.bus.publish(keys.goal(self.rig), Goal(rig=self.rig, stamp_ns=time.time_ns(), labels=["a"],
                                                       image=v.color, intrinsics=v.intrinsics,
                                                       world_to_camera=v.world_to_camera))
        assert wait_for(lambda: any(s.state == "waiting" for s in statuses), 10), self.hub.errors_from("planner")

    def _good_fusion(self):
        from shared.pipeline.extraction import Extractor, ExtractorServiceConfig

        scene, views, segs = self.scene
        sets = self.hub.record(keys.keypoints(self.rig), KeypointSet)
        ex = Extractor(ExtractorServiceConfig(features={"type": "daisy", "stride": 8}))
        stamp = time.time_ns()
        for v, seg in zip(views, segs):
            publish_frame(Lossless(self.hub.bus), self.rig, 3, stamp, v.camera_id, v.color, v.depth_m,
                          v.intrinsics, v.world_to_camera, seg)
            fmap = ex(RgbdFrame(rig=self.rig, seq=3, stamp_ns=stamp, camera_id=v.camera_id, color=v.color,
                                depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera))[0]
            Lossless(self.hub.bus).publish(keys.features(self.rig, v.camera_id), fmap)
        assert wait_for(lambda: len(sets) >= 1, 90), self.hub.errors_from("fusion")
        assert sets[0].stamp_ns == stamp and len(sets[0].points) > 0

    def _good_dispatcher(self):
        got = self.hub.record(keys.features(self.rig, CAM), FeatureMap)
        self.fake_worker.answer = None  # a real answer from now on
        self.deliver(Port("results", "", "FeatureMap", kind="replies"), "", None)
        assert wait_for(lambda: len(got) >= 1, 15), self.hub.errors_from("dispatcher")
        assert got[0].frame_seq == self._seq

    def _good_extractor(self):
        from shared.codec import decode, encode

        v = self.scene[1][0]
        frame = RgbdFrame(rig=self.rig, seq=9, stamp_ns=time.time_ns(), camera_id=CAM, color=v.color,
                          depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
        key = keys.worker_jobs(self.rig, self.cfg.pool, self.cfg.worker_id)
        replies = list(self.hub.bus.session.get(key, payload=encode(frame), timeout=15))
        ok = [decode(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        assert ok and isinstance(ok[0], FeatureMap) and ok[0].frame_seq == 9, replies

    def _good_arm(self):
        since = time.monotonic()
        self.hub.bus.publish(keys.arm_estop(self.rig, self.cfg.arm_id), ArmCommand(
            rig=self.rig, arm_id=self.cfg.arm_id, seq=1, stamp_ns=time.time_ns(), source="test", kind="estop"))
        assert wait_for(lambda: self.hub.beat("arm", since, lambda m: m.status == "estop"), 10), self.hub.beats[-3:]

    def _good_sim(self):
        self.hub.bus.publish(keys.joint_target(self.rig, self.cfg.arm_id), ArmCommand(
            rig=self.rig, arm_id=self.cfg.arm_id, seq=1, stamp_ns=time.time_ns(), source="test",
            kind="cartesian_pose", pose=np.eye(4)))
        assert wait_for(lambda: any("simulated arm takes" in m for m in self.hub.errors_from("sim")), 10), \
            self.hub.errors_from("sim")


class FakeWorker:
    """A pool worker that answers each job with `answer` (bytes), or with a valid FeatureMap when None."""

    def __init__(self, session, rig: str, pool: str, wid: str):
        from shared.codec import decode, encode

        self.answer: bytes | None = b""
        self.jobs = 0

        def on_query(query):
            self.jobs += 1
            if self.answer is None:
                f = decode(query.payload.to_bytes())
                blob = encode(FeatureMap(rig=rig, seq=f.seq, stamp_ns=f.stamp_ns, camera_id=f.camera_id,
                                         frame_seq=f.seq, backend="fake", scale=8.0,
                                         feats=np.zeros((2, 2, 3), np.float32)))
            else:
                blob = self.answer
            query.reply(query.key_expr, blob)
            query.drop()

        self._q = session.declare_queryable(keys.worker_jobs(rig, pool, wid), on_query)
        self._t = session.liveliness().declare_token(keys.worker_token(rig, pool, wid))


def test_every_service_with_inputs_is_covered_here():
    """A new service with inputs fails here until it has a starter (or an exception with its reason)."""
    missing = [n for n in services_with_inputs() if n not in NOT_COVERED and not hasattr(Rig, f"_cfg_{n}")]
    assert missing == [], f"services with inputs this file cannot start: {missing}"
    for name, m in services_with_inputs().items():
        for port in decoded_inputs(m):
            assert port.type in vars(messages), (name, port)


@pytest.mark.parametrize("service", sorted(services_with_inputs()))
def test_malformed_input_on_every_declared_key_is_reported_and_the_service_goes_on(service, services, tmp_path,
                                                                                   synth_scene):
    """Junk bytes and a valid message of the wrong type on every input the manifest declares: an ErrorReport
    on d3f/<rig>/errors/<service>/error naming the key and the problem; then the service still beats and
    still processes a good message."""
    if service in NOT_COVERED:
        pytest.skip(NOT_COVERED[service])
    rig = Rig(service, services, tmp_path, synth_scene)
    try:
        rig.start()
        wrong = messages_encode(_wrong_type(rig.rig))
        for port in decoded_inputs(manifests()[service]):
            key = fill(port.key, rig.values)
            expected_type = getattr(messages, port.type).TYPE
            where = rig.error_key(port, key)

            def reports(*words):
                return [e for e in rig.hub.errors if e.source == service and e.key == where
                        and all(w in e.message for w in words)]

            for payload, words in ((JUNK, ()), (wrong, ("heartbeat",))):
                before = len(reports(*words))
                # Sent again each second until reported: a heartbeat may come before every subscription exists.
                for _ in range(10):
                    rig.deliver(port, key, payload)
                    if wait_for(lambda: len(reports(*words)) > before, 1):
                        break
                assert len(reports(*words)) > before, \
                    (port.name, key, words, [(e.key, e.message) for e in rig.hub.errors])
            junk, = [e for e in reports() if "heartbeat" not in e.message][:1]
            assert "malformed" in junk.message or "bad result" in junk.message, junk.message
            typed = reports("heartbeat")[-1].message
            assert expected_type in typed or "unexpected heartbeat" in typed, typed
        since = time.monotonic()
        rig.good()
        assert wait_for(lambda: rig.hub.beat(service, since), 5), f"{service} stopped beating"
        assert services.threads[service][0].is_alive()
    finally:
        rig.hub.bus.close()


def messages_encode(msg) -> bytes:
    from shared.codec import encode
    return encode(msg)


# -- kill and restart: fusion, then the camera, as separate processes ---------------------------------------
class Proc:
    """A service as its own process (`d3f service NAME`), connected to the hub, with its own log."""

    def __init__(self, hub: Hub, service: str, tmp_path: Path, *sets: str):
        self.service, self.log_path = service, tmp_path / f"{service}-{time.monotonic_ns()}.log"
        env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        args = [sys.executable, "-m", "shared.cli", "service", service, "--config",
                f"deploy/services/{service}.yaml", "--set", f"rig={hub.rig}",
                "--set", f'bus.connect=["tcp/127.0.0.1:{hub.port}"]']
        for s in sets:
            args += ["--set", s]
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        self._log.close()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self) -> str:
        return self.log_path.read_text()[-2000:]


def test_the_pipeline_resumes_after_fusion_then_the_camera_is_killed_and_restarted(tmp_path):
    """camera (synth) → fusion → tracker, each its own process. SIGKILL fusion and start a new one: keypoints
    resume, nothing else restarted. Then SIGKILL the camera and start a new one (its frame counter starts at
    1 again): keypoints and tracks resume."""
    from shared.core.synth import SynthScene

    c = np.asarray(SynthScene.random(0, 3).primitives[1].center)  # the camera's scene (seed 0, 3 objects)
    box = [round(float(x), 3) for x in (c[0] - 0.08, c[0] + 0.08, c[1] - 0.08, c[1] + 0.08)] + [0.0, 0.15]
    rig = "phoenix"
    hub = Hub(rig)
    sets = hub.record(keys.keypoints(rig), KeypointSet)
    tracks = hub.record(keys.tracks(rig), Track)
    frames: list[tuple[str, int, int]] = []  # (camera, seq, stamp)
    hub.bus.subscribe(keys.rgbd(rig, "0"), lambda k, m: frames.append((m.camera_id, m.seq, m.stamp_ns)),
                      expected=RgbdFrame)
    camera_args = ("rate_hz=1.0",)
    fusion_args = ("per_instance=5", f"bounds={box}")
    procs: list[Proc] = []

    def start(service, *args):
        p = Proc(hub, service, tmp_path, *args)
        procs.append(p)
        return p

    def logs():
        return "\n".join(f"--- {p.service}\n{p.tail()}" for p in procs) + f"\nerrors: {hub.errors[-5:]}"

    def newer(items, stamp):
        return [m for m in list(items) if m.stamp_ns > stamp]

    try:
        camera = start("camera", *camera_args)
        fusion = start("fusion", *fusion_args)
        tracker = start("tracker", "tracking={max_iters: 2}")
        assert wait_for(lambda: len(tracks) >= 1, 90), logs()

        # 1. fusion dies without a word; a new one is started, nothing else is touched.
        fusion.kill()
        killed_ns = time.time_ns()
        fusion = start("fusion", *fusion_args)
        assert wait_for(lambda: newer(sets, killed_ns), 60), logs()
        assert camera.alive() and tracker.alive() and fusion.alive()

        # 2. the camera dies and comes back with its counter at 1.
        camera.kill()
        killed_ns = time.time_ns()
        before = max(seq for _, seq, _ in frames)
        assert before > 1
        camera = start("camera", *camera_args)
        assert wait_for(lambda: [f for f in frames if f[2] > killed_ns], 60), logs()
        # It restarted its counter: its frames number from 1 again (the first may be dropped on the way here:
        # frames are a droppable stream, and a loaded host drops), far below where the old camera was.
        assert min(seq for _, seq, stamp in frames if stamp > killed_ns) < before
        assert wait_for(lambda: newer(sets, killed_ns) and newer(tracks, killed_ns), 60), logs()
        assert fusion.alive() and tracker.alive()
        # The tracker was never restarted: its heartbeat's uptime runs on across both kills.
        beats = [m for _, m in hub.beats if m.service == "tracker"]
        assert beats[-1].uptime_s > beats[0].uptime_s and all(
            b.uptime_s <= a.uptime_s for b, a in zip(beats, beats[1:])), [b.uptime_s for b in beats]
    finally:
        for p in procs:
            if p.alive():
                p.kill()
        hub.bus.close()


# -- replay → tracker: the same tracks as live -----------------------------------------------------------------
def test_replay_feeds_the_tracker_the_same_tracks_as_live(tmp_path, services, synth_scene):
    """A tracker fed live keypoints and frame sets, recorded; a second tracker (another rig) fed the replay of
    that recording, one frame set at a time: bit-identical tracks."""
    from services.tracker.service import run as run_tracker
    from shared.codec import decode
    from shared.pipeline.tracker import TrackerServiceConfig
    from shared.recording.mcapio import RecordingWriter, WriterConfig, read_recording
    from shared.recording.recorder import Recorder
    from shared.recording.replay import replay, select
    from tests.test_recording import small

    live_rig, again_rig = "trklive", "trkagain"
    views, segs = small(*synth_scene[1:])
    cams = [v.camera_id for v in views]
    hub = Hub(live_rig)
    writer = RecordingWriter(tmp_path / "live.mcap", WriterConfig(flush_period_s=0.2, fsync=False))
    rec = Recorder(hub.bus.session, [keys.everything(live_rig)], writer)
    out = {live_rig: [], again_rig: []}
    up: set = set()
    for rig in out:
        hub.bus.subscribe(keys.heartbeat(rig, "tracker"), lambda k, m: up.add(m.rig), expected=Heartbeat)
        hub.bus.subscribe(keys.tracks(rig), lambda k, m, rig=rig: out[rig].append(m), expected=Track)
        services.start(f"tracker-{rig}", run_tracker, TrackerServiceConfig(rig=rig, cameras=cams, tracking={
            "max_iters": 4}, bus=hub.peer()))
    try:
        assert wait_for(lambda: up == set(out), 30), up
        assert wait_subscribed(hub.bus.session, *[k for rig in out for k in (keys.keypoints(rig),
                                                                             keys.rgbd(rig, cams[0]))])
        def put_live(key, msg):  # frames are droppable streams: here every one must arrive, even on a loaded host
            put_blocking(hub.bus.session, key, msg)

        t0 = 7_000_000_000
        hub.bus.publish(keys.keypoints(live_rig), _keypoints(views, segs, t0, live_rig, per_instance=8))
        time.sleep(0.3)
        rng = np.random.default_rng(0)
        for k in range(3):  # three frame sets a second apart, with different depth holes; each once tracked
            stamp = t0 + k * 1_000_000_000
            for v in views:
                depth = np.where(rng.random(v.depth_m.shape) < 0.05, 0, v.depth_m).astype(np.float32)
                put_live(keys.rgbd(live_rig, v.camera_id), RgbdFrame(
                    rig=live_rig, seq=k + 1, stamp_ns=stamp, camera_id=v.camera_id, color=v.color, depth=depth,
                    intrinsics=v.intrinsics, world_to_camera=v.world_to_camera))
            assert wait_for(lambda: len(out[live_rig]) == k + 1, 30, 0.05), (k, hub.errors_from("tracker"))
        assert wait_for(lambda: rec.stats.written >= 1 + 3 * len(views) + 3, 10), rec.stats
        rec.close()

        def put(key, payload):  # blocks rather than drops when the link is busy: each sample goes out once
            import zenoh

            hub.bus.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            if "/keypoints" in key:
                time.sleep(0.3)  # as live: the reference before the frames

        def next_set(n, frame):  # step mode: the next set once the previous one was tracked
            return wait_for(lambda: len(out[again_rig]) == n - 1, 30, 0.05)

        st = replay(select(tmp_path / "live.mcap", [keys.all_rgbd(live_rig), keys.keypoints(live_rig)]), put,
                    step=next_set, rig=again_rig)
        assert st.steps == 3 and st.published == 1 + 3 * len(views)
        assert wait_for(lambda: len(out[again_rig]) == 3, 30, 0.05), hub.errors_from("tracker")
    finally:
        hub.bus.close()
    stored = [decode(s.payload) for s in read_recording(tmp_path / "live.mcap") if s.type == "track"]
    assert len(stored) == 3
    for live, again, kept in zip(out[live_rig], out[again_rig], stored):
        assert again.rig == again_rig and live.seq == again.seq == kept.seq and live.stamp_ns == again.stamp_ns
        assert live.source_seq == again.source_seq
        for name in ("points", "instance", "transforms", "instance_ids", "feats", "source_instance_ids"):
            assert np.array_equal(getattr(live, name), getattr(again, name)), name
            assert np.array_equal(getattr(live, name), getattr(kept, name)), name
    assert [m.stamp_ns for m in out[live_rig]] == [t0 + k * 1_000_000_000 for k in range(3)]  # every set tracked


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the backend gives up, as meant
def test_an_arm_waiting_for_its_backend_does_not_say_ok(services, tmp_path):
    """Before its backend answers the arm takes no command: its heartbeat says it is starting."""
    from services.arm.service import run as run_arm
    from shared.pipeline.arm import ArmServiceConfig

    hub = Hub("nosim")
    try:
        services.start("arm", run_arm, ArmServiceConfig(rig="nosim", backend={"type": "sim", "wait_s": 3.0},
                                                        operator_socket=str(tmp_path / "arm.sock"), bus=hub.peer()))
        assert wait_for(lambda: hub.beat("arm"), 10), "no heartbeat from the arm"
        beats = [m for _, m in hub.beats if m.service == "arm"]
        assert beats[0].status == "starting" and "arm backend" in beats[0].detail, beats[0]
        assert all(m.status != "ok" for m in beats), beats
        services.threads["arm"][0].join(10)  # no sim: the backend gives up, the process would exit
        assert not services.threads["arm"][0].is_alive()
        services.threads.pop("arm")
    finally:
        hub.bus.close()


def test_an_estop_sent_while_the_arm_starts_is_engaged_once_it_runs(services, tmp_path):
    """An e-stop published before the arm's backend answers is not lost: the arm starts in e-stop."""
    from services.arm.service import run as run_arm
    from services.sim.service import run as run_sim
    from shared.sim.service_config import SimServiceConfig
    from shared.pipeline.arm import ArmServiceConfig

    hub = Hub("early")
    try:
        services.start("arm", run_arm, ArmServiceConfig(rig="early", backend={"type": "sim", "wait_s": 60.0},
                                                        operator_socket=str(tmp_path / "arm.sock"), bus=hub.peer()))
        assert wait_for(lambda: hub.beat("arm"), 10), "no heartbeat from the arm"
        assert wait_subscribed(hub.bus.session, keys.arm_estop("early", "gen3")), "the arm takes no e-stop yet"
        hub.bus.publish(keys.arm_estop("early", "gen3"), ArmCommand(rig="early", arm_id="gen3", seq=1,
                                                                    stamp_ns=time.time_ns(), source="test",
                                                                    kind="estop"))
        time.sleep(0.5)
        assert not hub.beat("arm", 0.0, lambda m: m.status == "estop")  # not running yet: nothing to engage
        since = time.monotonic()
        services.start("sim", run_sim, SimServiceConfig(rig="early", task="push", seed=1, camera_rate_hz=0,
                                                        score_period_s=0, bus=hub.peer()))
        assert wait_for(lambda: hub.beat("arm", since, lambda m: m.status == "estop"), 60), hub.beats[-3:]
    finally:
        hub.bus.close()
