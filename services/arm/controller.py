"""The arm controller: every command goes through the safety layer before anything reaches the backend.

Trajectories are checked whole (every sample, every step, the workspace) before the first target is sent,
then streamed at their sampling period; the e-stop and the watchdog are checked at every tick.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from services.arm.backends import ArmBackend
from shared.robot.primitives import Segment
from shared.robot.safety import EStop, SafetyError, SafetyLimits, SafetyMonitor, Watchdog
from shared.robot.trajectory import JointTrajectory

log = logging.getLogger("d3f.arm")


@dataclass
class ExecutionReport:
    completed: bool
    reason: str
    ticks: int


class ArmController:
    def __init__(self, backend: ArmBackend, kin, limits: SafetyLimits | None = None, clock=None):
        self.backend = backend
        self.kin = kin
        self.safety = SafetyMonitor(kin, limits)
        self.estop = EStop()
        import time

        self.watchdog = Watchdog(self.safety.limits.watchdog_timeout_s, clock or time.monotonic)
        self._last_target: np.ndarray | None = None

    # -- single commands ------------------------------------------------------------------------------------
    def command_joint_position(self, q_rad, dt_s: float) -> None:
        """One streamed joint target, dt_s after the previous one; refused before sending if unsafe."""
        self.estop.check()
        q_rad = np.asarray(q_rad, dtype=float)
        self.safety.check_configuration(q_rad)
        ref = self._last_target if self._last_target is not None else self.backend.read().q_rad
        self.safety.check_step(ref, q_rad, dt_s)
        self.backend.send_joint_target(q_rad)
        self._last_target = q_rad
        self.watchdog.feed()

    def command_gripper(self, opening_m: float) -> None:
        self.estop.check()
        if not np.isfinite(opening_m) or not (-1e-9 <= opening_m <= 0.0851):
            raise SafetyError(f"gripper opening {opening_m} outside 0 … 0.085 m")
        self.backend.send_gripper(float(opening_m))

    def tick(self) -> bool:
        """Call periodically: stops the arm (hold) when the watchdog has expired. Returns True if stopped."""
        if self.watchdog.expired():
            log.warning("watchdog: no command for %.2f s, holding position", self.watchdog.timeout_s)
            self.stop()
            return True
        return False

    def stop(self) -> None:
        self.backend.hold()
        self._last_target = None
        self.watchdog.disarm()

    def engage_estop(self, reason: str = "e-stop") -> None:
        self.estop.engage(reason)
        self.stop()

    def clear_estop(self) -> None:
        self.estop.clear()

    # -- trajectories ---------------------------------------------------------------------------------------
    def execute(self, traj: JointTrajectory, interrupt=None) -> ExecutionReport:
        """Check the whole trajectory, then stream it; `interrupt()` → reason string to abort (e.g. a
        watchdog or an external stop). Raises SafetyError, with no motion, when the check fails."""
        self.estop.check()
        state = self.backend.read()
        self.safety.check_trajectory(traj, state.q_rad)
        self._last_target = traj.q_rad[0]
        dts = np.diff(traj.times_s)
        for k in range(1, len(traj.q_rad)):
            reason = interrupt() if interrupt is not None else None
            if self.estop.engaged:
                reason = f"e-stop: {self.estop.reason}"
            if reason:
                self.stop()
                return ExecutionReport(False, reason, k)
            self.backend.send_joint_target(traj.q_rad[k])
            self._last_target = traj.q_rad[k]
            self.watchdog.feed()
            self.backend.advance(float(dts[k - 1]))
        return ExecutionReport(True, "done", len(traj.q_rad))

    def run_segments(self, segments: list[Segment], settle_s: float = 0.3) -> ExecutionReport:
        """Execute a primitive. Each trajectory is re-anchored at the measured position if the arm lags."""
        ticks = 0
        for seg in segments:
            if seg.gripper_opening_m is not None:
                self.command_gripper(seg.gripper_opening_m)
            if seg.trajectory is not None:
                traj = seg.trajectory
                q_now = self.backend.read().q_rad
                if np.abs(traj.q_rad[0] - q_now).max() > 1e-3:
                    traj = JointTrajectory(traj.times_s.copy(), traj.q_rad.copy())
                    traj.q_rad[0] = q_now
                rep = self.execute(traj)
                ticks += rep.ticks
                if not rep.completed:
                    return ExecutionReport(False, f"{seg.label}: {rep.reason}", ticks)
            if seg.hold_s > 0 or seg.trajectory is not None:
                self.backend.advance(max(seg.hold_s, settle_s if seg.trajectory is not None else 0))
        return ExecutionReport(True, "done", ticks)
