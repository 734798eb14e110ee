"""Goal-image correspondence (Eq. 9), the task cost (Eq. 10), rigid dynamics, rigid alignment and the MPC
planner with its safety layer."""

import math

import numpy as np
import pytest

from shared.core.correspondence import correspond, goal_correspondences, heatmap, mask_to_cells
from shared.core.dynamics import PushConfig, RigidPickPlace, RigidPush, planar_matrix
from shared.core.objective import GoalSequence, ReprojectionCost, project
from shared.core.planning import ACTION_PICK_PLACE, ACTION_PUSH, Planner, PlannerConfig, decode_action
from shared.core.rigid import kabsch, pose_to_vec, ransac_rigid, top_down_pose, vec_to_pose
from shared.core.synth import look_at

K_REF = np.array([[461.0, 0, 319.5], [0, 461.0, 239.5], [0, 0, 1]])
T_REF = look_at((0.4, -0.05, 0.7), (0.02, 0.0, 0.0))  # world→camera, the simulator's reference view
HOME_Q = np.array((0.0, 0.35, math.pi, -2.2, 0.0, -1.0, math.pi / 2))


def box_keypoints(centre_xy, half, n=100, seed=0):
    """n points on the surface of an upright box standing on the table (world metres)."""
    rng = np.random.default_rng(seed)
    half = np.asarray(half, float)
    pts = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = rng.choice([-1.0, 1.0], n) * half[face]
    return pts + [centre_xy[0], centre_xy[1], half[2]]


def goal_cost(points, tf, weights=None):
    """The Eq. 10 cost of the goal `points` moved by tf (4, 4, world), seen by the reference camera."""
    uv, _ = project(points @ tf[:3, :3].T + tf[:3, 3], K_REF, T_REF)
    return ReprojectionCost(K_REF, T_REF, uv, np.ones(len(uv)) if weights is None else weights)


@pytest.fixture(scope="module")
def arm():
    from shared.robot.kinematics import Gen3Kinematics
    from shared.robot.mount import ArmMount
    from shared.robot.safety import SafetyMonitor

    kin = Gen3Kinematics(mount=ArmMount())
    return kin, SafetyMonitor(kin)


def assert_safe(kin, monitor, result, planner):
    """Every pose of every emitted action passes check_pose, is reached by IK in sequence and passes
    check_configuration: the check the planner claims, redone independently."""
    q = HOME_Q
    for i, row in enumerate(result.actions):
        _, first, second = decode_action(row, kin.mount)
        lift = result.lifts[i] if len(result.lifts) else None
        poses = (planner.pick_place_poses(first, second, lift) if result.action_type == ACTION_PICK_PLACE
                 else planner.push_poses(first, second))
        for pose in poses:
            monitor.check_pose(pose)
            ik = kin.ik(pose, q)
            assert ik.success, ik.message
            monitor.check_configuration(ik.q)
            q = ik.q


# -- correspondence (Eq. 9) -------------------------------------------------------------------------------------
def test_unique_features_return_the_true_pixel():
    rng = np.random.default_rng(0)
    h, w, c = 12, 16, 32
    feats = rng.normal(size=(h, w, c)).astype(np.float32) * 3  # distinct cells, distances ~ 24 apart
    cells = [(0, 0), (5, 7), (11, 15), (3, 12)]
    query = np.stack([feats[r, q] for r, q in cells])
    uv, peak = correspond(feats, query, (120, 160), s=5.0)
    true = np.array([[q * 159 / 15, r * 119 / 11] for r, q in cells])
    np.testing.assert_allclose(uv, true, atol=0.05)
    corr = goal_correspondences(feats, query, (120, 160), s=5.0)
    assert (corr.confidence > 0.99).all() and (corr.spread_px < 0.5).all() and (peak > 0.99).all()


def test_heatmap_sharpens_as_s_grows():
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(10, 10, 8)).astype(np.float32)
    query = feats[4, 6][None] + rng.normal(0, 0.3, (1, 8)).astype(np.float32)
    peaks, spreads, entropies = [], [], []
    for s in (0.25, 1.0, 4.0, 16.0):
        hm = heatmap(feats, query, s)[0]
        assert hm.sum() == pytest.approx(1.0, abs=1e-5)
        peaks.append(hm.max())
        entropies.append(float(-(hm * np.log(hm + 1e-30)).sum()))
        spreads.append(goal_correspondences(feats, query, (100, 100), s=s).spread_px[0])
    assert np.all(np.diff(peaks) > 0) and np.all(np.diff(entropies) < 0) and np.all(np.diff(spreads) < 0)
    assert np.unravel_index(heatmap(feats, query, 16.0)[0].argmax(), (10, 10)) == (4, 6)


def test_masks_restrict_the_heatmap_to_the_instance():
    rng = np.random.default_rng(2)
    h, w = 10, 20
    feats = rng.normal(size=(h, w, 16)).astype(np.float32)
    feats[5, 15] = feats[5, 3]  # the same feature on two instances: unmasked, the answer is split between them
    query = feats[5, 3][None]
    image_hw = (100, 200)
    free = goal_correspondences(feats, query, image_hw, s=5.0)
    left = np.zeros(image_hw, bool)
    left[:, :100] = True
    right = ~left
    a = goal_correspondences(feats, query, image_hw, np.array([1]), {1: left}, s=5.0)
    b = goal_correspondences(feats, query, image_hw, np.array([1]), {1: right}, s=5.0)
    u_left, u_right = 3 * 199 / 19, 15 * 199 / 19
    assert u_left + 20 < free.uv[0, 0] < u_right - 20  # a blend of both, wrong for either
    assert abs(a.uv[0, 0] - u_left) < 0.5 and abs(b.uv[0, 0] - u_right) < 0.5
    assert a.confidence[0] > 0.99 > free.confidence[0]
    cells = mask_to_cells(left, (h, w))
    assert heatmap(feats, query, 5.0, cells)[0][~cells].max() == 0.0
    empty = goal_correspondences(feats, query, image_hw, np.array([1]), {1: np.zeros(image_hw, bool)})
    assert empty.confidence[0] == 0.0  # an instance the goal image does not show weighs nothing
    thin = np.zeros(image_hw, bool)
    thin[:, 57] = True  # one pixel wide, between two cell columns (52.4 and 62.8 px)
    assert mask_to_cells(thin, (h, w)).any()


# -- the task cost (Eq. 10) ---------------------------------------------------------------------------------------
def test_cost_is_zero_at_the_goal_and_grows_with_displacement():
    pts = box_keypoints((0.05, 0.0), (0.03, 0.02, 0.02))
    cost = goal_cost(pts, np.eye(4))
    assert cost(pts) == pytest.approx(0.0, abs=1e-12)
    shifted = [cost(pts + [d, 0.0, 0.0]) for d in (0.005, 0.01, 0.02, 0.04, 0.08)]
    assert np.all(np.diff(shifted) > 0) and shifted[0] > 0
    batch = np.stack([pts, pts + [0.0, 0.02, 0.0]])
    np.testing.assert_allclose(cost(batch), [cost(pts), cost(pts + [0.0, 0.02, 0.0])])
    # Confidence weighting: a point with weight 0 does not count.
    w = np.ones(len(pts))
    w[0] = 0.0
    weighted = ReprojectionCost(K_REF, T_REF, cost.goal_uv, w)
    moved = pts.copy()
    moved[0] += [0.3, 0.3, 0.0]
    assert weighted(moved) == pytest.approx(0.0, abs=1e-12) and cost(moved) > 0
    # Behind the camera: penalised above anything in view, more the further behind.
    cam_to_world = np.linalg.inv(T_REF)
    behind = [pts.copy(), pts.copy()]
    behind[0][0] = cam_to_world[:3, :3] @ [0, 0, -0.05] + cam_to_world[:3, 3]
    behind[1][0] = cam_to_world[:3, :3] @ [0, 0, -0.5] + cam_to_world[:3, 3]
    r0, r1 = cost.residuals(behind[0])[0], cost.residuals(behind[1])[0]
    assert r1 > r0 >= 800.0 ** 2


def test_goal_sequence_advances_when_a_stage_is_met():
    pts = box_keypoints((0.0, 0.0), (0.03, 0.02, 0.02))
    first = goal_cost(pts, planar_matrix(np.array([0.0]), np.array([[0.05, 0.0]]), np.zeros((1, 2)))[0])
    second = goal_cost(pts, planar_matrix(np.array([0.0]), np.array([[0.05, 0.08]]), np.zeros((1, 2)))[0])
    seq = GoalSequence([first, second], tolerance_px=2.0)
    assert seq.update(pts) is first and seq.index == 0
    at_first = pts + [0.05, 0.0, 0.0]
    assert seq.update(at_first) is second and seq.index == 1 and not seq.done(at_first)
    assert seq.done(pts + [0.05, 0.08, 0.0])


# -- rigid alignment ------------------------------------------------------------------------------------------------
def test_kabsch_with_ransac_recovers_a_transform_despite_outliers():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.1, 0.1, (80, 3))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    ang = 0.7
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
    t = np.array([0.05, -0.02, 0.1])
    dst = src @ rot.T + t + rng.normal(0, 0.001, src.shape)
    bad = rng.choice(80, 24, replace=False)  # 30 % wrong correspondences
    dst[bad] = rng.uniform(-0.2, 0.2, (24, 3))
    r_plain, _ = kabsch(src, dst)
    assert np.linalg.norm(r_plain - rot) > 0.05  # plain least squares is pulled off by the outliers
    res = ransac_rigid(src, dst, threshold=0.01, iterations=300)
    np.testing.assert_allclose(res.rotation, rot, atol=0.01)
    np.testing.assert_allclose(res.translation, t, atol=0.002)
    assert not res.inliers[bad].any() and res.inliers.sum() >= 50
    # 2D, as the planner uses it.
    a2 = src[:, :2]
    r2 = np.array([[math.cos(1.0), -math.sin(1.0)], [math.sin(1.0), math.cos(1.0)]])
    b2 = a2 @ r2.T + [0.1, 0.2]
    b2[bad] += 0.3
    res2 = ransac_rigid(a2, b2, threshold=0.005)
    np.testing.assert_allclose(res2.rotation, r2, atol=1e-6)


# -- dynamics ---------------------------------------------------------------------------------------------------
def test_pick_place_moves_the_instance_by_the_grasp_to_place_transform():
    a = box_keypoints((0.0, 0.0), (0.03, 0.02, 0.02), 50)
    b = box_keypoints((0.2, 0.0), (0.02, 0.02, 0.02), 50, seed=1)
    pts, inst = np.vstack([a, b]), np.repeat([1, 2], 50)
    grasp = top_down_pose([0.0, 0.0, 0.02], 0.0)
    place = top_down_pose([0.1, -0.1, 0.02], 0.6)
    out = RigidPickPlace().predict(pts, inst, [1], grasp[None], place[None])[0]
    motion = place @ np.linalg.inv(grasp)
    np.testing.assert_allclose(out[:50], a @ motion[:3, :3].T + motion[:3, 3], atol=1e-12)
    np.testing.assert_array_equal(out[50:], b)
    # Placed higher than grasped, it settles back onto the table.
    raised = place.copy()
    raised[2, 3] += 0.05
    high = RigidPickPlace().predict(pts, inst, [1], grasp[None], raised[None])[0]
    assert high[:50, 2].min() == pytest.approx(a[:, 2].min())


def test_push_dynamics_moves_points_as_documented():
    grid = np.stack(np.meshgrid(np.linspace(-0.03, 0.03, 7), np.linspace(-0.02, 0.02, 5)), -1).reshape(-1, 2)
    box = np.c_[grid, np.full(len(grid), 0.02)]
    far = box + [0.0, 0.3, 0.0]
    pts, inst = np.vstack([box, far]), np.repeat([1, 2], len(box))
    model = RigidPush(PushConfig())
    depth = model.cfg.depth_m
    starts = np.array([[-0.08, 0.0], [-0.08, 0.015], [-0.08, -0.015], [-0.08, 0.12], [0.0, 0.0]])
    out = model.predict(pts, inst, starts, starts + [0.15, 0.0])
    # Centred: translated until its back face is at the pusher's final front, no rotation.
    shift = (0.07 + depth / 2) - (-0.03)
    np.testing.assert_allclose(out[0, :len(box)], box + [shift, 0, 0], atol=1e-9)
    # Off centre: pushed on its +y side it turns clockwise (the far side leads), on its −y side mirrored.
    def heading(p):
        v = p[-1, :2] - p[0, :2]
        return math.atan2(v[1], v[0]) - math.atan2(0.04, 0.06)
    assert heading(out[1, :len(box)]) < -0.05 and heading(out[2, :len(box)]) > 0.05
    assert heading(out[1, :len(box)]) == pytest.approx(-heading(out[2, :len(box)]), abs=1e-9)
    # Nothing ahead of the front's band stays where it is; heights never change; instances do not interact.
    np.testing.assert_array_equal(out[3], pts)
    np.testing.assert_array_equal(out[:, len(box):], np.broadcast_to(far, (5, *far.shape)))
    np.testing.assert_array_equal(out[..., 2], np.broadcast_to(pts[:, 2], out.shape[:2]))
    # A stroke that starts on top of the box is flagged.
    assert model.landed.tolist() == [False, False, False, False, True]


# -- the planner --------------------------------------------------------------------------------------------------
def test_planner_recovers_a_known_planar_transform(arm):
    kin, monitor = arm
    pts = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    pivot = pts[:, :2].mean(0)
    true = planar_matrix(np.array([0.5]), np.array([[0.08, -0.12]]), pivot[None])[0]
    cost = goal_cost(pts, true)
    rng = np.random.default_rng(4)
    bad = rng.choice(len(pts), 20, replace=False)  # 20 % wrong correspondences, fully confident
    cost.goal_uv[bad] = rng.uniform([0, 0], [640, 480], (20, 2))
    planner = Planner(kin, monitor, PlannerConfig(seed=0))
    res = planner.plan(pts, np.ones(len(pts), int), cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PICK_PLACE and len(res.actions) == 1
    k, grasp, place = decode_action(res.actions[0], kin.mount)
    assert k == 1
    np.testing.assert_allclose(res.world_poses[0, 0], grasp, atol=1e-9)  # base-frame encoding round trip
    motion = place @ np.linalg.inv(grasp)
    assert math.degrees(abs(math.atan2(motion[1, 0], motion[0, 0]) - 0.5)) < 1.0
    # Released a few millimetres above where it was grasped, then it rests on the table again.
    assert motion[2, 3] == pytest.approx(planner.cfg.place_drop_m, abs=1e-9)
    moved = pts @ motion[:3, :3].T + motion[:3, 3] - [0, 0, planner.cfg.place_drop_m]
    goal_pts = pts @ true[:3, :3].T + true[:3, 3]
    assert np.abs(moved - goal_pts).max() < 0.003
    np.testing.assert_allclose(res.predicted_points[0], moved, atol=1e-9)
    assert_safe(kin, monitor, res, planner)
    # Replanning from the predicted (executed) state: the inlier correspondences are met.
    inl = np.ones(len(pts), bool)
    inl[bad] = False
    assert cost.subset(inl).rms_px(moved[inl]) < 1.0


@pytest.mark.parametrize("other_height_m, lift_m", [(0.16, 0.16 + 0.05), (0.04, 0.12)])
def test_a_carried_instance_is_lifted_over_the_others(arm, other_height_m, lift_m):
    """A 5 cm box moved past a 16 cm one: its lift (and the transfer's height) grows until its bottom passes
    carry_clearance_m (5 cm) above the other's top; beside a 4 cm one it stays lift_m (12 cm). The loop's
    arm steps use the planned lift."""
    from shared.pipeline.planner import ClosedLoop, PlannerServiceConfig

    kin, monitor = arm
    pts = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    tall = box_keypoints((0.1, -0.15), (0.03, 0.03, other_height_m / 2), seed=1)
    true = planar_matrix(np.array([0.0]), np.array([[0.08, -0.12]]), pts[:, :2].mean(0)[None])[0]
    goal = goal_cost(np.concatenate([pts, tall]), np.eye(4))
    goal.goal_uv[:len(pts)] = goal_cost(pts, true).goal_uv
    planner = Planner(kin, monitor, PlannerConfig(seed=0))
    res = planner.plan(np.concatenate([pts, tall]), np.repeat([1, 2], [len(pts), len(tall)]), goal, HOME_Q)
    assert res.status == "action" and decode_action(res.actions[0], kin.mount)[0] == 1
    assert res.lifts[0] == pytest.approx(lift_m, abs=0.002)
    assert_safe(kin, monitor, res, planner)
    loop = ClosedLoop.__new__(ClosedLoop)  # only its conversion of a plan into arm steps
    loop.planner, loop.mount, loop.home = planner, kin.mount, HOME_Q
    steps = {s.label: s for s in loop.action_steps(res)}
    grasp_z = kin.mount.to_world(steps["descend"].pose)[2, 3]
    assert kin.mount.to_world(steps["lift"].pose)[2, 3] - grasp_z == pytest.approx(res.lifts[0], abs=1e-9)


def test_planner_pushes_towards_the_goal(arm):
    kin, monitor = arm
    pts = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    cost = goal_cost(pts, planar_matrix(np.array([0.0]), np.array([[0.08, 0.0]]), np.zeros((1, 2)))[0])
    planner = Planner(kin, monitor, PlannerConfig(mode="push", seed=0))
    res = planner.plan(pts, np.ones(len(pts), int), cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PUSH
    assert math.sqrt(res.predicted_costs[-1]) < 0.2 * math.sqrt(res.cost)
    _, start, end = decode_action(res.actions[0], kin.mount)
    d = end[:2, 3] - start[:2, 3]
    assert abs(math.atan2(d[1], d[0])) < math.radians(30)  # pushed roughly along +x
    assert start[0, 3] < pts[:, 0].min()  # from behind the box
    assert_safe(kin, monitor, res, planner)


def test_planner_is_done_at_the_goal(arm):
    kin, monitor = arm
    pts = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    res = Planner(kin, monitor).plan(pts, np.ones(len(pts), int), goal_cost(pts, np.eye(4)), HOME_Q)
    assert res.status == "done" and len(res.actions) == 0


def test_unsafe_actions_are_never_emitted(arm):
    """A goal out of the arm's reach, and a safety layer with a keep-out region the planner's screening does
    not know: the planner emits a safe alternative or refuses, never an action the safety layer refuses."""
    from shared.robot.safety import SafetyError, SafetyMonitor

    kin, monitor = arm
    pts = box_keypoints((0.0, 0.0), (0.03, 0.02, 0.025))
    inst = np.ones(len(pts), int)
    far = goal_cost(pts, planar_matrix(np.array([0.0]), np.array([[0.9, 0.0]]), np.zeros((1, 2)))[0])
    planner = Planner(kin, monitor)
    res = planner.plan(pts, inst, far, HOME_Q)
    assert res.status in ("action", "refused")
    assert_safe(kin, monitor, res, planner)
    for row in res.actions:
        _, _, place = decode_action(row, kin.mount)
        assert place[0, 3] < 0.5  # not at the goal (x ≈ 0.9), which is out of reach
    # The safety check itself refuses a pose below the table, whatever proposes it.
    ok, _, why = planner.check_poses([top_down_pose([0.0, 0.0, -0.02], 0.0)], HOME_Q)
    assert not ok and "below the table" in why

    class KeepOut(SafetyMonitor):
        """No TCP target with y < −0.05 (a region the planner's screening does not model)."""

        def check_pose(self, pose_world):
            super().check_pose(pose_world)
            if pose_world[1, 3] < -0.05:
                raise SafetyError("keep-out region")

    strict = KeepOut(kin)
    target = goal_cost(pts, planar_matrix(np.array([0.3]), np.array([[0.0, -0.12]]), np.zeros((1, 2)))[0])
    for mode in ("pick_place", "push"):
        p = Planner(kin, strict, PlannerConfig(mode=mode, samples=32, iterations=3))
        out = p.plan(pts, inst, target, HOME_Q)
        assert out.status in ("action", "refused")
        if out.status == "refused":
            assert out.reason
        assert_safe(kin, strict, out, p)
        with pytest.raises(SafetyError, match="^keep-out region$"):  # the optimum itself would have been refused
            strict.check_pose(top_down_pose([0.0, -0.12, 0.03], 0.0))


def test_plan_message_round_trip(arm):
    from shared.codec import decode, encode

    kin, monitor = arm
    pts = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    cost = goal_cost(pts, planar_matrix(np.array([0.2]), np.array([[0.05, 0.0]]), pts[:, :2].mean(0)[None])[0])
    res = Planner(kin, monitor).plan(pts, np.ones(len(pts), int), cost, HOME_Q)
    msg = decode(encode(res.to_message(rig="r", seq=3, stamp_ns=7)))
    assert msg.action_type == ACTION_PICK_PLACE and msg.actions.shape == (1, 15)
    np.testing.assert_allclose(msg.actions, res.actions)
    assert msg.predicted_points.shape == (1, len(pts), 3)
    np.testing.assert_allclose(vec_to_pose(pose_to_vec(res.world_poses[0, 1]))[:3, :3], res.world_poses[0, 1][:3, :3],
                               atol=1e-12)


# -- rigid registration against the goal mask ---------------------------------------------------------------------
def _mask_of(points, hw=(480, 640), radius=4):
    """The goal-image mask of dense surface points: their pixels in the reference camera, dilated."""
    import cv2

    uv, _ = project(points, K_REF, T_REF)
    m = np.zeros(hw, np.uint8)
    px = np.rint(uv).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < hw[1]) & (px[:, 1] >= 0) & (px[:, 1] < hw[0])
    m[px[ok, 1], px[ok, 0]] = 1
    return cv2.dilate(m, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)).astype(bool)


def l_shape(centre_xy, n, seed=0):
    """n surface points of an L-shaped block (a long bar and a short one at its end) on the table."""
    a = box_keypoints((0.0, 0.0), (0.045, 0.012, 0.02), n - n // 3, seed)
    b = box_keypoints((0.033, 0.027), (0.012, 0.018, 0.02), n // 3, seed + 1)
    return np.vstack([a, b]) + [centre_xy[0], centre_xy[1], 0.0]


def test_registration_recovers_a_planar_motion_from_the_goal_mask():
    from shared.core.correspondence import register_planar

    dense, keys = l_shape((-0.05, 0.1), 3000, 1), l_shape((-0.05, 0.1), 80, 7)
    pivot = keys[:, :2].mean(0)
    true = planar_matrix(np.array([2.0]), np.array([[0.1, -0.15]]), pivot[None])[0]
    mask = _mask_of(dense @ true[:3, :3].T + true[:3, 3])
    reg = register_planar(keys, mask, K_REF, T_REF)
    moved = keys @ reg.transform[:3, :3].T + reg.transform[:3, 3]
    assert np.abs(moved - (keys @ true[:3, :3].T + true[:3, 3])).max() < 0.006
    assert abs(math.remainder(reg.theta - 2.0, 2 * math.pi)) < math.radians(3)
    uv, _ = project(moved, K_REF, T_REF)
    np.testing.assert_allclose(reg.uv, uv, atol=1e-6)  # the goal pixels are the registered keypoints'
    assert register_planar(keys, np.zeros_like(mask), K_REF, T_REF) is None  # nothing to register against


def test_registration_features_decide_what_the_silhouette_cannot():
    """A box turned by 180° has the same silhouette; keypoint features (one colour per end) pick the turn."""
    from shared.core.correspondence import register_planar, registered_correspondences

    half = (0.04, 0.02, 0.02)
    dense, keys = box_keypoints((0.0, 0.1), half, 3000, 1), box_keypoints((0.0, 0.1), half, 80, 3)
    pivot = keys[:, :2].mean(0)
    true = planar_matrix(np.array([0.6]), np.array([[-0.06, -0.1]]), pivot[None])[0]
    moved_dense = dense @ true[:3, :3].T + true[:3, 3]
    colour = lambda p: np.where((p[:, :1] > 0.0), [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])  # by end, box frame
    # The goal feature map (1/4 resolution, corners aligned): each dense point's colour at its pixel.
    h, w = 120, 160
    gmap = np.zeros((h, w, 3))
    uv, _ = project(moved_dense, K_REF, T_REF)
    cells = np.rint(uv * [(w - 1) / 639, (h - 1) / 479]).astype(int)
    gmap[cells[:, 1], cells[:, 0]] = colour(dense - [0.0, 0.1, 0.0])
    feats = colour(keys - [0.0, 0.1, 0.0])
    mask = _mask_of(moved_dense)
    truth = keys @ true[:3, :3].T + true[:3, 3]
    reg = register_planar(keys, mask, K_REF, T_REF, features=[(feats, gmap, 100.0)])
    assert reg.hypotheses >= 2  # the silhouette alone has (at least) the two turns
    moved = keys @ reg.transform[:3, :3].T + reg.transform[:3, 3]
    assert np.abs(moved - truth).max() < 0.008
    # Per instance, with a confidence; an instance with no goal mask gets none.
    pts = np.vstack([keys, keys + [0.0, -0.25, 0.0]])
    inst = np.repeat([1, 2], len(keys))
    corr, regs = registered_correspondences(pts, inst, {1: mask}, K_REF, T_REF, [(np.vstack([feats, feats]), gmap,
                                                                                  100.0)])
    assert set(regs) == {1} and (corr.confidence[:len(keys)] > 0.5).all() and not corr.confidence[len(keys):].any()


@pytest.mark.parametrize("turn", [0.6, 0.6 + math.pi])
def test_registration_turns_descriptors_that_turn_with_the_image(turn):
    """A box's two 180° turns have one silhouette, and its descriptor (the image direction of its long axis, a
    unit vector) is the same all over it: compared as they are, the turns tie. Turned with each pose by the
    backend's rule (here: rotate the vector by the image angle), only the true turn matches the goal."""
    from shared.core.correspondence import register_planar

    half = (0.04, 0.02, 0.02)
    dense, keys = box_keypoints((0.0, 0.1), half, 3000, 1), box_keypoints((0.0, 0.1), half, 80, 3)
    pivot = keys[:, :2].mean(0)
    true = planar_matrix(np.array([turn]), np.array([[-0.06, -0.1]]), pivot[None])[0]
    moved_dense = dense @ true[:3, :3].T + true[:3, 3]

    def image_direction(points, axis_xy):
        ends = np.array([[*points[:, :2].mean(0), 0.02], [*(points[:, :2].mean(0) + 0.05 * axis_xy), 0.02]])
        uv = project(ends, K_REF, T_REF)[0]
        return (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])

    h, w = 120, 160
    gmap = np.zeros((h, w, 2))
    uv, _ = project(moved_dense, K_REF, T_REF)
    cells = np.rint(uv * [(w - 1) / 639, (h - 1) / 479]).astype(int)
    gmap[cells[:, 1], cells[:, 0]] = image_direction(moved_dense, true[:2, 0])
    feats = np.repeat(image_direction(keys, np.array([1.0, 0.0]))[None], len(keys), 0)
    seen = []

    def rotate(kf, angle):
        seen.append(angle)
        c, s = math.cos(angle), math.sin(angle)
        return kf @ np.array([[c, -s], [s, c]]).T

    reg = register_planar(keys, _mask_of(moved_dense), K_REF, T_REF, features=[(feats, gmap, 100.0, rotate)])
    assert reg.hypotheses >= 2 and len(seen) >= 2  # both turns compared, each with its own turn of the descriptors
    assert abs(math.remainder(reg.theta - turn, 2 * math.pi)) < math.radians(5), (reg.theta, turn)


# -- grasps, and what the planner does when it cannot pick ------------------------------------------------------
def test_grasps_close_across_the_part_between_the_fingers(arm):
    kin, monitor = arm
    planner = Planner(kin, monitor)
    tip = planner.tip_below_tcp_m
    # An 80 × 50 mm box: closing across its 50 mm side, the fingers opened a little wider than that.
    box = box_keypoints((0.0, 0.1), (0.04, 0.025, 0.03), 300)
    g = planner.plan_grasp(box)
    assert g.pose is not None and abs(g.pose[1, 1]) > 0.99  # TCP y (the closing axis) along world y
    assert 0.05 < g.opening_m <= 0.05 + 2 * planner.cfg.open_margin_m + 0.002
    assert abs(g.pose[1, 3] - 0.1) < 0.002 and abs(g.pose[0, 3]) < 0.008  # centred across, near the middle along
    # A shoe: a sole wider than the gripper opens, a narrower upper; the fingertips stay above the sole.
    sole = box_keypoints((0.0, 0.1), (0.12, 0.05, 0.012), 300)
    upper = box_keypoints((0.0, 0.1), (0.07, 0.03, 0.025), 200, 1) + [0, 0, 0.024]
    g = planner.plan_grasp(np.vstack([sole, upper]))
    assert g.pose is not None and g.pose[2, 3] - tip >= 0.024 - 1e-9
    # A fork: the fingers close on the handle, not across the wide head beside it.
    handle = box_keypoints((-0.07, 0.1), (0.07, 0.009, 0.003), 200)
    head = box_keypoints((0.008, 0.1), (0.008, 0.025, 0.003), 100, 1)
    g = planner.plan_grasp(np.vstack([handle, head]))
    assert g.pose is not None and g.pose[0, 3] < -0.015
    assert g.pose[2, 3] - tip <= 0.003  # fingertips low enough to hold 6 mm
    # Too wide anywhere.
    g = planner.plan_grasp(box_keypoints((0.0, 0.1), (0.06, 0.05, 0.03), 600))
    assert g.pose is None and "wider than the gripper" in g.reason


def test_the_fingers_close_square_to_a_turned_part(arm):
    """Flat-sided parts turn in the fingers until they lie square to the pads: the grasp's yaw is the part's
    own axis, not the nearest of a few set directions (a fork grasped 1.7° off its axis arrived 1.7° off its
    goal). A fork's narrowest direction is no guide (its head makes every direction within a few degrees
    about as narrow): its principal axis is; a box's is the normal of its faces."""
    kin, monitor = arm
    planner = Planner(kin, monitor)
    rng = np.random.default_rng(3)

    def turned(pts, deg, about):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        out = pts.copy()
        rel = pts[:, :2] - about
        out[:, :2] = rel @ np.array([[c, -s], [s, c]]).T + about
        return out

    def yaw_error_deg(pose, deg):  # the TCP's x axis against the part's axis, modulo the half turn
        return abs(math.remainder(math.degrees(math.atan2(pose[1, 0], pose[0, 0])) - deg, 180.0))

    handle = box_keypoints((-0.07, 0.1), (0.07, 0.009, 0.003), 120)
    head = box_keypoints((0.008, 0.1), (0.008, 0.024, 0.003), 40, 1)
    tines = np.vstack([box_keypoints((0.046, 0.1 + y), (0.03, 0.0015, 0.003), 12, 2 + i)
                       for i, y in enumerate((-0.02, 0.0, 0.02))])
    fork = np.vstack([handle, head, tines])
    fork = fork + rng.normal(0, 0.0007, fork.shape) * [1, 1, 0]
    box = box_keypoints((0.0, 0.1), (0.04, 0.025, 0.03), 300)
    for deg in (36.66, 121.3, -7.8):
        g = planner.plan_grasp(turned(fork, deg, np.array([0.0, 0.1])))
        assert g.pose is not None, g.reason
        assert yaw_error_deg(g.pose, deg) < 0.5, (deg, g.pose[:3, :3])
        g = planner.plan_grasp(turned(box, deg, np.array([0.0, 0.1])))
        assert g.pose is not None, g.reason
        assert yaw_error_deg(g.pose, deg) < 0.5, (deg, g.pose[:3, :3])


def test_a_part_taller_than_the_rest_is_held_by_its_middle_not_by_its_end_near_the_centre_of_mass(arm):
    """A shoe as the simulator builds them: a sole wider than the gripper opens, a low heel behind and a tall
    toe box in front. Its centre of mass lies between them, where the fingers would hold the toe box's
    rounded end and the shoe pivots in them as it is lifted; the grasp is in the middle of the toe box."""
    kin, monitor = arm
    planner = Planner(kin, monitor)
    sole = box_keypoints((0.0, 0.1), (0.13, 0.044, 0.012), 300)
    heel = box_keypoints((-0.06, 0.1), (0.06, 0.04, 0.013), 200, 1) + [0, 0, 0.024]
    toe = box_keypoints((0.09, 0.1), (0.05, 0.035, 0.029), 200, 2) + [0, 0, 0.024]
    pts = np.vstack([sole, heel, toe])
    g = planner.plan_grasp(pts)
    assert g.pose is not None, g.reason
    assert 0.065 <= g.pose[0, 3] <= 0.115, g.pose[:3, 3]  # the toe box spans 0.04 … 0.14
    assert g.pose[2, 3] - planner.tip_below_tcp_m >= 0.024 - 1e-9  # the fingertips above the sole
    # Without the rule (the tall part "spans" the whole length) the search starts at the centre of mass, which
    # lies outside the toe box's middle.
    planner_com = Planner(kin, monitor, PlannerConfig(tall_part_fraction=0.0))
    com = planner_com.plan_grasp(pts)
    assert com.pose is not None and com.pose[0, 3] < 0.065, com.pose[:3, 3]


def test_fingers_keep_clear_of_neighbours(arm):
    kin, monitor = arm
    planner = Planner(kin, monitor)
    box = box_keypoints((0.0, 0.1), (0.03, 0.015, 0.03), 200)  # closes across y
    near = box_keypoints((0.0, 0.18), (0.03, 0.015, 0.03), 200, 1)  # 50 mm apart along the closing axis
    g = planner.plan_grasp(box)
    assert planner.fingers_hit(g.pose, near)  # fully open, a finger would land on it
    assert not planner.fingers_hit(g.pose, near, g.opening_m)  # opened only as wide as needed, it does not
    closer = box_keypoints((0.0, 0.14), (0.03, 0.008, 0.03), 200, 2)
    blocked = planner.plan_grasp(box, closer)
    assert blocked.pose is None and blocked.blocked_pose is not None and "come down on" in blocked.reason


def test_pick_place_mode_pushes_what_it_cannot_pick(arm):
    kin, monitor = arm
    wide = box_keypoints((0.0, 0.0), (0.06, 0.05, 0.03), 600)  # 100 mm across: no grasp fits
    cost = goal_cost(wide, planar_matrix(np.array([0.0]), np.array([[0.08, 0.0]]), np.zeros((1, 2)))[0])
    planner = Planner(kin, monitor, PlannerConfig(seed=0))
    res = planner.plan(wide, np.ones(len(wide), int), cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PUSH
    assert any("cannot be picked" in n for n in res.notes)
    assert math.sqrt(res.predicted_costs[0]) < math.sqrt(res.cost)
    assert_safe(kin, monitor, res, planner)
    # The same instance named push_only is pushed too, even where a grasp would fit.
    box = box_keypoints((0.0, 0.0), (0.03, 0.02, 0.025))
    cost = goal_cost(box, planar_matrix(np.array([0.0]), np.array([[0.08, 0.0]]), np.zeros((1, 2)))[0])
    assert planner.plan(box, np.ones(len(box), int), cost, HOME_Q, push_only=[1]).action_type == ACTION_PUSH


@pytest.mark.parametrize("defer_near_px, first", [(10.0, 2), (0.0, 3)])
def test_a_correction_near_its_goal_waits_while_room_can_be_made_for_an_instance_far_off(arm, defer_near_px,
                                                                                          first):
    """Instance 1 is 126 px from its goal, where instance 2 stands; instance 3 is 8 px from its own and can
    be corrected clear of everything. Within defer_near_px (10 px) the correction waits: instance 2 is moved
    aside for instance 1 first. With 0 the clear correction comes first, as it would for ever while execution
    noise kept instance 3 just above the tolerance."""
    kin, monitor = arm
    a = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    b = box_keypoints((-0.1, -0.1), (0.025, 0.02, 0.025), seed=1)  # stands where a must go; no goal of its own
    c = box_keypoints((-0.2, 0.2), (0.025, 0.02, 0.025), seed=2)
    pts, inst = np.vstack([a, b, c]), np.repeat([1, 2, 3], [len(a), len(b), len(c)])
    motions = [planar_matrix(np.array([0.0]), np.array([d]), p[:, :2].mean(0)[None])[0]
               for d, p in (([-0.1, -0.2], a), ([0.0, 0.0], b), ([0.02, 0.0], c))]
    uv = np.vstack([project(p @ m[:3, :3].T + m[:3, 3], K_REF, T_REF)[0] for p, m in zip((a, b, c), motions)])
    cost = ReprojectionCost(K_REF, T_REF, uv, np.r_[np.ones(len(a)), np.zeros(len(b)), np.ones(len(c))])
    rms = {k: np.sqrt(v[0]) for k, v in cost.instance_costs(pts, inst).items()}
    assert rms[1] > 100 and 6.0 < rms[3] < 10.0, rms  # above the default tolerance, within defer_near_px
    planner = Planner(kin, monitor, PlannerConfig(seed=0, defer_near_px=defer_near_px))
    res = planner.plan(pts, inst, cost, HOME_Q)
    assert res.status == "action" and int(round(res.actions[0, 0])) == first, res.notes
    if first == 2:
        assert any("moved aside for instance 1" in n for n in res.notes)
    assert_safe(kin, monitor, res, planner)
    with pytest.raises(ValueError, match="defer_near_px"):
        PlannerConfig(defer_near_px=-1.0).validate()


def test_an_instance_in_the_way_is_moved_aside(arm):
    kin, monitor = arm
    a = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025))
    b = box_keypoints((-0.1, -0.1), (0.025, 0.02, 0.025), seed=1)  # stands where a must go; no goal of its own
    pts = np.vstack([a, b])
    inst = np.repeat([1, 2], [len(a), len(b)])
    motion = planar_matrix(np.array([0.0]), np.array([[-0.1, -0.2]]), a[:, :2].mean(0)[None])[0]
    cost = goal_cost(pts, motion, np.r_[np.ones(len(a)), np.zeros(len(b))])
    planner = Planner(kin, monitor, PlannerConfig(seed=0))
    res = planner.plan(pts, inst, cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PICK_PLACE
    assert int(round(res.actions[0, 0])) == 2 and any("moved aside for instance 1" in n for n in res.notes)
    goal_a = a @ motion[:3, :3].T + motion[:3, 3]
    b_after = res.predicted_points[0][inst == 2]
    gap = np.linalg.norm(b_after[:, None, :2] - goal_a[None, :, :2], axis=-1).min()
    assert gap > planner.cfg.place_clearance_m
    assert_safe(kin, monitor, res, planner)


# -- granular material: the goal as a region ---------------------------------------------------------------------
def region_of(points_world, radius_px=6):
    """The goal image's mask of pieces standing at points_world (N, 3): a disc of radius_px around each."""
    import cv2

    mask = np.zeros((480, 640), np.uint8)
    uv, _ = project(points_world, K_REF, T_REF)
    for u, v in np.rint(uv).astype(int):
        cv2.circle(mask, (int(u), int(v)), radius_px, 1, -1)
    return mask.astype(bool)


def test_region_cost_is_zero_inside_the_pile_and_grows_with_the_distance_to_it():
    from shared.core.objective import RegionCost

    # A pile of pieces 12 mm apart (gaps between their masks), around (0.05, 0.0).
    ring = np.array([[0.05 + 0.012 * i, 0.012 * j, 0.005] for i in range(-2, 3) for j in range(-2, 3)])
    cost = RegionCost(region_of(ring), K_REF, T_REF, np.ones(3))
    inside = np.array([[0.05, 0.0, 0.005], [0.056, 0.006, 0.005], [0.044, -0.006, 0.005]])  # also in the gaps
    assert np.allclose(cost.residuals(inside), 0.0) and cost(inside) == 0.0
    near, far = [[0.05, 0.06, 0.005]], [[0.05, 0.12, 0.005]]
    pts = np.array([inside[0], near[0], far[0]])
    r = np.sqrt(cost.residuals(pts))
    assert 0 < r[1] < r[2]
    uv, _ = project(np.array([near[0], ring[-1]]), K_REF, T_REF)
    assert r[1] < np.linalg.norm(uv[0] - uv[1])  # to the region, not to a point of it
    # Per instance, subsets and other weights keep the region.
    per = cost.instance_costs(pts, np.array([1, 2, 2]))
    assert per[1] == (0.0, 1.0) and per[2][0] > 0
    assert np.allclose(cost.subset([1, 2]).residuals(pts[1:]), cost.residuals(pts)[1:])
    assert cost.with_weights(np.array([1.0, 0.0, 0.0]))(pts) == 0.0
    # Where to push: the region's centre on the table, near the pile's centre.
    assert np.linalg.norm(cost.target_xy(0.005) - [0.05, 0.0]) < 0.01
    with pytest.raises(ValueError, match="non-empty"):
        RegionCost(np.zeros((480, 640), bool), K_REF, T_REF, np.ones(3))


def test_the_planner_pushes_pieces_into_the_region_and_never_picks_them(arm):
    from shared.core.objective import RegionCost

    kin, monitor = arm
    pile = np.array([[0.05 + 0.012 * i, 0.012 * j, 0.005] for i in range(-2, 3) for j in range(-2, 3)])
    region = region_of(pile)
    # Two pieces: one in the pile, one 9 cm off it along +y.
    a = box_keypoints((0.05, 0.0), (0.006, 0.006, 0.005), n=30, seed=1)
    b = box_keypoints((0.05, 0.09), (0.006, 0.006, 0.005), n=30, seed=2)
    pts, inst = np.vstack([a, b]), np.repeat([1, 2], 30)
    cost = RegionCost(region, K_REF, T_REF, np.ones(len(pts)))
    planner = Planner(kin, monitor, PlannerConfig(mode="push", seed=0))
    res = planner.plan(pts, inst, cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PUSH, res.reason
    k, start, end = decode_action(res.actions[0], kin.mount)
    assert k == 2  # the piece off the pile
    d = end[:2, 3] - start[:2, 3]
    assert d[1] < 0 and abs(d[0]) < abs(d[1])  # towards the pile (−y)
    assert math.sqrt(res.predicted_costs[0]) < 0.5 * math.sqrt(res.cost)
    assert_safe(kin, monitor, res, planner)
    # Both in the pile: done.
    inside = np.vstack([a, box_keypoints((0.062, 0.012), (0.006, 0.006, 0.005), n=30, seed=2)])
    assert planner.plan(inside, inst, cost.with_weights(np.ones(60)), HOME_Q).status == "done"
    with pytest.raises(ValueError, match="reached by pushing"):
        planner.plan(pts, inst, cost, HOME_Q, mode="pick_place")


# -- standing a lying instance up (the mug-upright task) -----------------------------------------------------------
def cylinder_keypoints(centre, axis, radius, length, n=120, seed=0):
    """n points on the surface of a closed cylinder (world metres): centre (3,), unit axis (3,)."""
    rng = np.random.default_rng(seed)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    u = np.cross(axis, [0, 0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ang = rng.uniform(0, 2 * np.pi, n)
    along = rng.uniform(-length / 2, length / 2, n)
    r = np.full(n, radius)
    caps = rng.random(n) < 0.2  # some on the end discs
    along[caps] = np.sign(along[caps]) * length / 2
    r[caps] = radius * np.sqrt(rng.random(caps.sum()))
    return (np.asarray(centre, float) + along[:, None] * axis + (r * np.cos(ang))[:, None] * u
            + (r * np.sin(ang))[:, None] * v)


def test_a_lying_body_is_told_from_a_standing_one_and_a_flat_one():
    from shared.core.grasp import lying_axis, lying_centre

    axis = np.array([np.cos(0.4), np.sin(0.4), 0.0])
    lying = cylinder_keypoints([0.05, 0.1, 0.035], axis, 0.035, 0.1)
    found = lying_axis(lying)
    assert found is not None and abs(abs(found @ axis) - 1) < 0.02 and found[2] == 0.0
    centre, length = lying_centre(lying, found, 0.0)
    np.testing.assert_allclose(centre, [0.05, 0.1, 0.035], atol=0.006)
    assert length == pytest.approx(0.1, abs=0.005)
    assert lying_axis(cylinder_keypoints([0.05, 0.1, 0.05], [0, 0, 1], 0.035, 0.1)) is None  # standing
    pad = box_keypoints((0.0, 0.0), (0.07, 0.03, 0.003))
    assert lying_axis(pad) is None  # elongated and horizontal, but flat: nothing to stand up


def test_upright_mode_stands_a_lying_body_up_at_its_goal_through_the_safety_layer(arm):
    """The plan for a lying cylinder: one pick-and-place, the grasp top-down across its axis, the place pose
    turned 90° about the fingers' closing direction (its approach horizontal), the predicted keypoints
    standing at the goal; every pose of it, the wrist-back pose after the retreat included, passes the
    safety layer. Standing, the same body is planned as pick_place (a top-down place)."""
    kin, monitor = arm
    planner = Planner(kin, monitor, PlannerConfig(mode="upright"))
    axis = np.array([np.cos(0.4), np.sin(0.4), 0.0])
    lying = cylinder_keypoints([-0.05, 0.12, 0.035], axis, 0.035, 0.1)
    standing_goal = cylinder_keypoints([-0.1, -0.1, 0.05], [0, 0, 1], 0.035, 0.1)
    uv, _ = project(standing_goal, K_REF, T_REF)
    cost = ReprojectionCost(K_REF, T_REF, uv, np.ones(len(uv)))
    res = planner.plan(lying, np.ones(len(lying), int), cost, HOME_Q)
    assert res.status == "action" and res.action_type == ACTION_PICK_PLACE, res.reason
    assert any("stood up" in n for n in res.notes)
    _, grasp, place = decode_action(res.actions[0], kin.mount)
    assert grasp[2, 2] < -0.99  # top-down
    assert abs(grasp[:3, 1] @ axis) < 0.12  # the fingers close across the body's axis (within 7°: its estimate)
    assert abs(place[2, 2]) < 0.05  # turned: the approach is horizontal
    moved = res.predicted_points[0]
    assert np.ptp(moved[:, 2]) == pytest.approx(0.1, abs=0.015) and moved[:, 2].min() > -0.005  # standing on end
    np.testing.assert_allclose(moved.mean(0)[:2], [-0.1, -0.1], atol=0.02)
    poses = planner.pick_place_poses(grasp, place)
    assert len(poses) == 7 and poses[-1][2, 2] < -0.99  # the wrist turned back to top-down above the retreat
    assert_safe(kin, monitor, res, planner)
    upright = planner.plan(standing_goal + [0.15, 0.2, 0.0], np.ones(len(lying), int), cost, HOME_Q)
    assert upright.status == "action" and not any("stood up" in n for n in upright.notes)
    _, _, place2 = decode_action(upright.actions[0], kin.mount)
    assert place2[2, 2] < -0.99 and len(planner.pick_place_poses(*decode_action(upright.actions[0], kin.mount)[1:])) == 6


def test_upright_mode_refuses_a_lying_body_it_cannot_grasp_and_names_why(arm):
    kin, monitor = arm
    planner = Planner(kin, monitor, PlannerConfig(mode="upright"))
    wide = cylinder_keypoints([0.0, 0.1, 0.06], [1.0, 0, 0], 0.06, 0.2)  # 12 cm across: wider than the stroke
    uv, _ = project(wide + [0, -0.2, 0], K_REF, T_REF)
    res = planner.plan(wide, np.ones(len(wide), int), ReprojectionCost(K_REF, T_REF, uv, np.ones(len(uv))), HOME_Q)
    assert res.status == "refused" and res.reason.startswith("no lying instance can be stood up: instance 1: no grasp")
