"""The realsense and oak camera backends against strict test doubles of their SDKs (tests/fake_cameras), the
calibration files they read, and, where pyrealsense2 is installed, a recording written by its software
device and played back through the backend."""

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.drivers.calibration import CalibrationError, load_world_to_camera
from shared.drivers.camera import make_backend
from shared.drivers.camera_base import CameraUnavailable

FAKE_DIR = Path(__file__).parent / "fake_cameras"
POSE = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.8], [0.0, 0.0, 0.0, 1.0]])


def _forget(name):
    for mod in list(sys.modules):
        if mod == name or mod.startswith(name + "."):
            del sys.modules[mod]


@pytest.fixture
def fake_rs(monkeypatch):
    monkeypatch.syspath_prepend(str(FAKE_DIR))
    _forget("pyrealsense2")
    rs = importlib.import_module("pyrealsense2")
    assert rs.__file__.startswith(str(FAKE_DIR))
    yield rs
    _forget("pyrealsense2")


@pytest.fixture
def fake_dai(monkeypatch):
    monkeypatch.syspath_prepend(str(FAKE_DIR))
    _forget("depthai")
    dai = importlib.import_module("depthai")
    assert dai.__file__.startswith(str(FAKE_DIR))
    yield dai
    _forget("depthai")


@pytest.fixture
def calib(tmp_path):
    path = tmp_path / "cam.yaml"
    path.write_text("world_to_camera:\n" + "".join(f"  - {row.tolist()}\n" for row in POSE))
    return str(path)


# -- calibration files ---------------------------------------------------------------------------------------

def test_calibration_formats(tmp_path, calib):
    np.testing.assert_array_equal(load_world_to_camera(calib), POSE)
    np.save(tmp_path / "cam.npy", POSE)
    np.testing.assert_array_equal(load_world_to_camera(tmp_path / "cam.npy"), POSE)
    (tmp_path / "cam.json").write_text(json.dumps({"world_to_camera": POSE.tolist(), "note": "ignored"}))
    np.testing.assert_array_equal(load_world_to_camera(tmp_path / "cam.json"), POSE)


@pytest.mark.parametrize("content, match", [
    ("world_to_camera: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "4×4"),
    ("world_to_camera: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "rotation"),
    ("world_to_camera: [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "rotation"),
    ("world_to_camera: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]", "bottom row"),
    ("world_to_camera: [[1, 0, 0, .nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "non-finite"),
    ("world_to_camera: [[1, 0, 0, 500], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "beyond"),
    ("pose: [[1, 0, 0, 0]]", "world_to_camera"),
    ("world_to_camera: [[1, 0", "cannot read"),
    ("world_to_camera: [[a, b, c, d], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "not numeric"),
])
def test_calibration_errors(tmp_path, content, match):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    with pytest.raises(CalibrationError, match=match):
        load_world_to_camera(path)


def test_calibration_missing_and_unknown_format(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_world_to_camera(tmp_path / "nope.yaml")
    (tmp_path / "cam.txt").write_text("1 0 0 0")
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_world_to_camera(tmp_path / "cam.txt")


# -- realsense ------------------------------------------------------------------------------------------------

def _rs_camera(rs, serial="111", n=2, scale=0.00025):
    colors = [np.full((48, 64, 3), 10 * (i + 1), np.uint8) for i in range(n)]
    depths = [np.full((24, 32), 4000 * (i + 1), np.uint16) for i in range(n)]  # half resolution: must be aligned
    return rs.FakeCamera(serial, colors, depths, depth_scale=scale, intrinsics=(50.0, 51.0, 31.5, 23.5))


def test_realsense_live_by_serial(fake_rs, calib):
    fake_rs.DEVICES[:] = [_rs_camera(fake_rs, "999"), _rs_camera(fake_rs, "111")]
    fake_rs.CALLS.clear()
    cam = make_backend({"type": "realsense", "width": 64, "height": 48, "fps": 30,
                        "cameras": [{"id": "wrist", "serial": "111", "calibration": calib}]})
    sets = cam.frame_sets()
    (f,) = next(sets)
    assert f.camera_id == "wrist" and f.color.shape == (48, 64, 3) and f.color.dtype == np.uint8
    assert f.depth_m.shape == (48, 64) and f.depth_m.dtype == np.float32
    np.testing.assert_allclose(f.depth_m, 4000 * 0.00025)  # 1.0 m: units × depth scale
    np.testing.assert_allclose(f.intrinsics, [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    np.testing.assert_array_equal(f.world_to_camera, POSE)
    assert next(sets)[0].depth_m[0, 0] == pytest.approx(2.0)
    start = fake_rs.CALLS[0]
    assert start[0] == "start" and start[1] == "111"
    assert start[3][fake_rs.stream.color] == (64, 48, fake_rs.format.rgb8, 30)
    assert start[3][fake_rs.stream.depth] == (64, 48, fake_rs.format.z16, 30)
    with pytest.raises(CameraUnavailable, match="no frames within"):
        next(sets)  # the camera stopped sending
    cam.close()
    assert fake_rs.CALLS[-1] == ("stop",)


def test_realsense_playback_reads_every_frame_then_ends(fake_rs, calib, tmp_path):
    bag = tmp_path / "rec.bag"
    bag.write_bytes(b"")
    fake_rs.DEVICES[:] = []
    fake_rs.RECORDINGS.clear()
    fake_rs.RECORDINGS[str(bag)] = _rs_camera(fake_rs, n=3, scale=0.001)
    fake_rs.CALLS.clear()
    cam = make_backend({"type": "realsense", "cameras": [{"id": "0", "bag": str(bag), "calibration": calib}]})
    sets = list(cam.frame_sets())
    assert [s[0].depth_m[5, 5] for s in sets] == pytest.approx([4.0, 8.0, 12.0])
    assert [s[0].color[0, 0, 0] for s in sets] == [10, 20, 30]
    assert fake_rs.CALLS[0][2] is False  # repeat off
    assert ("set_real_time", False) in fake_rs.CALLS
    cam.close()


def test_realsense_config_errors(fake_rs, calib, tmp_path):
    fake_rs.DEVICES[:] = []
    with pytest.raises(ValueError, match="non-empty list"):
        make_backend({"type": "realsense", "cameras": []})
    with pytest.raises(ValueError, match="calibration"):
        make_backend({"type": "realsense", "cameras": [{"id": "0", "serial": "1"}]})
    with pytest.raises(ValueError, match="not both"):
        make_backend({"type": "realsense", "cameras": [{"serial": "1", "bag": "x.bag", "calibration": calib}]})
    with pytest.raises(ValueError, match="unknown keys"):
        make_backend({"type": "realsense", "cameras": [{"serail": "1", "calibration": calib}]})
    with pytest.raises(ValueError, match="repeated"):
        make_backend({"type": "realsense", "cameras": [{"id": "a", "calibration": calib}] * 2})
    with pytest.raises(ValueError, match="positive"):
        make_backend({"type": "realsense", "width": 0, "cameras": [{"calibration": calib}]})
    with pytest.raises(ValueError, match="bad parameters"):
        make_backend({"type": "realsense", "exposure": 3, "cameras": [{"calibration": calib}]})
    with pytest.raises(CameraUnavailable, match="recording .* not found"):
        make_backend({"type": "realsense", "cameras": [{"bag": str(tmp_path / "no.bag"), "calibration": calib}]})


def test_realsense_no_device(fake_rs, calib):
    fake_rs.DEVICES[:] = []
    with pytest.raises(CameraUnavailable, match="serial 123.*connected: none"):
        make_backend({"type": "realsense", "cameras": [{"serial": "123", "calibration": calib}]})
    with pytest.raises(CameraUnavailable, match="0 RealSense devices"):
        make_backend({"type": "realsense", "cameras": [{"calibration": calib}]})
    fake_rs.DEVICES[:] = [_rs_camera(fake_rs, "555")]
    with pytest.raises(CameraUnavailable, match=r"serial 123 \(connected: \['555'\]\)"):
        make_backend({"type": "realsense", "cameras": [{"serial": 123, "calibration": calib}]})
    cam = make_backend({"type": "realsense", "width": 64, "height": 48, "cameras": [{"calibration": calib}]})
    assert next(cam.frame_sets())[0].camera_id == "0"  # the only device, id from its position
    cam.close()


# The colour stream's lens distortion: undone onto the pinhole image of the same intrinsics.
DIST_K = (120.0, 121.0, 79.5, 59.5)  # fx, fy, ppx, ppy of a 160×120 stream
DIST_COEFFS = (-0.3, 0.1, 0.002, -0.003, 0.0)  # k1, k2, p1, p2, k3: several pixels of bend near the border
# A straight line of dots in the pinhole image, away from the principal point (a line through it stays straight).
DOTS = np.stack([np.linspace(24.0, 136.0, 9), np.linspace(20.0, 30.0, 9)], axis=1)


def _pinhole_of_distorted_pixels(model: str) -> np.ndarray:
    """(H, W, 2): where each pixel of the distorted image looks in the pinhole image, written from the SDK's
    definitions independently of the backend: inverse_brown_conrady maps distorted → pinhole by the
    Brown-Conrady formula; brown_conrady is OpenCV's model (inverted here by OpenCV)."""
    import cv2

    fx, fy, cx, cy = DIST_K
    v, u = np.mgrid[0:120, 0:160].astype(np.float64)
    if model == "inverse_brown_conrady":
        k1, k2, p1, p2, k3 = DIST_COEFFS
        x, y = (u - cx) / fx, (v - cy) / fy
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        xu = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yu = y * f + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xu * fx + cx, yu * fy + cy], axis=-1)
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, k, np.array(DIST_COEFFS), R=None, P=k, criteria=crit)
    return out.reshape(120, 160, 2)


def _dots_image(where: np.ndarray) -> np.ndarray:
    """Bright Gaussian dots (σ 1.2 px) at DOTS, seen through `where` (per pixel, its pinhole position)."""
    d2 = ((where[:, :, None, :] - DOTS[None, None]) ** 2).sum(-1)
    img = np.clip(255 * np.exp(-d2 / (2 * 1.2 ** 2)).sum(-1), 0, 255).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, axis=2)


def _centroids(img: np.ndarray) -> np.ndarray:
    import cv2

    gray = img[:, :, 0].astype(np.float64)
    n, labels = cv2.connectedComponents((gray > 40).astype(np.uint8))
    v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    out = [[(u * gray)[labels == i].sum() / gray[labels == i].sum(), (v * gray)[labels == i].sum() / gray[labels == i].sum()]
           for i in range(1, n)]
    return np.array(sorted(out))


def _off_line(points: np.ndarray) -> float:
    """The largest distance of `points` from their least-squares line."""
    centred = points - points.mean(0)
    normal = np.linalg.svd(centred)[2][1]
    return float(np.abs(centred @ normal).max())


def _distorted_camera(rs, model: str, coeffs=DIST_COEFFS, serial="777"):
    color = _dots_image(_pinhole_of_distorted_pixels(model))
    depth = np.full((120, 160), 1000, np.uint16)
    depth[:, 80:] = 3000  # a step: nearest resampling keeps both values, never one in between
    return rs.FakeCamera(serial, [color], [depth], depth_scale=0.001, intrinsics=DIST_K, model=model,
                         coeffs=coeffs)


@pytest.mark.parametrize("model", ["inverse_brown_conrady", "brown_conrady"])
def test_realsense_distortion_is_undone_to_a_pinhole_image(fake_rs, calib, model):
    """A line of dots straight in the pinhole image and bent by the lens comes out straight, at the pinhole
    positions; depth is resampled with the same map, nearest (only values that were there)."""
    fake_rs.DEVICES[:] = [_distorted_camera(fake_rs, model)]
    raw = fake_rs.DEVICES[0].colors[0]
    seen = _centroids(raw)  # the control: through the lens the line is bent, the dots moved
    assert len(seen) == len(DOTS) and _off_line(seen) > 1.0 and np.abs(seen - DOTS).max() > 4.0, seen - DOTS
    cam = make_backend({"type": "realsense", "width": 160, "height": 120, "cameras": [{"calibration": calib}]})
    (f,) = next(cam.frame_sets())
    cam.close()
    got = _centroids(f.color)
    assert len(got) == len(DOTS)
    assert _off_line(got) < 0.5, got
    assert np.abs(got - DOTS).max() < 0.5, got - DOTS
    np.testing.assert_allclose(f.intrinsics, [[120.0, 0, 79.5], [0, 121.0, 59.5], [0, 0, 1]])
    near, far = np.array([1000, 3000], np.uint16).astype(np.float32) * np.float32(0.001)
    assert set(np.unique(f.depth_m).tolist()) <= {0.0, float(near), float(far)}
    inner = f.depth_m[20:100]  # the border may see past the distorted image's edge: no depth there (0)
    assert (inner[:, 20:60] == near).all() and (inner[:, 100:140] == far).all()


@pytest.mark.parametrize("model", ["inverse_brown_conrady", "brown_conrady", "modified_brown_conrady", "none"])
def test_realsense_zero_distortion_leaves_frames_bit_identical(fake_rs, calib, model):
    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 65535, (48, 64), dtype=np.uint16)
    coeffs = (0.1, 0.0, 0.0, 0.0, 0.0) if model == "none" else (0.0,) * 5  # `none`: coefficients mean nothing
    fake_rs.DEVICES[:] = [fake_rs.FakeCamera("1", [color], [depth], 0.001, (50.0, 51.0, 31.5, 23.5), model, coeffs)]
    cam = make_backend({"type": "realsense", "width": 64, "height": 48, "cameras": [{"calibration": calib}]})
    (f,) = next(cam.frame_sets())
    cam.close()
    np.testing.assert_array_equal(f.color, color)
    np.testing.assert_array_equal(f.depth_m, depth.astype(np.float32) * np.float32(0.001))


@pytest.mark.parametrize("model", ["kannala_brandt4", "ftheta"])
def test_realsense_unsupported_distortion_is_refused_naming_the_model(fake_rs, calib, model):
    """A fisheye model is not a pinhole even with zero coefficients: refused at start, the pipeline stopped."""
    fake_rs.DEVICES[:] = [_rs_camera(fake_rs)]
    fake_rs.DEVICES[0].model = getattr(fake_rs.distortion, model)
    fake_rs.CALLS.clear()
    with pytest.raises(CameraUnavailable, match=rf"camera '0' colour stream: distortion model '{model}'.*pinhole"):
        make_backend({"type": "realsense", "width": 64, "height": 48, "cameras": [{"calibration": calib}]})
    assert fake_rs.CALLS[-1] == ("stop",)


def test_modified_brown_conrady_without_tangential_terms_is_brown_conrady():
    from shared.drivers.distortion import PinholeRemap

    k = np.array([[120.0, 0, 79.5], [0, 121.0, 59.5], [0, 0, 1]])
    plain = PinholeRemap("brown_conrady", (-0.3, 0.1, 0, 0, 0.01), k, 160, 120)
    modified = PinholeRemap("modified_brown_conrady", (-0.3, 0.1, 0, 0, 0.01), k, 160, 120)
    assert np.abs(plain.map_x - modified.map_x).max() < 1e-3 and np.abs(plain.map_y - modified.map_y).max() < 1e-3
    tangential = PinholeRemap("modified_brown_conrady", (-0.3, 0.1, 0.01, 0, 0.01), k, 160, 120)
    assert np.abs(plain.map_x - tangential.map_x).max() > 0.1  # the tangential terms do count


def test_missing_sdks_name_the_package(monkeypatch, calib):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    monkeypatch.setitem(sys.modules, "depthai", None)
    with pytest.raises(ImportError, match=r"pyrealsense2.*pip install pyrealsense2"):
        make_backend({"type": "realsense", "cameras": [{"serial": "1", "calibration": calib}]})
    with pytest.raises(ImportError, match=r"depthai.*pip install 'depthai<3'"):
        make_backend({"type": "oak", "cameras": [{"mxid": "1", "calibration": calib}]})


def test_oak_refuses_depthai_v3(fake_dai, monkeypatch, calib):
    monkeypatch.setattr(fake_dai, "__version__", "3.1.0")
    with pytest.raises(ImportError, match=r"depthai 3.1.0 is installed.*v2 API"):
        make_backend({"type": "oak", "cameras": [{"mxid": "1", "calibration": calib}]})


# -- oak ------------------------------------------------------------------------------------------------------

def test_oak_aligned_depth_in_metres(fake_dai, calib):
    fake_dai.DEVICES[:] = [fake_dai.FakeOak("AAA"), fake_dai.FakeOak("BBB", depth_lag_s=0.0)]
    cam = make_backend({"type": "oak", "fps": 15, "isp_scale": [1, 3],
                        "cameras": [{"id": "top", "mxid": "BBB", "calibration": calib}]})
    sets = cam.frame_sets()
    (f,) = next(sets)
    assert f.camera_id == "top" and f.color.shape == (360, 640, 3) and f.depth_m.shape == (360, 640)
    assert f.depth_m.dtype == np.float32 and f.depth_m[0, 0] == pytest.approx(0.5)  # 500 mm
    np.testing.assert_allclose(f.intrinsics, [[1400 / 3, 0, 320], [0, 1401 / 3, 180], [0, 0, 1]])
    np.testing.assert_array_equal(f.world_to_camera, POSE)
    assert next(sets)[0].depth_m[0, 0] == pytest.approx(0.75)
    assert fake_dai.OPENED[-1].mxid == "BBB"
    cam.close()
    assert fake_dai.DEVICES[1].closed and not fake_dai.DEVICES[0].closed


def test_oak_pairs_colour_and_depth_by_device_time(fake_dai, calib):
    fake_dai.DEVICES[:] = [fake_dai.FakeOak("AAA", frames=4, fps=10.0, depth_lag_s=-0.1)]  # depth one frame early
    cam = make_backend({"type": "oak", "fps": 10, "timeout_ms": 100, "cameras": [{"calibration": calib}]})
    sets = cam.frame_sets()
    f = next(sets)[0]
    assert f.color[0, 0, 0] == 0 and f.depth_m[0, 0] == pytest.approx(0.75)  # depth frame 1 has colour 0's stamp
    with pytest.raises(CameraUnavailable, match="no depth frame within"):
        for _ in range(4):
            next(sets)
    cam.close()


def test_oak_no_device_and_config_errors(fake_dai, calib):
    fake_dai.DEVICES[:] = []
    with pytest.raises(CameraUnavailable, match="MxId 14442C.*available: none"):
        make_backend({"type": "oak", "cameras": [{"mxid": "14442C", "calibration": calib}]})
    with pytest.raises(CameraUnavailable, match="0 OAK devices"):
        make_backend({"type": "oak", "cameras": [{"calibration": calib}]})
    for bad, match in [({"resolution": "720p"}, "resolution"), ({"isp_scale": [3, 1]}, "isp_scale"),
                       ({"mono_resolution": "1080p"}, "mono_resolution"), ({"fps": 0}, "positive")]:
        with pytest.raises(ValueError, match=match):
            make_backend({"type": "oak", **bad, "cameras": [{"calibration": calib}]})
    with pytest.raises(ValueError, match="realsense keys"):
        make_backend({"type": "oak", "cameras": [{"serial": "1", "calibration": calib}]})
    with pytest.raises(CalibrationError, match="not found"):
        make_backend({"type": "oak", "cameras": [{"calibration": "/nonexistent/cam.yaml"}]})


def test_example_configs_load():
    from shared.drivers.camera import CameraServiceConfig
    from shared.config import load

    rs_cfg = load(CameraServiceConfig, "deploy/services/camera-realsense.yaml")
    assert rs_cfg.backend["type"] == "realsense" and rs_cfg.publish_masks is False
    oak_cfg = load(CameraServiceConfig, "deploy/services/camera-oak.yaml")
    assert oak_cfg.backend["type"] == "oak" and oak_cfg.backend["cameras"][0]["mxid"]


# -- a real pyrealsense2 recording (software device), where the SDK is installed ------------------------------

def _real_pyrealsense2():
    try:
        rs = importlib.import_module("pyrealsense2")
    except ImportError:
        return None
    return rs if hasattr(rs, "software_device") and not str(getattr(rs, "__file__", "")).startswith(str(FAKE_DIR)) else None


def _record(rs, path, frames, width=64, height=48):
    """Writes `frames` (colour uint8 RGB, depth uint16 mm) through a software device's recorder."""
    dev = rs.software_device()
    depth_s, color_s = dev.add_sensor("Depth"), dev.add_sensor("Color")

    def video(kind, uid, fmt, bpp):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = width, height, 50.0, 51.0, 31.5, 23.5
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, width, height, 30, bpp, fmt
        vs.intrinsics = intr
        return vs

    depth_p = depth_s.add_video_stream(video(rs.stream.depth, 0, rs.format.z16, 2))
    color_p = color_s.add_video_stream(video(rs.stream.color, 1, rs.format.rgb8, 3))
    depth_s.add_read_only_option(rs.option.depth_units, 0.001)
    same = rs.extrinsics()
    same.rotation, same.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    depth_p.register_extrinsics_to(color_p, same)
    recorder = rs.recorder(str(path), dev)
    depth_s.open(depth_p)
    color_s.open(color_p)
    sink = rs.frame_queue(16)
    depth_s.start(sink)
    color_s.start(sink)
    for n, (color, depth) in enumerate(frames):
        for sensor, profile, pixels, bpp in ((depth_s, depth_p, depth, 2), (color_s, color_p, color, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, width * bpp
            f.timestamp, f.domain, f.frame_number = n * 33.3, rs.timestamp_domain.hardware_clock, n
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
    for s in (depth_s, color_s):
        s.stop()
        s.close()
    del recorder


def test_realsense_plays_back_a_software_device_recording(tmp_path, calib):
    rs = _real_pyrealsense2()
    if rs is None:
        pytest.skip("pyrealsense2 (with its software device) is not installed")
    frames = [(np.full((48, 64, 3), 40 * (i + 1), np.uint8), np.full((48, 64), 1000 + 250 * i, np.uint16))
              for i in range(4)]
    for suffix in (".db3", ".bag"):  # newer SDKs record rosbag2 (.db3), older ones ROS1 bags
        path = tmp_path / f"rec{suffix}"
        try:
            _record(rs, path, frames)
            break
        except RuntimeError:
            continue
    else:
        pytest.skip("this pyrealsense2 could not record a software device")
    cam = make_backend({"type": "realsense", "timeout_ms": 1500,  # the wait that tells the recording ended
                        "cameras": [{"id": "0", "bag": str(path), "calibration": calib}]})
    sets = list(cam.frame_sets())
    cam.close()
    assert sets, "no frame read back from the recording"
    by_color = {}
    for (f,) in sets:
        assert f.color.shape == (48, 64, 3) and f.depth_m.shape == (48, 64) and f.depth_m.dtype == np.float32
        np.testing.assert_allclose(f.intrinsics, [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]], atol=1e-4)
        by_color[int(f.color[0, 0, 0])] = f.depth_m
    assert set(by_color) <= {40, 80, 120, 160}
    for color, depth in frames:
        if int(color[0, 0, 0]) in by_color:  # the SDK may drop a frame it cannot pair
            valid = by_color[int(color[0, 0, 0])]
            valid = valid[valid > 0]
            assert valid.size and np.allclose(valid, depth[0, 0] / 1000.0, atol=1e-3)


def test_camera_service_publishes_a_realsense_recording_over_zenoh(fake_rs, calib, tmp_path):
    """The service with the realsense backend playing a recording: every frame published with depth in
    metres, the colour intrinsics and the calibration's pose; the service ends with the recording."""
    import threading
    import time

    from services.camera.service import run
    from shared.drivers.camera import CameraServiceConfig
    from shared import keys
    from shared.bus import Bus
    from shared.config import BusConfig
    from shared.messages import RgbdFrame
    from tests.conftest import free_port

    bag = tmp_path / "rec.bag"
    bag.write_bytes(b"")
    fake_rs.RECORDINGS.clear()
    fake_rs.RECORDINGS[str(bag)] = _rs_camera(fake_rs, n=3, scale=0.001)
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), "hw", "test")
    got = []
    hub.subscribe(keys.rgbd("hw", "wrist"), lambda k, m: got.append(m), expected=RgbdFrame)
    cfg = CameraServiceConfig(rig="hw", rate_hz=20.0, publish_masks=False,
                              backend={"type": "realsense", "cameras": [{"id": "wrist", "bag": str(bag),
                                                                          "calibration": calib}]},
                              bus=BusConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    stop, result = threading.Event(), []
    camera_bus = Bus(cfg.bus, "hw", "camera", session=hub.session)  # one session: no frame lost to discovery
    service = threading.Thread(target=lambda: result.append(run(cfg, stop, bus=camera_bus)), daemon=True)
    service.start()
    try:
        service.join(20)
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        service.join(5)
        hub.close()
    assert result == [3]
    assert [round(float(m.depth[0, 0]), 3) for m in got] == [4.0, 8.0, 12.0]
    np.testing.assert_allclose(got[0].intrinsics, [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(got[0].world_to_camera, POSE)
    assert got[0].color.shape == (48, 64, 3)
