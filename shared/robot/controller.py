"""The arm controller: every target that reaches the joints passes the safety layer first.

Motions (joint goals, TCP goals, primitives) become time-parameterised trajectories from the *measured*
configuration, checked whole (every sample, the lines between samples, per-tick velocity and acceleration)
before the first target is sent, then streamed one control tick at a time. At every tick the e-stop, the
watchdog (a stalled control loop) and the measured state (`StateMonitor`: jumps beyond the velocity limits,
straying from the command) are checked. A streamed motion is done when the arm has arrived at its last sample
(`settle_tolerance_rad`, within `settle_timeout_s`), not when that sample was sent. Holds and stops send only configurations that passed the same checks.
A backend that executes trajectories on the hardware itself (Kortex) gets the checked trajectory whole and
calls back every control period for the same checks, plus one on how far the arm is from its plan.
Any exception during a motion stops the arm before it propagates.

The e-stop reaches the backend's own emergency stop from the thread that engages it, not at the next tick;
a fault or e-stop the arm reports latches the project's e-stop; the operator's clear clears the arm's faults.
Poses are TCP poses in the world frame here; the arm service converts from the arm base frame (Kinova's
convention) through `ArmMount`, the one place that knows where the arm stands. Joint angles are unwrapped
(shared/robot/angles.py), so a plan through ±π on a continuous joint is a short motion, not a turn.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from shared.robot.backend import ArmBackend, MeasuredState, TrajectoryRequest
from shared.robot import description as gen3
from shared.robot.angles import nearest_turn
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
        # One clock for the controller's deadlines and the backend's readings (their t_s and age_s): the
        # backend's own, where it has one (the Kortex backend's `clock`), else the monotonic clock.
        self.clock = clock or getattr(backend, "clock", None) or time.monotonic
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
        self.arm_fault = ""  # the fault the arm itself reports, while it lasts
        # First listener: the hardware's emergency stop runs before anything else hears of the e-stop.
        self.estop.listeners.insert(0, self._on_estop)

    # -- measured state -------------------------------------------------------------------------------------
    def measure(self) -> MeasuredState:
        """Read the backend and check the reading; an implausible one latches the e-stop (a fault) and
        marks the state untrusted until the operator clears the e-stop."""
        with self._lock:
            s = self.backend.read()
            if s.t_s != self._state_t:
                self._state_t, self._state_fresh_at = s.t_s, self.clock()
            self._note_arm_fault(s.arm_fault)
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

    def _note_arm_fault(self, fault: str) -> None:
        """A fault or hardware e-stop the arm reports latches the e-stop once, when it appears. The state is
        still believed (the arm says what is wrong, it does not contradict itself)."""
        appeared = bool(fault) and not self.arm_fault
        self.arm_fault = fault
        if appeared:
            log.error("the arm reports a fault: %s", fault)
            if not self.estop.engaged:
                self.estop.engage(f"the arm reports: {fault}", "arm")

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
        return self.execute(traj, interrupt, on_tick, speed_scale)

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
            # The same pose without an extra turn of a continuous joint.
            traj = joint_move(q, nearest_turn(res.q, q), v, a, speed_scale=speed_scale)
        return self.execute(traj, interrupt, on_tick, speed_scale)

    def _acc(self) -> np.ndarray:
        return np.full(7, self.limits.acceleration_rad_s2)

    def command_gripper(self, opening_m: float) -> None:
        self.estop.check()
        if not np.isfinite(opening_m) or not (0.0 <= opening_m <= gen3.GRIPPER_STROKE_M + 1e-9):
            raise SafetyError(f"gripper opening {opening_m} m outside 0 … {gen3.GRIPPER_STROKE_M} m")
        self.backend.send_gripper(float(opening_m))

    def execute(self, traj: JointTrajectory, interrupt=None, on_tick=None,
                speed_scale: float | None = None) -> ExecutionReport:
        """Check the whole trajectory against the measured state, then stream it one sample per tick (or hand
        it to a backend that executes trajectories itself). `interrupt()` → a reason string aborts (an external
        stop); `on_tick(state)` sees every measured state. `speed_scale` is the fraction of the velocity limits
        the motion was planned with (None: the trajectory's own peak). Raises SafetyError, with no motion,
        when the check fails; any other exception stops the arm first."""
        self.estop.check()
        state = self._trusted_state()
        self.safety.check_trajectory(traj, state.q_rad)
        if self.backend.executes_trajectories:
            return self._execute_on_backend(traj, interrupt, on_tick, speed_scale)
        dts = np.diff(traj.times_s)
        self.moving = True
        # The reading above was fresh; checking the trajectory may take a while on a loaded machine, and that
        # time is not the state going stale: staleness counts from the start of streaming.
        self._state_fresh_at = self.clock()
        try:
            self.watchdog.feed()
            for k in range(1, len(traj.q_rad)):
                reason, _ = self._tick(interrupt, on_tick)
                if reason:
                    self.stop(reason)
                    return ExecutionReport(False, reason, k)
                self._send(traj.q_rad[k])
                self.watchdog.feed()
                self.backend.advance(float(dts[k - 1]))
            reason, ticks = self._settle(traj.q_rad[-1], float(dts.min()) if len(dts) else 0.01, interrupt, on_tick)
            if reason:
                self.stop(reason)
                return ExecutionReport(False, reason, len(traj.q_rad) + ticks)
            return ExecutionReport(True, "done", len(traj.q_rad) + ticks)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        finally:
            self.moving = False
            self.watchdog.disarm()

    def _tick(self, interrupt, on_tick) -> tuple[str, MeasuredState]:
        """One control tick's checks while streaming: (why to stop, "" when none; the measured state)."""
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
        return reason or "", state

    def _settle(self, q_end: np.ndarray, period_s: float, interrupt, on_tick) -> tuple[str, int]:
        """After a streamed trajectory's last sample: that target held, with every tick's checks, until the
        arm is within settle_tolerance_rad of it and nearly still, for at most settle_timeout_s. The arm lags
        its stream (a few millimetres at the TCP when the last sample goes out): a motion reported done before
        it arrives has the fingers close, or open, that far from where the plan put them. Returns (why to
        stop, "" when none; ticks spent)."""
        tol, timeout = self.limits.settle_tolerance_rad, self.limits.settle_timeout_s
        deadline, ticks = self.clock() + timeout, 0
        while True:
            reason, state = self._tick(interrupt, on_tick)
            if reason:
                return reason, ticks
            off = float(np.abs(np.asarray(state.q_rad) - q_end).max())
            if off <= tol and float(np.abs(np.asarray(state.dq_rad_s)).max()) <= 10 * tol:
                return "", ticks
            if self.clock() >= deadline:
                log.debug("motion done %.4f rad from its target after %.2f s of settling", off, timeout)
                return "", ticks
            self.watchdog.feed()
            self.backend.advance(period_s)
            ticks += 1

    def _stop_after(self, exc: BaseException) -> None:
        """Stop the arm after an exception in a motion."""
        log.error("motion failed (%s: %s): stopping the arm", type(exc).__name__, exc)
        self.stop_or_halt(f"motion failed: {type(exc).__name__}")

    def stop_or_halt(self, reason: str) -> None:
        """After a failure: hold a checked configuration (`stop`); if even that raises, the backend's plain halt,
        without one. Never raises: it is what runs when something else already went wrong."""
        try:
            self.stop(reason)
        except Exception:
            log.exception("holding after the failure failed too; halting")
            try:
                self.backend.halt()
            except Exception:
                log.exception("halting failed: the arm may still be moving")

    def _velocity_cap(self, traj: JointTrajectory, speed_scale: float | None) -> np.ndarray:
        vmax = self.safety.velocity_limits
        if speed_scale is None:  # a trajectory planned elsewhere (a primitive): its own peak
            speed_scale = float(np.max(traj.max_velocity() / vmax)) if len(traj.times_s) > 1 else 0.0
        return vmax * float(np.clip(speed_scale, 0.05, 1.0))

    def _deviation(self, traj: JointTrajectory, q, t_s: float | None, window_s: float = 0.1) -> tuple[float, int]:
        """(rad, joint) of the measured q from the nearest plan sample within ±window_s of t_s (the plan's
        start before the hardware started playing it): how far the arm is off its plan, allowing for the
        time the feedback and the notifications take."""
        times = traj.times_s
        if t_s is None:
            near = traj.q_rad[:1]
        else:
            lo, hi = np.searchsorted(times, [t_s - window_s, t_s + window_s])
            near = traj.q_rad[max(0, min(lo, len(times) - 1)):max(hi, lo + 1)]
        err = np.abs(near - np.asarray(q)[None, :])
        k = int(np.argmin(err.max(axis=1)))
        return float(err[k].max()), int(np.argmax(err[k]))

    def _execute_on_backend(self, traj, interrupt, on_tick, speed_scale) -> ExecutionReport:
        """The hardware plays the checked trajectory; every period the backend polls back and this checks
        what streaming would: a stop, the watchdog, fresh and plausible state, the e-stop, and the distance
        from the plan (beyond `position_tolerance_rad` the motion is aborted)."""
        tol = self.limits.position_tolerance_rad
        ticks = [0]

        def poll(t_s):
            ticks[0] += 1
            reason = interrupt() if interrupt is not None else None
            if self.watchdog.expired():
                reason = f"watchdog: control loop stalled for more than {self.watchdog.timeout_s:.2f} s"
            self._last_target = traj.q_rad[0] if t_s is None else traj.sample(t_s)
            state = self.measure()
            stale_s = max(self.clock() - self._state_fresh_at, state.age_s)
            if stale_s > self.limits.state_timeout_s:
                reason = f"no new arm state for more than {self.limits.state_timeout_s:.2f} s"
            if on_tick is not None:
                on_tick(state)
            if self.estop.engaged:
                reason = f"e-stop: {self.estop.reason}"
            if not reason:
                dev, joint = self._deviation(traj, state.q_rad, t_s)
                if dev > tol:
                    reason = (f"joint {joint + 1} is {dev:.3f} rad from its plan at t = {t_s or 0.0:.2f} s "
                              f"(tolerance {tol})")
            self.watchdog.feed()
            return reason

        request = TrajectoryRequest(traj, self._velocity_cap(traj, speed_scale))
        self.moving = True
        self._state_fresh_at = self.clock()  # the reading's own age (age_s) still counts at every poll
        try:
            self.watchdog.feed()
            outcome = self.backend.execute_trajectory(request, poll)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        finally:
            self.moving = False
            self.watchdog.disarm()
        if not outcome.completed:
            self.stop(outcome.reason)
            return ExecutionReport(False, outcome.reason, ticks[0])
        self._last_target = np.array(traj.q_rad[-1], dtype=float)
        return ExecutionReport(True, "done", ticks[0])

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

    def _on_estop(self, ev) -> None:
        """EStop listener, in the engaging thread: the hardware's emergency stop, at once."""
        if not ev.engaged:
            return
        try:
            self.backend.emergency_stop(ev.reason)
        except Exception:  # the listener must not keep the e-stop from the other listeners
            log.exception("the backend's emergency stop failed")

    def engage_estop(self, reason: str = "e-stop", source: str = "local") -> None:
        """Latch the e-stop (any thread); a running motion stops at its next tick, an idle arm at the next
        `tick`."""
        self.estop.engage(reason, source)

    def clear_estop(self, source: str) -> None:
        """Re-arm only: the arm's own faults are cleared (raises, leaving the e-stop engaged, when the arm still
        reports one), no target is sent; the next motion plans from the measured configuration. The state
        monitor restarts from the next reading."""
        with self._lock:
            self.backend.clear_faults()
            self.arm_fault = ""
            self.estop.clear(source)
            self.state_monitor.reset()
            self.backend.reset_state_checks()
            self.trusted, self.fault = True, ""
            self._held_for_estop = False
            self._last_target = None
            self._last_good = None
