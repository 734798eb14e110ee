"""The default deployment (deploy/sim.yaml) end to end: every process its own, over Zenoh, one whole episode.
In its own file so that the suite's workers can run it beside the rest."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import free_port

REPO = Path(__file__).resolve().parents[1]

@pytest.mark.slow
def test_the_demo_deployment_completes_an_episode(tmp_path):
    """`d3f up --episode` on deploy/sim.yaml, every process its own, a whole episode to the loop's own end: the
    push task on seed 3 (one shoe; in process the loop pushes it from IoU 0.37 to 0.97 in three pushes, `done`).
    Through the services it must make real progress: the final IoU at least 0.3 above the start."""
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", MUJOCO_GL="egl")
    logs = tmp_path / "logs"
    cmd = [sys.executable, "-m", "shared.cli", "up", "--config", "deploy/sim.yaml", "--episode",
           "--logs", str(logs), "--port", str(free_port()), "--timeout", "500",
           "--set", f"arm.operator_socket={tmp_path / 'arm.sock'}", "--set", "sim.task=push",
           "--set", "sim.seed=3", "--set", "planner.mode=push"]
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=560)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert "episode push (seed 3) ended: loop " in out and "final IoU" in out, out[-4000:]
    for name in ("router", "sim", "fusion", "tracker", "planner", "arm"):
        assert (logs / f"{name}.log").stat().st_size > 0
    final = [line for line in out.splitlines() if line.startswith("final IoU")][0]
    iou, start = float(final.split()[2]), float(final.split("(start ")[1].split(")")[0])
    assert iou >= start + 0.3, (final, out[-3000:])
