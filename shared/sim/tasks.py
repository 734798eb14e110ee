"""Manipulation tasks with goal images, and their ground-truth scoring.

A task, from a seed, picks objects, a start state and a goal state. The goal image is rendered at the goal
state from the `reference` camera (whose approximate intrinsics and world→camera extrinsics are given with
it) in one of the styles below; scoring compares masks in that camera (IoU, the paper's Fig. 5a) and
keypoint correspondences against their true goal-image positions (Fig. 5b).

Goal styles: same (the same instances), other-instances (other instances of the same categories at the goal
poses), color-shift (hue rotated), sketch (edge drawing), painterly (smoothed, flattened colours).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.sim.objects import ObjectSpec, make_object

TASKS = ("rearrange", "push", "debris", "mug-upright")
GOAL_STYLES = ("same", "other-instances", "color-shift", "sketch", "painterly")
REGION_X = (-0.25, 0.1)  # workspace region objects are placed in (world m) ...
REGION_Y = (-0.3, 0.3)
# ... where the arm can reach them: object centres (start and goal) at most this far from the arm base's
# vertical axis, horizontally. The Gen3 finds top-down poses 15 cm above the table out to about 0.70 m (the
# planner screens at 0.68 m); 0.62 m leaves room for the grasp offset. A push needs the pusher behind the
# object, so pushed objects stay within PUSH_REACH_M.
REACH_M = 0.62
PUSH_REACH_M = 0.56


def quat_z(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


@dataclass
class Episode:
    """poses: object name → (pos (3,), quat wxyz (4,)). `scored` lists the objects the IoU counts
    (pads and other fixtures are not scored); `union_score` scores their union (granular debris)."""

    task: str
    seed: int
    objects: list
    start: dict
    goal: dict
    style: str = "same"
    scored: list = field(default_factory=list)
    union_score: bool = False
    goal_objects: list | None = None  # other instances for the other-instances style


def _reachable(xy, reach_m: float) -> bool:
    from shared.robot.description import DEFAULT_BASE_XYZ_M

    return float(np.hypot(xy[0] - DEFAULT_BASE_XYZ_M[0], xy[1] - DEFAULT_BASE_XYZ_M[1])) <= reach_m


def _sample_layout(rng, objects: list[ObjectSpec], region_x=REGION_X, region_y=REGION_Y, taken=None,
                   max_tries: int = 500, reach_m: float = REACH_M, layouts: int = 100) -> dict:
    """Object name → (pos, quat) for objects placed in the region, within reach, apart from each other (and
    from `taken` (xy, radius) discs). A layout that gets stuck is drawn again from scratch."""
    for _ in range(layouts):
        placed = list(taken or [])
        out = {}
        for obj in objects:
            for _ in range(max_tries):
                xy = np.array([rng.uniform(*region_x), rng.uniform(*region_y)])
                if _reachable(xy, reach_m) and all(np.linalg.norm(xy - c) > obj.footprint_m + r + 0.015
                                                   for c, r in placed):
                    break
            else:
                break
            placed.append((xy, obj.footprint_m))
            out[obj.name] = (np.array([xy[0], xy[1], 0.001]), quat_z(rng.uniform(-math.pi, math.pi)))
        if len(out) == len(objects):
            return out
    raise RuntimeError(f"could not place {[o.name for o in objects]} without overlap within reach")


def make_episode(task: str, seed: int, style: str = "same") -> Episode:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; one of {TASKS}")
    if style not in GOAL_STYLES:
        raise ValueError(f"unknown goal style {style!r}; one of {GOAL_STYLES}")
    rng = np.random.default_rng(seed)
    if task == "rearrange":
        cats = list(rng.choice(["box", "mug", "shoe", "fork"], size=int(rng.integers(2, 5)), replace=True))
        objs = [make_object(c, seed * 100 + k, f"{c}_{k}") for k, c in enumerate(cats)]
        start = _sample_layout(rng, objs)
        goal = _sample_layout(rng, objs)
        ep = Episode(task, seed, objs, start, goal, style, [o.name for o in objs])
    elif task == "push":
        cat = str(rng.choice(["box", "shoe"]))
        obj = make_object(cat, seed * 100, f"{cat}_0")
        start = _sample_layout(rng, [obj], (-0.1, 0.15), (-0.15, 0.15), reach_m=PUSH_REACH_M)
        pos, quat = start[obj.name]
        for _ in range(2000):
            ang = rng.uniform(-math.pi, math.pi)
            dist = rng.uniform(0.08, 0.15)
            gpos = pos + [dist * math.cos(ang), dist * math.sin(ang), 0]
            if _reachable(gpos, PUSH_REACH_M):
                break
        goal = {obj.name: (gpos, quat_mul(quat_z(rng.uniform(-0.4, 0.4)), quat))}
        ep = Episode(task, seed, [obj], start, goal, style, [obj.name])
    elif task == "debris":
        n = int(rng.integers(15, 26))
        objs = [make_object("debris", seed * 100 + k, f"debris_{k}") for k in range(n)]
        start = {}
        for o in objs:
            start[o.name] = (np.array([rng.uniform(-0.15, 0.2), rng.uniform(-0.2, 0.2), 0.001]),
                             quat_z(rng.uniform(-math.pi, math.pi)))
        centre = np.array([rng.uniform(-0.05, 0.15), rng.uniform(-0.15, 0.15)])
        goal = {}
        ring = _sunflower(len(objs), 0.012)
        for o, off in zip(objs, ring):
            goal[o.name] = (np.array([*(centre + off), 0.001]), quat_z(rng.uniform(-math.pi, math.pi)))
        ep = Episode(task, seed, objs, start, goal, style, [o.name for o in objs], union_score=True)
    else:  # mug-upright
        mug = make_object("mug", seed * 100, "mug_0")
        pad = ObjectSpec("pad", "pad", [_pad_part()], (0.2, 0.2, 0.25, 1), (0.3, 0.3, 0.35, 1), "flat", 2.0, 0.07)
        layout = _sample_layout(rng, [pad, mug], (-0.1, 0.2), (-0.2, 0.2))
        lying = quat_mul(layout["mug_0"][1], np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]))
        mpos = layout["mug_0"][0].copy()
        mpos[2] = mug.extra["radius"] + 0.002
        start = {"pad": layout["pad"], "mug_0": (mpos, lying)}
        ppos = layout["pad"][0]
        goal = {"pad": layout["pad"], "mug_0": (np.array([ppos[0], ppos[1], 0.006 + 0.001]), quat_z(rng.uniform(-3, 3)))}
        ep = Episode(task, seed, [pad, mug], start, goal, style, ["mug_0"])
    if style == "other-instances":
        ep.goal_objects = [make_object(o.category, seed * 100 + 50 + k, o.name) if o.category in
                           ("mug", "shoe", "fork", "box", "debris") else o for k, o in enumerate(ep.objects)]
    return ep


def _pad_part():
    from shared.sim.objects import Part

    return Part("box", (0.06, 0.06, 0.003), (0, 0, 0.003))


def _sunflower(n: int, spacing: float) -> np.ndarray:
    """n points packed in a disc, about `spacing` apart."""
    k = np.arange(n) + 0.5
    r = spacing * np.sqrt(k) * 0.9
    theta = k * math.pi * (3 - math.sqrt(5))
    return np.stack([r * np.cos(theta), r * np.sin(theta)], 1)


# -- applying states ------------------------------------------------------------------------------------------
def apply_state(world, poses: dict, settle_s: float = 0.4) -> dict:
    """Put objects at `poses`, let physics settle, return the settled poses."""
    for name, (pos, quat) in poses.items():
        world.set_object_pose(name, pos, quat)
    world.forward()
    if settle_s > 0:
        world.step(settle_s)
    return {o.name: world.object_pose(o.name) for o in world.objects}


# -- goal images ----------------------------------------------------------------------------------------------
def stylise(image: np.ndarray, style: str, seed: int = 0) -> np.ndarray:
    """Apply a goal style to an RGB uint8 image (same and other-instances leave it unchanged)."""
    if style in ("same", "other-instances"):
        return image.copy()
    if style == "color-shift":
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        shift = 30 + int(np.random.default_rng(seed).integers(0, 120))
        hsv[..., 0] = ((hsv[..., 0].astype(int) + shift) % 180).astype(np.uint8)
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if style == "sketch":
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        edges = cv2.Canny(cv2.GaussianBlur(gray, (3, 3), 0), 30, 90)
        edges = cv2.dilate(edges, np.ones((2, 2), np.uint8))
        return np.repeat((255 - edges)[..., None], 3, axis=2)
    if style == "painterly":
        smooth = image.copy()
        for _ in range(3):
            smooth = cv2.bilateralFilter(smooth, 9, 60, 7)
        quant = (smooth // 32) * 32 + 16
        return cv2.medianBlur(quant.astype(np.uint8), 5)
    raise ValueError(f"unknown goal style {style!r}")


@dataclass
class GoalImage:
    """image (H, W, 3) uint8 styled; seg (H, W) instance ids of the goal state in the reference view;
    intrinsics/world_to_camera: true; approx_*: what a user would be given (a few mm and a fraction of a
    degree off)."""

    image: np.ndarray
    seg: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    approx_intrinsics: np.ndarray
    approx_world_to_camera: np.ndarray


def render_goal(world, ep: Episode, reference: str = "reference", goal_world=None) -> GoalImage:
    """Render the goal state from the reference camera. For other-instances, `goal_world` (a world built
    with ep.goal_objects) renders the image; the scoring mask always comes from the task's own objects."""
    apply_state(world, ep.goal, settle_s=0.4)
    view = world.render(reference, noise=False)
    image = view.color
    if ep.style == "other-instances":
        gw = goal_world
        if gw is None:
            raise ValueError("other-instances goals need a world built with the episode's goal objects")
        apply_state(gw, ep.goal, settle_s=0.4)
        image = gw.render(reference, noise=False).color
    rng = np.random.default_rng(ep.seed + 991)
    k_approx = view.intrinsics.copy()
    k_approx[:2, :2] *= 1 + rng.normal(0, 0.01)
    pert = np.eye(4)
    ang = rng.normal(0, math.radians(0.3), 3)
    pert[:3, :3] = cv2.Rodrigues(ang)[0]
    pert[:3, 3] = rng.normal(0, 0.003, 3)
    return GoalImage(stylise(image, ep.style, ep.seed), view.seg, view.intrinsics, view.world_to_camera,
                     k_approx, pert @ view.world_to_camera)


# -- scoring --------------------------------------------------------------------------------------------------
def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def goal_iou(world, ep: Episode, goal_seg: np.ndarray, final_seg: np.ndarray) -> float:
    """Mean per-object IoU of goal vs final masks in the reference view (union IoU for granular tasks)."""
    ids = {o.name: o.instance for o in world.objects}
    scored = [ids[n] for n in ep.scored]
    if ep.union_score:
        return mask_iou(np.isin(goal_seg, scored), np.isin(final_seg, scored))
    return float(np.mean([mask_iou(goal_seg == i, final_seg == i) for i in scored]))


def pieces_inside(world, ep: Episode, margin_m: float = 0.01) -> float:
    """Granular tasks: the fraction of scored pieces whose centre lies within the goal pile's disc (world xy:
    the goal positions' centre, out to the farthest goal position plus `margin_m`, about a piece's size)."""
    goal_xy = np.array([ep.goal[n][0][:2] for n in ep.scored], float)
    centre = goal_xy.mean(0)
    radius = float(np.linalg.norm(goal_xy - centre, axis=1).max()) + margin_m
    now = np.array([world.object_transform(n)[:2, 3] for n in ep.scored], float)
    return float((np.linalg.norm(now - centre, axis=1) <= radius).mean())


def score_final_state(world, ep: Episode, goal: GoalImage, reference: str = "reference") -> float:
    final = world.render(reference, noise=False)
    return goal_iou(world, ep, goal.seg, final.seg)


def correspondence_accuracy(pred_uv: np.ndarray, true_uv: np.ndarray,
                            thresholds_px=tuple(range(5, 55, 5))) -> dict:
    """Fraction of predicted goal-image positions within each pixel threshold of the true ones."""
    pred_uv, true_uv = np.asarray(pred_uv, float), np.asarray(true_uv, float)
    if pred_uv.shape != true_uv.shape or pred_uv.ndim != 2 or pred_uv.shape[1] != 2:
        raise ValueError(f"expected two (N, 2) arrays, got {pred_uv.shape} and {true_uv.shape}")
    err = np.linalg.norm(pred_uv - true_uv, axis=1)
    return {int(t): float((err <= t).mean()) if len(err) else 0.0 for t in thresholds_px}


def true_goal_pixels(points_world: np.ndarray, object_names: list[str], start_tf: dict, goal_tf: dict,
                     intrinsics: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """Where points on objects (world, start state) appear in the goal image: each point moves with its
    object's start→goal rigid motion, then is projected with the reference camera. Returns (N, 2) pixels."""
    pts = np.asarray(points_world, float)
    out = np.zeros((len(pts), 2))
    for i, (p, name) in enumerate(zip(pts, object_names)):
        moved = goal_tf[name] @ np.linalg.inv(start_tf[name]) @ np.append(p, 1.0)
        cam = world_to_camera @ moved
        uvw = intrinsics @ cam[:3]
        out[i] = uvw[:2] / uvw[2]
    return out


def pose_to_tf(pos, quat) -> np.ndarray:
    w, x, y, z = np.asarray(quat, float) / np.linalg.norm(quat)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = pos
    return out
