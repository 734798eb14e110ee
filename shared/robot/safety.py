"""The safety layer every target passes through before it reaches the joints.

Refused, with a SafetyError naming the reason and nothing sent to the arm: non-finite values, configurations
outside the joint position limits, configurations whose TCP, fingertips or any link leave the workspace box or
go below the table plane, and trajectories that do not start at the measured configuration or whose samples,
the straight lines between them, per-tick velocities or accelerations break the limits.

Measured state is checked too (`StateMonitor`): a reading that jumps further than the velocity limits allow
since the previous one, or strays from what was commanded, is a fault; the controller latches the e-stop.
The e-stop (`EStop`) is latched and thread-safe; engaging and clearing record their source.
All positions here are in the world frame (table top z = 0); joint vectors are 7 angles in radians.
"""

from __future__ import annotations

import collections

import threading
import time
from dataclasses import dataclass

import numpy as np

from shared.robot import description as gen3
from shared.robot.trajectory import sampled_acceleration


class SafetyError(ValueError):
    """A command the safety layer refused; nothing was sent."""


class StateFault(SafetyError):
    """Measured state that cannot be true (a jump beyond the velocity limits, far from the command)."""


TOOL_FRAMES = ("tool_frame", "end_effector_link", "left_finger_link", "right_finger_link")


@dataclass
class SafetyLimits:
    workspace_min_m: tuple = (-0.95, -0.75, -0.01)  # world box every link origin and the TCP must stay in
    workspace_max_m: tuple = (0.7, 0.75, 1.3)
    table_z_m: float = 0.0
    table_clearance_m: float = 0.005  # the TCP and fingers stay this far above the table top
    base_keepout_radius_m: float = 0.12  # links this close to the base axis may sit on the table
    velocity_scale: float = 1.0  # fraction of the joint velocity limits allowed
    acceleration_rad_s2: float = 2.8  # per-joint acceleration limit of any trajectory (≥ 2× the velocity limits)
    watchdog_timeout_s: float = 0.25  # the control loop may not stall longer than this during a motion
    state_timeout_s: float = 0.5  # a motion stops when the measured state has not changed for this long
    max_motion_duration_s: float = 60.0  # longer trajectories are refused (a goal many turns away)
    position_tolerance_rad: float = 0.05  # a trajectory must start this close to the measured position
    interpolation_step_rad: float = 0.02  # between trajectory samples, configurations are checked this densely
    # Measured-state plausibility (see StateMonitor).
    state_velocity_margin: float = 1.3  # a reading may move at most this × the velocity limits since the last
    state_slack_rad: float = 0.01  # plus this much (sensor noise, timing jitter)
    # Readings are compared with the newest believed one at least this much older (arrival times): states
    # that were delayed and arrive together in a burst then count the time they really span.
    state_window_s: float = 0.05
    max_tracking_error_rad: float = 0.35  # measured vs commanded (the arm lags ~0.25 s at full speed)
    # A streamed motion ends when every joint is this close to its last target and nearly still (at most
    # 10× this per second), or this long after its last sample: 1 mrad is ~0.7 mm at the TCP at full reach.
    settle_tolerance_rad: float = 0.001
    settle_timeout_s: float = 1.0

    def validate(self) -> None:
        lo, hi = np.asarray(self.workspace_min_m, float), np.asarray(self.workspace_max_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
            raise ValueError(f"workspace box must be min < max on x, y, z, got {self.workspace_min_m} … "
                             f"{self.workspace_max_m}")
        for name in ("velocity_scale",):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("acceleration_rad_s2", "watchdog_timeout_s", "state_timeout_s", "max_motion_duration_s",
                     "position_tolerance_rad",
                     "interpolation_step_rad", "settle_tolerance_rad", "state_velocity_margin", "max_tracking_error_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")
        if not 0 <= self.settle_timeout_s <= 10:
            raise ValueError(f"settle_timeout_s must be in [0, 10] s, got {self.settle_timeout_s}")
        if self.table_clearance_m < 0 or self.state_slack_rad < 0 or not 0 <= self.state_window_s <= 1:
            raise ValueError("table_clearance_m and state_slack_rad must be ≥ 0, state_window_s in [0, 1]")


class SafetyMonitor:
    """Configuration, pose and trajectory checks against `kin` (Gen3Kinematics, world frame) and the limits."""

    def __init__(self, kin, limits: SafetyLimits | None = None):
        self.kin = kin
        self.limits = limits or SafetyLimits()
        self.limits.validate()

    @property
    def velocity_limits(self) -> np.ndarray:
        return self.kin.velocity_limits * self.limits.velocity_scale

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
        base = self.kin.mount.xyz_m[:2]
        for name, pose in frames.items():
            p = pose[:3, 3]
            if np.any(p < lo) or np.any(p > hi):
                raise SafetyError(f"{name} would leave the workspace box at {np.round(p, 3).tolist()}")
            near_base = np.hypot(p[0] - base[0], p[1] - base[1]) < self.limits.base_keepout_radius_m
            floor = self.limits.table_z_m + (self.limits.table_clearance_m if name in TOOL_FRAMES else 0.0)
            if p[2] < floor and not near_base:
                raise SafetyError(f"{name} would go below the table plane (z = {p[2]:.3f} m)")
        # Link frames sit at the finger roots; the fingertips reach past the TCP along its z axis.
        tcp = frames.get(gen3.TCP_LINK)
        if tcp is not None:
            reach = gen3.GRIPPER_BASE_LENGTH_M + gen3.FINGER_LENGTH_M - gen3.TCP_OFFSET_M
            tip = tcp[:3, 3] + tcp[:3, 2] * reach
            if tip[2] < self.limits.table_z_m - 1e-6:
                raise SafetyError(f"the fingertips would go below the table plane (z = {tip[2]:.3f} m)")

    def check_pose(self, pose_world) -> None:
        """A TCP target (4, 4) in the world frame: finite, rigid, above the table, inside the workspace."""
        pose = self._finite("pose", pose_world)
        if pose.shape != (4, 4):
            raise SafetyError("pose must be 4×4")
        rot = pose[:3, :3]
        if not np.allclose(pose[3], [0, 0, 0, 1]) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(rot) < 0:
            raise SafetyError("pose is not a rigid transform")
        p = pose[:3, 3]
        if p[2] < self.limits.table_z_m + self.limits.table_clearance_m:
            raise SafetyError(f"target z = {p[2]:.3f} m is below the table plane")
        lo, hi = np.asarray(self.limits.workspace_min_m), np.asarray(self.limits.workspace_max_m)
        if np.any(p < lo) or np.any(p > hi):
            raise SafetyError(f"target {np.round(p, 3).tolist()} outside the workspace box")

    def check_segment(self, q_from, q_to) -> None:
        """Every configuration on the straight joint-space line between two checked samples."""
        step = float(np.abs(q_to - q_from).max())
        n = int(np.ceil(step / self.limits.interpolation_step_rad))
        for k in range(1, n):
            self.check_configuration(q_from + (q_to - q_from) * (k / n))

    def check_trajectory(self, traj, q_current) -> None:
        """The whole trajectory before its first target is sent: it starts at the measured configuration,
        every sample and the straight line between consecutive samples is a safe configuration, and the
        per-tick velocity and acceleration (from rest to rest) stay within the limits."""
        q_current = self._finite("current position", q_current)
        q = self._finite("trajectory", traj.q_rad)
        times = self._finite("trajectory times", traj.times_s)
        if len(q) == 0 or q.ndim != 2 or q.shape[1] != 7 or times.shape != (len(q),):
            raise SafetyError(f"trajectory must be (T, 7) samples with T times, got {q.shape}, {times.shape}")
        if np.abs(q[0] - q_current).max() > self.limits.position_tolerance_rad:
            raise SafetyError(f"trajectory starts {np.abs(q[0] - q_current).max():.3f} rad from the measured "
                              f"joint position (tolerance {self.limits.position_tolerance_rad})")
        dts = np.diff(times)
        if len(dts) and (dts <= 0).any():
            raise SafetyError("trajectory times must increase")
        if times[-1] - times[0] > self.limits.max_motion_duration_s:
            raise SafetyError(f"trajectory lasts {times[-1] - times[0]:.1f} s, more than the "
                              f"{self.limits.max_motion_duration_s:.0f} s allowed for one motion")
        for k in range(len(q)):
            self.check_configuration(q[k])
            if k:
                self.check_segment(q[k - 1], q[k])
        if len(q) < 2:
            return
        vel = np.diff(q, axis=0) / dts[:, None]
        vmax = self.velocity_limits
        over = np.argwhere(np.abs(vel) > vmax * (1 + 1e-6))
        if len(over):
            k, i = (int(v) for v in over[0])
            raise SafetyError(f"joint {i + 1} would move at {abs(vel[k, i]):.2f} rad/s at tick {k + 1}, "
                              f"limit {vmax[i]:.2f}")
        acc = sampled_acceleration(times, q)  # the arm is at rest before the first sample and holds the last
        amax = self.limits.acceleration_rad_s2 * 1.05  # sampling a smooth profile overshoots it slightly
        over = np.argwhere(np.abs(acc) > amax)
        if len(over):
            k, i = (int(v) for v in over[0])
            raise SafetyError(f"joint {i + 1} would accelerate at {abs(acc[k, i]):.2f} rad/s² at tick {k}, "
                              f"limit {self.limits.acceleration_rad_s2:.2f}")


class StateMonitor:
    """Believes a measured configuration only if the arm could have got there.

    A reading (q (7,) rad at t_s, a monotonic time of the measurement) is a fault when it is not finite,
    when any joint moved further than `state_velocity_margin` × its velocity limit allows (+
    `state_slack_rad`) since the reference reading, or when it is more than `max_tracking_error_rad` from
    the target the arm was last commanded to track. The reference is the newest believed reading at least
    `state_window_s` older (else the oldest one kept): over a bus, states held up by a busy host arrive
    together, and compared with each other they would seem to move in no time. A fault never becomes a
    reference. The first reading (and the one after `reset`) is believed as it is.
    """

    _KEEP_S = 1.0  # believed readings kept as references

    def __init__(self, velocity_limits, limits: SafetyLimits):
        self.vmax = np.asarray(velocity_limits, dtype=float)
        self.limits = limits
        self._history: collections.deque = collections.deque()  # (t_s, q (7,)) believed, oldest first

    def reset(self) -> None:
        self._history.clear()

    def _reference(self, t_s: float):
        ref = self._history[0]
        for t, q in reversed(self._history):
            if t <= t_s - self.limits.state_window_s:
                ref = (t, q)
                break
        return ref

    def check(self, q_rad, t_s: float, q_commanded=None) -> None:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (7,) or not np.isfinite(q).all():
            raise StateFault(f"measured joint positions are not 7 finite values: {q.tolist()}")
        if self._history:
            t_ref, q_ref = self._reference(float(t_s))
            dt = max(float(t_s) - t_ref, 0.0)
            allowed = self.vmax * self.limits.state_velocity_margin * dt + self.limits.state_slack_rad
            jump = np.abs(q - q_ref)
            bad = np.nonzero(jump > allowed)[0]
            if len(bad):
                i = int(bad[0])
                raise StateFault(f"measured joint {i + 1} jumped {jump[i]:.3f} rad in {dt * 1000:.0f} ms "
                                 f"(the velocity limits allow {allowed[i]:.3f})")
        if q_commanded is not None:
            err = np.abs(q - np.asarray(q_commanded, dtype=float))
            i = int(np.argmax(err))
            if err[i] > self.limits.max_tracking_error_rad:
                raise StateFault(f"measured joint {i + 1} is {err[i]:.3f} rad from its commanded target "
                                 f"(tolerance {self.limits.max_tracking_error_rad})")
        if self._history and self._history[-1][0] == float(t_s):
            self._history[-1] = (float(t_s), q.copy())  # the same reading read again
        else:
            self._history.append((float(t_s), q.copy()))
        while len(self._history) > 1 and self._history[1][0] <= t_s - max(self._KEEP_S, self.limits.state_window_s):
            self._history.popleft()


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


@dataclass
class EStopEvent:
    engaged: bool
    source: str
    reason: str
    stamp_ns: int


class EStop:
    """Latched emergency stop, safe to engage from any thread: once engaged, every motion is refused until
    `clear`. Every engage and clear is recorded with its source and passed to the listeners."""

    def __init__(self):
        self._lock = threading.Lock()
        self.engaged = False
        self.reason = ""
        self.source = ""
        self.listeners: list = []

    def engage(self, reason: str = "e-stop", source: str = "local") -> bool:
        """Latch; returns True if it was not engaged before."""
        with self._lock:
            first = not self.engaged
            self.engaged, self.reason, self.source = True, reason, source
        self._notify(EStopEvent(True, source, reason, time.time_ns()))
        return first

    def clear(self, source: str = "local") -> None:
        with self._lock:
            was, self.engaged, self.reason = self.reason, False, ""
            self.source = source
        self._notify(EStopEvent(False, source, f"cleared (was: {was or 'not engaged'})", time.time_ns()))

    def _notify(self, event: EStopEvent) -> None:
        for fn in list(self.listeners):
            fn(event)

    def check(self) -> None:
        if self.engaged:
            raise SafetyError(f"e-stop engaged ({self.reason}, by {self.source}); the operator clears it "
                              f"on the robot host")
