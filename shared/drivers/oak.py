"""The `oak` camera backend: Luxonis OAK-D cameras through depthai (API v2, imported lazily).

Config (`backend:` of the camera service):

    type: oak
    resolution: 1080p     # colour sensor mode: 1080p, 4k or 12mp
    isp_scale: [1, 3]     # colour output = sensor size × 1/3 (1080p → 640×360), pixels
    mono_resolution: 400p # stereo pair: 400p, 480p, 720p or 800p
    fps: 15
    timeout_ms: 5000      # no frame for this long is an error
    max_skew_ms: 0        # colour/depth pairing tolerance; 0 = half a frame period
    cameras:
      - id: "0"
        mxid: "14442C10D13EABCE00"  # the device's MxId; omitted = the only connected device
        calibration: calib/cam0.yaml  # world→camera (shared/drivers/calibration.py)

Each device runs a pipeline with the colour camera (RGB, interleaved, at the ISP output size) and stereo depth
from the mono pair, aligned to the colour socket and resized to the colour size on the device. Depth (mm)
becomes metres; the intrinsics are the factory calibration of the colour socket at the output size.
Colour and depth are paired by their device timestamps within `max_skew_ms`.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from shared.drivers.calibration import load_world_to_camera
from shared.drivers.camera_base import CameraBackend, CameraFrame, CameraUnavailable, check_cameras, import_sdk

log = logging.getLogger("d3f.camera.oak")

SDK_HINT = "the oak camera backend needs depthai with its v2 API: `pip install 'depthai<3'`"
COLOR_RESOLUTIONS = {"1080p": "THE_1080_P", "4k": "THE_4_K", "12mp": "THE_12_MP"}
MONO_RESOLUTIONS = {"400p": "THE_400_P", "480p": "THE_480_P", "720p": "THE_720_P", "800p": "THE_800_P"}
MM_TO_M = np.float32(0.001)
POLL_S = 0.002  # queue polling period, seconds


class _Device:
    def __init__(self, camera_id, device, color_queue, depth_queue, intrinsics, world_to_camera, size):
        self.camera_id = camera_id
        self.device = device
        self.color_queue = color_queue
        self.depth_queue = depth_queue
        self.intrinsics = intrinsics
        self.world_to_camera = world_to_camera
        self.size = size  # (width, height) pixels


class OakCamera(CameraBackend):
    """Frame sets from one or more OAK devices, each chosen by MxId."""

    def __init__(self, cameras: list, resolution: str = "1080p", isp_scale=(1, 3), mono_resolution: str = "400p",
                 fps: float = 15.0, timeout_ms: int = 5000, max_skew_ms: float = 0.0):
        specs = check_cameras(cameras)
        for cam in specs:
            if "serial" in cam or "bag" in cam:
                raise ValueError(f"camera {cam['id']!r}: serial/bag are realsense keys; oak devices use mxid")
        if resolution not in COLOR_RESOLUTIONS:
            raise ValueError(f"resolution {resolution!r} unknown; one of {sorted(COLOR_RESOLUTIONS)}")
        if mono_resolution not in MONO_RESOLUTIONS:
            raise ValueError(f"mono_resolution {mono_resolution!r} unknown; one of {sorted(MONO_RESOLUTIONS)}")
        if (not isinstance(isp_scale, (list, tuple)) or len(isp_scale) != 2
                or not all(isinstance(v, int) and v > 0 for v in isp_scale) or isp_scale[0] > isp_scale[1]):
            raise ValueError(f"isp_scale must be [numerator, denominator] with 0 < num ≤ den, got {isp_scale!r}")
        if fps <= 0 or timeout_ms <= 0 or max_skew_ms < 0:
            raise ValueError(f"fps and timeout_ms must be positive and max_skew_ms ≥ 0 "
                             f"(got {fps}, {timeout_ms}, {max_skew_ms})")
        extrinsics = {c["id"]: load_world_to_camera(c["calibration"]) for c in specs}
        self.resolution, self.isp_scale, self.mono_resolution = resolution, tuple(isp_scale), mono_resolution
        self.fps, self.timeout_s = float(fps), timeout_ms / 1000.0
        self.max_skew_s = (max_skew_ms / 1000.0) if max_skew_ms else 0.5 / self.fps
        self.dai = import_sdk("depthai", SDK_HINT)
        version = str(getattr(self.dai, "__version__", ""))
        if version.split(".")[0].isdigit() and int(version.split(".")[0]) >= 3:
            raise ImportError(f"depthai {version} is installed; {SDK_HINT}")
        self.devices: list[_Device] = []
        try:
            for cam in specs:
                self.devices.append(self._open(cam, extrinsics[cam["id"]]))
        except Exception:
            self.close()
            raise

    def _pipeline(self):
        """The device pipeline and the colour output size (width, height) in pixels."""
        dai = self.dai
        pipeline = dai.Pipeline()
        color = pipeline.create(dai.node.ColorCamera)
        color.setBoardSocket(dai.CameraBoardSocket.RGB)
        color.setResolution(getattr(dai.ColorCameraProperties.SensorResolution, COLOR_RESOLUTIONS[self.resolution]))
        color.setIspScale(*self.isp_scale)
        width, height = color.getIspSize()
        color.setPreviewSize(width, height)  # the whole ISP frame: no crop, no resize
        color.setInterleaved(True)
        color.setColorOrder(dai.ColorCameraProperties.ColorOrder.RGB)
        color.setFps(self.fps)
        mono_mode = getattr(dai.MonoCameraProperties.SensorResolution, MONO_RESOLUTIONS[self.mono_resolution])
        monos = []
        for socket in (dai.CameraBoardSocket.LEFT, dai.CameraBoardSocket.RIGHT):
            mono = pipeline.create(dai.node.MonoCamera)
            mono.setBoardSocket(socket)
            mono.setResolution(mono_mode)
            mono.setFps(self.fps)
            monos.append(mono)
        stereo = pipeline.create(dai.node.StereoDepth)
        stereo.setDefaultProfilePreset(dai.node.StereoDepth.PresetMode.HIGH_DENSITY)
        stereo.setLeftRightCheck(True)
        stereo.setDepthAlign(dai.CameraBoardSocket.RGB)
        stereo.setOutputSize(width, height)
        monos[0].out.link(stereo.left)
        monos[1].out.link(stereo.right)
        for name, output in (("rgb", color.preview), ("depth", stereo.depth)):
            xout = pipeline.create(dai.node.XLinkOut)
            xout.setStreamName(name)
            output.link(xout.input)
        return pipeline, (int(width), int(height))

    def _find(self, cam: dict):
        dai = self.dai
        available = [info.getMxId() for info in dai.Device.getAllAvailableDevices()]
        mxid = cam.get("mxid")
        if mxid is None:
            if len(available) != 1:
                raise CameraUnavailable(f"camera {cam['id']!r}: no mxid given and {len(available)} OAK devices "
                                        f"are available ({available}); name one with `mxid`")
            mxid = available[0]
        found, info = dai.Device.getDeviceByMxId(str(mxid))
        if not found:
            raise CameraUnavailable(f"camera {cam['id']!r}: no OAK device with MxId {mxid} "
                                    f"(available: {available or 'none'})")
        return str(mxid), info

    def _open(self, cam: dict, world_to_camera: np.ndarray) -> _Device:
        mxid, info = self._find(cam)
        pipeline, (width, height) = self._pipeline()
        device = self.dai.Device(pipeline, info)
        try:
            calib = device.readCalibration()
            k = np.array(calib.getCameraIntrinsics(self.dai.CameraBoardSocket.RGB, width, height), dtype=np.float64)
            if k.shape != (3, 3):
                raise CameraUnavailable(f"camera {cam['id']!r}: factory intrinsics of shape {k.shape}, not 3×3")
            color_q = device.getOutputQueue(name="rgb", maxSize=4, blocking=False)
            depth_q = device.getOutputQueue(name="depth", maxSize=4, blocking=False)
        except Exception:
            device.close()
            raise
        log.info("oak camera %s: MxId %s, %dx%d colour with aligned depth at %.3g fps", cam["id"], mxid, width,
                 height, self.fps)
        return _Device(cam["id"], device, color_q, depth_q, k, world_to_camera, (width, height))

    def _get(self, d: _Device, queue, what: str):
        """The next frame of `queue` (polled with tryGet), or CameraUnavailable after timeout_s."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            frame = queue.tryGet()
            if frame is not None:
                return frame
            if time.monotonic() > deadline:
                raise CameraUnavailable(f"camera {d.camera_id!r}: no {what} frame within {self.timeout_s:.3g} s")
            time.sleep(POLL_S)

    def read(self, d: _Device) -> CameraFrame:
        """One colour frame and the depth frame nearest it in device time (within max_skew_s)."""
        color = self._get(d, d.color_queue, "colour")
        depth = self._get(d, d.depth_queue, "depth")
        for _ in range(16):  # advance the older stream until the two stamps agree
            skew = (color.getTimestamp() - depth.getTimestamp()).total_seconds()
            if abs(skew) <= self.max_skew_s:
                break
            if skew > 0:
                depth = self._get(d, d.depth_queue, "depth")
            else:
                color = self._get(d, d.color_queue, "colour")
        else:
            raise CameraUnavailable(f"camera {d.camera_id!r}: colour and depth stamps never within "
                                    f"{self.max_skew_s * 1000:.3g} ms")
        width, height = d.size
        for f, what in ((color, "colour"), (depth, "depth")):
            if (f.getWidth(), f.getHeight()) != (width, height):
                raise CameraUnavailable(f"camera {d.camera_id!r}: {what} frame {f.getWidth()}×{f.getHeight()}, "
                                        f"expected {width}×{height} (depth must be aligned to colour)")
        rgb = np.array(np.asarray(color.getData(), dtype=np.uint8).reshape(height, width, 3), copy=True)
        depth_mm = np.asarray(depth.getData(), dtype=np.uint8).view(np.uint16).reshape(height, width)
        return CameraFrame(d.camera_id, rgb, depth_mm.astype(np.float32) * MM_TO_M, d.intrinsics.copy(),
                           d.world_to_camera.copy())

    def frame_sets(self):
        while True:
            yield [self.read(d) for d in self.devices]

    def close(self) -> None:
        for d in getattr(self, "devices", []):
            try:
                d.device.close()
            except Exception as exc:
                log.debug("oak camera %s: close: %s", d.camera_id, exc)
        self.devices = []

