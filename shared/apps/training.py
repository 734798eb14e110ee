"""Training the learned push dynamics (`shared.core.gnn`) on simulated interaction: an application on top of
the simulator (`shared/sim`), the arm's control stack (`shared/robot`) and the core.

Data. Each episode sets up a task (`push`: one box or shoe; `debris`: 15–25 pieces) and runs random pushes
with the real primitive (`shared.robot.primitives.push`) through the arm controller and its safety layer.
Keypoints are sampled once per object on its surface as the four cameras see it (depth back-projected
inside the object's segmentation, farthest point sampling) and stored in the object's frame; during the push
stroke they are carried by the object's simulated pose, which is what perfect tracking would report. A frame
is kept every `step_m` of pusher travel: keypoints (N, 3) and the TCP position (3,), world metres.

Training: one-step displacement regression (mean squared error in `scale_m` units) with Adam, a tqdm bar;
the checkpoint (`dynamics.pt`: weights, config, instance layout of the training task) and the loss curve
(`loss.png`) are written atomically. Evaluation rolls the model out over held-out episodes from their first
frame with the recorded pusher path and reports the mean keypoint error against keeping every keypoint where
it is (the constant-position baseline) and against the rigid push model.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from shared.core.gnn import load_checkpoint, save_checkpoint  # noqa: F401 (the checkpoints' home is the model's)

log = logging.getLogger(__name__)


@dataclass
class PushRecord:
    """One push stroke: points (T+1, N, 3) and pusher (T+1, 3) world metres, one row per `step_m` of pusher
    travel; instance (N,) indices 1..M."""

    points: np.ndarray
    pusher: np.ndarray
    instance: np.ndarray
    task: str
    seed: int


def object_keypoints(world, per_object: int, stride: int = 2) -> dict:
    """name → (n ≤ per_object, 3) surface keypoints in the object's frame, from what the cameras see."""
    from shared.core.keypoints import farthest_point_sampling

    views = world.render_all(noise=False)
    out = {}
    for obj in world.objects:
        pts = []
        for v in views:
            d = v.depth_m[::stride, ::stride]
            rows, cols = np.nonzero((d > 0) & (v.seg[::stride, ::stride] == obj.instance))
            z = d[rows, cols]
            k = v.intrinsics
            cam = np.stack([(cols * stride - k[0, 2]) / k[0, 0] * z, (rows * stride - k[1, 2]) / k[1, 1] * z, z], 1)
            c2w = np.linalg.inv(v.world_to_camera)  # world_to_camera is world→camera; this is camera→world
            pts.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
        pts = np.concatenate(pts)
        if len(pts) == 0:
            continue
        idx = farthest_point_sampling(torch.from_numpy(pts.astype(np.float32)), per_object).numpy()
        w2o = np.linalg.inv(world.object_transform(obj.name))
        out[obj.name] = pts[idx] @ w2o[:3, :3].T + w2o[:3, 3]
    return out


def _world_points(world, local: dict, names: list) -> np.ndarray:
    parts = []
    for name in names:
        tf = world.object_transform(name)
        parts.append(local[name] @ tf[:3, :3].T + tf[:3, 3])
    return np.concatenate(parts)


def simulate_pushes(task: str, episodes: int, seed: int = 0, pushes_per_episode: int = 2, per_object: int | None = None,
                    step_m: float = 0.01, height_m: float = 0.025, progress: bool = True) -> list[PushRecord]:
    """Random pushes in `episodes` simulated episodes of `task` (push | debris), seeds seed, seed+1, …"""
    from shared.drivers.arm import SimWorldArm
    from shared.robot.controller import ArmController
    from shared.sim.tasks import apply_state, make_episode
    from shared.sim.world import SimConfig, SimWorld
    from shared.robot.kinematics import Gen3Kinematics
    from shared.robot.primitives import push
    from shared.robot.safety import SafetyError
    from shared.robot.trajectory import PlanningError, joint_move

    if task not in ("push", "debris"):
        raise ValueError(f"push dynamics are trained on the push or debris task, not {task!r}")
    per_object = per_object or (60 if task == "push" else 8)
    records: list[PushRecord] = []
    bar = tqdm(total=episodes * pushes_per_episode, desc=f"simulate {task} pushes", disable=not progress)
    for e in range(episodes):
        ep = make_episode(task, seed + e)
        world = SimWorld(SimConfig(seed=seed + e), ep.objects)
        try:
            apply_state(world, ep.start)
            kin = Gen3Kinematics(mount=world.mount)
            ctl = ArmController(SimWorldArm(world), kin)
            names = [o.name for o in world.objects]
            local = object_keypoints(world, per_object)
            names = [n for n in names if n in local]
            instance = np.concatenate([np.full(len(local[n]), i + 1) for i, n in enumerate(names)]).astype(np.int64)
            rng = np.random.default_rng(10_000 + seed + e)
            for _ in range(pushes_per_episode):
                bar.update(1)
                pts = _world_points(world, local, names)
                base = np.asarray(world.mount.xyz_m[:2])
                centres = np.stack([pts[instance == i + 1, :2].mean(0) for i in range(len(names))])
                near = np.nonzero(np.linalg.norm(centres - base, axis=1) <= 0.62)[0]
                if len(near) == 0:
                    continue
                target = centres[rng.choice(near)]
                reach = float(np.linalg.norm(pts[:, :2] - target, axis=1).max()) if task == "push" else 0.03
                for _ in range(50):  # a random stroke whose ends the arm reaches top-down
                    ang = rng.uniform(-math.pi, math.pi)
                    d = np.array([math.cos(ang), math.sin(ang)])
                    n = np.array([-d[1], d[0]])
                    start = target - d * (reach + 0.03) + n * rng.uniform(-0.02, 0.02)
                    end = start + d * rng.uniform(0.08, 0.16)
                    if all(0.35 <= np.linalg.norm(p - base) <= 0.62 for p in (start, end)):
                        break
                else:
                    log.debug("no reachable stroke around %s", target.round(3))
                    continue
                try:
                    segs = push(kin, world.arm_state().q_rad, start, end, height_m=height_m)
                except PlanningError as exc:
                    log.debug("push %s → %s not planned: %s", start.round(3), end.round(3), exc)
                    continue
                frames: list = []

                def on_tick(state, frames=frames):
                    tcp = kin.fk(state.q_rad)[:3, 3]
                    if not frames or np.linalg.norm(tcp[:2] - frames[-1][1][:2]) >= step_m:
                        frames.append((_world_points(world, local, names), tcp))

                try:
                    for seg in segs:
                        if seg.gripper_opening_m is not None:
                            ctl.command_gripper(seg.gripper_opening_m)
                        if seg.trajectory is None:
                            ctl.backend.advance(seg.hold_s)
                            continue
                        q_now = world.arm_state().q_rad
                        if np.abs(seg.trajectory.q_rad[0] - q_now).max() > 1e-3:
                            ctl.execute(joint_move(q_now, seg.trajectory.q_rad[0], ctl.safety.velocity_limits,
                                                   2 * ctl.safety.velocity_limits))
                        rep = ctl.execute(seg.trajectory, on_tick=on_tick if seg.label == "push" else None)
                        if not rep.completed:
                            raise SafetyError(rep.reason)
                        ctl.backend.advance(0.2)
                except SafetyError as exc:
                    log.debug("push skipped: %s", exc)
                    continue
                log.debug("push recorded %d frames", len(frames))
                if len(frames) >= 3:
                    records.append(PushRecord(np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]),
                                              instance, task, seed + e))
        finally:
            world.close()
    bar.close()
    return records


def transitions(records: list[PushRecord]):
    """(points_t, instance, pusher_t, pusher_t+1, points_t+1) for every step of every record."""
    for r in records:
        for t in range(len(r.pusher) - 1):
            yield r.points[t], r.instance, r.pusher[t], r.pusher[t + 1], r.points[t + 1]


def train(records: list[PushRecord], steps: int = 2000, lr: float = 2e-3, batch: int = 16, config=None,
          seed: int = 0, noise_m: float = 0.0005, progress: bool = True):
    """Fit a ParticleGnn to one-step displacements; returns (model, losses per step). Transitions of the
    same keypoint layout (instance array) form one batched graph per step. `noise_m`: Gaussian noise added
    to the input keypoints (the target is the true next state), so that rollouts learn to correct the small
    errors they make, rather than compound them."""
    from shared.core.gnn import GnnConfig, ParticleGnn, single_thread

    groups: dict = {}
    for p, inst, a0, a1, p1 in transitions(records):
        groups.setdefault(inst.tobytes() + bytes(str(inst.shape), "ascii"), (inst, []))[1].append((p, a0, a1, p1))
    if not groups:
        raise ValueError("no push transitions to train on (did every simulated push fail?)")
    layouts = []
    for inst, rows in groups.values():
        p, a0, a1, p1 = (torch.as_tensor(np.stack(x), dtype=torch.float32) for x in zip(*rows))
        layouts.append((torch.as_tensor(inst), p, a0, a1, p1))
    sizes = np.array([len(lay[1]) for lay in layouts], float)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = ParticleGnn(config or GnnConfig())
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1))
    scale = model.cfg.scale_m
    losses = []
    with single_thread():
        for _ in tqdm(range(steps), desc="train dynamics", disable=not progress):
            inst, p, a0, a1, p1 = layouts[rng.choice(len(layouts), p=sizes / sizes.sum())]
            pick = torch.as_tensor(rng.integers(0, len(p), batch))
            noisy = p[pick] + torch.randn_like(p[pick]) * noise_m
            pred = model(noisy, inst, a0[pick], a1[pick])
            loss = ((pred - (p1[pick] - noisy)) ** 2).mean() / scale ** 2
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
    return model, np.array(losses)


def evaluate(model, records: list[PushRecord], rigid: bool = True) -> dict:
    """Mean keypoint error (m) over every step of rollouts from each record's first frame: the model, the
    constant-position baseline and the rigid push model."""
    from shared.core.dynamics import RigidPush
    from shared.core.gnn import rollout

    errs = {"gnn": [], "constant": [], "rigid": []}
    final = {"gnn": [], "constant": [], "rigid": []}
    push = RigidPush()
    for r in records:
        pred = rollout(model, r.points[0], r.instance, r.pusher, rigid)
        const = np.broadcast_to(r.points[0], r.points.shape)
        rig = [r.points[0]]
        for t in range(len(r.pusher) - 1):
            rig.append(push.predict(rig[-1], r.instance, r.pusher[None, t, :2], r.pusher[None, t + 1, :2])[0])
        rig = np.stack(rig)
        for name, p in (("gnn", pred), ("constant", const), ("rigid", rig)):
            e = np.linalg.norm(p - r.points, axis=-1)  # (T+1, N)
            errs[name].append(e[1:].mean())
            final[name].append(e[-1].mean())
    return {**{f"{k}_mean_error_m": float(np.mean(v)) for k, v in errs.items()},
            **{f"{k}_final_error_m": float(np.mean(v)) for k, v in final.items()}, "episodes": len(records)}


def loss_curve_png(losses: np.ndarray, path, title: str = "one-step loss") -> Path:
    """A loss curve (log scale) drawn with OpenCV, written atomically as PNG."""
    import cv2

    from shared.files import write_image

    w, h, pad = 640, 400, 50
    img = np.full((h, w, 3), 255, np.uint8)
    y = np.log10(np.maximum(np.asarray(losses, float), 1e-12))
    if len(y) > 20:  # a running mean makes the trend readable over minibatch noise
        k = max(1, len(y) // 50)
        y = np.convolve(y, np.ones(k) / k, mode="valid")
    lo, hi = float(y.min()), float(y.max())
    hi = hi if hi > lo else lo + 1
    xs = pad + (np.arange(len(y)) / max(len(y) - 1, 1)) * (w - 2 * pad)
    ys = h - pad - (y - lo) / (hi - lo) * (h - 2 * pad)
    cv2.rectangle(img, (pad, pad), (w - pad, h - pad), (0, 0, 0), 1)
    pts = np.stack([xs, ys], 1).round().astype(np.int32)
    cv2.polylines(img, [pts], False, (200, 60, 20), 2, cv2.LINE_AA)
    cv2.putText(img, title, (pad, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"1e{hi:.1f}", (5, pad + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"1e{lo:.1f}", (5, h - pad), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"step {len(losses)}", (w - pad - 70, h - pad + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    return write_image(path, img)


def train_dynamics(task: str, out_dir, episodes: int = 20, held_out: int = 4, steps: int = 2000, seed: int = 0,
                   pushes_per_episode: int = 3, config=None, progress: bool = True) -> dict:
    """`d3f train-dynamics`: simulate, train, evaluate on held-out episodes, write dynamics.pt and loss.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_rec = simulate_pushes(task, episodes, seed, pushes_per_episode, progress=progress)
    # Held-out episodes: the seeds right after the training ones (other objects, layouts and pushes).
    test_rec = simulate_pushes(task, held_out, seed + episodes, pushes_per_episode, progress=progress)
    model, losses = train(train_rec, steps, config=config, seed=seed, progress=progress)
    metrics = evaluate(model, test_rec)
    metrics.update(task=task, train_pushes=len(train_rec), train_transitions=sum(len(r.pusher) - 1 for r in train_rec),
                   held_out_pushes=len(test_rec), final_loss=float(losses[-20:].mean()))
    save_checkpoint(model, out / "dynamics.pt", {"task": task, "metrics": metrics})
    loss_curve_png(losses, out / "loss.png", f"{task} dynamics: one-step loss (log10)")
    metrics.update(checkpoint=str(out / "dynamics.pt"), loss_curve=str(out / "loss.png"))
    return metrics
