"""Manipulation primitives as sequences of segments: joint trajectories and gripper commands.

Poses are TCP poses in the world frame; heights are world z in metres (the table top is z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.robot.description import GRIPPER_STROKE_M
from shared.robot.trajectory import JointTrajectory, PlanningError, cartesian_line, joint_move

OPEN_M = GRIPPER_STROKE_M
CLOSED_M = 0.0


@dataclass
class Segment:
    label: str
    trajectory: JointTrajectory | None = None
    gripper_opening_m: float | None = None
    hold_s: float = 0.0  # time to wait after the segment (gripper travel, settling)

    @property
    def end_q(self) -> np.ndarray | None:
        return None if self.trajectory is None else self.trajectory.q_rad[-1]


def top_down_pose(xyz, yaw_rad: float = 0.0) -> np.ndarray:
    """TCP pose pointing straight down (TCP z = world −z) with the fingers closing along world (cos, sin)
    of yaw + 90°."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = xyz
    return pose


def _raised(pose: np.ndarray, dz: float) -> np.ndarray:
    out = pose.copy()
    out[2, 3] += dz
    return out


def _move_to(kin, q, pose, speed_scale, label) -> Segment:
    res = kin.ik(pose, q)
    if not res.success:
        raise PlanningError(f"{label}: {res.message}")
    return Segment(label, joint_move(q, res.q, kin.velocity_limits, 2 * kin.velocity_limits,
                                     speed_scale=speed_scale))


def _line(kin, q, pose, speed_scale, label) -> Segment:
    try:
        return Segment(label, cartesian_line(kin, q, pose, speed_scale=speed_scale))
    except PlanningError as exc:
        raise PlanningError(f"{label}: {exc}") from None


def grasp_and_place(kin, q0, grasp_pose: np.ndarray, place_pose: np.ndarray, approach_m: float = 0.1,
                    lift_m: float = 0.12, speed_scale: float = 0.5, open_m: float = OPEN_M,
                    close_m: float = CLOSED_M) -> list[Segment]:
    """Approach above the grasp, open, descend, close, lift, move above the place, descend, open, retreat."""
    segs = []
    q = np.asarray(q0, float)

    def add(seg):
        nonlocal q
        segs.append(seg)
        if seg.end_q is not None:
            q = seg.end_q

    add(_move_to(kin, q, _raised(grasp_pose, approach_m), speed_scale, "approach"))
    add(Segment("open", gripper_opening_m=open_m, hold_s=0.4))
    add(_line(kin, q, grasp_pose, speed_scale * 0.5, "descend"))
    add(Segment("close", gripper_opening_m=close_m, hold_s=0.8))
    add(_line(kin, q, _raised(grasp_pose, lift_m), speed_scale * 0.5, "lift"))
    add(_move_to(kin, q, _raised(place_pose, lift_m), speed_scale, "move"))
    add(_line(kin, q, place_pose, speed_scale * 0.5, "descend_place"))
    add(Segment("release", gripper_opening_m=open_m, hold_s=0.5))
    add(_line(kin, q, _raised(place_pose, approach_m), speed_scale * 0.5, "retreat"))
    return segs


def push(kin, q0, start_xy, end_xy, height_m: float = 0.025, approach_m: float = 0.1,
         speed_scale: float = 0.4) -> list[Segment]:
    """Closed gripper lowered behind start_xy to height_m, pushed in a straight line to end_xy, lifted away.
    The closing axis is kept across the push direction, so the two closed fingers side by side push as one
    wide paddle."""
    start = np.asarray(start_xy, float)
    end = np.asarray(end_xy, float)
    d = end - start
    if np.linalg.norm(d) < 1e-4:
        raise PlanningError("push start and end coincide")
    yaw = float(np.arctan2(d[1], d[0]))
    start_pose = top_down_pose([*start, height_m], yaw)
    end_pose = top_down_pose([*end, height_m], yaw)
    segs = [Segment("close", gripper_opening_m=CLOSED_M, hold_s=0.5)]
    q = np.asarray(q0, float)
    for label, maker, pose in (("approach", _move_to, _raised(start_pose, approach_m)),
                               ("descend", _line, start_pose), ("push", _line, end_pose),
                               ("retreat", _line, _raised(end_pose, approach_m))):
        seg = maker(kin, q, pose, speed_scale, label)
        segs.append(seg)
        q = seg.end_q
    return segs
