"""Render a task episode to disk: frames in the D³Fields layout plus the goal, for any user of the fusion tools.

Layout written under OUT:
    camera_<i>/{color,depth,seg}/<t>.png, camera_<i>/camera_extrinsics.npy (world→camera), camera_params.npy
    goal/color.png (styled goal image), goal/seg.png (goal-state instance ids in the reference view),
    goal/camera_params.npy + camera_extrinsics.npy (approximate, as a user gets them),
    goal/true_camera_params.npy + true_camera_extrinsics.npy, task.json (objects, instance ids, poses)
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from shared.sim.tasks import apply_state, make_episode, render_goal
from shared.sim.world import SimConfig, SimWorld
from shared.core.datasets import write_d3fields_frame
from shared.core.fusion import View
from shared.files import save_npy, write_image, write_text

log = logging.getLogger(__name__)


def _params(k: np.ndarray) -> np.ndarray:
    return np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])


def build_episode_worlds(task: str, seed: int, style: str = "same", cfg: SimConfig | None = None):
    """The episode, its world at the start state, and the goal image."""
    ep = make_episode(task, seed, style)
    world = SimWorld(cfg or SimConfig(seed=seed), ep.objects)
    goal_world = SimWorld(cfg or SimConfig(seed=seed), ep.goal_objects) if ep.goal_objects else None
    goal = render_goal(world, ep, goal_world=goal_world)
    if goal_world is not None:
        goal_world.close()
    ep.start = apply_state(world, ep.start)
    return ep, world, goal


def goal_message(rig: str, world, goal, stamp_ns: int):
    """The Goal the simulator hands the planner: the styled goal image from the reference camera, the
    approximate camera a user would be given (intrinsics, world→camera), the goal state's instance ids
    (label_map, the ids the sim-oracle masks use) and the objects' categories as labels."""
    from shared.messages import Goal

    return Goal(rig=rig, seq=0, stamp_ns=int(stamp_ns), camera_id="reference",
                labels=[o.category for o in world.objects], image=goal.image, intrinsics=goal.approx_intrinsics,
                world_to_camera=goal.approx_world_to_camera, label_map=np.asarray(goal.seg, np.int32))


def render_episode(task: str, seed: int, steps: int, out_dir, style: str = "same", step_s: float = 0.1,
                   cfg: SimConfig | None = None) -> Path:
    out = Path(out_dir)
    ep, world, goal = build_episode_worlds(task, seed, style, cfg)
    try:
        gdir = out / "goal"
        gdir.mkdir(parents=True, exist_ok=True)
        write_image(gdir / "color.png", cv2.cvtColor(goal.image, cv2.COLOR_RGB2BGR))
        write_image(gdir / "seg.png", goal.seg.astype(np.uint16))
        save_npy(gdir / "camera_params.npy", _params(goal.approx_intrinsics))
        save_npy(gdir / "camera_extrinsics.npy", goal.approx_world_to_camera)
        save_npy(gdir / "true_camera_params.npy", _params(goal.intrinsics))
        save_npy(gdir / "true_camera_extrinsics.npy", goal.world_to_camera)
        meta = {"task": task, "seed": seed, "style": style, "steps": steps, "step_s": step_s,
                "objects": [{"name": o.name, "category": o.category, "instance": o.instance} for o in world.objects],
                "scored": ep.scored, "union_score": ep.union_score,
                "start": {k: [list(map(float, p)), list(map(float, q))] for k, (p, q) in ep.start.items()},
                "goal": {k: [list(map(float, p)), list(map(float, q))] for k, (p, q) in ep.goal.items()}}
        write_text(out / "task.json", json.dumps(meta, indent=1))
        for t in tqdm(range(steps), desc=f"render {task}", disable=steps < 3):
            rendered = world.render_all()
            views = [View(r.depth_m, r.intrinsics, r.world_to_camera, r.color, camera_id=str(i))
                     for i, r in enumerate(rendered)]
            write_d3fields_frame(out, t, views, [r.seg for r in rendered])
            world.step(step_s)
    finally:
        world.close()
    log.info("episode %s seed %d: %d frames in %s", task, seed, steps, out)
    return out
