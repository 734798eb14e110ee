"""Model-predictive planning towards a goal image (paper Sec. 3.5): sampling optimisation of pick-and-place or
push actions under a dynamics model, minimising the Eq. 10 reprojection cost, every action through the
safety layer before it is emitted.

Frames. Keypoints, dynamics and the optimisation live in the world frame (z up, table top z = 0, metres).
Emitted actions are in the **arm command frame**: TCP poses in the arm base frame (Kinova's convention, the
frame `ArmCommand.pose` uses), converted from the world once through the kinematics' `ArmMount`.

Actions (`PlanResult.actions`, the rows of a `Plan` message), both types 15 floats per row:

- `ACTION_PICK_PLACE` ("pick_place_tcp_base_xyz_quat_wxyz"): [instance index, grasp TCP position x, y, z (m),
  grasp orientation quaternion w, x, y, z, place TCP position x, y, z (m), place quaternion w, x, y, z].
  Executed by `shared.robot.primitives.grasp_and_place` (approach, descend, close, lift, move, descend,
  release, retreat) after converting the poses to the world with `ArmMount.to_world`.
- `ACTION_PUSH` ("push_tcp_base_xyz_quat_wxyz"): [instance index the push aims at, stroke start TCP pose
  (x, y, z, w, x, y, z), stroke end TCP pose (x, y, z, w, x, y, z)], executed by
  `shared.robot.primitives.push` with the closed gripper.

Safety. Candidates are first screened cheaply (inside the safety layer's workspace box, above the table,
within the arm's horizontal reach from its base axis); the chosen ones are then checked as the arm would
run them: every pose of the primitive (pre-grasp, grasp, lift, pre-place, place, retreat; or approach,
stroke start, stroke end, retreat) with `SafetyMonitor.check_pose` (world), reached by IK from the current
configuration in sequence, each configuration through `SafetyMonitor.check_configuration`. A candidate that
fails is never emitted: the next best one is tried, and if none passes the plan is refused with the reason.

MPC. `Planner.plan(points, instance, goal, q_current)` plans from the keypoints now and returns the whole
action sequence with the predicted keypoints after each action; the caller executes the first action,
tracks the keypoints again and calls `plan` again (replanning after every executed action).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from shared.core.cem import cem
from shared.core.dynamics import RigidPickPlace, RigidPush, planar_matrix
from shared.core.grasp import Grasp, GraspPlanner, lying_axis, lying_centre
from shared.core.objective import GoalSequence, RegionCost, ReprojectionCost
from shared.core.rigid import (backproject_to_planes, planar_goal_alignment, pose_to_vec, rotation_about,
                               top_down_pose, vec_to_pose)

log = logging.getLogger(__name__)

ACTION_PICK_PLACE = "pick_place_tcp_base_xyz_quat_wxyz"
ACTION_PUSH = "push_tcp_base_xyz_quat_wxyz"
ACTION_SIZE = 15
PLANNER_MODES = ("pick_place", "push", "upright")
INFEASIBLE_PX2 = 1e7  # the cost a screened-out candidate gets (px², far above any reachable cost)


def decode_action(row: np.ndarray, mount) -> tuple[int, np.ndarray, np.ndarray]:
    """A (15,) action row → (instance index, first pose (4, 4) world, second pose (4, 4) world): grasp and
    place, or stroke start and end, converted from the arm base frame with `mount.to_world`."""
    row = np.asarray(row, float)
    if row.shape != (ACTION_SIZE,):
        raise ValueError(f"an action row has {ACTION_SIZE} values, got {row.shape}")
    return int(round(row[0])), mount.to_world(vec_to_pose(row[1:8])), mount.to_world(vec_to_pose(row[8:15]))


# Candidates closer than these (per parameter) to one the safety layer refused count as the same one:
# (θ rad, tx m, ty m) of a placement and (φ rad, offset m, length m) of a push.
SCALE_PICK_PLACE = np.array([0.05, 0.01, 0.01])
SCALE_PUSH = np.array([0.1, 0.01, 0.01])


def _near_any(x: np.ndarray, refused: list, scale: np.ndarray) -> bool:
    return any(np.all(np.abs(x - r) < scale) for r in refused)


# -- the planner ----------------------------------------------------------------------------------------------
@dataclass
class PlannerConfig:
    """mode: pick_place | push. Samples/iterations of the CEM per action; tolerance_px: the goal (a stage
    of a goal sequence) counts as reached at this RMS reprojection error; min_gain_px: an action must lower
    its instance's RMS error by at least this much to be worth doing. Heights are world z (m)."""

    mode: str = "pick_place"
    samples: int = 64
    iterations: int = 4
    elite_fraction: float = 0.15
    tolerance_px: float = 6.0
    defer_near_px: float = 10.0  # corrections of instances within this RMS error wait for the ones farther off
    min_gain_px: float = 1.0
    seed: int = 0
    # Rigid alignment of the correspondences (the optimiser's initialisation).
    ransac_threshold_m: float = 0.012
    ransac_iterations: int = 200
    reject_outliers: bool = True  # optimise on the alignment's inlier correspondences (see Planner.robust_cost)
    min_inlier_fraction: float = 0.3
    # Reach screening: horizontal distance of every TCP pose from the arm base axis. 0.70 m is where the
    # Gen3's IK stops finding top-down poses at 15 cm (the lifted pose) with the default mount.
    reach_min_m: float = 0.2
    reach_max_m: float = 0.68
    workspace_margin_m: float = 0.01
    # Pick-and-place geometry (as `primitives.grasp_and_place` runs it).
    grasp_depth_m: float = 0.02  # the TCP goes this far below the instance's top
    fingertip_clearance_m: float = 0.002  # fingertips at least this far above the table (a fork is 6 mm thin)
    grip_margin_m: float = 0.005  # the object must be this much narrower than the open gripper
    finger_width_m: float = 0.03  # the fingers' footprint along the principal axis (22 mm pads, with margin)
    finger_thickness_m: float = 0.02  # each finger, across (outside the open stroke)
    finger_clearance_m: float = 0.005  # other instances keep this far from the fingers
    open_margin_m: float = 0.015  # the fingers open this much wider than the part they grasp, on each side
    grasp_step_m: float = 0.004  # the fingertips are raised in these steps while the part is too wide ...
    min_contact_m: float = 0.008  # ... keeping at least this much of the part between the fingers
    grasp_offsets_m: tuple = (0.0, 0.01, -0.01, 0.02, -0.02, 0.035, -0.035, 0.05, -0.05, 0.07, -0.07)
    # ... from the middle of the part within tall_part_m (or a fifth of its height) of its top, where that part
    # spans less than tall_part_fraction of the instance's length; else from its centre of mass
    tall_part_m: float = 0.01
    tall_part_fraction: float = 0.6
    approach_m: float = 0.1
    lift_m: float = 0.12
    # A carried instance's bottom (the table it stood on: its keypoints only cover what the cameras see) passes
    # carry_clearance_m above the top keypoint of every other instance: the lift (and the height of the
    # transfer) grows from lift_m as far as max_lift_m for that. The margin covers the parts the keypoints
    # miss and the lean of a long part in the fingers (a shoe carried at lift_m over another shoe, 10° off
    # level, swept it off the table).
    carry_clearance_m: float = 0.05
    max_lift_m: float = 0.25
    place_clearance_m: float = 0.01  # a placed instance keeps this far from the others (xy)
    aside_step_m: float = 0.02  # the grid an instance in the way is put aside on ...
    aside_margin_m: float = 0.02  # ... this much further from where it was in the way than it needs to be,
    aside_grow_m: float = 0.05  # ... within the instances' extent grown by this much (the table, not the floor)
    # The release happens this much above the grasp height: an object that slid down in the fingers is not
    # pressed into the table (which tilts it and shifts it by millimetres when the fingers open).
    place_drop_m: float = 0.01
    # Pushing (as `primitives.push` runs it). In pick_place mode, instances that cannot be picked (wider
    # than the gripper, or named in plan(push_only=...)) are pushed instead when no pick-and-place helps.
    push_fallback: bool = True
    push_horizon: int = 2
    push_height_m: float = 0.025
    push_margin_m: float = 0.02  # the stroke starts this far behind the instance
    max_push_m: float = 0.2
    push_length_cost_px2_per_m: float = 20.0  # prefers short strokes among equally good ones
    # Upright mode (the mug-upright task): an instance lying on its side (grasp.lying_axis, its principal
    # axis within upright_axis_z of horizontal) is first stood up: grasped top-down across that axis,
    # reorient_grasp_depth_m below its top (the fingertips under a round body's widest line: held above it,
    # a mug slips out when the wrist turns), turned by 90° about the fingers' closing direction and set on
    # its end at its goal; once no instance lies, the mode plans as pick_place (position and turn).
    upright_axis_z: float = 0.5
    reorient_grasp_depth_m: float = 0.06
    # Safety checking of the chosen candidates.
    max_safety_candidates: int = 8
    ik_restarts: int = 3

    def validate(self) -> None:
        if self.mode not in PLANNER_MODES:
            raise ValueError(f"planner mode must be one of {PLANNER_MODES}, got {self.mode!r}")
        if self.samples < 4 or self.iterations < 1 or not 0 < self.elite_fraction <= 1:
            raise ValueError("need samples ≥ 4, iterations ≥ 1, elite_fraction in (0, 1]")
        if self.tolerance_px <= 0 or self.push_horizon < 1 or self.max_safety_candidates < 1:
            raise ValueError("tolerance_px > 0, push_horizon ≥ 1 and max_safety_candidates ≥ 1 required")
        if self.defer_near_px < 0:
            raise ValueError(f"defer_near_px must be ≥ 0, got {self.defer_near_px}")
        if self.carry_clearance_m < 0 or self.max_lift_m < self.lift_m:
            raise ValueError(f"carry_clearance_m must be ≥ 0 and max_lift_m ≥ lift_m, got {self.carry_clearance_m}, "
                             f"{self.max_lift_m} (lift_m {self.lift_m})")


@dataclass
class PlanResult:
    """status: "action" (actions[0] is the next one to execute), "done" (the goal is reached) or "refused"
    (no safe action lowers the cost; `reason` says why). actions (T, 15) in the arm base frame (see the
    module doc for the layout of `action_type`); world_poses (T, 2, 4, 4) the same two poses per action in
    the world; joint_solutions: per action the (P, 7) rad IK solutions of its primitive's poses, found from
    the configuration the arm had when planning; predicted_points (T, N, 3) world keypoints after each
    action; cost the Eq. 10 cost now and predicted_costs (T,) after each action (px²); stage the active goal
    stage; openings (T,) how far the gripper opens for each pick-and-place (it opens only as wide as the
    object needs, so that the fingers stay clear of its neighbours; 0 for a push); lifts (T,) how high above
    its grasp and its place each pick-and-place carries the instance (m; empty: PlannerConfig.lift_m)."""

    status: str
    action_type: str
    actions: np.ndarray
    world_poses: np.ndarray
    predicted_points: np.ndarray
    cost: float
    predicted_costs: np.ndarray
    joint_solutions: list = field(default_factory=list)
    reason: str = ""
    stage: int = 0
    notes: list = field(default_factory=list)
    openings: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per action, metres (0: closed, a push)
    lifts: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per pick-and-place, its lift (m; see carry_lift)

    @property
    def next_action(self) -> np.ndarray | None:
        return self.actions[0] if len(self.actions) else None

    def to_message(self, rig: str = "default", seq: int = 0, stamp_ns: int = 0):
        """The `Plan` message: actions (T, 15), action_type, cost = the predicted cost after the whole
        sequence (the cost now when there is none), predicted_points (T, N, 3)."""
        from shared.messages import Plan

        final = float(self.predicted_costs[-1]) if len(self.predicted_costs) else self.cost
        pred = self.predicted_points if len(self.predicted_points) else None
        return Plan(rig=rig, seq=seq, stamp_ns=stamp_ns, action_type=self.action_type, cost=final,
                    actions=np.asarray(self.actions, np.float64).reshape(-1, ACTION_SIZE),
                    predicted_points=None if pred is None else np.asarray(pred, np.float64))


class Planner:
    """MPC over rigid dynamics (or any model with the same `predict`) with CEM, safe by construction.

    kin: `Gen3Kinematics` (world frame, its `mount` converts to the arm base frame); safety: a
    `SafetyMonitor` over the same kinematics; config: `PlannerConfig`. pick_place_model / push_model: any
    model with `RigidPickPlace.predict` / `RigidPush.predict`'s signature (a push model may set `landed`
    (B,) bool after each call), e.g. the learned `shared.core.gnn.LearnedPush`.

    Pick-and-place: per instance, CEM over its planar motion (θ, tx, ty) from the RANSAC alignment; the
    instances are independent under rigid pick-and-place, so the sequence is the per-instance optima ordered
    by weighted gain, each placement kept clear of the other instances where they stand at that point.
    Push: CEM over `push_horizon` strokes (direction, lateral offset, distance past contact, relative to the
    instance the cost is largest on), scored by the mean cost after each stroke.
    """

    def __init__(self, kin, safety, config: PlannerConfig | None = None, pick_place_model=None, push_model=None):
        from shared.robot import description as gen3

        self.kin = kin
        self.safety = safety
        self.mount = kin.mount
        self.cfg = config or PlannerConfig()
        self.cfg.validate()
        self.pick_place_model = pick_place_model or RigidPickPlace()
        self.push_model = push_model or RigidPush()
        self.stroke_m = gen3.GRIPPER_STROKE_M
        # How far the fingertips reach below the TCP along its z axis (down for a top-down pose).
        self.tip_below_tcp_m = gen3.GRIPPER_BASE_LENGTH_M + gen3.FINGER_LENGTH_M - gen3.TCP_OFFSET_M
        self.grasps = GraspPlanner(self.cfg, self.stroke_m, self.tip_below_tcp_m, safety.limits.table_z_m)

    # -- the public entry point ------------------------------------------------------------------------------
    def plan(self, points: np.ndarray, instance: np.ndarray, goal, q_current, mode: str | None = None,
             push_only=()) -> PlanResult:
        """points (N, 3) world metres (freshly tracked), instance (N,) indices, goal a ReprojectionCost or a
        GoalSequence over the same N keypoints (a sequence advances past its met stages here), q_current
        (7,) rad the arm's measured configuration → PlanResult. The goal is reached ("done") when every
        instance's RMS error is within the tolerance. push_only: instances that pick_place mode pushes
        instead of picking (e.g. ones whose grasps keep failing)."""
        points = np.asarray(points, float)
        instance = np.asarray(instance)
        if points.ndim != 2 or points.shape[1] != 3 or instance.shape != (len(points),):
            raise ValueError(f"points must be (N, 3) with instance (N,), got {points.shape}, {instance.shape}")
        mode = mode or self.cfg.mode
        if mode not in PLANNER_MODES:
            raise ValueError(f"planner mode must be one of {PLANNER_MODES}, got {mode!r}")
        action_type = ACTION_PUSH if mode == "push" else ACTION_PICK_PLACE
        stage = 0
        if isinstance(goal, GoalSequence):
            # Advance past the stages that are met, judged like the planner judges its own goal.
            while goal.index < len(goal.stages) - 1 and self._met(points, instance, goal.active, goal.tolerance_px):
                goal.index += 1
            goal.history.append((goal.index, float(goal.active.rms_px(points))))
            cost_fn, stage, tol = goal.active, goal.index, goal.tolerance_px
        else:
            cost_fn, tol = goal, self.cfg.tolerance_px
        if cost_fn.num_points != len(points):
            raise ValueError(f"the goal covers {cost_fn.num_points} keypoints, the scene has {len(points)}")
        now = float(cost_fn(points))
        robust, aligns = self.robust_cost(points, instance, cost_fn)
        per = [ck for ck, wk in robust.instance_costs(points, instance).values() if wk > 0]
        rms = math.sqrt(max(per)) if per else 0.0
        q0 = np.asarray(q_current, float)
        if mode == "upright":
            lying = {int(k): a for k in np.unique(instance) if (a := lying_axis(
                points[instance == k], self.grasps.table_z_m, self.cfg.upright_axis_z)) is not None}
            if lying:  # standing it up comes first, whatever its keypoints' error says
                res = self._plan_stand_up(points, instance, cost_fn, lying, q0)
                res.cost, res.stage = now, stage
                return res
            mode = "pick_place"
        if rms <= tol:
            return self._empty("done", action_type, now, stage, f"RMS error of every instance ≤ {tol} px "
                               f"(largest {rms:.1f} px)")
        if mode == "pick_place" and isinstance(cost_fn, RegionCost):
            raise ValueError("a goal region (granular material) is reached by pushing: use the push mode")
        if mode == "pick_place":
            res = self._plan_pick_place(points, instance, robust, aligns, q0, {int(k) for k in push_only})
        else:
            res = self._plan_push(points, instance, robust, aligns, q0)
            if res.status == "refused" and isinstance(robust, RegionCost):
                res = self._push_another_piece(points, instance, robust, q0, res)
        res.cost, res.stage = now, stage
        return res

    def robust_cost(self, points, instance, cost_fn: ReprojectionCost):
        """The cost the planner optimises: Eq. 10 with the weight of every correspondence that the rigid
        planar alignment of its instance (`planar_goal_alignment`) rejects as an outlier set to 0, because
        a squared cost lets a few wrong correspondences pull a rigid object off its goal. An instance keeps
        all its weights when fewer than `min_inlier_fraction` of its correspondences are inliers (it is
        then not moving rigidly in the plane, or its correspondences are mostly wrong). Returns (cost,
        {instance: (θ, t, inliers)})."""
        c = self.cfg
        if isinstance(cost_fn, RegionCost):  # no goal pixel per keypoint to align to: every piece counts
            return cost_fn, {}
        weights = cost_fn.weights.copy()
        aligns = {}
        for k in np.unique(instance):
            sel = np.nonzero(instance == k)[0]
            if cost_fn.weights[sel].sum() <= 0:
                continue
            al = planar_goal_alignment(points[sel], cost_fn.subset(sel), c.ransac_threshold_m, c.ransac_iterations,
                                       c.seed + int(k))
            if al is None:
                continue
            aligns[int(k)] = al
            inl = al[2]
            if c.reject_outliers and inl.sum() >= max(3, c.min_inlier_fraction * (cost_fn.weights[sel] > 0).sum()):
                weights[sel[~inl]] = 0.0
        return cost_fn.with_weights(weights), aligns

    def _met(self, points, instance, cost_fn, tol) -> bool:
        robust, _ = self.robust_cost(points, instance, cost_fn)
        return bool(robust.rms_px(points) <= tol)

    def _empty(self, status, action_type, cost, stage, reason, notes=None) -> PlanResult:
        return PlanResult(status, action_type, np.zeros((0, ACTION_SIZE)), np.zeros((0, 2, 4, 4)),
                          np.zeros((0, 0, 3)), cost, np.zeros(0), [], reason, stage, list(notes or []))

    # -- screening and safety --------------------------------------------------------------------------------
    def reach_violation(self, xyz: np.ndarray) -> np.ndarray:
        """Metres by which TCP positions (..., 3) world leave the screened region (0 inside): the safety
        workspace box shrunk by the margin, above the table clearance, within [reach_min, reach_max] of
        the arm base axis horizontally."""
        xyz = np.asarray(xyz, float)
        lim = self.safety.limits
        lo = np.asarray(lim.workspace_min_m) + self.cfg.workspace_margin_m
        hi = np.asarray(lim.workspace_max_m) - self.cfg.workspace_margin_m
        lo = lo.copy()
        lo[2] = max(lo[2], lim.table_z_m + lim.table_clearance_m)
        box = (np.clip(lo - xyz, 0, None) + np.clip(xyz - hi, 0, None)).sum(-1)
        base = np.asarray(self.mount.xyz_m[:2])
        r = np.linalg.norm(xyz[..., :2] - base, axis=-1)
        ring = np.clip(self.cfg.reach_min_m - r, 0, None) + np.clip(r - self.cfg.reach_max_m, 0, None)
        return box + ring

    def check_poses(self, poses_world: list, q_start) -> tuple[bool, list, str]:
        """The safety layer on a primitive's TCP poses (world, in execution order): check_pose on each, IK
        from the previous solution (the first from q_start), check_configuration on each solution.
        Returns (ok, joint solutions, reason)."""
        from shared.robot.safety import SafetyError

        q = np.asarray(q_start, float)
        sols = []
        for i, pose in enumerate(poses_world):
            try:
                self.safety.check_pose(pose)
            except SafetyError as exc:
                return False, sols, f"pose {i}: {exc}"
            res = self.kin.ik(pose, q, restarts=self.cfg.ik_restarts)
            if not res.success:
                return False, sols, f"pose {i}: IK: {res.message}"
            try:
                self.safety.check_configuration(res.q)
            except SafetyError as exc:
                return False, sols, f"pose {i}: {exc}"
            q = res.q
            sols.append(res.q)
        return True, sols, ""

    def _raised(self, pose, dz):
        out = pose.copy()
        out[2, 3] += dz
        return out

    def pick_place_poses(self, grasp: np.ndarray, place: np.ndarray, lift_m: float | None = None) -> list:
        """The TCP poses (world) `grasp_and_place` passes through: pre-grasp, grasp, lift, pre-place, place,
        retreat (lift and pre-place lift_m above grasp and place; None: PlannerConfig.lift_m); after a place
        that is not top-down (an instance stood up), a seventh: above the retreat with the wrist turned back
        to top-down, so that the way home starts from a top-down configuration (a joint move from the turned
        wrist swings the fingers through the table)."""
        c = self.cfg
        lift = c.lift_m if lift_m is None else float(lift_m)
        poses = [self._raised(grasp, c.approach_m), grasp, self._raised(grasp, lift),
                 self._raised(place, lift), place, self._raised(place, c.approach_m)]
        if place[2, 2] > -0.9:  # the TCP's z axis is not pointing down
            # The fingers keep their closing direction (the TCP's y): only the turn about it is undone.
            back = top_down_pose(place[:3, 3], math.atan2(place[1, 1], place[0, 1]) - math.pi / 2)
            poses.append(self._raised(back, c.approach_m + c.lift_m))
        return poses

    def carry_lift(self, carried: np.ndarray, others: np.ndarray) -> float:
        """How far above its grasp (m) an instance (keypoints carried (n, 3) world) is lifted to be carried:
        lift_m, or as much more (up to max_lift_m) as its bottom (the table, or its lowest keypoint if lower)
        needs to pass carry_clearance_m above the highest of `others` (m, 3) world. It rises with the TCP, so
        the grasp's height does not enter."""
        c = self.cfg
        if not len(others):
            return c.lift_m
        bottom = min(float(np.min(carried[:, 2])) if len(carried) else np.inf, self.grasps.table_z_m)
        need = float(np.max(others[:, 2])) + c.carry_clearance_m - bottom
        return float(min(max(c.lift_m, need), c.max_lift_m))

    def push_poses(self, start: np.ndarray, end: np.ndarray) -> list:
        """The TCP poses (world) `push` passes through: approach, stroke start, stroke end, retreat."""
        return [self._raised(start, self.cfg.approach_m), start, end, self._raised(end, self.cfg.approach_m)]

    def encode(self, k: int, first_world: np.ndarray, second_world: np.ndarray) -> np.ndarray:
        """(15,) action row in the arm base frame from two world poses."""
        return np.concatenate([[float(k)], pose_to_vec(self.mount.to_base(first_world)),
                               pose_to_vec(self.mount.to_base(second_world))])

    # -- pick and place --------------------------------------------------------------------------------------
    def fingers_hit(self, pose: np.ndarray, obstacles: np.ndarray, opening_m: float | None = None) -> bool:
        """`GraspPlanner.fingers_hit` with this planner's gripper and table."""
        return self.grasps.fingers_hit(pose, obstacles, opening_m)

    def grasp_for(self, pts: np.ndarray, obstacles=None) -> tuple[np.ndarray | None, str]:
        """`plan_grasp` without the opening: (TCP pose (4, 4) world or None, reason)."""
        g = self.plan_grasp(pts, obstacles)
        return g.pose, g.reason

    def plan_grasp(self, pts: np.ndarray, obstacles=None) -> Grasp:
        """`GraspPlanner.plan_grasp` (a top-down grasp of one instance's keypoints (n, 3, world)) with this
        planner's gripper and table."""
        return self.grasps.plan_grasp(pts, obstacles)

    def _plan_pick_place(self, points, instance, cost_fn: ReprojectionCost, aligns: dict, q0,
                         push_only=frozenset()) -> PlanResult:
        """In this order of preference: pick-and-place placements that land clear of the other instances;
        moving an instance that is in the way (of another's placement or of its grasp) aside; (push_fallback)
        pushing an instance that cannot be picked; a placement that overlaps another instance."""
        c = self.cfg
        options, blocked, pushable, notes = self._pick_place_options(points, instance, cost_fn, aligns, push_only)
        # Corrections of instances already near their goal wait while one farther off can be placed, or
        # room made for it: chosen first (each clear of the others), they would take every action while
        # execution noise keeps them just above the tolerance, and the far instance never moves.
        far = {k: o for k, o in options.items() if math.sqrt(max(o["now"], 0.0)) > c.defer_near_px}
        if far and len(far) < len(options):
            res = self._sequence_pick_place(far, points, instance, cost_fn, q0, (False,), notes)
            if res.status == "action":
                return res
            aside = self._make_room(far, blocked, points, instance, cost_fn, aligns, q0, list(res.notes), push_only)
            if aside is not None:
                return aside
        res = self._sequence_pick_place(options, points, instance, cost_fn, q0, (False,), notes)
        if res.status == "action":
            return res
        notes = list(res.notes)
        aside = self._make_room(options, blocked, points, instance, cost_fn, aligns, q0, notes, push_only)
        if aside is not None:
            return aside
        if c.push_fallback:
            for k in pushable:
                pres = self._plan_push(points, instance, cost_fn, aligns, q0, target=k)
                if pres.status == "action":
                    pres.notes = notes + [f"instance {k}: pushed, it cannot be picked"] + pres.notes
                    return pres
                notes.append(f"instance {k}: {pres.reason}")
        if options:
            return self._sequence_pick_place(options, points, instance, cost_fn, q0, (True,), notes)
        return self._empty("refused", ACTION_PICK_PLACE, 0.0, 0, "; ".join(notes) or "nothing to do", notes)

    def _pick_place_options(self, points, instance, cost_fn: ReprojectionCost, aligns: dict, push_only):
        """Per instance above the tolerance, its grasp and the CEM's placements → (options {k: dict},
        blocked {k: Grasp} (grasps other instances are in the way of), instances to push instead (largest
        weighted error first), notes)."""
        c = self.cfg
        rng = np.random.default_rng(c.seed)
        per = cost_fn.instance_costs(points, instance)
        notes: list[str] = []
        options, blocked = {}, {}  # k → dict(grasp, opening, candidates sorted, costs, now); k → Grasp
        pushable = []
        for k, (cost_k, wk) in per.items():
            if wk <= 0 or math.sqrt(cost_k) <= c.tolerance_px:
                continue
            sel = np.nonzero(instance == k)[0]
            pts = points[sel]
            g = self.plan_grasp(pts, points[instance != k])
            if g.pose is None and g.blocked_pose is not None and k not in push_only:
                notes.append(f"instance {k}: not graspable now ({g.reason})")
                blocked[k] = g
                pushable.append((cost_k * wk, k))
                continue
            if g.pose is None or k in push_only:
                notes.append(f"instance {k}: not graspable ({g.reason or 'its grasps failed'})")
                pushable.append((cost_k * wk, k))
                continue
            grasp = g.pose
            if self.reach_violation(grasp[:3, 3] + [0, 0, c.lift_m]) > 0:
                r = float(np.linalg.norm(grasp[:2, 3] - np.asarray(self.mount.xyz_m[:2])))
                notes.append(f"instance {k}: out of the arm's reach ({r:.2f} m from its base axis, screened "
                             f"{c.reach_min_m}–{c.reach_max_m} m)")
                continue
            sub = cost_fn.subset(sel)
            init = aligns.get(int(k))
            x0 = np.zeros(3) if init is None else np.array([init[0], *init[1]])
            pivot = pts[:, :2].mean(0)

            def cost_x(x, pts=pts, sub=sub, pivot=pivot, grasp=grasp):
                tf = planar_matrix(x[:, 0], x[:, 1:3], np.broadcast_to(pivot, (len(x), 2)))
                moved = np.einsum("bij,nj->bni", tf[:, :3, :3], pts) + tf[:, None, :3, 3]
                place_xyz = np.einsum("bij,j->bi", tf[:, :3, :3], grasp[:3, 3]) + tf[:, :3, 3]
                viol = self.reach_violation(place_xyz) + self.reach_violation(place_xyz + [0, 0, c.lift_m])
                return sub(moved) + np.where(viol > 0, INFEASIBLE_PX2 * (1 + 10 * viol), 0.0)

            std = np.array([0.15, 0.02, 0.02])
            best_x, best_c, xs, cs = cem(cost_x, x0, std, c.samples, c.iterations, c.elite_fraction, rng=rng,
                                         extra=np.vstack([x0, np.zeros(3)]))
            if math.sqrt(max(best_c, 0)) > math.sqrt(cost_k) - c.min_gain_px:
                notes.append(f"instance {k}: no pick-and-place lowers its error ({math.sqrt(cost_k):.1f} px)")
                continue
            options[k] = dict(grasp=grasp, opening=g.opening_m, pivot=pivot, xs=xs, cs=cs, now=cost_k, weight=wk,
                              sel=sel)
        return options, blocked, [k for _, k in sorted(pushable, reverse=True)], notes

    def _sequence_pick_place(self, options, points, instance, cost_fn, q0, overlap_passes, notes) -> PlanResult:
        """The options in order: the largest weighted gain first, among the placements that do not land on
        another instance where it stands at that point of the sequence (overlap_passes (False, True):
        accept an overlapping placement when nothing else is left)."""
        notes = list(notes)
        if not options:
            return self._empty("refused", ACTION_PICK_PLACE, 0.0, 0, "; ".join(notes) or "nothing to do", notes)
        state = points.copy()
        q = q0.copy()
        rows, poses, preds, costs, sols, openings, lifts = [], [], [], [], [], [], []
        remaining = dict(options)
        while remaining:
            gain = {k: o["weight"] * (o["now"] - o["cs"][0]) for k, o in remaining.items()}
            order = sorted(remaining, key=lambda k: -gain[k])
            chosen = None
            for overlap_ok in overlap_passes:
                for k in order:
                    found = self._safe_pick_place(k, remaining[k], state, instance, q, overlap_ok)
                    if found is not None:
                        chosen = (k, found)
                        if overlap_ok:
                            notes.append(f"instance {k}: its placement overlaps another instance")
                        break
                if chosen is not None:
                    break
            if chosen is None:
                for k in order:
                    notes.append(f"instance {k}: {remaining[k].get('reason', 'no safe pick-and-place')}")
                break
            k, (grasp, place, qs, moved, lift) = chosen
            openings.append(remaining[k]["opening"])
            lifts.append(lift)
            del remaining[k]
            state = moved
            rows.append(self.encode(k, grasp, place))
            poses.append(np.stack([grasp, place]))
            preds.append(state.copy())
            costs.append(float(cost_fn(state)))
            sols.append(np.stack(qs))
            q = qs[-1]
        if not rows:
            return self._empty("refused", ACTION_PICK_PLACE, 0.0, 0, "; ".join(notes), notes)
        return PlanResult("action", ACTION_PICK_PLACE, np.stack(rows), np.stack(poses), np.stack(preds), 0.0,
                          np.array(costs), sols, "", 0, notes, np.array(openings), np.array(lifts))

    def _safe_pick_place(self, k, opt, state, instance, q, overlap_ok: bool):
        """The best of instance k's candidates (the CEM's, by cost) that is screened feasible, does not land
        on another instance (unless overlap_ok), keeps the fingers off the others at the grasp and at the
        place, and passes the safety layer from q: (grasp, place, joint solutions, predicted state, lift) or None
        (the reason is kept in opt['reason'])."""
        c = self.cfg
        sel = opt["sel"]
        others3 = state[instance != instance[sel[0]]]
        others = others3[:, :2]
        # The grasp follows the instance where it is now (an earlier action of the sequence does not move it).
        tried = []
        worth = (math.sqrt(opt["now"]) - c.min_gain_px) ** 2
        for x, cx in zip(opt["xs"], opt["cs"]):
            if len(tried) >= c.max_safety_candidates or cx >= INFEASIBLE_PX2 or cx > worth:
                break
            if _near_any(x, tried, SCALE_PICK_PLACE):
                continue  # as good as refused already: CEM's population crowds around its optimum
            tf = planar_matrix(x[:1], x[None, 1:3], opt["pivot"][None])[0]
            moved_k = state[sel] @ tf[:3, :3].T + tf[:3, 3]
            if not overlap_ok and len(others):
                gap = np.min(np.linalg.norm(moved_k[:, None, :2] - others[None], axis=-1))
                if gap < c.place_clearance_m:
                    opt["reason"] = "every placement overlaps another instance"
                    opt["blocked_at"] = moved_k
                    continue
            tried.append(x)
            found = self._safe_grasp_place(opt["grasp"], tf, opt["opening"], state, instance, sel, others3, q)
            if isinstance(found, str):
                opt["reason"] = found
                continue
            return found
        if not tried and "reason" not in opt:
            opt["reason"] = "no screened-feasible placement"
        return None

    def _safe_grasp_place(self, grasp, tf, opening, state, instance, sel, others3, q):
        """The grasp (or the same turned by 180°: a parallel gripper) carried by the planar motion tf: fingers
        clear of the others at both ends, then the safety layer → (grasp, place, joint solutions, predicted
        state, lift m (carry_lift)), or the reason it failed."""
        c = self.cfg
        reason = "no safe pick-and-place"
        lift = self.carry_lift(state[sel], others3)
        for flip in (0.0, math.pi):
            g = grasp.copy()
            if flip:
                g[:3, :2] = -g[:3, :2]  # top-down pose turned by π about its z axis
            place = tf @ g
            place[2, 3] += c.place_drop_m
            if self.fingers_hit(g, others3, opening) or self.fingers_hit(place, others3, opening):
                reason = "the fingers would come down on another instance"
                continue
            ok, qs, why = self.check_poses(self.pick_place_poses(g, place, lift), q)
            if ok:
                moved = self.pick_place_model.predict(state, instance, [instance[sel[0]]], g[None], place[None])[0]
                return g, place, qs, moved, lift
            reason = f"unsafe: {why}"
        return reason

    def _make_room(self, options, blocked, points, instance, cost_fn, aligns, q0, notes,
                   push_only=frozenset()) -> PlanResult | None:
        """When an instance's placement lands on another instance, or another instance is in the way of its
        grasp, pick that other instance up and put it where it is out of the way: clear of every instance
        and of the spot it blocks, the spot nearest its own goal (lowest Eq. 10 cost) on a grid of
        aside_step_m over the screened reach within the instances' extent (grown by aside_grow_m), turned as
        its goal alignment says. None when no such move is
        safe."""
        c = self.cfg
        wants = []  # (priority, k, keep-out test for a moved blocker (n, 3) → bool, blockers)
        ids = [int(j) for j in np.unique(instance)]
        for k, opt in options.items():
            spot = opt.get("blocked_at")
            if spot is None:
                continue
            near = [j for j in ids if j != k and np.min(np.linalg.norm(
                points[instance == j][:, None, :2] - spot[None, :, :2], axis=-1)) < c.place_clearance_m]
            wants.append((opt["weight"] * opt["now"], k, ("spot", spot), near))
        for k, g in blocked.items():
            near = [j for j in ids if j != k and self.fingers_hit(g.blocked_pose, points[instance == j], g.opening_m)]
            wants.append((0.0, k, ("grasp", g), near))
        for _, k, (kind, keep), near in sorted(wants, key=lambda w: -w[0]):
            for j in near:
                if j in push_only:
                    continue
                sel = np.nonzero(instance == j)[0]
                pts = points[sel]
                others = points[instance != j]
                g = self.plan_grasp(pts, others)
                if g.pose is None:
                    continue
                found = self._place_aside(j, sel, g, (kind, keep), points, instance, cost_fn, aligns, q0)
                if found is not None:
                    grasp, place, qs, moved, lift = found
                    note = f"instance {j}: moved aside for instance {k} ({'its placement' if kind == 'spot' else 'its grasp'})"
                    return PlanResult("action", ACTION_PICK_PLACE, self.encode(j, grasp, place)[None],
                                      np.stack([grasp, place])[None], moved[None], 0.0,
                                      np.array([float(cost_fn(moved))]), [np.stack(qs)], "", 0, notes + [note],
                                      np.array([g.opening_m]), np.array([lift]))
        return None

    def _place_aside(self, blocker: int, rows: np.ndarray, grasp: Grasp, keep_clear_of: tuple, points, instance,
                     cost_fn, aligns: dict, q_start):
        """Where instance `blocker` (its keypoints points[rows], picked with `grasp`) can go to be out of the
        way: clear of every instance and of `keep_clear_of`, ("spot", (m, 3) world points another instance's
        placement needs) or ("grasp", the blocked Grasp whose fingers would come down on it); turned as its goal
        alignment (aligns) says, the candidates nearest its own goal first. (grasp pose, place pose,
        configurations, moved keypoints, lift) of the first one the safety layer passes from q_start, or None."""
        kind, keep = keep_clear_of
        c = self.cfg
        pts = points[rows]
        pivot = pts[:, :2].mean(0)
        init = aligns.get(int(blocker))
        theta = 0.0 if init is None else float(init[0])
        # Where things already are (the table), not wherever the arm reaches: the instances' extent, grown.
        lo = np.maximum(np.asarray(self.safety.limits.workspace_min_m[:2]) + c.workspace_margin_m,
                        points[:, :2].min(0) - c.aside_grow_m)
        hi = np.minimum(np.asarray(self.safety.limits.workspace_max_m[:2]) - c.workspace_margin_m,
                        points[:, :2].max(0) + c.aside_grow_m)
        base = np.asarray(self.mount.xyz_m[:2])
        gx = np.arange(base[0] - c.reach_max_m, base[0] + c.reach_max_m, c.aside_step_m)
        gy = np.arange(base[1] - c.reach_max_m, base[1] + c.reach_max_m, c.aside_step_m)
        cx, cy = np.meshgrid(gx, gy)
        centres = np.stack([cx.ravel(), cy.ravel()], 1)
        centres = centres[np.all((centres >= lo) & (centres <= hi), axis=1)]
        t = centres - pivot
        tfs = planar_matrix(np.full(len(t), theta), t, np.broadcast_to(pivot, t.shape))
        moved = np.einsum("bij,nj->bni", tfs[:, :3, :3], pts) + tfs[:, None, :3, 3]
        place_xyz = np.einsum("bij,j->bi", tfs[:, :3, :3], grasp.pose[:3, 3]) + tfs[:, :3, 3]
        ok = (self.reach_violation(place_xyz) + self.reach_violation(place_xyz + [0, 0, c.lift_m])) == 0
        others = points[instance != blocker]
        if len(others) and ok.any():
            d = np.linalg.norm(moved[ok][:, :, None, :2] - others[None, None, :, :2], axis=-1).min((1, 2))
            ok[np.nonzero(ok)[0][d < c.place_clearance_m + 0.01]] = False
        if kind == "spot" and ok.any():
            d = np.linalg.norm(moved[ok][:, :, None, :2] - keep[None, None, :, :2], axis=-1).min((1, 2))
            ok[np.nonzero(ok)[0][d < c.place_clearance_m + c.aside_margin_m]] = False
        elif kind == "grasp":
            for i in np.nonzero(ok)[0]:
                if self.fingers_hit(keep.blocked_pose, moved[i], keep.opening_m + 2 * c.aside_margin_m):
                    ok[i] = False
        if not ok.any():
            return None
        idx = np.nonzero(ok)[0]
        costs = cost_fn.subset(rows)(moved[idx])
        for i in idx[np.argsort(costs)][:c.max_safety_candidates]:
            found = self._safe_grasp_place(grasp.pose, tfs[i], grasp.opening_m, points, instance, rows, others, q_start)
            if not isinstance(found, str):
                return found
        return None

    # -- standing a lying instance up -------------------------------------------------------------------------
    def _plan_stand_up(self, points, instance, cost_fn: ReprojectionCost, lying: dict, q0) -> PlanResult:
        """One pick-and-place that stands a lying instance (lying: index → its horizontal axis (3,)) on its
        end at its goal: a top-down grasp across the axis, reorient_grasp_depth_m below its top; the place
        pose the grasp turned by ±90° about the fingers' closing direction (the axis then vertical; of the two
        turns the first the safety layer passes, the wrist on the arm's side first) with the body's centre
        above its goal: the mean of its keypoints' goal pixels back-projected to half its length above the
        table. Which end ends down the keypoints do not say. The pick_place mode then corrects position and
        turn. Instances in order of their goal weight; refused with the reasons when none can be stood up."""
        import dataclasses

        c = self.cfg
        deep = GraspPlanner(dataclasses.replace(c, grasp_depth_m=c.reorient_grasp_depth_m), self.stroke_m,
                            self.tip_below_tcp_m, self.grasps.table_z_m)
        table_z = self.grasps.table_z_m
        reasons = []
        order = sorted(lying, key=lambda k: -float(cost_fn.weights[instance == k].sum()))
        for k in order:
            sel = np.nonzero(instance == k)[0]
            pts, axis = points[sel], lying[k]
            g = deep.plan_grasp(pts, points[instance != k], major=axis[:2])
            if g.pose is None:
                reasons.append(f"instance {k}: no grasp ({g.reason})")
                continue
            centre, length = lying_centre(pts, axis, table_z)
            # Held by a thin slice near its top the body slips out when the wrist turns: the fingertips go no
            # higher than half its radius above its widest line (there the pads span 87% of its width).
            radius = centre[2] - table_z
            if g.pose[2, 3] - self.tip_below_tcp_m > centre[2] + 0.5 * radius:
                reasons.append(f"instance {k}: no grasp (the fingertips would stay high above its widest line)")
                continue
            sub = cost_fn.subset(sel)
            w = np.asarray(sub.weights, float)
            if w.sum() <= 0:
                reasons.append(f"instance {k}: no goal pixels")
                continue
            uv = (np.asarray(sub.goal_uv, float) * w[:, None]).sum(0) / w.sum()
            up_z = table_z + length / 2 + c.place_drop_m
            goal, ok = backproject_to_planes(uv[None], np.array([up_z]), sub.intrinsics, sub.world_to_camera)
            if not ok[0]:
                reasons.append(f"instance {k}: its goal is not on the table")
                continue
            target = np.array([goal[0, 0], goal[0, 1], up_z])
            close_dir = g.pose[:3, 1]  # the fingers close along the TCP's y axis
            base_dir = target[:2] - np.asarray(self.mount.xyz_m[:2])
            turns = []
            for sign in (1.0, -1.0):
                rot = rotation_about(close_dir, sign * math.pi / 2)
                place = np.eye(4)
                place[:3, :3] = rot @ g.pose[:3, :3]
                place[:3, 3] = target + rot @ (g.pose[:3, 3] - centre)
                turns.append((-float(place[:2, 2] @ base_dir), rot, place))  # approach away from the base first
            why = ""
            for _, rot, place in sorted(turns, key=lambda t: t[0]):
                ok, qs, why = self.check_poses(self.pick_place_poses(g.pose, place), q0)
                if not ok:
                    continue
                moved = points.copy()
                moved[sel] = (pts - centre) @ rot.T + target
                note = f"instance {k}: stood up (lying along {np.round(axis[:2], 2).tolist()})"
                return PlanResult("action", ACTION_PICK_PLACE, self.encode(k, g.pose, place)[None],
                                  np.stack([g.pose, place])[None], moved[None], 0.0,
                                  np.array([float(cost_fn(moved))]), [np.stack(qs)], "", 0, [note],
                                  np.array([g.opening_m]))
            reasons.append(f"instance {k}: unsafe: {why}")
        return self._empty("refused", ACTION_PICK_PLACE, 0.0, 0, "no lying instance can be stood up: " +
                           "; ".join(reasons))

    # -- pushing ---------------------------------------------------------------------------------------------
    def _push_strokes(self, state: np.ndarray, anchor: np.ndarray, params: np.ndarray):
        """Stroke start/end (B, 2) world xy of one push per candidate: params (B, 3) = (direction φ rad,
        lateral offset o m of the stroke line from the anchor instance's centroid, push distance ℓ m past
        first contact), relative to the anchor's keypoints in state (B, N, 3). The stroke starts
        push_margin behind the anchor's rearmost keypoint along φ (pusher front at start + depth/2)."""
        c = self.cfg
        cfgp = self.push_model.cfg
        a = state[:, anchor, :2]  # (B, n, 2)
        g = a.mean(1)
        phi, off, dist = params[:, 0], params[:, 1], params[:, 2]
        d = np.stack([np.cos(phi), np.sin(phi)], 1)
        n = np.stack([-d[:, 1], d[:, 0]], 1)
        back = -(((a - g[:, None]) * d[:, None]).sum(-1).min(1))  # how far it reaches behind g along d
        start = g - d * (back + c.push_margin_m + cfgp.depth_m / 2)[:, None] + n * off[:, None]
        end = start + d * (c.push_margin_m + np.maximum(dist, 0.0))[:, None]
        return start, end

    def _push_another_piece(self, points, instance, cost_fn: RegionCost, q0, refused: PlanResult,
                            tries: int = 4) -> PlanResult:
        """Granular material: when no push helps the piece farthest off the region, the next ones in turn (up to
        `tries`), each judged by its own distance, before the planner gives up."""
        per = cost_fn.instance_costs(points, instance)
        order = sorted((k for k, (ck, wk) in per.items() if wk > 0 and ck > 0), key=lambda k: -per[k][0] * per[k][1])
        for k in order[1:tries + 1]:
            res = self._plan_push(points, instance, cost_fn, {}, q0, target=k)
            if res.status == "action":
                return res
        return refused

    def _rollout_push(self, points, instance, anchor, seq: np.ndarray):
        """seq (B, H, 3) push parameters → (states (B, H, N, 3), starts (B, H, 2), ends (B, H, 2), penalty
        (B,) px² for strokes that land on an instance or leave the screened region)."""
        c = self.cfg
        b, h, _ = seq.shape
        state = np.broadcast_to(points, (b, *points.shape)).copy()
        states, starts, ends = [], [], []
        penalty = np.zeros(b)
        for j in range(h):
            start, end = self._push_strokes(state, anchor, seq[:, j])
            state = self.push_model.predict(state, instance, start, end)
            landed = getattr(self.push_model, "landed", None)
            if landed is not None:
                penalty += np.where(landed, INFEASIBLE_PX2, 0.0)
            z = np.full((b, 1), c.push_height_m)
            viol = (self.reach_violation(np.c_[start, z]) + self.reach_violation(np.c_[end, z])
                    + self.reach_violation(np.c_[start, z + c.approach_m]))
            penalty += np.where(viol > 0, INFEASIBLE_PX2 * (1 + 10 * viol), 0.0)
            states.append(state)
            starts.append(start)
            ends.append(end)
        return np.stack(states, 1), np.stack(starts, 1), np.stack(ends, 1), penalty

    def _plan_push(self, points, instance, cost_fn: ReprojectionCost, aligns: dict, q0,
                   target: int | None = None) -> PlanResult:
        c = self.cfg
        rng = np.random.default_rng(c.seed)
        per = cost_fn.instance_costs(points, instance)
        # The push aims at `target`, by default at the instance that contributes most to the cost.
        contrib = {k: ck * wk for k, (ck, wk) in per.items() if wk > 0}
        if not contrib:
            return self._empty("refused", ACTION_PUSH, 0.0, 0, "no keypoint has a goal")
        k = max(contrib, key=contrib.get) if target is None else int(target)
        anchor = np.nonzero(instance == k)[0]
        if target is not None:  # judged by the target's own error (the push model moves it alone)
            w = np.zeros_like(cost_fn.weights)
            w[anchor] = cost_fn.weights[anchor]
            cost_fn = cost_fn.with_weights(w)
        pts = points[anchor]
        init = aligns.get(int(k))
        t = np.zeros(2) if init is None else init[1]
        if isinstance(cost_fn, RegionCost):  # towards the region's centre, on the anchor's height
            t = cost_fn.target_xy(float(pts[:, 2].mean())) - pts[:, :2].mean(0)
        dist = float(np.linalg.norm(t))
        phi0 = float(math.atan2(t[1], t[0])) if dist > 1e-3 else 0.0
        h = c.push_horizon
        radius = float(np.linalg.norm(pts[:, :2] - pts[:, :2].mean(0), axis=1).max())
        mean = np.tile([phi0, 0.0, dist / h], h)
        std = np.tile([0.4, max(radius / 2, 0.005), max(dist / (2 * h), 0.01)], h)
        lower = np.tile([-np.inf, -radius - 0.01, 0.0], h)
        upper = np.tile([np.inf, radius + 0.01, c.max_push_m], h)

        def cost_seq(x):
            seq = x.reshape(len(x), h, 3)
            states, starts, ends, pen = self._rollout_push(points, instance, anchor, seq)
            stroke = np.linalg.norm(ends - starts, axis=-1).sum(1)
            # The mean of the costs after each push, not only the last: MPC executes the first push alone, so
            # a sequence whose first push does nothing (the second doing all the work) must not win.
            return cost_fn(states).mean(1) + pen + c.push_length_cost_px2_per_m * stroke

        extra = np.vstack([mean, np.tile([phi0, 0.0, dist], h) * np.tile([1, 1, 1.0 / h], h)])
        _, best_c, xs, cs = cem(cost_seq, mean, std, c.samples, c.iterations, c.elite_fraction, lower, upper,
                                rng, extra)
        now = float(cost_fn(points))
        if best_c >= INFEASIBLE_PX2 or math.sqrt(max(best_c, 0)) > math.sqrt(now) - c.min_gain_px:
            return self._empty("refused", ACTION_PUSH, now, 0, f"no feasible push lowers the error of instance "
                               f"{k} ({math.sqrt(now):.1f} px)")
        # The best sequences in turn, until one whose first stroke passes the safety layer.
        reason = ""
        tried = []
        worth = (math.sqrt(now) - c.min_gain_px) ** 2
        for x, cx in zip(xs, cs):
            if len(tried) >= c.max_safety_candidates or cx >= INFEASIBLE_PX2 or cx > worth:
                break
            if _near_any(x, tried, np.tile(SCALE_PUSH, h)):
                continue
            tried.append(x)
            seq = x.reshape(1, h, 3)
            states, starts, ends, _ = self._rollout_push(points, instance, anchor, seq)
            if float(cost_fn(states[0, 0])) > worth:
                reason = "the first push of the best sequences does not lower the error"
                continue
            rows, poses, preds, costs, sols = [], [], [], [], []
            q = q0
            for j in range(h):
                d = ends[0, j] - starts[0, j]
                yaw = float(math.atan2(d[1], d[0]))
                p0 = top_down_pose([*starts[0, j], c.push_height_m], yaw)
                p1 = top_down_pose([*ends[0, j], c.push_height_m], yaw)
                ok, qs, why = self.check_poses(self.push_poses(p0, p1), q)
                if not ok:
                    reason = f"unsafe: {why}"
                    break
                rows.append(self.encode(k, p0, p1))
                poses.append(np.stack([p0, p1]))
                preds.append(states[0, j])
                costs.append(float(cost_fn(states[0, j])))
                sols.append(np.stack(qs))
                q = qs[-1]
            if rows:
                return PlanResult("action", ACTION_PUSH, np.stack(rows), np.stack(poses), np.stack(preds), now,
                                  np.array(costs), sols, "", 0, [reason] if reason else [], np.zeros(len(rows)))
        return self._empty("refused", ACTION_PUSH, now, 0, reason or "no safe push")
