"""The arm controller: every target that reaches the joints passes the safety layer first.

Motions (joint goals, TCP goals, primitives) become time-parameterised trajectories from the *measured*
configuration, checked whole (every sample, the lines between samples, per-tick velocity and acceleration)
before the first target is sent, then streamed one control tick at a time. At every tick the e-stop, the
watchdog (a stalled control loop) and the measured state (`StateMonitor`: jumps beyond the velocity limits,
straying from the command) are checked. Holds and stops send only configurations that passed the same checks.
Poses are TCP poses in the world frame here; the arm service converts from the arm base frame (Kinova's
convention) through `ArmMount`, the one place that knows where the arm stands.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from services.arm.backends import ArmBackend, MeasuredState
from shared.robot import description as gen3
from shared.robot.primitives import Segment
from shared.robot.safety import EStop, SafetyError, SafetyLimits, SafetyMonitor, StateFault, StateMonitor, Watchdog
from shared.robot.trajectory import JointTrajectory, PlanningError, cartesian_line, joint_move

log = logging.getLogger("d3f.arm")


@dataclass
class ExecutionReport:
    completed: bool
    reason: str
    ticks: int


class ArmController:
    """Drives `backend` under the safety layer. Thread-safe for `engage_estop` (any thread) and
    `clear_estop` (the operator's channel); everything else runs in one control thread."""

    def __init__(self, backend: ArmBackend, kin, limits: SafetyLimits | None = None, clock=None):
        self.backend = backend
        self.kin = kin
        self.safety = SafetyMonitor(kin, limits)
        self.limits = self.safety.limits
        self.estop = EStop()
        self.clock = clock or time.monotonic
        self.watchdog = Watchdog(self.limits.watchdog_timeout_s, self.clock)
        self.state_monitor = StateMonitor(kin.velocity_limits, self.limits)
        self._lock = threading.RLock()
        self._last_target: np.ndarray | None = None  # the last configuration sent (it passed the checks)
        self._last_good: MeasuredState | None = None  # the last measured state that was believed
        self.trusted = True
        self.fault = ""
        self._held_for_estop = False
        self.moving = False
        self._state_t: float | None = None  # the backend time of the newest reading
        self._state_fresh_at = self.clock()  # when (controller clock) a new reading last arrived

    # -- measured state -------------------------------------------------------------------------------------
    def measure(self) -> MeasuredState:
        """Read the backend and check the reading; an implausible one latches the e-stop (a fault) and
        marks the state untrusted until the operator clears the e-stop."""
        with self._lock:
            s = self.backend.read()
            if s.t_s != self._state_t:
                self._state_t, self._state_fresh_at = s.t_s, self.clock()
            try:
                if s.fault:
                    raise StateFault(s.fault)
                self.state_monitor.check(s.q_rad, s.t_s, self._last_target)
                if self.trusted:
                    self._last_good = s
            except StateFault as exc:
                if self.trusted:
                    self.trusted = False
                    self.fault = str(exc)
                    log.error("arm state fault: %s", exc)
                    self.estop.engage(f"state fault: {exc}", "state monitor")
            return s

    def _trusted_state(self) -> MeasuredState:
        s = self.measure()
        if not self.trusted:
            raise SafetyError(f"measured state is not trusted ({self.fault}); the operator must clear the e-stop")
        return s

    # -- motions --------------------------------------------------------------------------------------------
    def move_joints(self, q_goal, speed_scale: float = 1.0, interrupt=None, on_tick=None) -> ExecutionReport:
        """A synchronised joint-space move from the measured configuration to q_goal (7,) rad."""
        self.estop.check()
        q_goal = np.asarray(q_goal, dtype=float)
        self.safety.check_configuration(q_goal)
        q = self._trusted_state().q_rad
        traj = joint_move(q, q_goal, self.safety.velocity_limits, self._acc(), speed_scale=speed_scale)
        return self.execute(traj, interrupt, on_tick)

    def move_tcp(self, pose_world, speed_scale: float = 1.0, interrupt=None, on_tick=None) -> ExecutionReport:
        """The TCP to pose_world (4, 4, world frame): a straight line when one exists, else a joint move to
        an IK solution near the measured configuration."""
        self.estop.check()
        self.safety.check_pose(pose_world)
        q = self._trusted_state().q_rad
        v, a = self.safety.velocity_limits, self._acc()
        try:
            traj = cartesian_line(self.kin, q, pose_world, v_max=v, a_max=a, speed_scale=speed_scale)
        except PlanningError:
            res = self.kin.ik(pose_world, q)
            if not res.success:
                raise PlanningError(f"pose unreachable: {res.message}") from None
            traj = joint_move(q, res.q, v, a, speed_scale=speed_scale)
        return self.execute(traj, interrupt, on_tick)

    def _acc(self) -> np.ndarray:
        return np.full(7, self.limits.acceleration_rad_s2)

    def command_gripper(self, opening_m: float) -> None:
        self.estop.check()
        if not np.isfinite(opening_m) or not (0.0 <= opening_m <= gen3.GRIPPER_STROKE_M + 1e-9):
            raise SafetyError(f"gripper opening {opening_m} m outside 0 … {gen3.GRIPPER_STROKE_M} m")
        self.backend.send_gripper(float(opening_m))

    def execute(self, traj: JointTrajectory, interrupt=None, on_tick=None) -> ExecutionReport:
        """Check the whole trajectory against the measured state, then stream it one sample per tick.
        `interrupt()` → a reason string aborts (an external stop); `on_tick(state)` sees every measured state.
        Raises SafetyError, with no motion, when the check fails."""
        self.estop.check()
        state = self._trusted_state()
        self.safety.check_trajectory(traj, state.q_rad)
        dts = np.diff(traj.times_s)
        self.moving = True
        try:
            self.watchdog.feed()
            for k in range(1, len(traj.q_rad)):
                reason = interrupt() if interrupt is not None else None
                if self.watchdog.expired():
                    reason = f"watchdog: control loop stalled for more than {self.watchdog.timeout_s:.2f} s"
                state = self.measure()
                if self.clock() - self._state_fresh_at > self.limits.state_timeout_s:
                    reason = f"no new arm state for more than {self.limits.state_timeout_s:.2f} s"
                if on_tick is not None:
                    on_tick(state)
                if self.estop.engaged:
                    reason = f"e-stop: {self.estop.reason}"
                if reason:
                    self.stop(reason)
                    return ExecutionReport(False, reason, k)
                self._send(traj.q_rad[k])
                self.watchdog.feed()
                self.backend.advance(float(dts[k - 1]))
            return ExecutionReport(True, "done", len(traj.q_rad))
        finally:
            self.moving = False
            self.watchdog.disarm()

    def _send(self, q_checked: np.ndarray) -> None:
        self.backend.send_joint_target(q_checked)
        self._last_target = np.array(q_checked, dtype=float)

    def run_segments(self, segments: list[Segment], settle_s: float = 0.3) -> ExecutionReport:
        """Execute a primitive. A trajectory that no longer starts at the measured configuration (the arm
        lags its plan) gets a checked joint move to its start first."""
        ticks = 0
        for seg in segments:
            if seg.gripper_opening_m is not None:
                self.command_gripper(seg.gripper_opening_m)
            if seg.trajectory is not None:
                traj = seg.trajectory
                q_now = self._trusted_state().q_rad
                if np.abs(traj.q_rad[0] - q_now).max() > 1e-3:
                    lead = joint_move(q_now, traj.q_rad[0], self.safety.velocity_limits, self._acc())
                    rep = self.execute(lead)
                    ticks += rep.ticks
                    if not rep.completed:
                        return ExecutionReport(False, f"{seg.label}: {rep.reason}", ticks)
                rep = self.execute(traj)
                ticks += rep.ticks
                if not rep.completed:
                    return ExecutionReport(False, f"{seg.label}: {rep.reason}", ticks)
            if seg.hold_s > 0 or seg.trajectory is not None:
                self.backend.advance(max(seg.hold_s, settle_s if seg.trajectory is not None else 0))
        return ExecutionReport(True, "done", ticks)

    # -- stopping -------------------------------------------------------------------------------------------
    def hold_target(self) -> np.ndarray | None:
        """Where to hold: the measured configuration if it is believed and safe, else the last target sent
        (it passed every check), else nothing (the arm keeps what it was given)."""
        candidates = []
        if self.trusted:
            s = self.measure()
            if self.trusted:
                candidates.append(s.q_rad)
        if self._last_target is not None:
            candidates.append(self._last_target)
        elif self._last_good is not None:
            candidates.append(self._last_good.q_rad)
        for q in candidates:
            try:
                self.safety.check_configuration(q)
                return np.asarray(q, dtype=float)
            except SafetyError as exc:
                log.warning("not holding at %s: %s", np.round(q, 3).tolist(), exc)
        return None

    def stop(self, reason: str = "stop") -> None:
        """Stop moving: the backend holds a checked configuration (or stops on its own, e.g. Kortex Stop)."""
        q = self.hold_target()
        self.backend.hold(q)
        if q is not None:
            self._last_target = q
        if self.estop.engaged:
            self._held_for_estop = True
        self.watchdog.disarm()
        log.info("holding (%s)", reason)

    def tick(self) -> MeasuredState:
        """Call once per control period when no motion runs: checks the state, holds once after an e-stop
        engaged from another thread, returns the measured state."""
        s = self.measure()
        if self.estop.engaged and not self._held_for_estop:
            self.stop(f"e-stop: {self.estop.reason}")
        return s

    def engage_estop(self, reason: str = "e-stop", source: str = "local") -> None:
        """Latch the e-stop (any thread); a running motion stops at its next tick, an idle arm at the next
        `tick`."""
        self.estop.engage(reason, source)

    def clear_estop(self, source: str) -> None:
        """Re-arm only: nothing is sent; the next motion plans from the measured configuration. The state
        monitor restarts from the next reading."""
        with self._lock:
            self.estop.clear(source)
            self.state_monitor.reset()
            self.backend.reset_state_checks()
            self.trusted, self.fault = True, ""
            self._held_for_estop = False
            self._last_target = None
            self._last_good = None
