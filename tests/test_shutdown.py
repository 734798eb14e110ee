"""A signalled service is gone within a second, even in the middle of a long frame set.

These start real processes (`python -m shared.cli service fusion`, a stub service) on loopback and time the
stop from the signal to the process's exit: a bound on stopping, not a speed benchmark.
"""

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import Heartbeat, InstanceMasks, KeypointSet, RgbdFrame
from tests.conftest import free_port, put_blocking, wait_for, wait_subscribed

REPO = Path(__file__).resolve().parents[1]
RIG = "shutdown"
STOP_BOUND_S = 1.5  # the services promise 1 s; the rest is slack for a loaded test machine


# A 2 m × 2 m × 1 m box at the 8 mm coarse step is ~8 M field evaluations before the first refinement of the
# box keypoint path: many seconds of work for one frame set on a CPU (the default surface path takes ~0.3 s).
HEAVY_BOUNDS = [-1, 1, -1, 1, -0.5, 0.5]  # world metres


class _Process:
    """A child process whose combined output is collected line by line in a thread."""

    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def saw(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def stop_time(self, sig: int, timeout_s: float = 10.0) -> float:
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        self.proc.wait(timeout_s)
        elapsed = time.monotonic() - t0
        self._reader.join(2)
        return elapsed

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def output(self) -> str:
        return "\n".join(self.lines[-40:])


def _frame_set(views, segs, seq=1):
    """(key, message) pairs of one frame set: every camera's RgbdFrame and InstanceMasks."""
    out = []
    for v, seg in zip(views, segs):
        ids = np.unique(seg[seg > 0]).astype(np.int32)
        out.append((keys.rgbd(RIG, v.camera_id),
                    RgbdFrame(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id=v.camera_id, color=v.color,
                              depth=v.depth_m, intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)))
        out.append((keys.masks(RIG, v.camera_id),
                    InstanceMasks(rig=RIG, seq=seq, stamp_ns=time.time_ns(), camera_id=v.camera_id, frame_seq=seq,
                                  labels=[f"o{i}" for i in ids], label_map=seg.astype(np.int32),
                                  scores=np.ones(len(ids), np.float32), instance_ids=ids)))
    return out


def test_field_evaluation_and_sampling_honour_the_stop_hook(synth_scene):
    from shared.pipeline.fusion import FrameSetFuser, FusionServiceConfig
    from shared.core.fusion import Cancelled
    from shared.core.keypoints import farthest_point_sampling

    _, views, segs = synth_scene
    entry = {(m.camera_id, "rgbd" if isinstance(m, RgbdFrame) else "masks"): m for _, m in _frame_set(views, segs)}
    polls = []

    def stop_after_five():
        polls.append(time.monotonic())
        return len(polls) > 5

    t0 = time.monotonic()
    with pytest.raises(Cancelled, match="^field evaluation cancelled$"):
        FrameSetFuser(FusionServiceConfig(bounds=HEAVY_BOUNDS, keypoints="box"))(entry, should_stop=stop_after_five)
    assert len(polls) == 6  # it stopped at the first poll that said so
    assert time.monotonic() - t0 < 5.0  # the whole set takes far longer
    with pytest.raises(Cancelled, match="^farthest point sampling cancelled$"):
        farthest_point_sampling(torch.rand(1000, 3), 500, should_stop=lambda: True)


def test_fusion_run_returns_soon_after_stop_mid_frame_set(synth_scene, caplog):
    from shared.pipeline.fusion import FusionServiceConfig
    from services.fusion.service import run as run_fusion

    _, views, segs = synth_scene
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    beats, got = [], []
    hub.subscribe(keys.heartbeat(RIG, "fusion"), lambda k, m: beats.append(m), expected=Heartbeat)
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    cfg = FusionServiceConfig(rig=RIG, bounds=HEAVY_BOUNDS, keypoints="box",
                              bus=BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]))
    stop = threading.Event()
    worker = threading.Thread(target=run_fusion, args=(cfg, stop), daemon=True)
    try:
        worker.start()
        assert wait_for(lambda: beats, 15)
        # A heartbeat may say `starting`, before the subscriptions: they are waited for themselves.
        assert wait_subscribed(hub.session, keys.rgbd(RIG, views[0].camera_id), keys.masks(RIG, views[0].camera_id))
        with caplog.at_level(logging.INFO, logger="d3f.fusion"):
            for key, msg in _frame_set(views, segs):
                put_blocking(hub.session, key, msg)
            # Generous: beside a whole deployment on two cores the set may take a while to arrive and start.
            assert wait_for(lambda: "frame set 1 (frames 1): fusing" in caplog.text, 60)
            time.sleep(0.3)
            assert worker.is_alive() and not got
            t0 = time.monotonic()
            stop.set()
            worker.join(5)
            elapsed = time.monotonic() - t0
    finally:
        stop.set()
        hub.close()
    assert not worker.is_alive()
    assert elapsed < 2.0 and not got, elapsed  # it left the frame set instead of finishing it
    assert "frame set 1 (frames 1): cancelled" in caplog.text


def test_fusion_service_stops_mid_frame_set_on_sigterm(synth_scene):
    _, views, segs = synth_scene
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    beats, got = [], []
    hub.subscribe(keys.heartbeat(RIG, "fusion"), lambda k, m: beats.append(m), expected=Heartbeat)
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    service = _Process([sys.executable, "-m", "shared.cli", "service", "fusion",
                        "--set", f"rig={RIG}", "--set", f"bounds={HEAVY_BOUNDS}", "--set", "keypoints=box",
                        "--set", f'bus.connect=["tcp/127.0.0.1:{port}"]', "--set", 'bus.listen=["tcp/127.0.0.1:0"]'])
    try:
        assert wait_for(lambda: beats, 60), service.output()
        assert wait_subscribed(hub.session, keys.rgbd(RIG, views[0].camera_id),
                               keys.masks(RIG, views[0].camera_id), timeout_s=60), service.output()
        for key, msg in _frame_set(views, segs):
            put_blocking(hub.session, key, msg)
        assert wait_for(lambda: service.saw("frame set 1 (frames 1): fusing"), 20), service.output()
        time.sleep(0.5)  # well inside the frame set
        assert service.proc.poll() is None and not got, "the frame set finished too soon to test a stop in it"
        elapsed = service.stop_time(signal.SIGTERM)
    finally:
        service.kill()
        hub.close()
    assert elapsed < STOP_BOUND_S, (elapsed, service.output())
    assert service.proc.returncode == 0, service.output()
    # Normally through the cancellation hook ("frame set 1 (frames 1): cancelled"); on a starved machine the grace
    # period may run out first, and the process must be gone all the same. The hook has its own tests below.
    assert service.saw("frame set 1 (frames 1): cancelled") or service.saw("exiting without waiting"), service.output()


STUCK_SERVICE = """
import dataclasses, logging, sys, time
from shared.node import service_main

@dataclasses.dataclass
class Config:
    pass

def run(cfg, stop):
    print("working", flush=True)
    time.sleep(60)  # one long call that never looks at `stop`, like a native kernel

logging.basicConfig(level=logging.INFO)
sys.exit(service_main("stuck", Config, run, []))
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_service_stuck_in_a_long_call_still_exits(sig):
    service = _Process([sys.executable, "-c", STUCK_SERVICE])
    try:
        assert wait_for(lambda: service.saw("working"), 20), service.output()
        elapsed = service.stop_time(sig)
    finally:
        service.kill()
    assert elapsed < STOP_BOUND_S, (elapsed, service.output())
    assert service.saw("exiting without waiting"), service.output()
