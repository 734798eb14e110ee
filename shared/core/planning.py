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

from shared.core.dynamics import RigidPickPlace, RigidPush, planar_matrix
from shared.core.objective import GoalSequence, ReprojectionCost

log = logging.getLogger(__name__)

ACTION_PICK_PLACE = "pick_place_tcp_base_xyz_quat_wxyz"
ACTION_PUSH = "push_tcp_base_xyz_quat_wxyz"
ACTION_SIZE = 15
INFEASIBLE_PX2 = 1e7  # the cost a screened-out candidate gets (px², far above any reachable cost)


# -- poses ----------------------------------------------------------------------------------------------------
def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z) with w ≥ 0."""
    m = np.asarray(rot, float)
    tr = np.trace(m)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
    """Quaternion (w, x, y, z) → (3, 3) rotation."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_to_vec(pose: np.ndarray) -> np.ndarray:
    """(4, 4) pose → (7,) position (m) and quaternion (w, x, y, z)."""
    return np.concatenate([pose[:3, 3], quat_from_matrix(pose[:3, :3])])


def vec_to_pose(vec) -> np.ndarray:
    """(7,) position and quaternion (w, x, y, z) → (4, 4) pose."""
    vec = np.asarray(vec, float)
    out = np.eye(4)
    out[:3, :3] = matrix_from_quat(vec[3:7])
    out[:3, 3] = vec[:3]
    return out


def top_down_pose(xyz, yaw_rad: float) -> np.ndarray:
    """The primitives' top-down TCP pose (world): TCP z along world −z, fingers closing along yaw + 90°."""
    from shared.robot.primitives import top_down_pose as _td

    return _td(xyz, yaw_rad)


def decode_action(row: np.ndarray, mount) -> tuple[int, np.ndarray, np.ndarray]:
    """A (15,) action row → (instance index, first pose (4, 4) world, second pose (4, 4) world): grasp and
    place, or stroke start and end, converted from the arm base frame with `mount.to_world`."""
    row = np.asarray(row, float)
    if row.shape != (ACTION_SIZE,):
        raise ValueError(f"an action row has {ACTION_SIZE} values, got {row.shape}")
    return int(round(row[0])), mount.to_world(vec_to_pose(row[1:8])), mount.to_world(vec_to_pose(row[8:15]))


# -- rigid alignment ------------------------------------------------------------------------------------------
def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R (d, d) and translation t (d,) minimising Σ w ‖R src + t − dst‖², for (n, d) point sets
    with d = 2 or 3 (weighted Kabsch/Umeyama without scale; a reflection is turned into the nearest
    rotation)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or len(src) < 2:
        raise ValueError(f"kabsch needs two (n ≥ 2, d) sets of the same shape, got {src.shape}, {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    if w.sum() <= 0:
        raise ValueError("kabsch weights sum to zero")
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    cov = (dst - mu_d).T @ ((src - mu_s) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    fix = np.eye(src.shape[1])
    fix[-1, -1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ fix @ vt
    return rot, mu_d - rot @ mu_s


@dataclass
class Alignment:
    """R (d, d), t (d,): dst ≈ R src + t; inliers (n,) bool; rms_m the inlier RMS residual."""

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    rms_m: float


def ransac_rigid(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, threshold: float = 0.01,
                 iterations: int = 200, seed: int = 0) -> Alignment:
    """A rigid transform dst ≈ R src + t robust to outliers: minimal samples (2 points in 2D, 3 in 3D, drawn
    in proportion to the weights), the hypothesis with the largest inlier weight (residual ≤ threshold, in
    the points' units) wins, then a weighted Kabsch fit on its inliers, repeated once on the refit's inliers."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n, dim = src.shape
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    m = 2 if dim == 2 else 3
    ok = w > 0
    if ok.sum() < m:
        raise ValueError(f"ransac needs at least {m} points with positive weight, got {int(ok.sum())}")
    rng = np.random.default_rng(seed)
    p = w / w.sum()
    best_score, best_in = -1.0, None
    for _ in range(iterations):
        idx = rng.choice(n, m, replace=False, p=p)
        if np.linalg.norm(src[idx[0]] - src[idx[1]]) < 1e-6:
            continue
        rot, t = kabsch(src[idx], dst[idx])
        res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
        inl = (res <= threshold) & ok
        score = w[inl].sum()
        if score > best_score:
            best_score, best_in = score, inl
    if best_in is None or best_in.sum() < m:
        best_in = ok
    for _ in range(2):
        rot, t = kabsch(src[best_in], dst[best_in], w[best_in])
        res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
        refit = (res <= threshold) & ok
        if refit.sum() >= m:
            best_in = refit
    rot, t = kabsch(src[best_in], dst[best_in], w[best_in])
    res = np.linalg.norm(src @ rot.T + t - dst, axis=1)
    return Alignment(rot, t, best_in, float(np.sqrt(np.mean(res[best_in] ** 2))))


def backproject_to_planes(uv: np.ndarray, z_world: np.ndarray, intrinsics: np.ndarray,
                          world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays through pixels uv (n, 2) of a camera (intrinsics (3, 3), world_to_camera (4, 4),
    world→camera) meet the horizontal planes z = z_world (n,) (world metres). Returns (n, 3) world points
    and ok (n,) bool: false where the ray is parallel to its plane or meets it behind the camera."""
    uv = np.asarray(uv, float)
    kinv = np.linalg.inv(intrinsics)
    rays_cam = np.c_[uv, np.ones(len(uv))] @ kinv.T
    c2w = np.linalg.inv(world_to_camera)
    rays = rays_cam @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    dz = rays[:, 2]
    safe = np.where(np.abs(dz) < 1e-9, 1e-9, dz)
    lam = (np.asarray(z_world, float) - origin[2]) / safe
    ok = (np.abs(dz) >= 1e-9) & (lam > 0)
    return origin + lam[:, None] * rays, ok


def planar_goal_alignment(points: np.ndarray, cost: ReprojectionCost, threshold_m: float = 0.01,
                          iterations: int = 200, seed: int = 0) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The planar rigid motion (rotation θ rad about the vertical axis through the points' xy centroid,
    translation t (2,) m) that best carries one instance's keypoints (n, 3, world) to their goal pixels:
    each goal pixel is back-projected onto the horizontal plane at its keypoint's current height (a planar
    motion on the table keeps heights), then a 2D Kabsch fit with RANSAC (outliers: wrong correspondences)
    on the xy coordinates, weighted by the confidences. `cost` covers exactly these points. Returns (θ, t,
    inliers (n,)), or None when fewer than 2 keypoints have a usable goal."""
    target, ok = backproject_to_planes(cost.goal_uv, points[:, 2], cost.intrinsics, cost.world_to_camera)
    use = ok & (cost.weights > 0)
    if use.sum() < 2:
        return None
    pivot = points[:, :2].mean(0)
    res = ransac_rigid(points[use, :2] - pivot, target[use, :2] - pivot, cost.weights[use], threshold_m,
                       iterations, seed)
    theta = float(math.atan2(res.rotation[1, 0], res.rotation[0, 0]))
    inliers = np.zeros(len(points), bool)
    inliers[np.nonzero(use)[0][res.inliers]] = True
    return theta, res.translation, inliers


# -- sampling optimiser ---------------------------------------------------------------------------------------
def cem(cost_fn, mean: np.ndarray, std: np.ndarray, samples: int = 64, iterations: int = 4,
        elite_fraction: float = 0.15, lower: np.ndarray | None = None, upper: np.ndarray | None = None,
        rng: np.random.Generator | None = None, extra: np.ndarray | None = None):
    """Cross-entropy method: Gaussian samples (samples, D) around mean (D,) with std (D,), clipped to
    [lower, upper]; the elite fraction refits the Gaussian, each iteration. cost_fn maps (B, D) → (B,).
    `extra` (E, D) candidates are evaluated in the first iteration too (e.g. an analytic initialisation),
    and the best candidate ever seen is kept. Returns (best x (D,), best cost, every candidate (K, D) and
    its cost (K,), sorted by cost)."""
    rng = rng or np.random.default_rng(0)
    mean, std = np.asarray(mean, float).copy(), np.asarray(std, float).copy()
    n_elite = max(2, int(round(samples * elite_fraction)))
    seen_x, seen_c = [], []
    for it in range(iterations):
        x = mean + rng.standard_normal((samples, len(mean))) * std
        x[0] = mean  # the current mean is always a candidate
        if it == 0 and extra is not None:
            x = np.vstack([np.atleast_2d(extra), x])
        if lower is not None or upper is not None:
            x = np.clip(x, lower, upper)
        c = np.asarray(cost_fn(x), float)
        seen_x.append(x)
        seen_c.append(c)
        elite = x[np.argsort(c)[:n_elite]]
        mean = elite.mean(0)
        std = np.maximum(elite.std(0), 1e-6)  # a floor keeps sampling alive where elites agree
    allx, allc = np.vstack(seen_x), np.concatenate(seen_c)
    order = np.argsort(allc, kind="stable")
    return allx[order[0]], float(allc[order[0]]), allx[order], allc[order]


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
    fingertip_clearance_m: float = 0.004  # fingertips at least this far above the table
    grip_margin_m: float = 0.01  # the object must be this much narrower than the open gripper
    approach_m: float = 0.1
    lift_m: float = 0.12
    place_clearance_m: float = 0.01  # a placed instance keeps this far from the others (xy)
    # Pushing (as `primitives.push` runs it).
    push_horizon: int = 2
    push_height_m: float = 0.025
    push_margin_m: float = 0.02  # the stroke starts this far behind the instance
    max_push_m: float = 0.2
    push_length_cost_px2_per_m: float = 20.0  # prefers short strokes among equally good ones
    # Safety checking of the chosen candidates.
    max_safety_candidates: int = 8
    ik_restarts: int = 3

    def validate(self) -> None:
        if self.mode not in ("pick_place", "push"):
            raise ValueError(f"planner mode must be pick_place or push, got {self.mode!r}")
        if self.samples < 4 or self.iterations < 1 or not 0 < self.elite_fraction <= 1:
            raise ValueError("need samples ≥ 4, iterations ≥ 1, elite_fraction in (0, 1]")
        if self.tolerance_px <= 0 or self.push_horizon < 1 or self.max_safety_candidates < 1:
            raise ValueError("tolerance_px > 0, push_horizon ≥ 1 and max_safety_candidates ≥ 1 required")


@dataclass
class PlanResult:
    """status: "action" (actions[0] is the next one to execute), "done" (the goal is reached) or "refused"
    (no safe action lowers the cost; `reason` says why). actions (T, 15) in the arm base frame (see the
    module doc for the layout of `action_type`); world_poses (T, 2, 4, 4) the same two poses per action in
    the world; joint_solutions: per action the (P, 7) rad IK solutions of its primitive's poses, found from
    the configuration the arm had when planning; predicted_points (T, N, 3) world keypoints after each
    action; cost the Eq. 10 cost now and predicted_costs (T,) after each action (px²); stage the active goal
    stage."""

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

    # -- the public entry point ------------------------------------------------------------------------------
    def plan(self, points: np.ndarray, instance: np.ndarray, goal, q_current, mode: str | None = None) -> PlanResult:
        """points (N, 3) world metres (freshly tracked), instance (N,) indices, goal a ReprojectionCost or a
        GoalSequence over the same N keypoints (a sequence advances past its met stages here), q_current
        (7,) rad the arm's measured configuration → PlanResult."""
        points = np.asarray(points, float)
        instance = np.asarray(instance)
        if points.ndim != 2 or points.shape[1] != 3 or instance.shape != (len(points),):
            raise ValueError(f"points must be (N, 3) with instance (N,), got {points.shape}, {instance.shape}")
        mode = mode or self.cfg.mode
        if mode not in ("pick_place", "push"):
            raise ValueError(f"planner mode must be pick_place or push, got {mode!r}")
        action_type = ACTION_PICK_PLACE if mode == "pick_place" else ACTION_PUSH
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
        rms = math.sqrt(float(robust(points)))
        if rms <= tol:
            return self._empty("done", action_type, now, stage, f"RMS error {rms:.1f} px ≤ {tol} px")
        q0 = np.asarray(q_current, float)
        if mode == "pick_place":
            res = self._plan_pick_place(points, instance, robust, aligns, q0)
        else:
            res = self._plan_push(points, instance, robust, aligns, q0)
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
        robust = ReprojectionCost(cost_fn.intrinsics, cost_fn.world_to_camera, cost_fn.goal_uv, weights,
                                  cost_fn.image_hw, cost_fn.z_min_m, cost_fn.behind_penalty_px)
        return robust, aligns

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

    def pick_place_poses(self, grasp: np.ndarray, place: np.ndarray) -> list:
        """The TCP poses (world) `grasp_and_place` passes through: pre-grasp, grasp, lift, pre-place, place,
        retreat."""
        c = self.cfg
        return [self._raised(grasp, c.approach_m), grasp, self._raised(grasp, c.lift_m),
                self._raised(place, c.lift_m), place, self._raised(place, c.approach_m)]

    def push_poses(self, start: np.ndarray, end: np.ndarray) -> list:
        """The TCP poses (world) `push` passes through: approach, stroke start, stroke end, retreat."""
        return [self._raised(start, self.cfg.approach_m), start, end, self._raised(end, self.cfg.approach_m)]

    def encode(self, k: int, first_world: np.ndarray, second_world: np.ndarray) -> np.ndarray:
        """(15,) action row in the arm base frame from two world poses."""
        return np.concatenate([[float(k)], pose_to_vec(self.mount.to_base(first_world)),
                               pose_to_vec(self.mount.to_base(second_world))])

    # -- pick and place --------------------------------------------------------------------------------------
    def grasp_for(self, pts: np.ndarray) -> tuple[np.ndarray | None, str]:
        """A top-down grasp of one instance's keypoints (n, 3, world): at their xy centroid, fingers closing
        across the narrow principal axis, the TCP grasp_depth below the top (never letting the fingertips
        nearer the table than the clearance). (None, reason) when the instance is wider than the gripper."""
        c = self.cfg
        xy = pts[:, :2]
        centre = xy.mean(0)
        cov = np.cov((xy - centre).T) if len(xy) > 2 else np.eye(2)
        evals, evecs = np.linalg.eigh(cov)
        major = evecs[:, 1]
        yaw = float(math.atan2(major[1], major[0]))
        across = np.array([-major[1], major[0]])
        width = float(np.ptp((xy - centre) @ across))
        if width > self.stroke_m - c.grip_margin_m:
            return None, f"{width * 1000:.0f} mm across, wider than the gripper opens"
        z_min = self.safety.limits.table_z_m + self.tip_below_tcp_m + c.fingertip_clearance_m
        z = max(float(pts[:, 2].max()) - c.grasp_depth_m, z_min)
        return top_down_pose([centre[0], centre[1], z], yaw), ""

    def _plan_pick_place(self, points, instance, cost_fn: ReprojectionCost, aligns: dict, q0) -> PlanResult:
        c = self.cfg
        rng = np.random.default_rng(c.seed)
        per = cost_fn.instance_costs(points, instance)
        notes: list[str] = []
        options = {}  # k → dict(grasp, candidates sorted, costs, now)
        for k, (cost_k, wk) in per.items():
            if wk <= 0 or math.sqrt(cost_k) <= c.tolerance_px:
                continue
            sel = np.nonzero(instance == k)[0]
            pts = points[sel]
            grasp, why = self.grasp_for(pts)
            if grasp is None:
                notes.append(f"instance {k}: not graspable ({why})")
                continue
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
            options[k] = dict(grasp=grasp, pivot=pivot, xs=xs, cs=cs, now=cost_k, weight=wk, sel=sel)
        if not options:
            return self._empty("refused", ACTION_PICK_PLACE, 0.0, 0, "; ".join(notes) or "nothing to do", notes)
        # Order: the largest weighted gain first, among the placements that do not land on another instance
        # where it stands at that point of the sequence.
        state = points.copy()
        q = q0.copy()
        rows, poses, preds, costs, sols = [], [], [], [], []
        remaining = dict(options)
        while remaining:
            gain = {k: o["weight"] * (o["now"] - o["cs"][0]) for k, o in remaining.items()}
            order = sorted(remaining, key=lambda k: -gain[k])
            chosen = None
            for overlap_ok in (False, True):  # accept a placement onto another instance only as a last resort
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
            k, (grasp, place, qs, moved) = chosen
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
                          np.array(costs), sols, "", 0, notes)

    def _safe_pick_place(self, k, opt, state, instance, q, overlap_ok: bool):
        """The best of instance k's candidates (the CEM's, by cost) that is screened feasible, does not land
        on another instance (unless overlap_ok) and passes the safety layer from q: (grasp, place, joint
        solutions, predicted state) or None (the reason is kept in opt['reason'])."""
        c = self.cfg
        sel = opt["sel"]
        others = state[instance != instance[sel[0]], :2]
        # The grasp follows the instance where it is now (an earlier action of the sequence does not move it).
        tried = []
        worth = (math.sqrt(opt["now"]) - c.min_gain_px) ** 2
        for x, cx in zip(opt["xs"], opt["cs"]):
            if len(tried) >= c.max_safety_candidates or cx >= INFEASIBLE_PX2 or cx > worth:
                break
            if _near_any(x, tried, SCALE_PICK_PLACE):
                continue  # as good as refused already: CEM's population crowds around its optimum
            tf = planar_matrix(x[:1], x[None, 1:3], opt["pivot"][None])[0]
            grasp = opt["grasp"]
            moved_k = state[sel] @ tf[:3, :3].T + tf[:3, 3]
            if not overlap_ok and len(others):
                gap = np.min(np.linalg.norm(moved_k[:, None, :2] - others[None], axis=-1))
                if gap < c.place_clearance_m:
                    opt["reason"] = "every placement overlaps another instance"
                    continue
            tried.append(x)
            for flip in (0.0, math.pi):  # a parallel gripper grasps the same way turned by 180°
                g = grasp.copy()
                if flip:
                    g[:3, :2] = -g[:3, :2]  # top-down pose turned by π about its z axis
                place = tf @ g
                ok, qs, why = self.check_poses(self.pick_place_poses(g, place), q)
                if ok:
                    moved = self.pick_place_model.predict(state, instance, [instance[sel[0]]], g[None], place[None])[0]
                    return g, place, qs, moved
                opt["reason"] = f"unsafe: {why}"
        if not tried and "reason" not in opt:
            opt["reason"] = "no screened-feasible placement"
        return None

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

    def _plan_push(self, points, instance, cost_fn: ReprojectionCost, aligns: dict, q0) -> PlanResult:
        c = self.cfg
        rng = np.random.default_rng(c.seed)
        per = cost_fn.instance_costs(points, instance)
        # The push aims at the instance that contributes most to the cost.
        contrib = {k: ck * wk for k, (ck, wk) in per.items() if wk > 0}
        if not contrib:
            return self._empty("refused", ACTION_PUSH, 0.0, 0, "no keypoint has a goal")
        k = max(contrib, key=contrib.get)
        anchor = np.nonzero(instance == k)[0]
        pts = points[anchor]
        init = aligns.get(int(k))
        t = np.zeros(2) if init is None else init[1]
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
                                  np.array(costs), sols, "", 0, [reason] if reason else [])
        return self._empty("refused", ACTION_PUSH, now, 0, reason or "no safe push")
