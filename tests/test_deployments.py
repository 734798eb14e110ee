"""The default deployment end to end, in one file so that the suite runs its whole deployments one after another
(each is a dozen processes on a small machine): on one host, a whole episode; then on two hosts for real:
network namespaces made by the test, joined by a veth pair with addresses of its own.
The robot host runs the router (the committed mutual-TLS configuration), the sim and the arm; the GPU host
runs an extraction worker that turns every camera frame into a feature message. Frames and features cross
the link over TLS; cutting the link stops them while the arm holds still and trusted; they flow again when
the link returns, with no restart. The whole demo deployment split over the two hosts completes an episode
over TLS, and `d3f bus-bench` measures a frame across the link. The namespaces are removed in every outcome."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from shared import security
from tests.conftest import free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_the_demo_deployment_completes_an_episode(tmp_path):
    """`d3f up --episode` on deploy/sim.yaml, every process its own, a whole episode to the loop's own end: the
    push task on seed 3 (one shoe; in process the loop pushes it from IoU 0.37 to 0.97 in three pushes, `done`).
    Through the services it must make real progress: the final IoU at least 0.3 above the start. The goal's
    tolerance is 5 px here, not the deployment's 3: measured, the services' second push leaves the shoe ~4 px
    off (IoU 0.37 → ~0.8) and the pushes after it correct by a pixel or two each, ~20 s apiece, until the
    planner refuses; the loop's ending is the same code either way."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", MUJOCO_GL="egl")
    logs = tmp_path / "logs"
    cmd = [sys.executable, "-m", "shared.cli", "up", "--config", "deploy/sim.yaml", "--episode",
           "--logs", str(logs), "--port", str(free_port()), "--timeout", "500",
           "--set", f"arm.operator_socket={tmp_path / 'arm.sock'}", "--set", "sim.task=push",
           "--set", "sim.seed=3", "--set", "planner.mode=push", "--set", "planner.planning.tolerance_px=5"]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=560)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert "episode push (seed 3) ended: loop " in out and "final IoU" in out, out[-4000:]
    for name in ("router", "sim", "fusion", "tracker", "planner", "arm"):
        assert (logs / f"{name}.log").stat().st_size > 0
    final = [line for line in out.splitlines() if line.startswith("final IoU")][0]
    iou, start = float(final.split()[2]), float(final.split("(start ")[1].split(")")[0])
    assert iou >= start + 0.3, (final, out[-3000:])
    # The sim scores each object too (the episode's IoU is their mean) and names those the loop set aside.
    per = [line for line in out.splitlines() if line.startswith("per object: ")]
    assert per, out[-3000:]
    objects, aside = per[0][len("per object: "):].split("; left where they were: ")
    values = [float(item.split()[1]) for item in objects.split(", ")]
    assert [item.split()[0] for item in objects.split(", ")] == ["shoe_0"] and aside == "none", per
    assert abs(sum(values) / len(values) - iou) < 2e-3, (per, final)


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("network namespaces need the `ip` tool and root")
    tag = uuid.uuid4().hex[:6]
    robot, gpu = f"d3f-robot-{tag}", f"d3f-gpu-{tag}"
    vr, vg = f"d3r{tag}", f"d3g{tag}"
    net = f"10.{200 + int(tag[:2], 16) % 50}.{int(tag[2:4], 16) % 250}"
    created = []
    try:
        res = _ip("netns", "add", robot, check=False)
        if res.returncode != 0:
            pytest.skip(f"network namespaces are not permitted here: {res.stderr.strip()}")
        created.append(robot)
        _ip("netns", "add", gpu)
        created.append(gpu)
        _ip("link", "add", vr, "type", "veth", "peer", "name", vg)
        _ip("link", "set", vr, "netns", robot)
        _ip("link", "set", vg, "netns", gpu)
        for ns, dev, addr in ((robot, vr, f"{net}.1"), (gpu, vg, f"{net}.2")):
            _ip("netns", "exec", ns, "ip", "addr", "add", f"{addr}/24", "dev", dev)
            _ip("netns", "exec", ns, "ip", "link", "set", dev, "up")
            _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield {"robot": robot, "gpu": gpu, "robot_addr": f"{net}.1", "gpu_dev": vg}
    finally:
        for ns in created:  # deleting a namespace removes its end of the veth pair, and with it the pair
            _ip("netns", "del", ns, check=False)


class Role:
    """One role's process in its namespace; its JSON status lines are collected."""

    def __init__(self, ns: str, role: str, addr: str, port: int, certs: Path, *extra: str):
        env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
        self.proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, str(ROOT / "tests" / "twohost_roles.py"),
                                      role, addr, str(port), str(certs), *extra], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[dict] = []
        self.err: list[str] = []
        threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True).start()
        threading.Thread(target=self._read, args=(self.proc.stderr, False), daemon=True).start()

    def _read(self, stream, is_status):
        for line in stream:
            if is_status:
                try:
                    self.lines.append(json.loads(line))
                except ValueError:
                    pass
            else:
                self.err.append(line)

    def last(self, key, default=None):
        return self.lines[-1].get(key, default) if self.lines else default

    def stop(self):
        try:
            self.proc.stdin.close()
            self.proc.wait(10)
        except (subprocess.TimeoutExpired, OSError):
            self.proc.kill()
            self.proc.wait(5)


def test_robot_and_gpu_hosts_over_tls_survive_a_link_cut(two_hosts, tmp_path):
    h = two_hosts
    security.make_certs(tmp_path, ["router", "sim", "arm", "fusion", "viewer", "dispatcher"],
                        router_hosts=[h["robot_addr"], "localhost", "127.0.0.1"])
    port = free_port()
    robot = Role(h["robot"], "robot", h["robot_addr"], port, tmp_path)
    gpu = Role(h["gpu"], "gpu", h["robot_addr"], port, tmp_path)
    try:
        assert wait_for(lambda: robot.last("features", 0) >= 4 and robot.last("arm_mode") == "ready", 120), \
            ("".join(robot.err[-20:]), "".join(gpu.err[-20:]))
        q_before = robot.last("q")
        _ip("netns", "exec", h["gpu"], "ip", "link", "set", h["gpu_dev"], "down")
        time.sleep(1.5)  # what was in flight arrives or is lost
        cut_features, cut_frames = robot.last("features"), gpu.last("frames")
        time.sleep(3.0)
        assert robot.last("features") == cut_features and gpu.last("frames") == cut_frames  # the link is down
        assert robot.last("arm_mode") == "ready" and robot.last("estop") is False
        assert max(abs(a - b) for a, b in zip(robot.last("q"), q_before)) < 1e-3  # it holds still
        _ip("netns", "exec", h["gpu"], "ip", "link", "set", h["gpu_dev"], "up")
        assert wait_for(lambda: robot.last("features", 0) >= cut_features + 3, 60), \
            ("".join(robot.err[-20:]), "".join(gpu.err[-20:]))
        assert gpu.proc.poll() is None and robot.proc.poll() is None  # neither side restarted
    finally:
        gpu.stop()
        robot.stop()


GPU_SIDE = ("extractor",)  # the deployment's processes on the GPU host; the rest (less the router) at the robot


def test_the_demo_deployment_completes_an_episode_across_two_hosts_over_tls(two_hosts, tmp_path):
    """deploy/sim.yaml split over the two hosts: the robot host runs the router (mutual TLS, access control),
    the sim, dispatcher, fusion, tracker, planner and arm; the GPU host runs the two extractor workers. Every
    service is a client of the router under its own identity; the episode runs to its end (the sim's final
    EpisodeOutcome, as `d3f up --episode` reads it), here once the planner has carried out one action (its
    limit, set to 1: every message of an action has crossed the secured router by then)."""
    from shared.apps.deployment import Supervisor, load_deployment

    h = two_hosts
    dep = load_deployment(ROOT / "deploy" / "sim.yaml")
    rig = f"twohost{uuid.uuid4().hex[:4]}"
    certs = tmp_path / "certs"
    names = sorted({p.service for p in dep.processes} | {"viewer"})
    security.make_certs(certs, names, router_hosts=[h["robot_addr"], "localhost", "127.0.0.1"])
    port = free_port()
    logs = tmp_path / "logs"
    sup = Supervisor(dep, logs, port)
    procs = []
    for p in sup.procs:
        spec = next(s for s in dep.processes if p.name in s.instances())
        if spec.service == "router":
            continue
        gpu_side = spec.name in GPU_SIDE
        addr = h["robot_addr"] if gpu_side else "127.0.0.1"
        secured = [f"rig={rig}", "bus.mode=client", f'bus.connect=["tls/{addr}:{port}"]', "bus.auth=tls",
                   f"bus.tls_dir={certs}"]
        if spec.service == "arm":
            secured.append(f"operator_socket={tmp_path / 'arm.sock'}")
        if spec.service == "planner":
            secured.append("max_actions=1")
        argv = p.argv + [x for item in secured for x in ("--set", item)]
        p.argv = ["ip", "netns", "exec", h["gpu"] if gpu_side else h["robot"], *argv]
        p.env = dict(p.env, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", MUJOCO_GL="egl")
        procs.append(p)
    router = Role(h["robot"], "router", h["robot_addr"], port, certs, rig)

    def logs_tail():
        out = ["router role: " + "".join(router.err[-10:])]
        for p in procs:
            text = p.log_path.read_text(errors="replace") if p.log_path.exists() else ""
            out.append(f"---- {p.name} ----\n" + text[-1500:])
        return "\n".join(out)

    try:
        assert wait_for(lambda: router.lines, 30), logs_tail()
        for p in procs:
            p.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 240 and not router.last("final"):
            for p in procs:
                p.poll(time.monotonic())  # restart what crashed, as d3f up does
            time.sleep(0.5)
        assert router.last("final"), (router.lines[-1:], logs_tail())
        iou = router.last("iou")
        assert 0.0 <= iou <= 1.0
        assert router.last("loop") == "limit" and router.last("actions") == 1, (router.lines[-1:], logs_tail())
        print(f"episode {router.last('task')} ended across two hosts: loop {router.last('loop')} after "
              f"{router.last('actions')} actions, IoU {router.last('iou_start'):.3f} → {iou:.3f} "
              f"in {time.monotonic() - t0:.0f} s")
        assert all(p.restarts == 0 for p in procs), [(p.name, p.restarts) for p in procs]
        assert {"extractor-0", "extractor-1"} <= {p.name for p in procs if h["gpu"] in p.argv}
    finally:
        import signal

        for p in reversed(procs):
            p.signal(signal.SIGTERM)
        for p in reversed(procs):
            if not p.wait(5.0):
                p.signal(signal.SIGKILL)
                p.wait(2.0)
        router.stop()


def test_bus_bench_across_the_namespace_link(two_hosts, tmp_path):
    """`d3f bus-bench --listen` at the robot host (the routers), `--connect` from the GPU host: each frame
    crosses the veth link to the router and back, plain TCP and mutual TLS + ACL; the numbers are printed."""
    h = two_hosts
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    bench = [sys.executable, "-m", "shared.apps.operations", "bus-bench", "--certs", str(tmp_path)]
    routers = subprocess.Popen(["ip", "netns", "exec", h["robot"], *bench, "--listen", f"{h['robot_addr']}:{port}"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env=env)
    try:
        assert "bus-bench routers" in routers.stdout.readline()
        done = subprocess.run(["ip", "netns", "exec", h["gpu"], *bench, "--connect", f"{h['robot_addr']}:{port}",
                               "--frames", os.environ.get("D3F_BENCH_FRAMES", "20")],
                              capture_output=True, text=True, env=env, timeout=180)
        assert done.returncode == 0, done.stdout + done.stderr
        print(done.stdout)
        assert "plain TCP" in done.stdout and "mutual TLS + ACL" in done.stdout
        assert f"through the router at {h['robot_addr']}" in done.stdout
    finally:
        routers.stdin.close()
        try:
            routers.wait(10)
        except subprocess.TimeoutExpired:
            routers.kill()
            routers.wait(5)
