"""The runtime every service shares: thread budgets from the config, headless rendering, readiness."""

import dataclasses
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import ErrorReport, Heartbeat, KeypointSet
from tests.conftest import Lossless, free_port, wait_for

REPO = Path(__file__).resolve().parents[1]
NUMERIC_SERVICES = ("arm", "camera", "extractor", "fusion", "planner", "sim", "tracker", "viewer")


def _run(code: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY",
                                                             "WAYLAND_DISPLAY", "OMP_NUM_THREADS")}
    base.update(PYTHONPATH=str(REPO), **(env or {}))
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=base, capture_output=True, text=True,
                          timeout=timeout)


# -- thread budget -------------------------------------------------------------------------------------------
_BUDGET_PROBE = """
import dataclasses, os, sys, threading
from shared.node import service_main

@dataclasses.dataclass
class ProbeConfig:
    threads: int = 1

def run(cfg, stop):
    import cv2, torch
    print("worker", torch.get_num_threads(), cv2.getNumThreads(), os.environ.get("OMP_NUM_THREADS"), flush=True)

sys.exit(service_main("probe", ProbeConfig, run, sys.argv[1:]))
"""


@pytest.mark.parametrize("sets, env_set, torch_threads", [([], "", 1), (["threads=2"], "", 2), ([], "threads=2", 2),
                                                          (["threads=1"], "threads=3; threads=2", 1)])
def test_a_service_takes_its_thread_budget_from_its_config(sets, env_set, torch_threads):
    """`service_main` applies `threads` before the work starts, in the thread that does it, whatever the
    environment says (here OMP_NUM_THREADS is unset: torch alone would use one thread per core). D3F_SET's
    overrides come before the command line's, which win."""
    args = [a for s in sets for a in ("--set", s)]
    out = _run(_BUDGET_PROBE.replace("sys.argv[1:]", repr(args)), env={"D3F_SET": env_set})
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("worker"))
    _, torch_n, cv_n, env_n = line.split()
    assert int(torch_n) == torch_threads and env_n == str(torch_threads)
    assert int(cv_n) == torch_threads


def test_a_thread_budget_of_zero_leaves_the_defaults_and_a_negative_one_is_refused():
    from shared.node import thread_budget

    assert thread_budget(0) == 0
    with pytest.raises(ValueError, match="threads must be 0"):
        thread_budget(-1)


def test_every_numeric_service_config_has_a_one_thread_default():
    from shared.apps.manifests import manifests

    found = manifests()
    for name in NUMERIC_SERVICES:
        cfg_cls = found[name].config_class()
        fields = {f.name: f.default for f in dataclasses.fields(cfg_cls)}
        assert fields.get("threads") == 1, f"{name}: {cfg_cls.__name__} has no threads: int = 1"


# -- headless rendering --------------------------------------------------------------------------------------
_RENDER_PROBE = """
import os
from shared.sim.world import SimWorld, SimConfig
w = SimWorld(SimConfig(width=64, height=48))
v = w.render("reference", noise=False)
print("rendered", os.environ.get("MUJOCO_GL"), v.color.shape, float((v.depth_m > 0).mean()))
"""


def test_rendering_picks_egl_on_a_host_without_a_display():
    out = _run(_RENDER_PROBE)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("rendered"))
    assert line.startswith("rendered egl (48, 64, 3)") and float(line.split()[-1]) > 0.5, line


def test_a_renderer_that_cannot_start_says_what_to_install():
    # OSMesa is not installed on these hosts (and where it is, the probe renders and the test says so).
    out = _run(_RENDER_PROBE, env={"MUJOCO_GL": "osmesa"})
    if out.returncode == 0:
        pytest.skip("OSMesa is installed here: the renderer started")
    assert "MuJoCo cannot render with MUJOCO_GL=osmesa" in out.stderr, out.stderr[-2000:]
    assert "apt-get install" in out.stderr


def test_the_user_choice_of_gl_backend_is_kept(monkeypatch):
    from shared.sim import gl

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl.choose_gl_backend() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert gl.choose_gl_backend() == "" and "MUJOCO_GL" not in os.environ


# -- readiness -----------------------------------------------------------------------------------------------
RIG = "ready"


def test_a_frame_set_sent_right_after_the_first_ok_heartbeat_is_fused(monkeypatch, synth_scene):
    """The fusion service says `starting` while it builds its stage (here slowed down as a model load would
    be) and `ok` only once it has subscribed: a frame set published at the first `ok` is fused."""
    import services.fusion.service as fusion_service
    from shared.node import publish_frame
    from shared.pipeline.fusion import FusionServiceConfig

    real = fusion_service.FrameSetFuser

    def slow_fuser(cfg):
        time.sleep(2.5)  # longer than two heartbeat periods
        return real(cfg)

    monkeypatch.setattr(fusion_service, "FrameSetFuser", slow_fuser)
    scene, views, segs = synth_scene
    port = free_port()
    hub = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), RIG, "test")
    beats, got = [], []
    first_ok = threading.Event()

    def on_beat(key, msg: Heartbeat):
        beats.append(msg.status)
        if msg.status == "ok":
            first_ok.set()

    hub.subscribe(keys.heartbeat(RIG, "fusion"), on_beat, expected=Heartbeat)
    hub.subscribe(keys.keypoints(RIG), lambda k, m: got.append(m), expected=KeypointSet)
    errors = []
    hub.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m.message), expected=ErrorReport)
    stop = threading.Event()
    cfg = FusionServiceConfig(rig=RIG, per_instance=20, max_sets=1,
                              bus=BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]))
    fusion = threading.Thread(target=fusion_service.run, args=(cfg, stop), daemon=True)
    fusion.start()
    try:
        assert first_ok.wait(60), f"no ok heartbeat: {beats}"
        assert beats[0] == "starting", beats  # the stage was still being built at the first heartbeat
        stamp = time.time_ns()
        labels = {i: f"object_{i}" for i in range(1, scene.num_instances + 1)}
        for v, seg in zip(views, segs):
            publish_frame(Lossless(hub), RIG, 1, stamp, v.camera_id, v.color, v.depth_m, v.intrinsics,
                          v.world_to_camera, seg=seg.astype(np.int32), labels=labels)
        assert wait_for(lambda: got or errors, 120), "the frame set sent at the first ok heartbeat was not fused"
        assert got, f"the frame set was reported instead of fused: {errors}"
        assert got[0].stamp_ns == stamp and set(np.unique(got[0].instance)) == {1, 2, 3}
    finally:
        stop.set()
        fusion.join(10)
        hub.close()
    assert not fusion.is_alive()


def test_health_does_not_count_starting_as_ready():
    from shared.apps.operations import HEALTH_OK

    assert "starting" not in HEALTH_OK and "ok" in HEALTH_OK


def test_the_deployment_table_counts_starting_as_not_ready():
    from shared.apps.deployment import readiness

    rows = [("router", "pid 1", "ok", ""), ("fusion", "pid 2", "starting", "loading"),
            ("tracker", "pid 3", "degraded", "rgbd stale 3.0 s"), ("arm", "down (exit 1)", "-", "")]
    assert readiness(rows) == "ready 2/4 (not yet: fusion, arm)"
    assert readiness(rows[:1]) == "ready 1/1"


def test_the_contention_benchmark_variants_are_valid_fusion_configs(capsys):
    from shared.apps.bench.contention import CONTENTION_VARIANTS, print_contention
    from shared.config import load
    from shared.pipeline.fusion import FusionServiceConfig

    seen = set()
    for name, sets in CONTENTION_VARIANTS.items():
        cfg = load(FusionServiceConfig, "deploy/services/fusion.yaml", sets)
        seen.add((cfg.threads, cfg.keypoints))
    assert seen == {(0, "box"), (1, "box"), (0, "surface"), (1, "surface")}
    row = {"quiet_s": 1.0, "quiet_cpu_s": 1.0, "busy_s": 8.0, "busy_cpu_s": 2.0, "busy_all_s": [8.0]}
    fast = dict(row, quiet_s=0.25, busy_s=0.5)
    print_contention({"cameras": 4, "image": [480, 640], "instances": 3, "per_instance": 100, "busy_loops": 2,
                      "sets": 1, "logs": "x", "load_average_1min_at_start": 0.5,
                      "variants": {"box path, library threads": row, "surface path, 1 thread": fast}})
    assert "4.0× faster quiet, 16.0× faster beside the busy loops" in capsys.readouterr().out
