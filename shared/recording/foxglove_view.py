"""Bus messages as Foxglove's well-known schemas (protobuf, from the `foxglove-sdk` package), for MCAP files
Foxglove opens and for its live WebSocket view.

Topics (frame ids: `world` = the rig's world, z up, table top at 0; `camera_<id>` = a camera's optical frame,
OpenCV axes x right, y down, z forward; the Gen3's links by their URDF names, `base_link` on the calibrated
mount):
  /tf                          FrameTransforms: world → camera_<id> (each frame's pose: the inverse of the
                               message's world→camera), world → base_link → … every URDF link from the
                               measured joints, world → camera_goal (the goal's reference camera)
  /cameras/<id>/color          CompressedImage (JPEG)       /cameras/<id>/calibration  CameraCalibration
  /cameras/<id>/depth          RawImage: 16UC1 millimetres when the camera sends millimetres, else 32FC1 metres
  /cameras/<id>/masks          RawImage 16UC1: the instance id of each pixel (0 background)
  /keypoints, /tracks          PointCloud in `world`: x, y, z float32 metres, instance uint32 (1..M)
  /plan/predicted              PointCloud in `world`: every step of the plan's predicted keypoints (step uint32)
  /arm/joint_states            JointStates: joint_1 … joint_7, rad and rad/s as measured
  /goal/image                  CompressedImage (JPEG)       /goal/calibration          CameraCalibration
  /errors, /safety             Log: error reports (WARNING), e-stops engaged (ERROR) and cleared (INFO)
Every message's timestamp and log time is its `stamp_ns` (capture time, ns since the Unix epoch).

The converter is pure (messages in, (topic, Foxglove message) out); `McapView` writes them into a recording
beside the project's own channels, `LiveView` hands them to a Foxglove WebSocket server.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterator

import numpy as np

from shared.messages import (ArmState, ErrorReport, Goal, InstanceMasks, KeypointSet, Message, Plan, RgbdFrame,
                             SafetyEvent, Track)
from shared.robot import description as gen3

log = logging.getLogger(__name__)

WORLD_FRAME = "world"
GOAL_FRAME = "camera_goal"
JPEG_QUALITY = 90
SDK_HINT = "the Foxglove view needs the foxglove-sdk package: pip install 'foxglove-sdk>=0.30'"


def import_foxglove():
    """The SDK, imported only where a Foxglove view is asked for, with a clear error when it is missing."""
    try:
        import foxglove
        import foxglove.messages
    except ImportError as exc:  # pragma: no cover - the project's environment has it
        raise RuntimeError(f"{SDK_HINT} ({exc})") from exc
    return foxglove


def camera_frame(camera_id: str) -> str:
    return f"camera_{camera_id}"


def urdf_parents(urdf_path: str | Path = gen3.URDF_PATH) -> dict[str, str]:
    """child link → parent link, for every joint of the URDF."""
    root = ET.parse(str(urdf_path)).getroot()
    return {j.find("child").get("link"): j.find("parent").get("link") for j in root.iter("joint")}


def _rotation_quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → quaternion (x, y, z, w), Foxglove's order."""
    from shared.core.rigid import quat_from_matrix

    w, x, y, z = quat_from_matrix(rot)
    return np.array([x, y, z, w])


class FoxgloveConverter:
    """Turns decoded bus messages into Foxglove messages. `arm_base_xyz_m` / `arm_base_rpy_rad`: where the
    arm's base_link sits in the world (the arm service's mount); `urdf_path`: the links drawn from ArmState."""

    def __init__(self, arm_base_xyz_m=gen3.DEFAULT_BASE_XYZ_M, arm_base_rpy_rad=gen3.DEFAULT_BASE_RPY_RAD,
                 urdf_path: str | Path = gen3.URDF_PATH, jpeg_quality: int = JPEG_QUALITY):
        from shared.robot.mount import ArmMount

        self.fg = import_foxglove().messages
        self.mount = ArmMount(tuple(arm_base_xyz_m), tuple(arm_base_rpy_rad))
        self.urdf_path = Path(urdf_path)
        self.jpeg_quality = int(jpeg_quality)
        self._kin = None
        self._parents: dict[str, str] | None = None
        self.counts: dict[str, int] = {}

    # -- pieces ---------------------------------------------------------------------------------------------
    def _stamp(self, stamp_ns: int):
        return self.fg.Timestamp(int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000)

    def _transform(self, stamp, parent: str, child: str, child_in_parent: np.ndarray):
        """child_in_parent (4, 4): the child frame's pose in the parent frame (parent ← child)."""
        fg = self.fg
        t = np.asarray(child_in_parent, float)
        q = _rotation_quat(t[:3, :3])
        return fg.FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                 translation=fg.Vector3(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3])),
                                 rotation=fg.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def _jpeg(self, stamp, frame_id: str, rgb: np.ndarray):
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(np.asarray(rgb)[..., ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"JPEG encoding of a {np.asarray(rgb).shape} image failed")
        return self.fg.CompressedImage(timestamp=stamp, frame_id=frame_id, data=buf.tobytes(), format="jpeg")

    def _calibration(self, stamp, frame_id: str, intrinsics: np.ndarray, height: int, width: int):
        k = np.asarray(intrinsics, float)
        p = np.zeros((3, 4))
        p[:, :3] = k
        return self.fg.CameraCalibration(timestamp=stamp, frame_id=frame_id, width=int(width), height=int(height),
                                         distortion_model="plumb_bob", D=[0.0] * 5, K=k.ravel().tolist(),
                                         R=np.eye(3).ravel().tolist(), P=p.ravel().tolist())

    def _raw(self, stamp, frame_id: str, image: np.ndarray, encoding: str):
        image = np.ascontiguousarray(image)
        h, w = image.shape[:2]
        return self.fg.RawImage(timestamp=stamp, frame_id=frame_id, width=w, height=h, encoding=encoding,
                                step=int(image.strides[0]), data=image.tobytes())

    def _cloud(self, stamp, points: np.ndarray, extra_name: str, extra: np.ndarray):
        """Points (N, 3) metres in the world with one uint32 field per point."""
        fg = self.fg
        pts = np.asarray(points, float).reshape(-1, 3)
        rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (extra_name, "<u4")])
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        rec[extra_name] = np.asarray(extra, np.int64).reshape(-1)
        num = fg.PackedElementFieldNumericType
        fields = [fg.PackedElementField(name=n, offset=4 * i, type=num.Float32) for i, n in enumerate("xyz")]
        fields.append(fg.PackedElementField(name=extra_name, offset=12, type=num.Uint32))
        return fg.PointCloud(timestamp=stamp, frame_id=WORLD_FRAME, pose=self._identity_pose(), point_stride=16,
                             fields=fields, data=rec.tobytes())

    def _identity_pose(self):
        fg = self.fg
        return fg.Pose(position=fg.Vector3(x=0.0, y=0.0, z=0.0), orientation=fg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    def _arm_transforms(self, stamp, q: np.ndarray) -> list:
        if self._kin is None:
            from shared.robot.kinematics import Gen3Kinematics

            self._kin = Gen3Kinematics(self.urdf_path, mount=self.mount)
            self._parents = urdf_parents(self.urdf_path)
        frames = self._kin.all_frames(q)  # every link's pose in the world
        out = [self._transform(stamp, WORLD_FRAME, "base_link", self.mount.base_to_world)]
        for child, parent in self._parents.items():
            if child in frames and parent in frames:
                out.append(self._transform(stamp, parent, child, np.linalg.solve(frames[parent], frames[child])))
        return out

    # -- messages -------------------------------------------------------------------------------------------
    def convert(self, msg: Message) -> Iterator[tuple[str, object]]:
        """(topic, Foxglove message) pairs for one bus message; nothing for types with no Foxglove view
        (heartbeats, feature maps, commands, pool statistics)."""
        fg = self.fg
        stamp = self._stamp(msg.stamp_ns)
        if isinstance(msg, RgbdFrame):
            cam, frame = msg.camera_id, camera_frame(msg.camera_id)
            h, w = msg.depth.shape
            pose = np.linalg.inv(np.asarray(msg.world_to_camera, float))  # the camera in the world
            yield "/tf", fg.FrameTransforms(transforms=[self._transform(stamp, WORLD_FRAME, frame, pose)])
            yield f"/cameras/{cam}/color", self._jpeg(stamp, frame, msg.color)
            yield f"/cameras/{cam}/calibration", self._calibration(stamp, frame, msg.intrinsics, h, w)
            if msg.depth.dtype == np.uint16 and abs(msg.depth_scale_m - 1e-3) < 1e-12:
                yield f"/cameras/{cam}/depth", self._raw(stamp, frame, msg.depth.astype("<u2"), "16UC1")
            else:
                yield f"/cameras/{cam}/depth", self._raw(stamp, frame, msg.depth_m().astype("<f4"), "32FC1")
        elif isinstance(msg, InstanceMasks):
            if msg.label_map is not None:
                ids = np.asarray(msg.label_map)
            else:  # channel k is instance_ids[k-1]
                ids = np.concatenate([[0], msg.instance_ids])[np.asarray(msg.probs).argmax(0)]
            if int(ids.max(initial=0)) > 0xFFFF:
                raise ValueError(f"instance ids up to {int(ids.max())} do not fit a 16-bit mask image")
            yield f"/cameras/{msg.camera_id}/masks", self._raw(stamp, camera_frame(msg.camera_id),
                                                               ids.astype("<u2"), "16UC1")
        elif isinstance(msg, KeypointSet):
            yield "/keypoints", self._cloud(stamp, msg.points, "instance", msg.instance)
        elif isinstance(msg, Track):
            yield "/tracks", self._cloud(stamp, msg.points, "instance", msg.instance)
        elif isinstance(msg, Plan):
            if msg.predicted_points is not None and len(msg.predicted_points):
                pred = np.asarray(msg.predicted_points, float)  # (T, N, 3)
                steps = np.repeat(np.arange(pred.shape[0]), pred.shape[1])
                yield "/plan/predicted", self._cloud(stamp, pred.reshape(-1, 3), "step", steps)
        elif isinstance(msg, ArmState):
            q = np.asarray(msg.joint_positions, float)
            dq = np.asarray(msg.joint_velocities, float)
            yield "/arm/joint_states", fg.JointStates(timestamp=stamp, joints=[
                fg.JointState(name=n, position=float(a), velocity=float(v)) for n, a, v in zip(gen3.JOINT_NAMES, q, dq)])
            yield "/tf", fg.FrameTransforms(transforms=self._arm_transforms(stamp, q))
        elif isinstance(msg, Goal):
            h, w = msg.image.shape[:2]
            pose = np.linalg.inv(np.asarray(msg.world_to_camera, float))
            yield "/tf", fg.FrameTransforms(transforms=[self._transform(stamp, WORLD_FRAME, GOAL_FRAME, pose)])
            yield "/goal/image", self._jpeg(stamp, GOAL_FRAME, msg.image)
            yield "/goal/calibration", self._calibration(stamp, GOAL_FRAME, msg.intrinsics, h, w)
        elif isinstance(msg, ErrorReport):
            yield "/errors", fg.Log(timestamp=stamp, level=fg.LogLevel.Warning, name=msg.source or "?",
                                    message=f"on {msg.key}: {msg.message}")
        elif isinstance(msg, SafetyEvent):
            level = fg.LogLevel.Error if msg.event == "estop_engaged" else fg.LogLevel.Info
            yield "/safety", fg.Log(timestamp=stamp, level=level, name=msg.source or msg.arm_id,
                                    message=f"{msg.arm_id} {msg.event}: {msg.reason}")

    def messages(self, msg: Message) -> list[tuple[str, object]]:
        out = list(self.convert(msg))
        for topic, _ in out:
            self.counts[topic] = self.counts.get(topic, 0) + 1
        return out


class McapView:
    """Writes the Foxglove topics of each bus sample into a `RecordingWriter`, beside its project channel."""

    def __init__(self, writer, converter: FoxgloveConverter | None = None):
        self.writer = writer
        self.converter = converter or FoxgloveConverter()

    def write(self, msg: Message, log_time_ns: int | None = None) -> int:
        """Foxglove messages written for `msg`, each at its capture stamp (`log_time_ns` when it has none)."""
        t = msg.stamp_ns or log_time_ns or 0
        n = 0
        for topic, fmsg in self.converter.messages(msg):
            s = fmsg.get_schema()
            self.writer.write_view(topic, (s.name, s.encoding, bytes(s.data)), fmsg.encode(), t)
            n += 1
        return n


def export(recording: str | Path, out: str | Path, arm_base_xyz_m=gen3.DEFAULT_BASE_XYZ_M,
           arm_base_rpy_rad=gen3.DEFAULT_BASE_RPY_RAD, progress: bool = False) -> dict[str, int]:
    """A copy of `recording` (every project sample byte for byte, with its times) plus the Foxglove topics, in
    one indexed MCAP file at `out`. Returns messages written per Foxglove topic, and `project` / `undecodable`."""
    from shared.codec import decode
    from shared.files import atomic_write
    from shared.messages import MessageError
    from shared.recording.mcapio import RecordingWriter, WriterConfig, read_recording
    from shared.recording.replay import count

    if Path(out).resolve() == Path(recording).resolve():
        raise ValueError(f"the export must go to a new file, not over {recording}")
    conv = FoxgloveConverter(arm_base_xyz_m, arm_base_rpy_rad)
    total = count(recording)
    project = bad = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="msg", desc=f"export {Path(recording).name}")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as tmp:
        w = RecordingWriter(tmp, WriterConfig(fsync=False))
        view = McapView(w, conv)
        for s in read_recording(recording):
            w.write(s.key, s.payload, s.log_time_ns)
            project += 1
            if bar is not None:
                bar.update(1)
            try:
                msg = decode(s.payload)
            except MessageError as exc:
                bad += 1
                log.warning("%s: not shown in the Foxglove view: %s", s.key, exc)
                continue
            view.write(msg, s.log_time_ns)
        w.close()
    if bar is not None:
        bar.close()
    return {**conv.counts, "project": project, **({"undecodable": bad} if bad else {})}


class LiveView:
    """A Foxglove WebSocket server (read-only: no client publishing, parameters or services) showing what
    `log(key, msg, arrival_ns)` is given; the viewer service feeds it from the bus."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, converter: FoxgloveConverter | None = None,
                 name: str = "d3fields"):
        foxglove = import_foxglove()
        self._fg = foxglove
        self.context = foxglove.Context()
        self.converter = converter or FoxgloveConverter()
        self.server = foxglove.start_server(name=name, host=host, port=port, capabilities=[],
                                            context=self.context)
        self.port = self.server.port
        self._channels: dict[str, object] = {}
        self.counts = self.converter.counts

    def log(self, key: str, msg: Message, arrival_ns: int | None = None) -> None:
        for topic, fmsg in self.converter.messages(msg):
            ch = self._channels.get(topic)
            if ch is None:
                s = fmsg.get_schema()
                ch = self._channels[topic] = self._fg.Channel(topic, schema=s, message_encoding=s.encoding,
                                                              context=self.context)
            ch.log(fmsg.encode(), log_time=int(msg.stamp_ns or arrival_ns or 0))

    def flush(self) -> None:
        """Nothing is buffered here: each message goes to the connected clients as it is logged."""

    def close(self) -> None:
        self.server.stop()
