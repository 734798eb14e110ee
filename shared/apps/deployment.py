"""Deployments: which processes run together (deploy/<name>.yaml: the rig, the router, each process's service,
config file and overrides), whether every declared input has a producer, and `d3f up`, which starts them
supervised on this machine (restarts with back-off, one log each, their heartbeats in a status table). The
services themselves are described by their manifests (shared/apps/manifests.py)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import yaml

from shared.apps.manifests import ANY, PRODUCED_BY, key_pattern, manifests

# -- deployments: which processes run together ---------------------------------------------------------------
@dataclass(frozen=True)
class ProcessSpec:
    """One process of a deployment: a service, its config file and `--set` overrides; `replicas` copies
    (extraction workers), each named `<name>-<i>` when more than one; `nice` its scheduling niceness (0–19,
    Linux `nice`: a higher one yields the cores to the others when they are short)."""

    name: str
    service: str
    config: str | None = None
    set: tuple[str, ...] = ()
    replicas: int = 1
    nice: int = 0

    def instances(self) -> list[str]:
        return [self.name] if self.replicas == 1 else [f"{self.name}-{i}" for i in range(self.replicas)]


@dataclass(frozen=True)
class DeploymentSpec:
    """A deployment file (deploy/<name>.yaml): the rig, the router (host, port; 0 = a free one), where the
    logs go, and the processes, started in the order listed."""

    name: str
    rig: str
    processes: tuple[ProcessSpec, ...]
    router_host: str = "127.0.0.1"
    router_port: int = 0
    log_dir: str = "outputs/logs"
    path: Path | None = None

    def process(self, name: str) -> ProcessSpec:
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(f"deployment {self.name} has no process {name!r}")


def load_deployment(path: str | Path) -> DeploymentSpec:
    """Parse and check a deployment file: every process names a known service and an existing config."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"deployment file {path} does not exist")
    raw = yaml.safe_load(path.read_text())
    if not isinstance(raw, dict) or not isinstance(raw.get("processes"), dict) or not raw["processes"]:
        raise ValueError(f"{path}: a deployment is a mapping with a non-empty `processes` mapping")
    unknown = set(raw) - {"name", "rig", "router", "log_dir", "processes"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    known = manifests()
    router = raw.get("router") or {}
    procs = []
    for name, spec in raw["processes"].items():
        where = f"{path}: processes.{name}"
        if not isinstance(spec, dict) or "service" not in spec:
            raise ValueError(f"{where}: needs `service`")
        bad = set(spec) - {"service", "config", "set", "replicas", "nice"}
        if bad:
            raise ValueError(f"{where}: unknown keys {sorted(bad)}")
        if spec["service"] not in known:
            raise ValueError(f"{where}: unknown service {spec['service']!r}; known: {sorted(known)}")
        config = spec.get("config")
        if config is not None and not _resolve(path, config).is_file():
            raise ValueError(f"{where}: config {config} does not exist")
        sets = spec.get("set") or []
        if not isinstance(sets, list) or not all(isinstance(s, str) and "=" in s for s in sets):
            raise ValueError(f"{where}: `set` is a list of key=value strings")
        replicas = int(spec.get("replicas", 1))
        if replicas < 1:
            raise ValueError(f"{where}: replicas must be ≥ 1")
        nice = spec.get("nice", 0)
        if not isinstance(nice, int) or isinstance(nice, bool) or not 0 <= nice <= 19:
            raise ValueError(f"{where}: nice must be an integer in 0…19 (only a lower priority), got {nice!r}")
        procs.append(ProcessSpec(str(name), spec["service"], None if config is None else str(_resolve(path, config)),
                                 tuple(sets), replicas, nice))
    return DeploymentSpec(str(raw.get("name", path.stem)), str(raw.get("rig", "default")), tuple(procs),
                          str(router.get("host", "127.0.0.1")), int(router.get("port", 0)),
                          str(raw.get("log_dir", "outputs/logs")), path)


def _resolve(deployment_path: Path, config: str) -> Path:
    """Config paths are relative to the working directory when they exist there (the repository root),
    else to the deployment file's folder's parent (deploy/..)."""
    p = Path(config)
    if p.is_absolute() or p.exists():
        return p
    return deployment_path.resolve().parent.parent / p


def effective_config(proc: ProcessSpec, extra: tuple[str, ...] = ()):
    """The typed config a process will run with (its file and overrides)."""
    from shared.config import load

    return load(manifests()[proc.service].config_class(), proc.config, list(proc.set) + list(extra))


def unproduced_inputs(dep: DeploymentSpec) -> list[str]:
    """Every declared input of the deployment's processes without a producer among them (an output of the
    matching kind, key templates that intersect, the same message type or `any`), as sentences; conditional
    inputs (`backend: X`) count only when the process's config selects backend X; `external` inputs (sent by
    people or tools: e-stops, storage queries) need no producer."""
    import zenoh

    known = manifests()
    produced = []
    for proc in dep.processes:
        for port in known[proc.service].outputs:
            produced.append((proc.name, port, zenoh.KeyExpr(key_pattern(port.key, dep.rig))))
    missing = []
    for proc in dep.processes:
        m = known[proc.service]
        cfg = None
        for port in m.inputs:
            if port.external:
                continue
            if port.backend:
                cfg = cfg or effective_config(proc)
                if (getattr(cfg, "backend", None) or {}).get("type") != port.backend:
                    continue
            ke = zenoh.KeyExpr(key_pattern(port.key, dep.rig))
            if not any(p.kind == PRODUCED_BY[port.kind] and (p.type == port.type or ANY in (p.type, port.type))
                       and ke.intersects(k) for _, p, k in produced):
                what = port.type or port.kind
                missing.append(f"{proc.name}.{port.name} ({port.key}, {what}) has no producer")
    return missing


# -- the supervisor: one machine, every process of a deployment ------------------------------------------------
def free_tcp_port(host: str = "127.0.0.1") -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when the supervisor dies, so no process outlives it."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _child_setup(nice: int):
    """What a supervised child does before exec: die with the supervisor, then take its niceness."""
    import os

    def setup() -> None:
        _die_with_parent()
        if nice:
            os.nice(nice)

    return setup


class Supervised:
    """One supervised process: its command, log file, restarts with back-off (1 s doubling to
    `max_backoff_s`, reset after `stable_s` of running)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict, max_backoff_s: float = 30.0,
                 stable_s: float = 30.0, cwd: str | Path | None = None, nice: int = 0):
        self.name, self.argv, self.log_path, self.env, self.cwd, self.nice = name, argv, log_path, env, cwd, nice
        self.max_backoff_s, self.stable_s = max_backoff_s, stable_s
        self.proc = None
        self.started_at = 0.0
        self.restarts = 0
        self.backoff_s = 1.0
        self.next_start = 0.0
        self.last_exit: int | None = None

    def start(self) -> None:
        import subprocess
        import time

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        log.write(f"\n==== {time.strftime('%Y-%m-%d %H:%M:%S')} start: {' '.join(self.argv)}\n".encode())
        log.flush()
        self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=self.env, cwd=self.cwd, start_new_session=True,
                                     preexec_fn=_child_setup(self.nice))
        log.close()  # the child holds its own descriptor
        self.started_at = time.monotonic()

    def poll(self, now: float) -> str | None:
        """Restart a process that ended, after its back-off; returns a line to log when something happened."""
        if self.proc is None:
            if now >= self.next_start:
                self.start()
                return f"{self.name}: restarted (restart {self.restarts})"
            return None
        code = self.proc.poll()
        if code is None:
            if now - self.started_at > self.stable_s:
                self.backoff_s = 1.0
            return None
        self.last_exit = code
        self.proc = None
        self.restarts += 1
        self.next_start = now + self.backoff_s
        line = f"{self.name}: exited with status {code}; restarting in {self.backoff_s:.0f} s (log {self.log_path})"
        self.backoff_s = min(self.backoff_s * 2, self.max_backoff_s)
        return line

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def exited(self) -> bool:
        """Started and ended since (without restarting it: that is `poll`'s)."""
        return self.proc is not None and self.proc.poll() is not None

    def stop(self, kill_after_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL if it is still running after kill_after_s."""
        import signal

        self.signal(signal.SIGTERM)
        if not self.wait(kill_after_s):
            self.signal(signal.SIGKILL)
            self.wait(2.0)

    def signal(self, sig) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout_s: float) -> bool:
        import subprocess

        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout_s)
            return True
        except subprocess.TimeoutExpired:
            return False


class Supervisor:
    """Starts a deployment's processes on this machine (`d3f service <name> --config … --set …`, every one
    connected to the deployment's router, multicast scouting off), restarts the ones that crash, writes one
    log per process under `log_dir`, and follows their heartbeats for `status_rows()`. `stop()` ends them
    all: SIGTERM, then SIGKILL after `kill_after_s`."""

    def __init__(self, dep: DeploymentSpec, log_dir: str | Path | None = None, router_port: int | None = None,
                 extra_sets: dict | None = None, python: str | None = None, kill_after_s: float = 3.0):
        import os
        import sys

        self.dep = dep
        self.log_dir = Path(log_dir or dep.log_dir)
        port = router_port if router_port is not None else dep.router_port
        self.port = port or free_tcp_port(dep.router_host)
        self.endpoint = f"tcp/{dep.router_host}:{self.port}"
        self.kill_after_s = kill_after_s
        self.extra_sets = extra_sets or {}  # process name → extra overrides
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        # Each service sets its numeric thread budget from its own config (`threads`, shared.node.thread_budget),
        # as it does under `d3f service` and compose; idle OpenMP workers sleep rather than spin.
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        self.procs: list[Supervised] = []
        python = python or sys.executable
        for proc in dep.processes:
            for inst in proc.instances():
                argv = [python, "-m", "shared.cli", "service", proc.service]
                if proc.config:
                    argv += ["--config", proc.config]
                for item in self.overrides(proc) + list(self.extra_sets.get(proc.name, ())):
                    argv += ["--set", item]
                self.procs.append(Supervised(inst, argv, self.log_dir / f"{inst}.log", env, nice=proc.nice))
        self.heartbeats: dict[str, object] = {}  # service → (arrival monotonic, Heartbeat)
        self.bus = None
        self._lock = threading.Lock()

    def overrides(self, proc: ProcessSpec) -> list[str]:
        """What every process of the deployment is told: the rig, how to reach the router."""
        if proc.service == "router":
            return [f"rig={self.dep.rig}", f'listen=["{self.endpoint}"]', "multicast_scouting=false", *proc.set]
        return [f"rig={self.dep.rig}", "bus.mode=peer", f'bus.connect=["{self.endpoint}"]',
                f'bus.listen=["tcp/{self.dep.router_host}:0"]', "bus.multicast_scouting=false", *proc.set]

    def client_bus_config(self):
        from shared.config import BusConfig

        return BusConfig(mode="peer", listen=[f"tcp/{self.dep.router_host}:0"], connect=[self.endpoint])

    def start(self) -> None:
        """Start every process (the router first) and a bus session of our own for the heartbeats."""
        import time

        from shared import keys
        from shared.bus import Bus
        from shared.messages import Heartbeat

        for p in self.procs:
            p.start()
            if p.name == "router":
                time.sleep(0.3)  # the others wait for it anyway; this only spares them a retry
        self.bus = Bus(self.client_bus_config(), self.dep.rig, "supervisor")

        def on_beat(key, msg: Heartbeat):
            with self._lock:
                self.heartbeats[msg.service] = (time.monotonic(), msg)

        self.bus.subscribe(keys.all_heartbeats(self.dep.rig), on_beat, expected=Heartbeat)

    def poll(self) -> list[str]:
        import time

        now = time.monotonic()
        return [line for p in self.procs if (line := p.poll(now))]

    def status_rows(self) -> list[tuple[str, str, str, str]]:
        """(process, pid/state, heartbeat status, detail) per process, from the newest heartbeats."""
        import time

        now = time.monotonic()
        rows = []
        with self._lock:
            beats = dict(self.heartbeats)
        for p in self.procs:
            service = next(s.service for s in self.dep.processes if p.name in s.instances())
            running = p.proc is not None and p.proc.poll() is None
            state = f"pid {p.proc.pid}" if running else f"down (exit {p.last_exit})"
            if p.restarts:
                state += f", {p.restarts} restarts"
            seen = beats.get(service)
            if seen is None:
                rows.append((p.name, state, "starting" if running else "-", ""))
                continue
            age = now - seen[0]
            status = seen[1].status if age < 3.0 else f"silent {age:.0f} s"
            rows.append((p.name, state, status, seen[1].detail))
        return rows

    def format_status(self) -> str:
        """The status table, under a line that counts the processes ready (heartbeat `ok` or `degraded`, as
        `d3f health` counts them: `starting` is not ready yet)."""
        rows = self.status_rows()
        width = max(len(r[0]) for r in rows)
        return "\n".join([f"  {readiness(rows)}"] + [f"  {n:<{width}}  {s:<28} {h:<12} {d}"[:160]
                                                      for n, s, h, d in rows])


    def stop(self) -> None:
        """SIGTERM to every process (they exit within a second), SIGKILL to what is left after kill_after_s."""
        import signal
        import time

        for p in reversed(self.procs):
            p.signal(signal.SIGTERM)
        deadline = time.monotonic() + self.kill_after_s
        for p in reversed(self.procs):
            if not p.wait(max(0.0, deadline - time.monotonic())):
                p.signal(signal.SIGKILL)
                p.wait(2.0)
        if self.bus is not None:
            self.bus.close()
            self.bus = None


def readiness(rows: list[tuple[str, str, str, str]]) -> str:
    """"ready k/n (not yet: …)" over status rows (process, state, heartbeat status, detail): ready is what
    `d3f health` accepts (`ok`, `degraded`); `starting`, silent, down and error are not."""
    from shared.apps.operations import HEALTH_OK

    waiting = [n for n, _, h, _ in rows if h not in HEALTH_OK]
    return f"ready {len(rows) - len(waiting)}/{len(rows)}" + (f" (not yet: {', '.join(waiting)})" if waiting else "")


def sets_by_process(items: list[str]) -> dict:
    """`--set PROCESS.key=value` items → {process: [key=value, ...]}."""
    out: dict = {}
    for item in items:
        head, sep, rest = item.partition(".")
        if not sep or "=" not in rest:
            raise ValueError(f"--set {item!r}: expected PROCESS.key=value, e.g. sim.seed=3")
        out.setdefault(head, []).append(rest)
    return out


def up(path: str | Path, log_dir: str | None = None, port: int | None = None, sets: list[str] | None = None,
       episode: bool = False, timeout_s: float = 0.0, status_period_s: float = 5.0, out=print,
       outcome: list | None = None) -> int:
    """`d3f up`: run a deployment until Ctrl-C (or, with `episode`, until the simulator reports the end of its
    episode: progress lines, the final IoU, exit 0; 1 on `timeout_s`). Returns the exit status; `outcome`, a
    list, gains the episode's final EpisodeOutcome."""
    import signal
    import threading
    import time

    from shared import keys
    from shared.messages import EpisodeOutcome, LoopStatus

    dep = load_deployment(path)
    extra = sets_by_process(sets or [])
    unknown = set(extra) - {p.name for p in dep.processes}
    if unknown:
        raise ValueError(f"--set names processes {sorted(unknown)} that {dep.name} does not have")
    sup = Supervisor(dep, log_dir, port, extra)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    final: list[EpisodeOutcome] = []
    latest: dict = {}
    t0 = time.monotonic()
    out(f"d3f up {dep.name}: {len(sup.procs)} processes, router {sup.endpoint}, logs in {sup.log_dir}/")
    code = 0
    try:
        sup.start()
        if episode:
            def on_loop(key, msg: LoopStatus):
                latest["loop"] = msg

            def on_episode(key, msg: EpisodeOutcome):
                latest["episode"] = msg
                if msg.final:
                    final.append(msg)
                    stop.set()

            sup.bus.subscribe(keys.loop_status(dep.rig), on_loop, expected=LoopStatus, history=True)
            sup.bus.subscribe(keys.episode(dep.rig), on_episode, expected=EpisodeOutcome, history=True)
        next_status = time.monotonic() + status_period_s
        last_line = ""
        while not stop.wait(0.5):
            for line in sup.poll():
                out(line)
            now = time.monotonic()
            if episode:
                loop, ep = latest.get("loop"), latest.get("episode")
                line = (f"[{now - t0:5.0f} s] loop {loop.state if loop else 'starting'}"
                        f" {loop.actions_executed if loop else 0}/{loop.max_actions if loop else '?'} actions"
                        f"{f', RMS {loop.rms_px:.0f} px' if loop and loop.rms_px else ''}"
                        f" | IoU {ep.iou_start if ep else 0:.2f} → {ep.iou if ep else 0:.2f}")
                if line.split("]", 1)[1] != last_line:
                    out(line)
                    last_line = line.split("]", 1)[1]
            if now >= next_status:
                next_status = now + (status_period_s * (6 if episode else 1))
                out(f"[{now - t0:5.0f} s] status\n{sup.format_status()}")
            if timeout_s and now - t0 > timeout_s:
                out(f"timed out after {timeout_s:.0f} s\n{sup.format_status()}")
                code = 1
                break
    finally:
        sup.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    if episode and final:
        f = final[-1]
        if outcome is not None:
            outcome.append(f)
        out(f"episode {f.task} (seed {f.episode_seed}) ended: loop {f.loop_state} after {f.actions_executed} "
            f"actions{f' ({f.reason})' if f.reason else ''}")
        out(f"final IoU {f.iou:.3f} (start {f.iou_start:.3f}) after {time.monotonic() - t0:.0f} s")
        if f.objects and f.object_iou is not None:
            out("per object: " + ", ".join(f"{n} {v:.3f}" for n, v in zip(f.objects, f.object_iou))
                + f"; left where they were: {', '.join(f.set_aside) or 'none'}")
        out(f"logs: {sup.log_dir}/")
        return 0
    if episode and not code:
        out(f"stopped before the episode ended; logs: {sup.log_dir}/")
        return 1
    out(f"stopped; logs: {sup.log_dir}/")
    return code
