"""Fusion beside busy neighbours: the fusion service's time per frame set, alone and with busy loops on the
same host, per variant (`CONTENTION_VARIANTS`: the thread budget, `threads`: 0 = the libraries' defaults, one
thread per core, 1 = the shipped default; and the keypoint search, `keypoints`: the box path the service ran
before, the surface path it runs now). `d3f bench contention`.

The service is the real process (`d3f service fusion` with its deploy config, masks and colour from the bus)
fed 4-camera 480×640 frame sets of the synthetic scene by this process; a set's time is fusion's own
(`start_ns` → `done_ns` of the KeypointSet's timing attachment), its CPU is read from /proc.
"""

from __future__ import annotations

import logging
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from shared.apps.bench.common import PIPELINE_RIG
from shared.apps.bench.pipeline import _free_port, _PipelineProbe, _proc_sample, _start_service, _stop

log = logging.getLogger("d3f.bench")

BUSY_LOOP = "while True:\n    pass\n"
# name → the fusion service's overrides; the first is how the service ran before, the last how it runs now.
CONTENTION_VARIANTS = {
    "box path, library threads": ["threads=0", "keypoints=box"],
    "box path, 1 thread": ["threads=1", "keypoints=box"],
    "surface path, library threads": ["threads=0", "keypoints=surface"],
    "surface path, 1 thread": ["threads=1", "keypoints=surface"],
}


def _wait_ready(probe: _PipelineProbe, beats: list, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(b.status in ("ok", "degraded") for b in beats):
            return True
        time.sleep(0.05)
    return False


def _fuse_sets(probe: _PipelineProbe, pid: int, count: int, timeout_s: float) -> list[tuple[float, float]]:
    """(fusion seconds, fusion-process CPU seconds) of `count` frame sets sent one at a time. A set not fused
    within `timeout_s` counts as inf and ends the series (the service is still busy with it)."""
    out = []
    for _ in range(count):
        before = _proc_sample(pid)
        seq = probe.publish_set(with_masks=True)
        stamp = probe.sets[seq]["stamp_ns"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with probe.lock:
                got = probe.keypoints.get(stamp)
            if got is not None:
                break
            time.sleep(0.02)
        else:
            after = _proc_sample(pid)
            out.append((float("inf"), after[0] - before[0] if before and after else float("nan")))
            log.warning("no keypoints for a frame set within %.0f s", timeout_s)
            break
        after = _proc_sample(pid)
        cpu = after[0] - before[0] if before and after else float("nan")
        out.append(((got["done_ns"] - got["start_ns"]) * 1e-9, cpu))
    return out


NAN = float("nan")


def _done(series: list[tuple[float, float]]) -> bool:
    return all(t < float("inf") for t, _ in series)


def bench_contention(quick: bool = False, busy_loops: int = 2, variants=None, timeout_s: float = 120.0) -> dict:
    """Per variant: fusion seconds and CPU seconds per frame set (median), quiet and beside `busy_loops`
    single-threaded busy loops (each a Python process spinning on one core)."""
    import os

    from shared import keys
    from shared.core.synth import SynthScene
    from shared.messages import Heartbeat

    scene = SynthScene.random(seed=0, num_objects=3)
    views, segs = scene.views()
    sets = 2 if quick else 4
    log_dir = Path(tempfile.mkdtemp(prefix="d3f-bench-contention-"))
    port = _free_port()
    probe = _PipelineProbe(port, views, segs)
    out = {"cameras": len(views), "image": list(views[0].color.shape[:2]), "instances": scene.num_instances,
           "per_instance": 100, "busy_loops": busy_loops, "sets": sets, "logs": str(log_dir),
           "load_average_1min_at_start": os.getloadavg()[0], "variants": {}}
    try:
        for name in variants or CONTENTION_VARIANTS:
            beats: list = []
            sub = probe.bus.subscribe(keys.heartbeat(PIPELINE_RIG, "fusion"), lambda k, m: beats.append(m),
                                      expected=Heartbeat)
            fusion = _start_service("fusion", port, CONTENTION_VARIANTS[name] + ["masks=bus", "features=color",
                                                                               "per_instance=100"], log_dir)
            busy: list[subprocess.Popen] = []
            try:
                if not _wait_ready(probe, beats, 60):
                    raise RuntimeError(f"the fusion service did not become ready (log in {log_dir})")
                # A series after a set that timed out would time the leftover set: not measured (nan).
                warm = _fuse_sets(probe, fusion.pid, 1, timeout_s)  # warm-up: first-call allocations
                quiet = _fuse_sets(probe, fusion.pid, sets, timeout_s) if _done(warm) else [(NAN, NAN)]
                if _done(quiet):
                    busy = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy_loops)]
                loaded = _fuse_sets(probe, fusion.pid, sets, timeout_s) if _done(quiet) else [(NAN, NAN)]
            finally:
                for p in busy:
                    p.kill()
                    p.wait()
                _stop({"fusion": fusion}, "fusion")
                sub.undeclare()
            out["variants"][name] = {
                "quiet_s": statistics.median(t for t, _ in quiet), "quiet_cpu_s": statistics.median(c for _, c in quiet),
                "busy_s": statistics.median(t for t, _ in loaded), "busy_cpu_s": statistics.median(c for _, c in loaded),
                "busy_all_s": [round(t, 3) for t, _ in loaded], "timeout_s": timeout_s}
            log.info("%s: %s", name, out["variants"][name])
    finally:
        probe.close()
    return out


def print_contention(r: dict) -> None:
    print(f"\nfusion service per frame set, {r['cameras']} cameras {r['image'][0]}×{r['image'][1]}, "
          f"{r['instances']} instances × {r['per_instance']} keypoints, masks and colour from the bus; median of "
          f"{r['sets']} sets, quiet and beside {r['busy_loops']} busy loops (logs {r['logs']})")
    print(f"  load average at the start {r['load_average_1min_at_start']:.1f}")
    print(f"  {'variant':<30} {'quiet s':>8} {'CPU s':>7} {'busy s':>8} {'CPU s':>7}  busy sets")

    def secs(v: float, timeout: float) -> str:  # inf: timed out; nan: not measured (an earlier set timed out)
        return f"{'–':>8}" if v != v else f"{v:8.2f}" if v != float("inf") else f"{'>' + format(timeout, '.0f'):>8}"

    for name, b in r["variants"].items():
        t = b.get("timeout_s", 0)
        print(f"  {name:<30} {secs(b['quiet_s'], t)} {b['quiet_cpu_s']:7.2f} {secs(b['busy_s'], t)} "
              f"{b['busy_cpu_s']:7.2f}  {b['busy_all_s']}")
    names = list(r["variants"])
    if len(names) > 1:
        first, last = r["variants"][names[0]], r["variants"][names[-1]]

        def ratio(key: str) -> str:
            a, b = first[key], last[key]
            if a == float("inf"):
                return f"more than {first.get('timeout_s', 0) / b:.0f}× faster"
            return f"{a / b:.1f}× faster" if a == a and b == b else "not measured"

        print(f"  {names[-1]} against {names[0]}: {ratio('quiet_s')} quiet, {ratio('busy_s')} beside the "
              f"busy loops")
