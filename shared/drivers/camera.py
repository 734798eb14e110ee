"""Camera backends behind one interface, chosen by the config's `type`.

A backend yields frame sets: one `CameraFrame` per camera, captured together. The hardware backends
(`realsense`: shared/drivers/realsense.py, `oak`: shared/drivers/oak.py) import
their vendor SDK lazily so that the rest of the system installs without it.
"""

from __future__ import annotations

import dataclasses


from shared.config import BusConfig
from shared.drivers.camera_base import CameraBackend, CameraFrame  # noqa: F401  (the interface, re-exported)


class DatasetCamera(CameraBackend):
    """Replays a D³Fields-layout folder, all cameras of each time index together (optionally looping)."""

    def __init__(self, path: str, loop: bool = False):
        from shared.core.datasets import list_times

        self.path = path
        self.loop = loop
        self.times = list_times(path)
        if not self.times:
            raise ValueError(f"{path}: no frames in camera_0/color/")

    def frame_sets(self):
        from shared.core.datasets import load_d3fields_frame

        while True:
            for t in self.times:
                views, segs = load_d3fields_frame(self.path, t, with_seg=True)
                yield [CameraFrame(v.camera_id, v.color, v.depth_m, v.intrinsics, v.world_to_camera, s)
                       for v, s in zip(views, segs)]
            if not self.loop:
                return


class SynthCamera(CameraBackend):
    """Renders a random synthetic scene (shared.core.synth) from its ring of cameras, every set the same."""

    def __init__(self, seed: int = 0, objects: int = 3):
        from shared.core.synth import SynthScene

        self.scene = SynthScene.random(seed, objects)
        views, segs = self.scene.views()
        self._set = [CameraFrame(v.camera_id, v.color, v.depth_m, v.intrinsics, v.world_to_camera, s)
                     for v, s in zip(views, segs)]

    def frame_sets(self):
        while True:
            yield self._set


def _realsense(**params) -> CameraBackend:
    """The `realsense` backend (shared/drivers/realsense.py; pyrealsense2 is imported when it starts)."""
    from shared.drivers.realsense import RealSenseCamera

    return RealSenseCamera(**params)


def _oak(**params) -> CameraBackend:
    """The `oak` backend (shared/drivers/oak.py; depthai is imported when it starts)."""
    from shared.drivers.oak import OakCamera

    return OakCamera(**params)


BACKENDS = {"dataset": DatasetCamera, "synth": SynthCamera, "realsense": _realsense, "oak": _oak}


def make_backend(spec: dict) -> CameraBackend:
    from shared.config import build_backend

    return build_backend(BACKENDS, spec, "camera")


@dataclasses.dataclass
class CameraServiceConfig:
    """The camera service: which backend (`type` and its parameters), how often a frame set goes out, how
    many (0: until stopped), and whether simulated sources' ground-truth masks are published too."""

    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    backend: dict = dataclasses.field(default_factory=lambda: {"type": "synth"})  # realsense, oak, dataset, synth
    rate_hz: float = 2.0  # frame sets per second
    max_frame_sets: int = 0  # 0 = run until stopped
    publish_masks: bool = True  # ground-truth segmentation of simulated sources, labelled sim-oracle
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
