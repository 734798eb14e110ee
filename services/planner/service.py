"""Planner service: config → session → goal (latched), tracks, arm state → the closed loop
(shared/pipeline/planner.py) → arm commands, Plan and LoopStatus messages.

Callbacks only keep the newest goal, track and arm state; the loop runs in this service's worker thread.
After an episode ends the service waits for a newer goal and runs the loop again."""

from __future__ import annotations

import collections
import logging
import threading
import time

from shared import keys
from shared.bus import Bus
from shared.messages import ArmCommand, ArmState, ErrorReport, Goal, LoopStatus, Plan, RgbdFrame, Track
from shared.node import Node, service_main
from shared.pipeline.planner import ClosedLoop, PlannerServiceConfig

log = logging.getLogger("d3f.planner")


class BusLoopIO:
    """The loop's view of the bus (shared.pipeline.planner.LoopIO)."""

    def __init__(self, node: Node, cfg: PlannerServiceConfig, stop: threading.Event | None = None):
        self.node, self.cfg = node, cfg
        self._stop = stop or threading.Event()
        self._cond = threading.Condition()
        self._goal: Goal | None = None
        self._track: Track | None = None
        self._state: ArmState | None = None
        self._errors: collections.deque = collections.deque(maxlen=64)  # (arrival ns, ErrorReport)
        rig = cfg.rig
        node.subscribe(keys.goal(rig), self._on_goal, expected=Goal, history=True)
        node.subscribe(keys.tracks(rig), self._on_track, expected=Track, input="tracks",
                       stale_after_s=max(cfg.stale_after_s, 10.0))  # tracks stop while the arm works
        node.subscribe(keys.arm_state(rig, cfg.arm_id), self._on_state, expected=ArmState, input="arm_state",
                       stale_after_s=cfg.stale_after_s)
        node.subscribe(keys.errors(rig, "arm"), self._on_arm_error, expected=ErrorReport)
        # The newest frame of each camera (read once per goal, to refine the goal camera; decoding a frame costs
        # well under a millisecond, and malformed ones are reported like any input).
        self._frames: dict[str, RgbdFrame] = {}
        if cfg.refine_goal_camera:
            node.subscribe(keys.all_rgbd(rig), self._on_frame, expected=RgbdFrame)

    def _on_goal(self, key, msg: Goal):
        with self._cond:
            if self._goal is None or msg.stamp_ns >= self._goal.stamp_ns:
                self._goal = msg
            self._cond.notify_all()

    def _on_track(self, key, msg: Track):
        with self._cond:
            if self._track is None or msg.stamp_ns >= self._track.stamp_ns:
                self._track = msg
            self._cond.notify_all()

    def _on_state(self, key, msg: ArmState):
        with self._cond:
            self._state = msg

    def _on_arm_error(self, key, msg: ErrorReport):
        with self._cond:
            self._errors.append((time.time_ns(), msg))

    # -- LoopIO ----------------------------------------------------------------------------------------------
    def now_ns(self) -> int:
        return time.time_ns()

    def sleep(self, seconds: float) -> None:
        self._stop.wait(seconds)

    def send(self, cmd: ArmCommand) -> None:
        self.node.bus.publish(keys.arm_command(self.cfg.rig, self.cfg.arm_id), cmd)

    def arm_state(self) -> ArmState | None:
        with self._cond:
            return self._state

    def arm_errors_since(self, stamp_ns: int) -> list[ErrorReport]:
        with self._cond:
            return [e for t, e in self._errors if t >= stamp_ns]

    def track_after(self, stamp_ns: int, timeout_s: float) -> Track | None:
        with self._cond:
            ok = self._cond.wait_for(lambda: self._track is not None and self._track.stamp_ns >= stamp_ns,
                                     timeout_s)
            return self._track if ok else None

    def goal(self) -> Goal | None:
        with self._cond:
            return self._goal

    def _on_frame(self, key, msg: RgbdFrame):
        if msg.camera_id not in self.cfg.cameras:
            return  # only the rig's cameras are kept: made-up camera ids must not grow this
        with self._cond:
            self._frames[msg.camera_id] = msg
            self._cond.notify_all()

    def frame_set(self, cameras: list, timeout_s: float, tolerance_s: float = 0.05) -> list[RgbdFrame] | None:
        """One frame of each camera, all captured after this call and within tolerance_s of each other; None
        after timeout_s."""
        since = time.time_ns()

        def complete():
            got = [self._frames.get(c) for c in cameras]
            if any(f is None or f.stamp_ns < since for f in got):
                return False
            stamps = [f.stamp_ns for f in got]
            return max(stamps) - min(stamps) <= tolerance_s * 1e9

        with self._cond:
            if self._cond.wait_for(complete, timeout_s):
                return [self._frames[c] for c in cameras]
            return None

    def publish_plan(self, plan: Plan) -> None:
        self.node.bus.publish(keys.plan(self.cfg.rig), plan)

    def publish_status(self, status: LoopStatus) -> None:
        self.node.bus.publish_latched(keys.loop_status(self.cfg.rig), status)

    def report_error(self, message: str) -> None:
        self.node.bus.report_error(keys.tracks(self.cfg.rig), message)


def run(cfg: PlannerServiceConfig, stop: threading.Event, bus: Bus | None = None) -> list[LoopStatus]:
    """Run episodes until `stop`; returns the final LoopStatus of each."""
    node = Node("planner", cfg.rig, cfg.bus, bus=bus)
    io = BusLoopIO(node, cfg, stop)
    node.ready()
    outcomes = []
    last_goal = None
    # An episode that failed (the arm refused, an e-stop, no fresh track) is an error until a new goal.
    node.set_status_hook(lambda: ("error", f"loop failed: {outcomes[-1].reason}")
                         if outcomes and outcomes[-1].state == "failed" and io.goal().stamp_ns <= last_goal else None)
    try:
        while not stop.is_set():
            goal = io.goal()
            if goal is None or (last_goal is not None and goal.stamp_ns <= last_goal):
                stop.wait(0.1)
                continue
            last_goal = goal.stamp_ns
            loop = ClosedLoop(cfg, io, stop)
            try:
                status = loop.run()
            except Exception as exc:  # a bug or a backend failure: reported, the service stays up
                log.exception("the loop failed")
                node.bus.report_error(keys.loop_status(cfg.rig), f"loop failed: {type(exc).__name__}: {exc}")
                status = loop._report("failed", f"{type(exc).__name__}: {exc}")
            if status.final:
                outcomes.append(status)
    finally:
        node.close()
    return outcomes


def main(argv: list[str] | None = None) -> int:
    return service_main("planner", PlannerServiceConfig, run, argv)
