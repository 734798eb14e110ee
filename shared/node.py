"""What every service shares: the `Node` base (session, liveliness token, heartbeats whose status is real,
input staleness, peer check), heartbeats, a stop event wired to SIGINT/SIGTERM, and the process entry point
that guarantees a signalled service is gone within a second."""

from __future__ import annotations

import argparse
import atexit
import logging
import os
import signal
import sys
import threading
import time

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig, env_overrides, load
from shared.messages import Heartbeat
from shared.pipeline.frameset import camera_messages

log = logging.getLogger(__name__)

# After SIGINT/SIGTERM a service's loop gets this long to finish cleanly before the process exits anyway.
STOP_GRACE_S = 0.8
# The thread-count variables of the numeric libraries (read by a library when it loads: they reach the
# processes a service starts, and the libraries it loads later).
# What torch (intra-op), BLAS and OpenCV read at import: a library imported after the budget is set starts with it.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def thread_budget(threads: int) -> int:
    """Limit this process's numeric thread pools (torch intra- and inter-op, OpenMP, BLAS, OpenCV) to
    `threads`; 0 leaves the libraries' defaults (one thread per core). Returns the budget applied.

    Several numeric processes on one host each default to a pool per core, and the pools spin against each
    other: measured on 2 cores, fusion of one frame set took 1.2 s alone and 4.4–4.9 s beside two busy loops
    with default pools. OpenMP keeps its thread count per calling thread, so a service applies the budget in
    every thread that runs numeric work (`service_main` does it in the main and the worker thread)."""
    if threads < 0:
        raise ValueError(f"threads must be 0 (library defaults) or a positive count, got {threads}")
    if threads == 0:
        return 0
    for var in THREAD_ENV:
        os.environ[var] = str(threads)
    # The pools of the libraries already loaded are set here; one imported later reads the variables above. So
    # a service that never needs torch (the router, the arm, the sim) does not pay 2 s of CPU importing it.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(threads)
        except RuntimeError:  # settable once, before the first inter-op work; the intra-op pool is what matters
            pass
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.setNumThreads(threads)
    return threads


class Heartbeats:
    """Publishes a Heartbeat for `service` every `period_s` from a daemon thread until stopped."""

    def __init__(self, bus: Bus, service: str, period_s: float = 1.0, status=lambda: "ok"):
        """`status()` returns "starting" | "ok" | "degraded" | "error" | "estop", or a (status, detail) pair."""
        self._bus, self._service, self._period, self._status = bus, service, period_s, status
        self._stop = threading.Event()
        self._start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"{service}-heartbeat", daemon=True)
        self._thread.start()

    def _run(self):
        seq = 0
        while not self._stop.wait(self._period):
            seq += 1
            try:
                status = self._status()
                status, detail = status if isinstance(status, tuple) else (status, "")
                self._bus.publish(keys.heartbeat(self._bus.rig, self._service),
                                  Heartbeat(rig=self._bus.rig, seq=seq, stamp_ns=time.time_ns(),
                                            service=self._service, status=status, detail=detail,
                                            uptime_s=time.monotonic() - self._start))
            except Exception:
                log.exception("heartbeat failed")

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2)


PEER_WAIT_S = 5.0


class Node:
    """The base of every service process: config → session → inputs → work → outputs.

    It owns the bus (session), a liveliness token on `keys.alive(rig, name, instance)`, heartbeats whose
    status says what is wrong: `error` with the reason set by `fail()`, `starting` until the service calls
    `ready()` (its subscriptions are declared and its models loaded: pub/sub does not replay to a subscriber
    declared later, so `ok` must not be said before), `degraded` naming the stalest
    declared input and its age (an input is stale when nothing arrived for its `stale_after_s`, counted from
    readiness until the first sample), else `ok`. A node that finds no peer or router within 5 s
    says so in its log and its heartbeat. Subscriptions through `subscribe(..., input=NAME)` mark arrivals.
    """

    def __init__(self, name: str, rig: str, bus_cfg: BusConfig | None = None, bus: Bus | None = None,
                 heartbeat_period_s: float = 1.0, peer_wait_s: float = PEER_WAIT_S):
        self.name, self.rig = name, rig
        self.instance = f"{os.getpid()}-{os.urandom(3).hex()}"
        self._own_bus = bus is None
        self.bus = bus or Bus(bus_cfg or BusConfig(), rig, name)
        self._lock = threading.Lock()
        self._inputs: dict[str, list[float]] = {}  # name → [stale_after_s, last arrival (monotonic)]
        self._error = ""
        self._extra_status = None
        self._started = time.monotonic()
        self._peer_wait_s = peer_wait_s
        self._no_peer = False
        self._ready = False
        self._starting_detail = "declaring subscriptions and loading models"
        self._token = self.bus.session.liveliness().declare_token(keys.alive(rig, name, self.instance))
        self._beats = Heartbeats(self.bus, name, heartbeat_period_s, status=self.status)

    # -- inputs -------------------------------------------------------------------------------------------
    def watch_input(self, name: str, stale_after_s: float) -> None:
        with self._lock:
            self._inputs[name] = [float(stale_after_s), self._started]

    def saw(self, name: str) -> None:
        with self._lock:
            if name in self._inputs:
                self._inputs[name][1] = time.monotonic()

    def subscribe(self, key_expr: str, on_message, expected=None, input: str | None = None,
                  stale_after_s: float = 2.0, history: bool = False):
        """Bus subscription; with `input`, each valid message marks that input fresh; with `history`, values
        latched before this node started arrive too (`Bus.publish_latched`)."""
        if input is None:
            return self.bus.subscribe(key_expr, on_message, expected, history=history)
        self.watch_input(input, stale_after_s)

        def marked(key, msg):
            self.saw(input)
            on_message(key, msg)

        return self.bus.subscribe(key_expr, marked, expected, history=history)

    def stale_inputs(self) -> list[tuple[str, float]]:
        """(name, age s) of every input older than its limit, stalest first."""
        now = time.monotonic()
        with self._lock:
            stale = [(n, now - t) for n, (limit, t) in self._inputs.items() if now - t > limit]
        return sorted(stale, key=lambda x: -x[1])

    # -- status -------------------------------------------------------------------------------------------
    def fail(self, reason: str) -> None:
        """Report `error` with this reason in every heartbeat until `recover()`."""
        with self._lock:
            self._error = reason

    def recover(self) -> None:
        with self._lock:
            self._error = ""

    def ready(self) -> None:
        """Say `ok` from now on (subject to inputs, errors and the status hook): call once every subscription
        is declared and every model loaded."""
        now = time.monotonic()
        with self._lock:
            was, self._ready = self._ready, True
            if not was:  # inputs are awaited from now on: staleness counts from readiness, not from start
                for watched in self._inputs.values():
                    watched[1] = max(watched[1], now)
        if not was:
            log.info("%s: ready after %.1f s", self.name, time.monotonic() - self._started)

    def starting(self, detail: str) -> None:
        """What the heartbeat's `starting` names while the service is not ready yet."""
        with self._lock:
            self._starting_detail = detail

    @property
    def is_ready(self) -> bool:
        with self._lock:
            return self._ready

    def set_status_hook(self, hook) -> None:
        """`hook()` → None, or a (status, detail) that overrides ok/degraded (e.g. the arm's e-stop)."""
        self._extra_status = hook

    def _check_peers(self) -> None:
        if self._no_peer or time.monotonic() - self._started < self._peer_wait_s:
            return
        try:
            info = self.bus.session.info
            alone = not list(info.peers_zid()) and not list(info.routers_zid())
        except Exception:
            return
        if alone:
            self._no_peer = True
            log.warning("%s: no Zenoh peer or router found within %.0f s: check bus.connect / bus.listen "
                        "(and that the router is running)", self.name, self._peer_wait_s)

    def status(self) -> tuple[str, str]:
        self._check_peers()
        with self._lock:
            error, ready, starting = self._error, self._ready, self._starting_detail
        if error:
            return "error", error
        if not ready:
            return "starting", starting
        if self._extra_status is not None:
            extra = self._extra_status()
            if extra:
                return extra
        stale = self.stale_inputs()
        if stale:
            return "degraded", "; ".join(f"{n} stale {age:.1f} s" for n, age in stale)
        if self._no_peer:
            return "degraded", "no peer or router"
        return "ok", ""

    def close(self) -> None:
        self._beats.stop()
        try:
            self._token.undeclare()
        except Exception:  # the session may already be closed
            pass
        if self._own_bus:
            self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop


def publish_frame(bus: Bus, rig: str, seq: int, stamp_ns: int, camera_id: str, color, depth_m, intrinsics,
                  world_to_camera, seg=None, labels: dict | None = None) -> None:
    """One camera's RgbdFrame and, for simulated sources with ground truth, its segmentation as
    InstanceMasks labelled sim-oracle (labels: instance id → name); see `camera_messages`."""
    frame, masks = camera_messages(rig, seq, stamp_ns, camera_id, color, depth_m, intrinsics, world_to_camera,
                                   seg, labels)
    bus.publish(keys.rgbd(rig, camera_id), frame)
    if masks is not None:
        bus.publish(keys.masks(rig, camera_id), masks)


def _exit_now(code: int) -> None:
    """End the process at once: run the atexit handlers (log flushing among them), flush stdio, then skip
    the interpreter's teardown of every module, which with torch loaded alone takes ~0.5 s."""
    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)


def service_main(name: str, config_cls, run, argv: list[str] | None = None,
                 grace_s: float = STOP_GRACE_S) -> int:
    """`d3f service <name> [--config FILE] [--set key=value ...]`: load the typed config, run until signalled.

    `run(cfg, stop)` works in a worker thread; the main thread only waits, because Python runs signal
    handlers in the main thread and a main thread inside a long native call (a torch kernel, a blocking
    read) would not run them until that call returns. After a signal the worker gets `grace_s` to notice
    `stop` and clean up (close its session); then the process exits, at once, whether or not the worker is
    done: a stop request is never held hostage by the work it stops (a worker stuck in native code, or not
    checking `stop`, is abandoned). Exit status 0 for a signalled stop, 1 if the worker failed while
    stopping. Without a signal, returns 0 when `run` returns and re-raises what it raised.
    """
    p = argparse.ArgumentParser(prog=f"d3f service {name}")
    p.add_argument("--config", default=None, help="YAML file under deploy/")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value (after those of the D3F_SET environment variable)")
    args = p.parse_args(argv)
    cfg = load(config_cls, args.config, env_overrides() + args.set)
    threads = thread_budget(int(getattr(cfg, "threads", 1)))
    log.info("%s: %s", name, f"{threads} numeric thread(s)" if threads else "numeric threads: library defaults")
    stop = stop_on_signals()
    done = threading.Event()
    failure: list[BaseException] = []

    def work():
        try:
            thread_budget(threads)  # OpenMP's thread count belongs to the calling thread
            run(cfg, stop)
        except BaseException as exc:  # handed to the main thread, which decides the exit
            failure.append(exc)
        finally:
            done.set()

    # A daemon thread: if it is abandoned after the grace period, it cannot keep the interpreter alive.
    threading.Thread(target=work, name=f"{name}-service", daemon=True).start()
    while not done.wait(0.05):
        if stop.is_set():
            if not done.wait(grace_s):
                log.warning("%s: still busy %.1f s after the stop signal; exiting without waiting for it",
                            name, grace_s)
                _exit_now(0)
            if failure:
                log.error("%s failed while stopping", name, exc_info=failure[0])
                _exit_now(1)
            log.info("%s stopped", name)
            _exit_now(0)
    if stop.is_set():  # the worker ended right after the signal: the same fast exit, not a full teardown
        if failure:
            log.error("%s failed while stopping", name, exc_info=failure[0])
            _exit_now(1)
        log.info("%s stopped", name)
        _exit_now(0)
    if failure:
        raise failure[0]
    return 0
