"""Top-down parallel grasps of one instance's keypoints: which axis the fingers close across, where along it
and how high they hold the part, whether the pads touch it well, and whether the open fingers would come down
on another instance. Placement (where a grasped part goes) is the planner's (shared/core/planning.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.core.rigid import top_down_pose


def grasp_axis(xy: np.ndarray, step_deg: float = 0.5, tolerance_m: float = 0.002,
               elongation: float = 2.0) -> np.ndarray:
    """The unit direction (2,) a parallel grasp of points xy (n, 2) should close across (its "long axis").

    An elongated part (its keypoints' spread along their principal axis at least `elongation` times the
    spread across it: a fork, a shoe) is closed across that principal axis. Its narrowest direction is no
    guide there: a fork's head makes its width change by a quarter of a millimetre per degree, so every
    direction within ±7° is as narrow within two millimetres, and flat-sided parts turn in the fingers until
    they lie square to the pads (a fork grasped 1.7° off its axis arrived 1.7° off its goal). Otherwise, of
    the directions (every step_deg) whose width across is within tolerance of the narrowest, the middle of
    the widest such range: a box's faces give one narrow direction; a mug's body is as narrow in every
    direction but the handle's, and the middle of that range keeps the fingers away from the handle."""
    xy = np.asarray(xy, float)
    if len(xy) < 3:
        return np.array([1.0, 0.0])
    evals, evecs = np.linalg.eigh(np.cov((xy - xy.mean(0)).T))
    if evals[0] > 0 and evals[1] >= elongation ** 2 * evals[0]:
        return evecs[:, 1] * (1.0 if evecs[1, 1] >= 0 else -1.0)  # as below: in [0°, 180°)
    angles = np.radians(np.arange(0.0, 180.0, step_deg))
    across = np.stack([-np.sin(angles), np.cos(angles)], 1)
    width = np.ptp(xy @ across.T, axis=0)
    ok = width <= width.min() + tolerance_m
    n = len(ok)
    # The longest circular run of narrow directions (180° wraps onto 0°).
    best_len, best_start = 0, int(np.argmin(width))
    if ok.all():
        return np.array([1.0, 0.0])
    start = int(np.argmin(ok))  # a direction that is not narrow: runs cannot wrap past it
    run = 0
    for j in range(1, n + 1):
        idx = (start + j) % n
        if ok[idx]:
            run += 1
            if run > best_len:
                best_len, best_start = run, (idx - run + 1) % n
        else:
            run = 0
    a = angles[best_start] + math.radians(step_deg) * (best_len - 1) / 2
    return np.array([math.cos(a), math.sin(a)])


def poor_contact(along: np.ndarray, across: np.ndarray, width_m: float, band_m: float = 0.004,
                  tolerance: float = 0.15, floor_m: float = 0.01, flat: bool = False) -> bool:
    """Whether the part under the fingers (keypoints relative to the fingers' centre: along the principal
    axis, across it; the pads width_m wide) is a poor thing to squeeze between parallel pads. Two signs of
    the narrowing end of a round body (the pads touch it only at their inner edge and squeeze it out) or of
    a step, like a fork's head beside its handle (touched by a corner): on either side, the keypoints within
    band_m of the part's extreme across (where a pad touches first) lie, on average, more than a quarter of
    the pads' width towards one end; or the part's width in the pads' three bands (those with 4 keypoints
    or more) differs by more than `tolerance` of it (at least floor_m). With `flat` (a grasp away from the
    keypoints' centroid, where a round body narrows), every such band must reach within band_m of both
    extremes. A box's face, or a body grasped through its middle, touches the pads all along."""
    if len(along) < 3:
        return True
    for ext in (across.max(), across.min()):
        near = np.abs(across - ext) <= band_m
        if abs(float(along[near].mean())) > width_m / 4:
            return True
    edges = np.linspace(-width_m / 2, width_m / 2, 4)
    bands = [across[(along >= lo) & (along <= hi)] for lo, hi in zip(edges[:-1], edges[1:])]
    bands = [b for b in bands if len(b) >= 4]
    widths = [float(np.ptp(b)) for b in bands]
    if len(widths) >= 2 and (max(widths) - min(widths)) > max(tolerance * max(widths), floor_m):
        return True
    return flat and any(b.max() < across.max() - band_m or b.min() > across.min() + band_m for b in bands)


@dataclass
class Grasp:
    """A planned grasp: pose (4, 4) world TCP or None (not graspable: reason); opening_m how far the fingers
    open for it (and for its release); blocked_pose the grasp that other instances are in the way of."""

    pose: np.ndarray | None
    opening_m: float
    reason: str = ""
    blocked_pose: np.ndarray | None = None


def lying_axis(pts: np.ndarray, table_z_m: float = 0.0, max_axis_z: float = 0.5,
               min_height_m: float = 0.03) -> np.ndarray | None:
    """The horizontal unit axis (3,) of a body lying on its side (a mug, a bottle), or None when it stands
    (or is flat: its top less than min_height_m above the table, like a pad): the principal axis of its
    keypoints (n, 3, world), lying when that axis is within max_axis_z (its z component) of horizontal.
    Measured on simulated mugs: lying 0.01–0.07, standing 0.99–1.0."""
    pts = np.asarray(pts, float)
    if len(pts) < 6 or pts[:, 2].max() - table_z_m < min_height_m:
        return None
    axis = np.linalg.svd(pts - pts.mean(0), full_matrices=False)[2][0]
    if abs(axis[2]) >= max_axis_z:
        return None
    # The direction from the top ridge (the keypoints within 8 mm of the highest: a line along a lying round
    # body), where it holds enough points: the principal axis of the whole body tilts towards its width.
    top = pts[pts[:, 2] >= pts[:, 2].max() - 0.008, :2]
    if len(top) >= 5:
        _, sv, vt = np.linalg.svd(top - top.mean(0), full_matrices=False)
        if sv[0] > 1.5 * sv[1]:
            axis = np.array([vt[0][0], vt[0][1], 0.0])
    flat = np.array([axis[0], axis[1], 0.0])
    return flat / np.linalg.norm(flat)


def lying_centre(pts: np.ndarray, axis: np.ndarray, table_z_m: float) -> tuple[np.ndarray, float]:
    """(centre (3,) world, length m along the axis) of a lying round body: midway along `axis` between its
    extreme keypoints; across it, under its top ridge (the keypoints within 8 mm of the highest: a handle
    sticking out sideways does not shift it); at half its top's height above the table."""
    pts = np.asarray(pts, float)
    along = pts @ axis
    top = pts[pts[:, 2] >= pts[:, 2].max() - 0.008]
    across_dir = np.array([-axis[1], axis[0], 0.0])
    mid_along = (along.min() + along.max()) / 2
    centre = axis * mid_along + across_dir * float(np.mean(top @ across_dir))
    centre[2] = table_z_m + (pts[:, 2].max() - table_z_m) / 2
    return centre, float(np.ptp(along))


class GraspPlanner:
    """Grasps for a gripper of stroke_m whose fingertips reach tip_below_tcp_m below its TCP, above a table at
    table_z_m (world), with the finger and margin settings of `cfg` (a PlannerConfig: finger_width_m,
    finger_thickness_m, finger_clearance_m, fingertip_clearance_m, grasp_offsets_m, grasp_depth_m,
    grasp_step_m, min_contact_m, grip_margin_m, open_margin_m)."""

    def __init__(self, cfg, stroke_m: float, tip_below_tcp_m: float, table_z_m: float):
        self.cfg, self.stroke_m, self.tip_below_tcp_m, self.table_z_m = cfg, stroke_m, tip_below_tcp_m, table_z_m

    def fingers_hit(self, pose: np.ndarray, obstacles: np.ndarray, opening_m: float | None = None) -> bool:
        """Whether the fingers of a top-down TCP pose (world), open opening_m (default the full stroke), would
        come down on any of the obstacle points (m, 3, world): the two fingers and the gap between them
        (finger_width_m along the TCP's x; the opening plus both fingers' finger_thickness_m across; from
        the fingertips up), grown by finger_clearance_m."""
        obstacles = np.asarray(obstacles, float).reshape(-1, 3)
        if not len(obstacles):
            return False
        c = self.cfg
        opening = self.stroke_m if opening_m is None else opening_m
        inv = np.linalg.inv(pose)
        p = obstacles @ inv[:3, :3].T + inv[:3, 3]
        reach = opening / 2 + c.finger_thickness_m + c.finger_clearance_m
        return bool(((np.abs(p[:, 0]) <= c.finger_width_m / 2 + c.finger_clearance_m) & (np.abs(p[:, 1]) <= reach)
                     & (p[:, 2] <= self.tip_below_tcp_m + c.finger_clearance_m)).any())

    def plan_grasp(self, pts: np.ndarray, obstacles=None, major: np.ndarray | None = None) -> "Grasp":
        """A top-down grasp of one instance's keypoints (n, 3, world), fingers closing across the axis
        `grasp_axis` picks (or `major` (2,), a unit direction given by the caller: a lying body's axis). Along
        that axis, grasp positions are tried from the instance's centre of mass (a volume estimate) outwards
        (grasp_offsets_m); at each, the fingers' footprint (finger_width_m wide) holds the part of the object
        they will close on: its keypoints above the fingertips, with the TCP
        grasp_depth_m below the part's top, or the fingertips raised (grasp_step_m, keeping min_contact_m)
        while that keeps a wider part lower down (a shoe's sole) below them. The first position and height
        whose part is narrower than the open gripper less grip_margin and touches the pads well
        (`poor_contact`) wins, centred between the part's extremes across the axis (both fingers touch at
        once; the object is not shoved), unless the fingers would come down on `obstacles` (m, 3: the other
        instances' keypoints). The fingers open only to the part's width plus open_margin_m on each side. The
        fingertips never go nearer the table than the clearance."""
        c = self.cfg
        xy = pts[:, :2]
        # Near the centre of mass, estimated by volume: each keypoint weighted by its height above the table
        # (a tall part of an object holds more of it than its low rim does).
        height = np.maximum(pts[:, 2] - self.table_z_m, 0.0) + 1e-3
        centre = (xy * height[:, None]).sum(0) / height.sum()
        major = grasp_axis(xy) if major is None else np.asarray(major, float) / np.linalg.norm(major)
        yaw = float(math.atan2(major[1], major[0]))
        across_axis = np.array([-major[1], major[0]])
        along = (xy - centre) @ major
        # A part distinctly taller than the rest (a shoe's toe box above its sole and heel) is where the
        # fingers hold it along a straight side; near the centre of mass they may hold the rounded end of that
        # part, and it pivots about the two points they touch (measured: a shoe turned 13° as it was lifted
        # there, 1-3° held by the middle of its toe box). The search starts from the middle of the tall part.
        tall = height >= height.max() - max(0.2 * height.max(), c.tall_part_m)
        lo, hi = float(along[tall].min()), float(along[tall].max())
        if hi - lo < c.tall_part_fraction * float(np.ptp(along)):
            centre = centre + major * (lo + hi) / 2
            along = (xy - centre) @ major
        across = (xy - centre) @ across_axis
        z_min = self.table_z_m + self.tip_below_tcp_m + c.fingertip_clearance_m
        limit = self.stroke_m - c.grip_margin_m
        at_centre, blocked = math.inf, None
        for off in c.grasp_offsets_m:
            if not along.min() <= off <= along.max():
                continue
            slab = np.abs(along - off) <= c.finger_width_m / 2
            if slab.sum() < 3:
                continue
            top = float(pts[slab, 2].max())
            # Fingertips as low as the grasp depth allows, raised in steps while the part they would close on
            # (every keypoint above them) is too wide or touches the pads badly: a shoe is held by its upper
            # just above the sole, by near-vertical sides, not by the curved top.
            tip = max(top - c.grasp_depth_m - self.tip_below_tcp_m, z_min - self.tip_below_tcp_m)
            highest = max(top - c.min_contact_m, tip)  # a thin object (a fork) at the lowest level alone
            while tip <= highest + 1e-9:
                part = slab & (pts[:, 2] >= tip - c.fingertip_clearance_m)
                width = float(np.ptp(across[part])) if part.any() else 0.0
                at_centre = min(at_centre, width) if off == 0.0 else at_centre
                if width <= limit and not poor_contact(along[part] - off, across[part], c.finger_width_m,
                                                        flat=off != 0.0):
                    mid = centre + major * off + across_axis * (across[part].min() + across[part].max()) / 2
                    pose = top_down_pose([mid[0], mid[1], tip + self.tip_below_tcp_m], yaw)
                    opening = min(self.stroke_m, width + 2 * c.open_margin_m)
                    if obstacles is not None and self.fingers_hit(pose, obstacles, opening):
                        blocked = blocked or Grasp(pose, opening, "the fingers would come down on another instance")
                        break
                    return Grasp(pose, opening, "")
                tip += c.grasp_step_m
        if blocked is not None:
            return Grasp(None, blocked.opening_m, blocked.reason, blocked.pose)
        return Grasp(None, self.stroke_m, f"{at_centre * 1000:.0f} mm across, wider than the gripper opens")
