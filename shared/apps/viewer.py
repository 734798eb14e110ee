"""Bus messages in rerun: live (the viewer service) or from a recording (`d3f view FILE.mcap`).

Entities (world frame = the rig's world; camera extrinsics world→camera as the messages carry them):
  world/cameras/<id>            Transform3D (world→camera) and Pinhole (intrinsics, RDF = OpenCV axes)
  world/cameras/<id>/rgb        Image (colour)          …/depth  DepthImage (metres)
  world/cameras/<id>/masks      SegmentationImage (instance ids)
  world/keypoints/instance      Points3D coloured by instance (class ids = instance index, labels)
  world/keypoints/descriptor    Points3D coloured by a PCA of the keypoint descriptors (fitted on the first
                                set with descriptors and kept, so colours mean the same over time)
  world/tracks/points           Points3D of tracked keypoints; world/tracks/paths: LineStrips3D of their
                                last positions
  world/plan/predicted          LineStrips3D: each keypoint's predicted path over the plan
  world/arm/…                   the Gen3 from its URDF (shared/robot/gen3.urdf), joints from ArmState;
                                world/arm/tcp the measured tool centre point, world/arm/tcp_path its recent path
  goal/image                    the goal image; goal/image/keypoints: current keypoints projected into the
                                goal's reference camera; goal/image/predicted: the plan's final keypoints
  plan/cost, plan/actions/<i>   Scalars; arm/commands, errors, health/<service>: TextLog
  timings/<stage>               Scalars: arrival − capture stamp in ms per stage (camera, masks, fusion, …)
Timelines: `capture` (the message's stamp_ns) and `arrival` (when the sample reached the recorder/viewer).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import numpy as np

from shared.codec import decode
from shared.config import BusConfig
from shared.core.pca import FeaturePCA
from shared.messages import (ArmCommand, ArmState, ErrorReport, FeatureMap, Goal, Heartbeat, InstanceMasks,
                             KeypointSet, Message, MessageError, Plan, RgbdFrame, Track)
from shared.robot import description as gen3

log = logging.getLogger(__name__)

APP_ID = "d3fields"
TRACK_HISTORY = 30  # positions kept per tracked point for its path
TCP_HISTORY = 500  # measured TCP positions drawn as the executed path (10 s of 50 Hz arm state)


def _own(a) -> np.ndarray:
    """A fresh C-ordered copy. Decoded arrays are views into the payload at whatever offset the array had in
    it; rerun's Arrow import aborts the process on buffers not aligned to its liking, so it gets its own."""
    return np.array(a, copy=True, order="C")


def _palette(n: int) -> np.ndarray:
    """Distinct colours for instance indices 0..n-1 (0, the background, grey)."""
    hues = (np.arange(n) * 0.618033988749895) % 1.0
    out = np.zeros((n, 3), np.uint8)
    for i, h in enumerate(hues):
        k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
        out[i] = (255 * (1 - np.clip(np.minimum(k, 4 - k), 0, 1) * 0.75)).astype(np.uint8)
    out[0] = 128
    return out


def blueprint(cameras: list[str]):
    """The default layout: the 3D scene, the cameras (colour with masks, depth), the goal, the timings."""
    import rerun.blueprint as rrb

    cams = [rrb.Spatial2DView(origin=f"world/cameras/{c}", name=f"camera {c}",
                              contents=["$origin/rgb", "$origin/masks"]) for c in cameras]
    depths = [rrb.Spatial2DView(origin=f"world/cameras/{c}", name=f"depth {c}", contents=["$origin/depth"])
              for c in cameras]
    # The scene without the depth clouds (shown in 2D): they would hide the keypoints. The eye looks at the
    # table (z up, workspace around the origin) from above one corner.
    scene = rrb.Spatial3DView(origin="world", name="scene",
                              contents=["$origin/**", *[f"- $origin/cameras/{c}/depth" for c in cameras]],
                              eye_controls=rrb.EyeControls3D(position=[0.9, -0.9, 0.8], look_target=[0.0, 0.0, 0.05],
                                                             eye_up=[0.0, 0.0, 1.0]))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(scene,
                         rrb.TimeSeriesView(origin="timings", name="stage timings (ms)"),
                         row_shares=[3, 1]),
            rrb.Vertical(rrb.Grid(*cams, *depths, name="cameras"),
                         rrb.Horizontal(rrb.Spatial2DView(origin="goal", name="goal"),
                                        rrb.TimeSeriesView(origin="plan", name="plan"),
                                        rrb.TextLogView(name="log")),
                         row_shares=[2, 1]),
            column_shares=[3, 2]),
        collapse_panels=True)


class RerunLogger:
    """Logs decoded messages to one rerun RecordingStream."""

    def __init__(self, rec, arm_base_xyz_m=gen3.DEFAULT_BASE_XYZ_M, arm_base_rpy_rad=gen3.DEFAULT_BASE_RPY_RAD,
                 urdf_path: str | Path = gen3.URDF_PATH):
        import rerun as rr

        self.rr, self.rec = rr, rec
        self._pca: FeaturePCA | None = None
        self._track_hist: list[np.ndarray] = []
        self._goal: Goal | None = None
        self._keypoints: KeypointSet | None = None
        self._labels: tuple = ()
        self._health: dict[str, str] = {}
        self._masks_context = False
        self._tcp_path: list[np.ndarray] = []
        self.counts: dict[str, int] = {}
        self._arm_joints = None
        self._urdf_path = Path(urdf_path)
        from shared.robot.mount import ArmMount

        self._mount = ArmMount(tuple(arm_base_xyz_m), tuple(arm_base_rpy_rad))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # the rig's world: z up, table at 0

    # -- set-up --------------------------------------------------------------------------------------------
    def _arm(self):
        """Log the URDF model once (static) and attach its root link to the world at the arm's mount."""
        if self._arm_joints is None:
            from rerun.urdf import UrdfTree

            tree = UrdfTree.from_file_path(self._urdf_path, "world")
            tree.log_urdf_to_recording(self.rec)
            b2w = self._mount.base_to_world  # the calibrated mount: base_link in the world
            self.rec.log("world/arm/mount", self.rr.Transform3D(translation=b2w[:3, 3], mat3x3=b2w[:3, :3],
                                                                parent_frame="tf#/world",
                                                                child_frame=tree.root_link().name), static=True)
            self._arm_joints = {j.name: j for j in tree.joints() if j.joint_type != "fixed"}
        return self._arm_joints

    def _time(self, stamp_ns: int, arrival_ns: int | None) -> None:
        self.rec.set_time("capture", timestamp=np.datetime64(int(stamp_ns), "ns"))
        if arrival_ns is not None:
            self.rec.set_time("arrival", timestamp=np.datetime64(int(arrival_ns), "ns"))

    # -- messages ------------------------------------------------------------------------------------------
    def log(self, key: str, msg: Message, arrival_ns: int | None = None) -> None:
        rr, rec = self.rr, self.rec
        self._time(msg.stamp_ns, arrival_ns)
        self.counts[msg.TYPE] = self.counts.get(msg.TYPE, 0) + 1
        parts = key.split("/")
        if arrival_ns is not None and len(parts) > 2 and not isinstance(msg, (Heartbeat, ErrorReport)):
            rec.log(f"timings/{parts[2]}", rr.Scalars((arrival_ns - msg.stamp_ns) * 1e-6))
        if isinstance(msg, RgbdFrame):
            base = f"world/cameras/{msg.camera_id}"
            w2c = np.asarray(msg.world_to_camera, float)
            h, w = msg.depth.shape
            rec.log(base, rr.Transform3D(translation=_own(w2c[:3, 3]), mat3x3=_own(w2c[:3, :3]),
                                         relation=rr.TransformRelation.ChildFromParent),
                    rr.Pinhole(image_from_camera=_own(np.asarray(msg.intrinsics, float)), resolution=[w, h],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
            rec.log(f"{base}/rgb", rr.Image(_own(msg.color)))
            rec.log(f"{base}/depth", rr.DepthImage(_own(msg.depth_m()), meter=1.0))
        elif isinstance(msg, InstanceMasks):
            seg = msg.label_map if msg.label_map is not None else np.asarray(msg.probs).argmax(0)
            if msg.label_map is None:  # channel k is instance_ids[k-1]
                seg = np.concatenate([[0], msg.instance_ids])[seg]
            if not self._masks_context:  # background (0) transparent, so the masks overlay the colour image
                rec.log("world/cameras", rr.AnnotationContext([rr.AnnotationInfo(id=0, label="background",
                                                                                 color=[0, 0, 0, 0])]), static=True)
                self._masks_context = True
            rec.log(f"world/cameras/{msg.camera_id}/masks",
                    rr.SegmentationImage(_own(np.asarray(seg, np.int32)), opacity=0.45))
        elif isinstance(msg, KeypointSet):
            self._keypoints = msg
            self._log_keypoints(msg)
        elif isinstance(msg, Track):
            self._track_hist = (self._track_hist + [np.asarray(msg.points, np.float32)])[-TRACK_HISTORY:]
            colors = _palette(int(msg.instance.max(initial=0)) + 1)[msg.instance]
            rec.log("world/tracks/points", rr.Points3D(_own(msg.points), colors=colors, radii=0.004))
            same = [h for h in self._track_hist if h.shape == msg.points.shape]
            if len(same) > 1:
                rec.log("world/tracks/paths", rr.LineStrips3D(np.stack(same, 1), colors=colors, radii=0.001))
            rec.log("plan/track_loss", rr.Scalars(msg.loss))
        elif isinstance(msg, Goal):
            self._goal = msg
            rec.log("goal/image", rr.Image(_own(msg.image)))
            if self._keypoints is not None:
                self._project_to_goal("goal/image/keypoints", self._keypoints.points, self._keypoints.instance)
        elif isinstance(msg, Plan):
            rec.log("plan/cost", rr.Scalars(msg.cost))
            for i, v in enumerate(np.asarray(msg.actions, float)[0] if len(msg.actions) else []):
                rec.log(f"plan/actions/{i}", rr.Scalars(v))
            if msg.predicted_points is not None and len(msg.predicted_points):
                pred = np.asarray(msg.predicted_points, np.float32)  # (T, N, 3)
                rec.log("world/plan/predicted", rr.LineStrips3D(_own(np.moveaxis(pred, 0, 1)), radii=0.001))
                inst = self._keypoints.instance if (self._keypoints is not None and
                                                    len(self._keypoints.instance) == pred.shape[1]) else None
                self._project_to_goal("goal/image/predicted", pred[-1], inst)
        elif isinstance(msg, ArmState):
            joints = self._arm()
            for name, q in zip(gen3.JOINT_NAMES, np.asarray(msg.joint_positions, float)):
                if name in joints:
                    rec.log(f"world/arm/joints/{name}", joints[name].compute_transform(float(q), clamp=False))
            tcp_world = self._mount.to_world(np.asarray(msg.tcp_pose, float))  # ArmState speaks the base frame
            rec.log("world/arm/tcp", rr.Points3D(tcp_world[:3, 3][None], radii=0.01,
                                                 colors=[[255, 64, 64]] if msg.estop else [[64, 200, 64]]))
            self._tcp_path = (self._tcp_path + [tcp_world[:3, 3]])[-TCP_HISTORY:]
            if len(self._tcp_path) > 1:  # the executed motion: where the TCP went
                rec.log("world/arm/tcp_path", rr.LineStrips3D([np.array(self._tcp_path)], colors=[[64, 200, 64]],
                                                              radii=0.002))
            rec.log("plan/gripper_opening_m", rr.Scalars(msg.gripper_opening_m))
        elif isinstance(msg, ArmCommand):
            what = msg.kind if msg.joint_positions is None else f"{msg.kind} {np.round(msg.joint_positions, 3).tolist()}"
            rec.log("arm/commands", rr.TextLog(f"{msg.source or '?'}: {what}", level="INFO"))
        elif isinstance(msg, ErrorReport):
            rec.log("errors", rr.TextLog(f"{msg.source} on {msg.key}: {msg.message}", level="WARN"))
        elif isinstance(msg, Heartbeat):
            state = f"{msg.status} {msg.detail}".strip()
            if self._health.get(msg.service) != state:  # only changes: a heartbeat a second is noise
                self._health[msg.service] = state
                rec.log(f"health/{msg.service}", rr.TextLog(state, level="INFO" if msg.status == "ok" else "WARN"))
        elif isinstance(msg, FeatureMap):
            pass  # dense descriptors: shown through the keypoints' PCA colours, not as images

    def _log_keypoints(self, msg: KeypointSet) -> None:
        rr, rec = self.rr, self.rec
        labels = tuple(msg.labels)
        if labels != self._labels:
            self._labels = labels
            pal = _palette(len(labels) + 1)
            rec.log("world/keypoints", rr.AnnotationContext(
                [rr.AnnotationInfo(id=k, label=name, color=pal[k].tolist()) for k, name in enumerate(labels, 1)]),
                static=True)
        rec.log("world/keypoints/instance", rr.Points3D(_own(msg.points), class_ids=_own(msg.instance), radii=0.003))
        if msg.feats is not None and len(msg.feats) >= 3:
            feats = np.asarray(msg.feats, np.float64)
            if self._pca is None or self._pca.mean.shape[0] != feats.shape[1]:
                self._pca = FeaturePCA.fit(feats)
            rgb = (self._pca.transform(feats) * 255).astype(np.uint8)
            rec.log("world/keypoints/descriptor", rr.Points3D(_own(msg.points), colors=rgb, radii=0.003))
        if self._goal is not None:
            self._project_to_goal("goal/image/keypoints", msg.points, msg.instance)

    def _project_to_goal(self, path: str, points: np.ndarray, instance) -> None:
        g = self._goal
        if g is None:
            return
        cam = np.asarray(points, float) @ g.world_to_camera[:3, :3].T + g.world_to_camera[:3, 3]
        front = cam[:, 2] > 1e-6
        uv = cam[front] @ np.asarray(g.intrinsics, float).T
        uv = uv[:, :2] / uv[:, 2:3]
        ids = None if instance is None else np.asarray(instance)[front]
        colors = None if ids is None else _palette(int(ids.max(initial=0)) + 1)[ids]
        self.rec.log(path, self.rr.Points2D(uv, colors=colors, radii=2.0))


def open_stream(out_rrd: str | Path | None, connect_url: str | None, cameras: list[str], recording_id=None):
    """A RecordingStream writing `out_rrd` or streaming to a viewer at `connect_url`, with the blueprint."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    bp = blueprint(cameras)
    if connect_url:
        rec.connect_grpc(connect_url, default_blueprint=bp)
    elif out_rrd:
        Path(out_rrd).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(out_rrd), default_blueprint=bp)
    else:
        raise ValueError("give an .rrd file to write or a viewer URL to stream to")
    return rec


def view_recording(path: str | Path, out_rrd: str | Path | None = None, connect_url: str | None = None,
                   key_exprs: list[str] | None = None) -> dict[str, int]:
    """Log a recording to rerun; returns messages logged per type. Payloads that do not decode are skipped
    and counted under "undecodable"."""
    from shared.recording.replay import recorded_keys

    # Camera ids for the layout, from the keys alone: the samples themselves are streamed, never all held.
    cams = sorted({k.split("/")[3] for k in recorded_keys(path) if k.endswith("/rgbd") and len(k.split("/")) == 5},
                  key=lambda c: (len(c), c))
    if connect_url or not out_rrd:
        return _view(path, key_exprs, open_stream(None, connect_url, cams or ["0"]))
    from shared.files import atomic_write

    Path(out_rrd).parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out_rrd) as tmp:  # the .rrd appears complete or not at all
        return _view(path, key_exprs, open_stream(tmp, None, cams or ["0"]))


def _view(path, key_exprs, rec) -> dict[str, int]:
    from shared.recording.replay import select

    lg = RerunLogger(rec)
    bad = 0
    for s in select(path, key_exprs):
        try:
            msg = decode(s.payload)
        except MessageError as exc:
            bad += 1
            log.warning("%s: %s", s.key, exc)
            continue
        lg.log(s.key, msg, s.log_time_ns)
    rec.flush()
    rec.disconnect()
    return {**lg.counts, **({"undecodable": bad} if bad else {})}


def screenshot(rrd: str | Path, png: str | Path, settle_s: float = 8.0) -> Path:
    """Open `rrd` in a headless rerun viewer (the `rerun` executable of this environment) and save what it
    shows with the default blueprint to `png`. Needs a graphics adapter: a GPU, or Mesa's lavapipe
    (Debian: mesa-vulkan-drivers) for software rendering."""
    import os
    import shutil
    import socket
    import sys
    import time

    from rerun.experimental import ViewerClient

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).is_file():
        raise RuntimeError("the rerun viewer executable was not found (it comes with rerun-sdk)")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True, executable_path=exe)
    try:
        viewer.open(str(Path(rrd).resolve()))
        time.sleep(settle_s)  # loading and the first frames of a software renderer
        out = Path(png).resolve()
        out.parent.mkdir(parents=True, exist_ok=True)
        viewer.save_screenshot(str(out))
    finally:
        viewer.quit()
    if not out.is_file():
        raise RuntimeError(f"the viewer did not write {out}")
    return out


@dataclasses.dataclass
class ViewerServiceConfig:
    """url: a rerun viewer to stream to (e.g. rerun+http://127.0.0.1:9876/proxy); else rrd: a file to write.
    foxglove: serve Foxglove's WebSocket protocol on foxglove_host:foxglove_port instead of rerun (read-only;
    loopback unless the host is set otherwise). capacity: samples waiting for the logging thread (older ones
    are dropped when it falls behind)."""

    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    keys: str = "d3f/{rig}/**"  # what it subscribes to
    url: str = ""  # a rerun viewer to stream to, e.g. rerun+http://127.0.0.1:9876/proxy
    rrd: str = "recordings/live.rrd"  # without url: the file it writes
    cameras: list = dataclasses.field(default_factory=lambda: ["0", "1", "2", "3"])
    capacity: int = 64  # samples waiting for the logging thread; older ones drop when it falls behind
    foxglove: bool = False  # serve Foxglove's WebSocket protocol instead of rerun (read-only)
    foxglove_host: str = "127.0.0.1"  # the address the Foxglove server listens on (loopback)
    foxglove_port: int = 8765  # its port
    arm_base_xyz_m: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_XYZ_M))
    arm_base_rpy_rad: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_RPY_RAD))
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if not self.foxglove and not self.url and not self.rrd:
            raise ValueError("viewer: set url (a running rerun viewer) or rrd (a file to write), or foxglove: true")
        if self.foxglove and not 0 <= self.foxglove_port <= 65535:
            raise ValueError(f"foxglove_port must be a TCP port (0: any free one), got {self.foxglove_port}")
        if self.capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {self.capacity}")


class LiveViewer:
    """Subscribes to `key_expr` on a bus and logs what arrives to `logger` (a RerunLogger on `rec` by default;
    any object with `log(key, message, arrival_ns)`, e.g. the Foxglove LiveView). A ring of `capacity` samples
    sits between the session and the logging thread: a viewer that cannot keep up loses old samples, never
    stalls the bus."""

    def __init__(self, bus, key_expr: str, rec, capacity: int = 64, logger: RerunLogger | None = None):
        import time

        import zenoh

        self.bus, self.rec = bus, rec
        self.logger = logger or RerunLogger(rec)
        self._sub = bus.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        self._stop = threading.Event()
        self._time = time
        self.logged = 0
        self._thread = threading.Thread(target=self._run, name="viewer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self._sub.try_recv()
            except Exception:  # the session closed
                return
            if sample is None:
                self._time.sleep(0.005)
                continue
            key = str(sample.key_expr)
            arrival = self._time.time_ns()
            try:
                msg = decode(sample.payload.to_bytes())
            except MessageError as exc:
                self.bus.report_error(key, f"malformed message: {exc}")
                continue
            try:
                self.logger.log(key, msg, arrival)
                self.logged += 1
            except Exception as exc:  # one odd message must not end the viewer
                log.exception("logging %s failed", key)
                self.bus.report_error(key, f"viewer could not show it: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sub.undeclare()
        if self.rec is not None:
            self.rec.flush()


