"""The `realsense` camera backend: Intel RealSense cameras through pyrealsense2 (imported lazily).

Config (`backend:` of the camera service):

    type: realsense
    width: 640            # colour and depth stream size, pixels
    height: 480
    fps: 30
    timeout_ms: 5000      # a live camera sending nothing for this long is an error
    cameras:
      - id: "0"                       # the camera id frames are published under
        serial: "123456789012"        # the device's serial number; omitted = the only connected device
        calibration: calib/cam0.yaml  # world→camera (shared/drivers/calibration.py)
      - id: "1"
        bag: recordings/cam1.bag      # play back a recording (.bag, or .db3 from newer SDKs) instead
        calibration: calib/cam1.npy

Each camera runs its own pipeline with a colour stream (RGB8) and a depth stream (Z16); depth is aligned to
the colour stream (rs.align), scaled to metres by the depth sensor's depth scale, and the intrinsics are
those of the colour stream profile (fx, fy, cx, cy in pixels). Fusion assumes a pinhole camera: when the
colour stream reports a Brown-Conrady distortion (brown_conrady, modified_brown_conrady or
inverse_brown_conrady, what D400 colour streams report) with a non-zero coefficient, colour and aligned depth
are resampled onto the pinhole image of the same intrinsics (shared/drivers/distortion.py: bilinear for
colour, nearest for depth); with zero coefficients, or model `none`, frames pass unchanged; any other model
(fisheye: ftheta, kannala_brandt4) is refused at start, naming it. A recording is played once, not in real
time, so every recorded frame is read in order; the backend ends when any recording ends.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.drivers.calibration import load_world_to_camera
from shared.drivers.camera_base import CameraBackend, CameraFrame, CameraUnavailable, check_cameras, import_sdk
from shared.drivers.distortion import PinholeRemap, UnsupportedDistortion

log = logging.getLogger("d3f.camera.realsense")

SDK_HINT = "the realsense camera backend needs pyrealsense2: `pip install pyrealsense2`"


# rs.distortion members by the names shared.drivers.distortion uses (the SDK's own names).
DISTORTION_NAMES = ("none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady", "ftheta",
                    "kannala_brandt4")


def distortion_name(rs, model) -> str:
    """The name of an rs.distortion value (`str(model)` for one this list does not know)."""
    for name in DISTORTION_NAMES:
        member = getattr(rs.distortion, name, None)
        if member is not None and model == member:
            return name
    return str(model)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The (3, 3) float64 pinhole matrix, in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


@dataclass
class _Stream:
    """One open camera: its pipeline, the aligner to colour, and what every frame of it carries."""

    camera_id: str
    pipeline: object
    align: object
    depth_scale: float  # metres per depth unit
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    playback: bool
    pinhole: PinholeRemap  # the colour stream's distortion undone (identity when there is none)


def _check_size(width, height, fps):
    if int(width) <= 0 or int(height) <= 0 or int(fps) <= 0:
        raise ValueError(f"width, height and fps must be positive, got {width}×{height} at {fps}")


class RealSenseCamera(CameraBackend):
    """Frame sets from one or more RealSense cameras (live by serial number, or recordings played back)."""

    def __init__(self, cameras: list, width: int = 640, height: int = 480, fps: int = 30,
                 timeout_ms: int = 5000):
        _check_size(width, height, fps)
        if int(timeout_ms) <= 0:
            raise ValueError(f"timeout_ms must be positive, got {timeout_ms}")
        specs = check_cameras(cameras)
        for cam in specs:
            if "mxid" in cam:
                raise ValueError(f"camera {cam['id']!r}: mxid is an oak key; realsense cameras use serial or bag")
            if cam.get("serial") and cam.get("bag"):
                raise ValueError(f"camera {cam['id']!r}: give serial or bag, not both")
        extrinsics = {c["id"]: load_world_to_camera(c["calibration"]) for c in specs}
        self.width, self.height, self.fps, self.timeout_ms = int(width), int(height), int(fps), int(timeout_ms)
        self.rs = import_sdk("pyrealsense2", SDK_HINT)
        self.streams: list[_Stream] = []
        try:
            for cam in specs:
                self.streams.append(self._open(cam, extrinsics[cam["id"]]))
        except Exception:
            self.close()
            raise

    def _open(self, cam: dict, world_to_camera: np.ndarray) -> _Stream:
        rs = self.rs
        config = rs.config()
        bag = cam.get("bag")
        if bag:
            if not Path(bag).is_file():
                raise CameraUnavailable(f"camera {cam['id']!r}: recording {bag!r} not found")
            config.enable_device_from_file(str(bag), repeat_playback=False)
            config.enable_stream(rs.stream.color)
            config.enable_stream(rs.stream.depth)
            what = f"recording {bag}"
        else:
            serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            serial = cam.get("serial")
            if serial is None:
                if len(serials) != 1:
                    raise CameraUnavailable(
                        f"camera {cam['id']!r}: no serial given and {len(serials)} RealSense devices are "
                        f"connected ({serials}); name one with `serial`")
                serial = serials[0]
            serial = str(serial)
            if serial not in serials:
                raise CameraUnavailable(f"camera {cam['id']!r}: no RealSense device with serial {serial} "
                                        f"(connected: {serials or 'none'})")
            config.enable_device(serial)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            what = f"serial {serial}"
        pipeline = rs.pipeline()
        profile = pipeline.start(config)
        try:
            device = profile.get_device()
            if bag:
                device.as_playback().set_real_time(False)
            depth_scale = float(device.first_depth_sensor().get_depth_scale())
            if not (depth_scale > 0):
                raise CameraUnavailable(f"camera {cam['id']!r}: depth scale {depth_scale} is not positive")
            ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            k = intrinsics_matrix(ci.fx, ci.fy, ci.ppx, ci.ppy)
            model = distortion_name(rs, ci.model)
            try:
                pinhole = PinholeRemap(model, ci.coeffs, k, ci.width, ci.height, f"camera {cam['id']!r} colour stream")
            except UnsupportedDistortion as exc:
                raise CameraUnavailable(str(exc)) from None
        except Exception:
            pipeline.stop()
            raise
        log.info("realsense camera %s: %s, %dx%d colour, depth scale %.6g m/unit, distortion %s%s", cam["id"], what,
                 ci.width, ci.height, depth_scale, model,
                 "" if pinhole.identity else f" {pinhole.coeffs.tolist()} (undistorted to pinhole)")
        return _Stream(cam["id"], pipeline, rs.align(rs.stream.color), depth_scale, k, world_to_camera, bool(bag),
                       pinhole)

    def read(self, s: _Stream):
        """One aligned frame of stream `s` as a CameraFrame, or None when its recording has ended."""
        if s.playback:
            ok, frames = s.pipeline.try_wait_for_frames(self.timeout_ms)
            if not ok:
                return None
        else:
            try:
                frames = s.pipeline.wait_for_frames(self.timeout_ms)
            except RuntimeError as exc:
                raise CameraUnavailable(f"camera {s.camera_id!r}: no frames within {self.timeout_ms} ms ({exc})") from None
        aligned = s.align.process(frames)
        color_frame, depth_frame = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color_frame or not depth_frame:
            raise CameraUnavailable(f"camera {s.camera_id!r}: a frame set without colour or depth")
        color = np.array(np.asanyarray(color_frame.get_data()), dtype=np.uint8, copy=True)
        depth_units = np.asanyarray(depth_frame.get_data())
        if color.ndim != 3 or color.shape[2] != 3 or depth_units.shape != color.shape[:2]:
            raise CameraUnavailable(f"camera {s.camera_id!r}: colour {color.shape} and aligned depth "
                                    f"{depth_units.shape} disagree")
        if color.shape[:2] != s.pinhole.size and not s.pinhole.identity:
            raise CameraUnavailable(f"camera {s.camera_id!r}: a {color.shape[1]}x{color.shape[0]} frame from a "
                                    f"{s.pinhole.size[1]}x{s.pinhole.size[0]} stream")
        color = s.pinhole.color(color)
        depth_units = s.pinhole.depth(np.ascontiguousarray(depth_units))
        depth_m = depth_units.astype(np.float32) * np.float32(s.depth_scale)
        return CameraFrame(s.camera_id, color, depth_m, s.intrinsics.copy(), s.world_to_camera.copy())

    def frame_sets(self):
        while True:
            frames = [self.read(s) for s in self.streams]
            if any(f is None for f in frames):
                log.info("realsense: a recording ended")
                return
            yield frames

    def close(self) -> None:
        for s in getattr(self, "streams", []):
            try:
                s.pipeline.stop()
            except Exception as exc:  # already stopped
                log.debug("realsense camera %s: stop: %s", s.camera_id, exc)
        self.streams = []
