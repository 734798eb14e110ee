"""Closed-loop evaluation in the simulator (the paper's Fig. 5), of the loop the deployment runs.

An episode is the planner service's `ClosedLoop` with the stages of a deployment (default deploy/sim.yaml, its
configs and `set` overrides, plus the evaluation's own `sets`), driven one of two ways:
- in process (the default): `SimLoopIO` (shared.pipeline.sim_loop) calls the sim, extraction, fusion and
  tracker stages and the arm's controller in turn, in simulated time: fast, and the same actions on every run;
- `services`: `d3f up` of the deployment for the episode, every stage its own process over Zenoh, the score
  read from the sim's final EpisodeOutcome.
The task picks the planner's mode (push: pushes only) and the `2d` method sets fusion's `descriptors:
single_view` (each keypoint's descriptor read from the one camera that sees it best, not fused); everything
else is the deployment's.

Per episode: the mean mask IoU of the final vs goal masks in the reference view at the start and the end,
success (final IoU ≥ `success_iou`), the loop's end, and in process the correspondence accuracy at 5–50 px of
the first look's goal pixels (Eq. 9 and, where the goal has masks, the registered ones) against where the
keypoints really appear in the goal image, the goal camera's error before and after refinement, and a trace of
every action (the object's pose before, where a pick meant to put it, where it went and its goal, per-object
IoU after). Inputs that are not the rig's own: the goal image's instance masks are the simulator's goal
segmentation (in place of Grounded-SAM on the goal image), and its camera is the approximate one a user would
be given (`GoalImage.approx_*`). Frames: world (table top z = 0); actions decode from the arm base frame
through the world's mount.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np

log = logging.getLogger("d3f.eval")

# d3fields: fused descriptors (and on debris the learned GNN dynamics); 2d: single-view descriptors; rigid:
# d3fields with the rigid push model (debris: what the learned dynamics are compared with).
METHODS = ("d3fields", "2d", "rigid")
PLANNER_MODE = {"rearrange": "pick_place", "push": "push", "debris": "push", "mug-upright": "upright"}  # the task → the planner's mode
# Per task, the settings of its kind of goal, per service (before the evaluation's own sets, which may change
# them): debris is granular, its goal a region to push every piece into, with more pushes than one object
# needs, and fewer keypoints per piece: 8, as the learned dynamics are trained (a piece is a centimetre).
# Its MPC is smaller too (one push deep, 24 × 3 candidates): a learned rollout of every piece's keypoints costs
# ~0.1 s per 1 cm of stroke for 24 candidates here, and the rigid model is run with the same settings.
TASK_SETS = {"debris": {
    "planner": ["objective=region", "max_actions=12",
                "planning={samples: 24, iterations: 3, push_horizon: 1, max_push_m: 0.12, tolerance_px: 3.0}"],
    "fusion": ["per_instance=8"]}}
STAGES = ("sim", "extractor", "fusion", "tracker", "planner", "arm")  # the services an episode runs


@dataclass
class EvalConfig:
    """What is about evaluating; how the loop works is the deployment's. deployment: its file; sets:
    PROCESS.key=value overrides on top of it (as `d3f up --set`); success_iou: an episode succeeds at this
    final IoU; services: run each episode as `d3f up` (every stage a process over Zenoh) instead of in
    process, within timeout_s; log_dir: where the services' logs go (one folder per episode); record: a folder
    where each in-process episode is written as a recording (TASK-STYLE-METHOD-SEED.mcap: what the stages would
    have put on the bus, under the deployment's keys, with Foxglove's schemas beside it)."""

    deployment: str = "deploy/sim.yaml"
    sets: list = field(default_factory=list)
    success_iou: float = 0.6
    services: bool = False
    timeout_s: float = 900.0
    log_dir: str = "outputs/eval/logs"
    record: str = ""
    dynamics_dir: str = "outputs/dynamics"  # learned push dynamics per task: DIR/TASK/dynamics.pt, trained if absent

    def validate(self) -> None:
        if not 0 < self.success_iou <= 1:
            raise ValueError(f"success_iou must be in (0, 1], got {self.success_iou}")
        if self.timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.record and self.services:
            raise ValueError("record: in-process episodes only; record a deployment with its recorder service")
        from shared.apps.deployment import sets_by_process

        sets_by_process(list(self.sets))


@dataclass
class EpisodeResult:
    task: str
    seed: int
    style: str
    method: str
    iou_start: float
    iou_final: float
    success: bool
    actions: int
    correspondence: dict = field(default_factory=dict)  # threshold px → fraction, Eq. 9 goal pixels
    registered: dict = field(default_factory=dict)  # the same for the registered goal pixels
    notes: list = field(default_factory=list)
    trace: list = field(default_factory=list)  # one dict per action, see run_episode
    seconds: float = 0.0
    goal_camera_px: dict = field(default_factory=dict)  # reprojection error of the goal camera: given, used
    loop: str = ""  # how the loop ended: done, refused, limit, failed
    # debris: the fraction of pieces inside the goal pile's region at the start and the end (in process)
    inside_start: float | None = None
    inside_final: float | None = None
    # the objects the loop left where they were (set aside), with their final mask IoU to the goal
    set_aside: dict = field(default_factory=dict)
    object_iou: dict = field(default_factory=dict)  # each scored object's final mask IoU to its goal
    mode: str = "in-process"  # or services


def episode_sets(cfg: EvalConfig, task: str, seed: int, style: str, method: str) -> list[str]:
    """The PROCESS.key=value overrides of one episode: the evaluation's own, then the episode's task, seed and
    goal style, the planner's mode for the task, and fusion's descriptors for the method."""
    from shared.apps.deployment import load_deployment

    if task not in PLANNER_MODE:
        raise ValueError(f"task {task!r}: the closed loop runs {sorted(PLANNER_MODE)}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    dep = load_deployment(cfg.deployment)
    name = {}
    for service in ("sim", "planner", "fusion"):
        procs = [p.name for p in dep.processes if p.service == service]
        if not procs:
            raise ValueError(f"{cfg.deployment}: no {service} process; an episode needs one")
        name[service] = procs[0]
    planner = name["planner"]
    task_sets = [f"{name[svc]}.{kv}" for svc, kvs in TASK_SETS.get(task, {}).items() for kv in kvs]
    dynamics = []
    if task == "debris" and method == "d3fields":
        dynamics = [f"{planner}.dynamics=learned", f"{planner}.dynamics_checkpoint={ensure_dynamics(cfg, task)}"]
    return task_sets + list(cfg.sets) + dynamics + [
        f"{name['sim']}.task={task}", f"{name['sim']}.seed={seed}", f"{name['sim']}.goal_style={style}",
        f"{planner}.mode={PLANNER_MODE[task]}", f"{name['fusion']}.descriptors={'single_view' if method == '2d' else 'fused'}"]


# How the evaluation trains the learned dynamics it needs (`d3f train-dynamics --task T --episodes 12
# --held-out 3 --steps 800` gives the same): measured here, about 10 min on two cores.
DYNAMICS_RECIPE = dict(episodes=12, held_out=3, steps=800, seed=0, pushes_per_episode=3)


def ensure_dynamics(cfg: EvalConfig, task: str) -> str:
    """The learned push dynamics of `task` (cfg.dynamics_dir/TASK/dynamics.pt), trained first when absent
    (`d3f train-dynamics`'s recipe and defaults, with its progress bars); returns the checkpoint's path."""
    from pathlib import Path

    path = Path(cfg.dynamics_dir) / task / "dynamics.pt"
    if not path.is_file():
        from shared.apps.training import train_dynamics

        log.info("no learned %s dynamics at %s: training them (simulated pushes, then the GNN)", task, path)
        m = train_dynamics(task, path.parent, **DYNAMICS_RECIPE)
        log.info("%s dynamics: held-out mean error %.1f mm (keypoints left still: %.1f mm)", task,
                 1e3 * m["gnn_mean_error_m"], 1e3 * m["constant_mean_error_m"])
    return str(path.resolve())


def stage_configs(deployment: str, sets: list[str]):
    """The typed configs of the deployment's stages (StageConfigs), each as its process would run it: its
    config file, the deployment's `set`, then `sets` (PROCESS.key=value), on the deployment's rig."""
    from shared.apps.deployment import effective_config, load_deployment, sets_by_process
    from shared.pipeline.sim_loop import StageConfigs

    dep = load_deployment(deployment)
    extra = sets_by_process(list(sets))
    unknown = set(extra) - {p.name for p in dep.processes}
    if unknown:
        raise ValueError(f"sets name processes {sorted(unknown)} that {dep.name} does not have")
    found = {}
    for p in dep.processes:
        if p.service in STAGES and p.service not in found:
            found[p.service] = effective_config(p, (f"rig={dep.rig}", *extra.get(p.name, [])))
    missing = [s for s in STAGES if s not in found and s != "extractor"]
    if missing:
        raise ValueError(f"{deployment}: no process of the services {missing}; an episode needs them")
    return StageConfigs(found["sim"], found.get("extractor"), found["fusion"], found["tracker"], found["planner"],
                        found["arm"])


def _camera_error_px(k, t, k_true, t_true) -> float:
    """Scoring only: mean pixel distance between where a camera and the true one see points 3 cm above the
    task region (the objects' heights)."""
    from shared.core.objective import project
    from shared.sim.tasks import REGION_X, REGION_Y

    xs, ys = np.meshgrid(np.linspace(*REGION_X, 8), np.linspace(*REGION_Y, 8))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.03)], 1)
    return float(np.linalg.norm(project(pts, k, t)[0] - project(pts, k_true, t_true)[0], axis=1).mean())


def _yaw_deg(tf) -> float:
    return math.degrees(math.atan2(tf[1, 0], tf[0, 0]))


def _pose_row(tf) -> list:
    """x, y (mm) and yaw (deg) of a (4, 4) pose, for the trace."""
    return [round(float(tf[0, 3]) * 1000, 1), round(float(tf[1, 3]) * 1000, 1), round(_yaw_deg(tf), 1)]


def _instance_objects(track, rendered, world) -> dict:
    """Scoring only: the simulated object each of the track's instances is ({instance index: name}), by the
    simulator's segmentation at its keypoints in the frame set they were found in (the views where a keypoint
    is in front of the depth by less than 1 cm vote)."""
    from shared.core.objective import project

    by_id = {o.instance: o.name for o in world.objects}
    out = {}
    pts, inst = np.asarray(track.points, float), np.asarray(track.instance)
    for k in np.unique(inst):
        votes = []
        for r in rendered:
            uv, z = project(pts[inst == k], r.intrinsics, r.world_to_camera)
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            h, w = r.seg.shape
            ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            d = r.depth_m[v[ok], u[ok]]
            seen = np.abs(d - z[ok]) < 0.01
            votes += [int(x) for x in r.seg[v[ok][seen], u[ok][seen]] if x > 0]
        if votes:
            out[int(k)] = by_id.get(int(np.bincount(votes).argmax()))
    return out


def run_episode(task: str, seed: int, style: str = "same", method: str = "d3fields",
                cfg: EvalConfig | None = None) -> EpisodeResult:
    """One closed-loop episode (see the module doc), in process or, with cfg.services, as services."""
    cfg = cfg or EvalConfig()
    cfg.validate()
    sets = episode_sets(cfg, task, seed, style, method)
    return (_services_episode if cfg.services else _in_process_episode)(task, seed, style, method, cfg, sets)


def _services_episode(task, seed, style, method, cfg: EvalConfig, sets) -> EpisodeResult:
    import time
    from pathlib import Path

    from shared.apps.deployment import up

    t0 = time.monotonic()
    outcome: list = []
    logs = Path(cfg.log_dir) / f"{task}-{style}-{method}-{seed}"
    code = up(cfg.deployment, log_dir=str(logs), sets=sets, episode=True, timeout_s=cfg.timeout_s,
              out=lambda line: log.info("%s", line), outcome=outcome)
    if code != 0 or not outcome:
        raise RuntimeError(f"{task} seed {seed}: the deployment did not finish its episode (exit {code}); "
                           f"logs in {logs}/")
    f = outcome[-1]
    per = dict(zip(f.objects, f.object_iou if f.object_iou is not None else []))
    return EpisodeResult(task, seed, style, method, float(f.iou_start), float(f.iou), f.iou >= cfg.success_iou,
                         int(f.actions_executed), notes=[f.reason] if f.reason else [],
                         seconds=round(time.monotonic() - t0, 1), loop=f.loop_state, mode="services",
                         set_aside={n: round(float(per[n]), 3) for n in f.set_aside if n in per},
                         object_iou={n: round(float(v), 3) for n, v in per.items()})


def _in_process_episode(task, seed, style, method, cfg: EvalConfig, sets) -> EpisodeResult:
    import time

    from shared.core.planning import ACTION_PICK_PLACE, decode_action
    from shared.node import thread_budget
    from shared.pipeline.planner import ClosedLoop
    from shared.pipeline.sim_loop import SimLoopIO
    from shared.sim.episode import build_episode_worlds
    from shared.sim.tasks import (correspondence_accuracy, goal_iou, mask_iou, pieces_inside, pose_to_tf,
                                  true_goal_pixels)
    from shared.sim.world import SimConfig

    t0 = time.monotonic()
    stages = stage_configs(cfg.deployment, sets)
    thread_budget(stages.fusion.threads)
    sim = stages.sim
    ep, world, goal = build_episode_worlds(task, seed, style, SimConfig(
        seed=seed, depth_noise_std_m=sim.depth_noise_std_m, depth_hole_fraction=sim.depth_hole_fraction,
        arm_base_xyz_m=tuple(sim.arm_base_xyz_m), arm_base_rpy_rad=tuple(sim.arm_base_rpy_rad)))
    try:
        ids = {o.name: o.instance for o in world.objects}
        goal_tf = {n: pose_to_tf(*ep.goal[n]) for n in ep.goal}
        looks: dict[int, dict] = {}  # capture stamp → the objects' poses and per-object IoU then (scoring only)

        def observe(stamp_ns: int, rendered) -> None:
            seg = world.render("reference", noise=False).seg
            views = [dataclasses.replace(r, color=None) for r in rendered]  # what the scoring reads
            looks[stamp_ns] = dict(views=views,
                                   poses={o.name: world.object_transform(o.name) for o in world.objects},
                                   iou={n: round(mask_iou(goal.seg == ids[n], seg == ids[n]), 3) for n in ep.scored},
                                   score=goal_iou(world, ep, goal.seg, seg))

        tap, recording = _episode_recording(cfg, task, style, method, seed, stages)
        try:
            io = SimLoopIO(stages, world, goal, observer=observe, tap=tap)
            iou_start = goal_iou(world, ep, goal.seg, world.render("reference", noise=False).seg)
            inside_start = pieces_inside(world, ep) if task == "debris" else None
            loop = ClosedLoop(stages.planner, io)
            end = loop.run()
        finally:
            if recording is not None:
                recording.close()
        iou_final = goal_iou(world, ep, goal.seg, world.render("reference", noise=False).seg)
        result = EpisodeResult(task, seed, style, method, iou_start, iou_final, iou_final >= cfg.success_iou,
                               end.actions_executed, loop=end.state, notes=[f"{end.state}: {end.reason}"])
        result.notes += [e.message[:300] for e in io.errors][:20]
        model = loop.model
        if model is not None:
            result.goal_camera_px = {
                "given": round(_camera_error_px(goal.approx_intrinsics, goal.approx_world_to_camera,
                                                goal.intrinsics, goal.world_to_camera), 2),
                "used": round(_camera_error_px(model.intrinsics, model.world_to_camera, goal.intrinsics,
                                               goal.world_to_camera), 2)}
        if task == "debris":
            result.inside_start, result.inside_final = inside_start, pieces_inside(world, ep)
        final_seg = world.render("reference", noise=False).seg
        by_id = {o.instance: o.name for o in world.objects}
        result.object_iou = {n: round(mask_iou(goal.seg == ids[n], final_seg == ids[n]), 3) for n in ep.scored}
        result.set_aside = {by_id[i]: result.object_iou[by_id[i]] for i in sorted(loop.set_aside)
                            if by_id.get(i) in result.object_iou}
        if io.tracks and model is not None and model.objective == "keypoints":
            first = io.tracks[0]
            names = _instance_objects(first, looks[first.stamp_ns]["views"], world)
            sel = np.array([names.get(int(k)) in ep.scored for k in first.instance])
            if sel.any():
                start_tf = {n: looks[first.stamp_ns]["poses"][n] for n in ep.scored}
                true_uv = true_goal_pixels(np.asarray(first.points, float)[sel],
                                           [names[int(k)] for k in first.instance[sel]], start_tf, goal_tf,
                                           goal.intrinsics, goal.world_to_camera)
                eq9, reg = model.goal_pixels(first)
                result.correspondence = correspondence_accuracy(eq9.uv[sel], true_uv)
                if reg is not None:
                    result.registered = correspondence_accuracy(reg.uv[sel], true_uv)
        result.trace = _trace(io, looks, goal_tf, world, decode_action, ACTION_PICK_PLACE)
        result.seconds = round(time.monotonic() - t0, 1)
        return result
    finally:
        world.close()


def _episode_recording(cfg: EvalConfig, task, style, method, seed, stages):
    """(tap, writer) writing an episode's messages into cfg.record (see EvalConfig), or (None, None)."""
    if not cfg.record:
        return None, None
    from pathlib import Path

    from shared.codec import encode
    from shared.recording.foxglove_view import FoxgloveConverter, McapView
    from shared.recording.mcapio import RecordingWriter, WriterConfig

    writer = RecordingWriter(Path(cfg.record) / f"{task}-{style}-{method}-{seed}.mcap", WriterConfig(fsync=False))
    view = McapView(writer, FoxgloveConverter(stages.arm.base_xyz_m, stages.arm.base_rpy_rad))

    def tap(key, msg) -> None:  # in process a message arrives when it is made: log time = its stamp
        writer.write(key, encode(msg), msg.stamp_ns)
        view.write(msg, msg.stamp_ns)

    return tap, writer


def _trace(io, looks: dict, goal_tf: dict, world, decode_action, pick_place: str) -> list:
    """One dict per executed action: the look it was planned from, its type, instance and object, the
    object's pose (x, y mm, yaw deg) and tilt before, where a pick meant to put it, where it was at the next
    look and its goal, the error to the goal (mm) and the per-object IoU at the next look."""
    out = []
    for step, (plan, track) in enumerate(io.planned):
        if plan.actions is None or not len(plan.actions):
            continue
        later = [t.stamp_ns for t in io.tracks if t.stamp_ns > track.stamp_ns]
        if not later:
            continue  # planned but not executed (the loop ended)
        before, after = looks[track.stamp_ns], looks[later[0]]
        k, first, second = decode_action(plan.actions[0], world.mount)
        obj = _instance_objects(track, before["views"], world).get(int(k))
        entry = dict(step=step, action="pick_place" if plan.action_type == pick_place else "push", instance=int(k),
                     object=obj, iou=after["iou"])
        if obj:
            b, a, g = before["poses"][obj], after["poses"][obj], goal_tf.get(obj)
            # How far the object's own z axis leans from the world's, before and at the next look (deg): 90 for a
            # mug lying on its side, 0 standing.
            tilt = [round(math.degrees(math.acos(float(np.clip(t[2, 2], -1, 1)))), 1) for t in (b, a)]
            entry.update(before=_pose_row(b), reached=_pose_row(a), tilt_deg=tilt)
            if plan.action_type == pick_place:
                entry["planned"] = _pose_row(second @ np.linalg.inv(first) @ b)
            if g is not None:
                entry.update(goal=_pose_row(g),
                             error_mm=round(float(np.linalg.norm(a[:2, 3] - g[:2, 3])) * 1000, 1))
        out.append(entry)
    return out


def evaluate(tasks, styles, episodes: int, seed: int, methods=METHODS, cfg: EvalConfig | None = None,
             progress: bool = True) -> list[EpisodeResult]:
    """Every (task, style, method) over `episodes` seeds from `seed`, with a progress bar."""
    from tqdm import tqdm

    jobs = [(t, st, m, seed + e) for t in tasks for st in styles for m in methods for e in range(episodes)]
    out = []
    for t, st, m, s in tqdm(jobs, desc="episodes", disable=not progress):
        res = run_episode(t, s, st, m, cfg)
        log.info("%s/%s/%s seed %d: IoU %.2f → %.2f, %d actions %s", t, st, m, s, res.iou_start, res.iou_final,
                 res.actions, "; ".join(res.notes))
        out.append(res)
    return out


def summarise(results: list[EpisodeResult]) -> list[dict]:
    """One row per (task, style, method): mean start/final IoU, success rate, mean correspondence accuracy
    of the Eq. 9 and of the registered goal pixels, mean actions and seconds per episode."""
    rows = []
    keys = sorted({(r.task, r.style, r.method) for r in results}, key=lambda k: (k[0], k[1], METHODS.index(k[2])))
    for task, style, method in keys:
        rs = [r for r in results if (r.task, r.style, r.method) == (task, style, method)]

        def mean_acc(attr):
            thresholds = sorted({t for r in rs for t in getattr(r, attr)})
            return {t: float(np.mean([getattr(r, attr).get(t, 0.0) for r in rs])) for t in thresholds}

        rows.append(dict(task=task, style=style, method=method, episodes=len(rs),
                         iou_start=float(np.mean([r.iou_start for r in rs])),
                         iou_final=float(np.mean([r.iou_final for r in rs])),
                         success=float(np.mean([r.success for r in rs])), correspondence=mean_acc("correspondence"),
                         registered=mean_acc("registered"), actions=float(np.mean([r.actions for r in rs])),
                         seconds=float(np.mean([r.seconds for r in rs])),
                         inside_final=float(np.mean([r.inside_final for r in rs])) if all(
                             r.inside_final is not None for r in rs) else None,
                         # objects left where they were although their mask overlaps its goal by < 0.8
                         set_aside_below_08=sum(v < 0.8 for r in rs for v in r.set_aside.values())))
    return rows


def format_table(rows: list[dict]) -> str:
    head = f"{'task':<12}{'style':<16}{'method':<10}{'n':>3}{'IoU start':>11}{'IoU final':>11}{'success':>9}" \
           f"{'corr@10':>9}{'corr@20':>9}{'corr@50':>9}{'reg@20':>8}{'actions':>9}{'s/ep':>7}{'in goal':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        c, g = r["correspondence"], r.get("registered", {})
        lines.append(f"{r['task']:<12}{r['style']:<16}{r['method']:<10}{r['episodes']:>3}{r['iou_start']:>11.2f}"
                     f"{r['iou_final']:>11.2f}{r['success']:>9.2f}{c.get(10, math.nan):>9.2f}"
                     f"{c.get(20, math.nan):>9.2f}{c.get(50, math.nan):>9.2f}{g.get(20, math.nan):>8.2f}"
                     f"{r.get('actions', math.nan):>9.1f}{r.get('seconds', math.nan):>7.0f}"
                     f"{r['inside_final'] if r.get('inside_final') is not None else math.nan:>9.2f}")
    return "\n".join(lines)


def bar_chart(rows: list[dict], path) -> None:
    """A Fig. 5-like PNG: final IoU and correspondence accuracy at 20 px per task/style, one bar per method."""
    import cv2

    from shared.files import write_image

    groups = sorted({(r["task"], r["style"]) for r in rows})
    colours = {"d3fields": (200, 110, 40), "2d": (80, 170, 240), "rigid": (120, 120, 120)}
    panel_w, h = max(320, 120 * len(groups)), 360
    img = np.full((h, 2 * panel_w + 40, 3), 255, np.uint8)
    for p, (metric, title) in enumerate((("iou_final", "final mask IoU"), ("corr20", "correspondence @ 20 px"))):
        x0, y0, y1 = 20 + p * (panel_w + 20), 40, h - 60
        cv2.putText(img, title, (x0, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.line(img, (x0, y1), (x0 + panel_w - 10, y1), (0, 0, 0), 1)
        slot = (panel_w - 10) // max(len(groups), 1)
        for g, (task, style) in enumerate(groups):
            for m, method in enumerate(METHODS):
                row = next((r for r in rows if (r["task"], r["style"], r["method"]) == (task, style, method)), None)
                if row is None:
                    continue
                value = row["iou_final"] if metric == "iou_final" else row["correspondence"].get(20, 0.0)
                bw = slot // (len(METHODS) + 1)
                bx = x0 + g * slot + m * bw + bw // 2
                top = int(y1 - value * (y1 - y0))
                cv2.rectangle(img, (bx, top), (bx + bw - 4, y1), colours[method][::-1], -1)
                cv2.putText(img, f"{value:.2f}", (bx, top - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                            cv2.LINE_AA)
            cv2.putText(img, f"{task}/{style}"[:24], (x0 + g * slot, y1 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (0, 0, 0), 1, cv2.LINE_AA)
    shown = [m for m in METHODS if any(r["method"] == m for r in rows)]  # the legend names what was run
    for m, method in enumerate(shown):
        cv2.rectangle(img, (20 + 120 * m, h - 25), (34 + 120 * m, h - 11), colours[method][::-1], -1)
        cv2.putText(img, method, (40 + 120 * m, h - 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, img[..., ::-1])


def results_json(results: list[EpisodeResult]) -> dict:
    return {"episodes": [asdict(r) for r in results], "summary": summarise(results)}


# -- correspondence under in-plane turns ----------------------------------------------------------------------
TURNS_DEG = (0, 45, 90, 180)


def turned_correspondence(seeds, turns_deg=TURNS_DEG, task: str = "rearrange", cfg: EvalConfig | None = None,
                          progress: bool = True) -> list[dict]:
    """How well goal correspondences hold when every object of the goal is its start pose turned in place.

    Per seed and turn: the task's start scene, one frame set fused into keypoints by the deployment's stages
    (as an episode's first look), and a goal image of the same scene with each scored object turned by the
    angle about its own vertical axis (rendered from the reference camera, camera known). The keypoints' goal
    pixels from Eq. 9 and from the registration (descriptors turned with each pose it compares, and as they
    are) are scored against where each keypoint truly lands. Returns one row per turn: corr@20 (Eq. 9),
    reg@20 (registration, descriptors turned), reg@20_plain (not turned), the same per category, and the
    keypoints counted."""
    from tqdm import tqdm

    from shared.perception.features import make_feature_backend
    from shared.pipeline.planner import GoalModel
    from shared.pipeline.sim_loop import SimLoopIO
    from shared.sim.episode import build_episode_worlds
    from shared.sim.tasks import GoalImage, apply_state, pose_to_tf, quat_mul, quat_z, true_goal_pixels
    from shared.sim.world import SimConfig

    cfg = cfg or EvalConfig()
    sums: dict = {}
    jobs = [(s, t) for s in seeds for t in turns_deg]
    for seed, turn in tqdm(jobs, desc="turned goals", disable=not progress):
        stages = stage_configs(cfg.deployment, episode_sets(cfg, task, seed, "same", "d3fields"))
        sim = stages.sim
        ep, world, _ = build_episode_worlds(task, seed, "same", SimConfig(
            seed=seed, depth_noise_std_m=sim.depth_noise_std_m, depth_hole_fraction=sim.depth_hole_fraction,
            arm_base_xyz_m=tuple(sim.arm_base_xyz_m), arm_base_rpy_rad=tuple(sim.arm_base_rpy_rad)))
        try:
            start = {o.name: world.object_pose(o.name) for o in world.objects}
            start_tf = {n: pose_to_tf(*p) for n, p in start.items()}
            turned = {n: (pos, quat_mul(quat_z(math.radians(turn)), quat)) if n in ep.scored else (pos, quat)
                      for n, (pos, quat) in start.items()}
            apply_state(world, turned, settle_s=0.0)  # in place, no physics: only the image is wanted
            view = world.render("reference", noise=False)
            goal = GoalImage(view.color, view.seg, view.intrinsics, view.world_to_camera, view.intrinsics,
                             view.world_to_camera)
            goal_tf = {n: pose_to_tf(*turned[n]) for n in ep.scored}
            apply_state(world, start, settle_s=0.0)
            seen = {}
            io = SimLoopIO(stages, world, goal, observer=lambda stamp, rendered: seen.setdefault(stamp, rendered))
            track = io.track_after(0, 1.0)
            if track is None:
                continue
            names = _instance_objects(track, seen[track.stamp_ns], world)
            sel = np.array([names.get(int(k)) in ep.scored for k in track.instance])
            if not sel.any():
                continue
            objs = [names[int(k)] for k in track.instance[sel]]
            true_uv = true_goal_pixels(np.asarray(track.points, float)[sel], objs, start_tf, goal_tf,
                                       goal.intrinsics, goal.world_to_camera)
            backend = make_feature_backend(stages.planner.features) if stages.planner.features != "color" else None
            found = {}
            for key, turn_descriptors in (("reg", True), ("reg_plain", False)):
                model = GoalModel(dataclasses.replace(stages.planner, turn_descriptors=turn_descriptors),
                                  io.goal(), backend)
                eq9, reg = model.goal_pixels(track)
                found["corr"] = eq9.uv[sel]
                if reg is not None:
                    found[key] = reg.uv[sel]
            categories = np.array([next(o.category for o in world.objects if o.name == n) for n in objs])
            row = sums.setdefault(turn, {})
            for key, uv in found.items():
                hit = np.linalg.norm(uv - true_uv, axis=1) <= 20.0
                for group in ("all", *np.unique(categories)):
                    m = np.ones(len(hit), bool) if group == "all" else categories == group
                    acc = row.setdefault((key, str(group)), [0, 0])
                    acc[0] += int(hit[m].sum())
                    acc[1] += int(m.sum())
        finally:
            world.close()
    rows = []
    for turn in turns_deg:
        acc = sums.get(turn, {})
        row = {"turn_deg": turn, "keypoints": acc.get(("corr", "all"), [0, 0])[1]}
        for (key, group), (hit, n) in sorted(acc.items()):
            row[f"{key}@20" if group == "all" else f"{key}@20[{group}]"] = round(hit / n, 3) if n else None
        rows.append(row)
    return rows


def format_turn_table(rows: list[dict]) -> str:
    """The turned-goal rows as a text table: Eq. 9 and the registration (turned / plain descriptors), overall
    and per category."""
    cats = sorted({k[k.index("[") + 1:-1] for r in rows for k in r if "[" in k})
    head = ["turn", "keypoints", "corr@20", "reg@20", "reg@20 plain"] + [f"reg@20 {c}" for c in cats]
    lines = ["  ".join(f"{h:>12}" for h in head)]
    for r in rows:
        vals = [f"{r['turn_deg']}°", r["keypoints"], r.get("corr@20"), r.get("reg@20"), r.get("reg_plain@20")]
        vals += [r.get(f"reg@20[{c}]") for c in cats]
        lines.append("  ".join(f"{'-' if v is None else v:>12}" for v in vals))
    return "\n".join(lines)
