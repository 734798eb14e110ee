"""The safety layer every arm command passes through, before any motion.

Refused, with a SafetyError naming the reason and nothing sent to the arm: non-finite values, joint targets
outside the position limits, steps faster than the velocity limits, and configurations whose tool or any link
leaves the workspace box or goes below the table plane. A watchdog stops the arm when commands stop arriving;
an e-stop holds position until it is cleared.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


class SafetyError(ValueError):
    """A command the safety layer refused; nothing was sent."""


@dataclass
class SafetyLimits:
    workspace_min_m: tuple = (-0.95, -0.75, -0.01)  # world box every link origin and the TCP must stay in
    workspace_max_m: tuple = (0.7, 0.75, 1.3)
    table_z_m: float = 0.0
    table_clearance_m: float = 0.005  # the TCP and fingers stay this far above the table top
    base_xy_m: tuple = (-0.55, 0.0)  # links near the base may sit on the table
    base_keepout_radius_m: float = 0.12
    velocity_scale: float = 1.0  # fraction of the joint velocity limits allowed
    watchdog_timeout_s: float = 0.25
    position_tolerance_rad: float = 0.05  # a trajectory must start this close to the measured position


class SafetyMonitor:
    def __init__(self, kin, limits: SafetyLimits | None = None):
        self.kin = kin
        self.limits = limits or SafetyLimits()

    def _finite(self, name, arr):
        arr = np.asarray(arr, dtype=float)
        if not np.isfinite(arr).all():
            raise SafetyError(f"{name} contains NaN or inf")
        return arr

    def check_configuration(self, q) -> None:
        q = self._finite("joint target", q)
        if q.shape != (7,):
            raise SafetyError(f"joint target must have 7 values, got shape {q.shape}")
        low, high = self.kin.lower, self.kin.upper
        bad = np.nonzero((q < low - 1e-9) | (q > high + 1e-9))[0]
        if len(bad):
            i = int(bad[0])
            raise SafetyError(f"joint {i + 1} target {q[i]:.3f} rad outside [{low[i]:.3f}, {high[i]:.3f}]")
        lo = np.asarray(self.limits.workspace_min_m)
        hi = np.asarray(self.limits.workspace_max_m)
        frames = self.kin.all_frames(q)
        base = np.asarray(self.limits.base_xy_m)
        for name, pose in frames.items():
            p = pose[:3, 3]
            if np.any(p < lo) or np.any(p > hi):
                raise SafetyError(f"{name} would leave the workspace box at {np.round(p, 3).tolist()}")
            near_base = np.linalg.norm(p[:2] - base) < self.limits.base_keepout_radius_m
            tool = name in ("tool_frame", "end_effector_link", "left_finger_link", "right_finger_link")
            floor = self.limits.table_z_m + (self.limits.table_clearance_m if tool else 0.0)
            if p[2] < floor and not near_base:
                raise SafetyError(f"{name} would go below the table plane (z = {p[2]:.3f} m)")
        # Link frames sit at the finger roots; the fingertips reach past the TCP along its z axis.
        tcp = frames.get("tool_frame")
        if tcp is not None:
            from shared.robot.description import FINGER_LENGTH_M, GRIPPER_BASE_LENGTH_M, TCP_OFFSET_M

            reach = GRIPPER_BASE_LENGTH_M + FINGER_LENGTH_M - TCP_OFFSET_M
            tip = tcp[:3, 3] + tcp[:3, 2] * reach
            if tip[2] < self.limits.table_z_m - 1e-6:
                raise SafetyError(f"the fingertips would go below the table plane (z = {tip[2]:.3f} m)")

    def check_pose(self, pose) -> None:
        pose = self._finite("pose", pose)
        if pose.shape != (4, 4):
            raise SafetyError("pose must be 4×4")
        p = pose[:3, 3]
        if p[2] < self.limits.table_z_m + self.limits.table_clearance_m:
            raise SafetyError(f"target z = {p[2]:.3f} m is below the table plane")
        lo, hi = np.asarray(self.limits.workspace_min_m), np.asarray(self.limits.workspace_max_m)
        if np.any(p < lo) or np.any(p > hi):
            raise SafetyError(f"target {np.round(p, 3).tolist()} outside the workspace box")

    def check_step(self, q_from, q_to, dt_s: float) -> None:
        """Velocity limit between two consecutive targets dt_s apart."""
        q_from = self._finite("current position", q_from)
        q_to = self._finite("joint target", q_to)
        if dt_s <= 0:
            raise SafetyError("time step must be positive")
        vel = np.abs(q_to - q_from) / dt_s
        vmax = self.kin.velocity_limits * self.limits.velocity_scale
        bad = np.nonzero(vel > vmax * (1 + 1e-6))[0]
        if len(bad):
            i = int(bad[0])
            raise SafetyError(f"joint {i + 1} would move at {vel[i]:.2f} rad/s, limit {vmax[i]:.2f}")

    def check_trajectory(self, traj, q_current) -> None:
        """Every sample and every step of a trajectory, before the first is sent."""
        q_current = self._finite("current position", q_current)
        if len(traj.q_rad) == 0:
            raise SafetyError("empty trajectory")
        if np.abs(traj.q_rad[0] - q_current).max() > self.limits.position_tolerance_rad:
            raise SafetyError("trajectory does not start at the measured joint position")
        self._finite("trajectory", traj.q_rad)
        dts = np.diff(traj.times_s)
        if len(dts) and (dts <= 0).any():
            raise SafetyError("trajectory times must increase")
        for k in range(len(traj.q_rad)):
            self.check_configuration(traj.q_rad[k])
            if k:
                self.check_step(traj.q_rad[k - 1], traj.q_rad[k], float(dts[k - 1]))


class Watchdog:
    """Expires when `feed` has not been called for timeout_s."""

    def __init__(self, timeout_s: float, clock=time.monotonic):
        self.timeout_s = timeout_s
        self._clock = clock
        self._last: float | None = None

    def feed(self) -> None:
        self._last = self._clock()

    def disarm(self) -> None:
        self._last = None

    @property
    def armed(self) -> bool:
        return self._last is not None

    def expired(self) -> bool:
        return self._last is not None and self._clock() - self._last > self.timeout_s


class EStop:
    """Latched emergency stop: once engaged, every motion command is refused until `clear`."""

    def __init__(self):
        self.engaged = False
        self.reason = ""

    def engage(self, reason: str = "e-stop") -> None:
        self.engaged = True
        self.reason = reason

    def clear(self) -> None:
        self.engaged = False
        self.reason = ""

    def check(self) -> None:
        if self.engaged:
            raise SafetyError(f"e-stop engaged ({self.reason}); clear it first")
