"""Joint-space and Cartesian straight-line trajectories under joint velocity and acceleration limits.

Trajectories are sampled at a fixed period: times_s (T,) from 0 and q_rad (T, 7). Time scaling is the
minimum-jerk quintic s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, whose peak speed is 1.875 and peak acceleration 5.774 times
the mean, so the duration is the shortest for which every joint stays within its limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PEAK_VEL = 1.875
PEAK_ACC = 5.7735


class PlanningError(RuntimeError):
    """A motion that cannot be planned (IK failure along a line, a jump between solutions)."""


@dataclass
class JointTrajectory:
    times_s: np.ndarray
    q_rad: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1]) if len(self.times_s) else 0.0

    def sample(self, t_s: float) -> np.ndarray:
        """Linear interpolation between samples, clamped to the ends."""
        t = float(np.clip(t_s, 0.0, self.duration_s))
        i = int(np.searchsorted(self.times_s, t, side="right")) - 1
        i = min(max(i, 0), len(self.times_s) - 2) if len(self.times_s) > 1 else 0
        if len(self.times_s) == 1:
            return self.q_rad[0].copy()
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        a = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return (1 - a) * self.q_rad[i] + a * self.q_rad[i + 1]

    def max_velocity(self) -> np.ndarray:
        if len(self.times_s) < 2:
            return np.zeros(self.q_rad.shape[1])
        return np.abs(np.diff(self.q_rad, axis=0) / np.diff(self.times_s)[:, None]).max(0)


def _quintic(tau: np.ndarray) -> np.ndarray:
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def _duration(dq_ds_max: np.ndarray, v_max: np.ndarray, a_max: np.ndarray) -> float:
    """Shortest T for a path whose |dq/ds| per joint peaks at dq_ds_max, under the quintic scaling."""
    t_v = PEAK_VEL * dq_ds_max / v_max
    t_a = np.sqrt(PEAK_ACC * dq_ds_max / a_max)
    return float(max(t_v.max(), t_a.max(), 1e-3))


def joint_move(q0, q1, v_max, a_max, dt_s: float = 0.01, speed_scale: float = 1.0) -> JointTrajectory:
    """Synchronised straight line in joint space from q0 to q1 (7,), all joints starting and ending together."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    if not (np.isfinite(q0).all() and np.isfinite(q1).all()):
        raise PlanningError("joint move endpoints must be finite")
    if not 0 < speed_scale <= 1:
        raise ValueError("speed_scale must be in (0, 1]")
    v = np.asarray(v_max, float) * speed_scale
    a = np.asarray(a_max, float) * speed_scale
    total = _duration(np.abs(q1 - q0), v, a)
    n = max(2, int(np.ceil(total / dt_s)) + 1)
    times = np.arange(n) * dt_s
    s = _quintic(np.clip(times / total, 0, 1))
    q = q0 + s[:, None] * (q1 - q0)
    q[-1] = q1
    return JointTrajectory(times, q)


def retime_path(path_q: np.ndarray, v_max, a_max, dt_s: float = 0.01, speed_scale: float = 1.0) -> JointTrajectory:
    """Time-scale a joint path (N, 7) (piecewise linear in its index) with the quintic, within the limits."""
    path_q = np.asarray(path_q, float)
    if len(path_q) < 2:
        return JointTrajectory(np.zeros(1), path_q[:1].copy())
    seg = np.diff(path_q, axis=0)
    n_seg = len(seg)
    dq_ds = np.abs(seg).max(0) * n_seg  # path parameter s ∈ [0, 1], n_seg segments
    v = np.asarray(v_max, float) * speed_scale
    a = np.asarray(a_max, float) * speed_scale
    total = _duration(dq_ds, v, a)
    for _ in range(12):
        n = max(2, int(np.ceil(total / dt_s)) + 1)
        times = np.arange(n) * dt_s
        s = _quintic(np.clip(times / total, 0, 1)) * n_seg
        idx = np.minimum(np.floor(s).astype(int), n_seg - 1)
        frac = (s - idx)[:, None]
        q = path_q[idx] + frac * seg[idx]
        q[-1] = path_q[-1]
        # The quintic bounds the path's first derivative only: where the path bends (IK waypoints of a TCP
        # line) the sampled accelerations exceed it. They scale as 1/T², so stretch T until they fit.
        over = float((sampled_acceleration(times, q) / a).max())
        if over <= 1.0:
            break
        total *= np.sqrt(over) * 1.01
    return JointTrajectory(times, q)


def sampled_acceleration(times_s: np.ndarray, q_rad: np.ndarray) -> np.ndarray:
    """|acceleration| (N, 7) rad/s² of samples q_rad (N, 7) at times_s (N,) s, from rest before the first sample
    to rest after the last (finite differences of the segment velocities): what the safety layer checks."""
    if len(q_rad) < 2:
        return np.zeros((1, q_rad.shape[1]))
    dts = np.diff(times_s)
    vel = np.diff(q_rad, axis=0) / dts[:, None]
    padded = np.vstack([np.zeros((1, q_rad.shape[1])), vel, np.zeros((1, q_rad.shape[1]))])
    tick = np.concatenate([dts[:1], (dts[:-1] + dts[1:]) / 2, dts[-1:]])
    return np.abs(np.diff(padded, axis=0) / tick[:, None])


def interpolate_poses(start: np.ndarray, goal: np.ndarray, step_m: float = 0.005,
                      step_rad: float = 0.05) -> list[np.ndarray]:
    """Poses (4, 4) on the straight line from start to goal (position linear, rotation geodesic)."""
    import pinocchio as pin

    dist = float(np.linalg.norm(goal[:3, 3] - start[:3, 3]))
    rot_delta = np.asarray(pin.log3(start[:3, :3].T @ goal[:3, :3]))
    n = max(1, int(np.ceil(max(dist / step_m, np.linalg.norm(rot_delta) / step_rad))))
    out = []
    for k in range(1, n + 1):
        a = k / n
        pose = np.eye(4)
        pose[:3, :3] = start[:3, :3] @ np.asarray(pin.exp3(rot_delta * a))
        pose[:3, 3] = (1 - a) * start[:3, 3] + a * goal[:3, 3]
        out.append(pose)
    return out


def cartesian_line(kin, q0, goal: np.ndarray, v_max=None, a_max=None, dt_s: float = 0.01,
                   speed_scale: float = 1.0, step_m: float = 0.005, max_joint_jump_rad: float = 0.25,
                   q_posture=None) -> JointTrajectory:
    """TCP straight line from FK(q0) to `goal` (4, 4, world): IK at every `step_m`, each from the previous
    solution; raises PlanningError when a waypoint is unreachable or the solution jumps (a branch switch)."""
    q0 = np.asarray(q0, float)
    v_max = kin.velocity_limits if v_max is None else np.asarray(v_max, float)
    a_max = 2.0 * v_max if a_max is None else np.asarray(a_max, float)
    path = [q0]
    q = q0
    posture = q0 if q_posture is None else q_posture
    for k, pose in enumerate(interpolate_poses(kin.fk(q0), goal, step_m)):
        res = kin.ik(pose, q, q_posture=posture, restarts=0, max_iterations=100)
        if not res.success:
            raise PlanningError(f"line waypoint {k} unreachable: {res.message}")
        if np.abs(res.q - q).max() > max_joint_jump_rad:
            raise PlanningError(f"joint jump of {np.abs(res.q - q).max():.2f} rad at waypoint {k}")
        q = res.q
        path.append(q)
    return retime_path(np.array(path), v_max, a_max, dt_s, speed_scale)


def resample(traj: JointTrajectory, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The trajectory on a uniform grid of `dt_s` from 0, for hardware that plays samples at a fixed period
    (Kortex pre-computed trajectories: 1 ms). A cubic Hermite curve through the samples, with central-
    difference velocities and rest at both ends (the trajectories here go from rest to rest), so velocity is
    continuous where linear interpolation would step it every sample period.

    Returns times (N,) s, positions (N, 7) rad, velocities (N, 7) rad/s, accelerations (N, 7) rad/s². The
    last grid time is the first multiple of dt_s at or after the end; the curve holds the last sample there.
    """
    t = np.asarray(traj.times_s, dtype=float) - float(traj.times_s[0])
    q = np.asarray(traj.q_rad, dtype=float)
    n = int(np.ceil(t[-1] / dt_s - 1e-9)) + 1 if len(t) > 1 else 1
    grid = np.arange(n) * dt_s
    if len(t) < 2:
        return grid, np.repeat(q[:1], n, axis=0), np.zeros((n, q.shape[1])), np.zeros((n, q.shape[1]))
    m = np.zeros_like(q)
    m[1:-1] = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
    i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 2)
    h = (t[i + 1] - t[i])[:, None]
    s = np.clip((grid[:, None] - t[i][:, None]) / h, 0.0, 1.0)
    q0, q1, m0, m1 = q[i], q[i + 1], m[i] * h, m[i + 1] * h
    s2, s3 = s * s, s * s * s
    pos = (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * q1 + (s3 - s2) * m1
    vel = ((6 * s2 - 6 * s) * q0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * q1 + (3 * s2 - 2 * s) * m1) / h
    acc = ((12 * s - 6) * q0 + (6 * s - 4) * m0 + (-12 * s + 6) * q1 + (6 * s - 2) * m1) / h ** 2
    beyond = grid >= t[-1]
    pos[beyond], vel[beyond], acc[beyond] = q[-1], 0.0, 0.0
    return grid, pos, vel, acc


def velocity_at(traj: JointTrajectory, t_s: float) -> np.ndarray:
    """(7,) rad/s: the slope of the sample interval that contains t_s (0 outside the trajectory)."""
    times = traj.times_s
    if len(times) < 2 or t_s < times[0] or t_s >= times[-1]:
        return np.zeros(traj.q_rad.shape[1])
    i = int(np.searchsorted(times, t_s, side="right")) - 1
    i = min(max(i, 0), len(times) - 2)
    return (traj.q_rad[i + 1] - traj.q_rad[i]) / (times[i + 1] - times[i])
