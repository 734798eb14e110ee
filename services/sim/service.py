"""Sim service: owns physics and rendering of a task episode; publishes what real cameras and a real arm
would (RgbdFrame per camera, ground-truth InstanceMasks labelled sim-oracle, the goal, the arm's measured
state with the TCP in the arm base frame) and accepts joint targets and gripper commands. Like the real
arm's firmware it enforces the joint position and velocity limits and its protection zones whoever sends the
target (`shared.sim.firmware`); refusals go to the errors key."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from shared.node import Node, publish_frame, service_main
from shared import keys
from shared.bus import Bus
from shared.messages import ArmCommand, ArmState, EpisodeOutcome, LoopStatus
from shared.robot.description import TCP_LINK
from shared.sim.service_config import SimServiceConfig

log = logging.getLogger("d3f.sim")


def run(cfg: SimServiceConfig, stop: threading.Event, bus: Bus | None = None) -> int:
    from shared.sim.episode import build_episode_worlds, goal_message
    from shared.sim.firmware import FirmwareRefusal
    from shared.sim.world import SimConfig

    ep, world, goal = build_episode_worlds(cfg.task, cfg.seed, cfg.goal_style,
                                           SimConfig(seed=cfg.seed, depth_noise_std_m=cfg.depth_noise_std_m,
                                                     depth_hole_fraction=cfg.depth_hole_fraction,
                                                     arm_base_xyz_m=tuple(cfg.arm_base_xyz_m),
                                                     arm_base_rpy_rad=tuple(cfg.arm_base_rpy_rad)))
    from shared.sim.tasks import goal_iou, mask_iou

    node = Node("sim", cfg.rig, cfg.bus, bus=bus)
    bus = node.bus
    lock = threading.Lock()
    episode_start_ns = time.time_ns()
    loop_end: list[LoopStatus] = []
    stale = [0]

    def on_target(key, cmd: ArmCommand):
        if (time.time_ns() - cmd.stamp_ns) * 1e-9 > cfg.max_target_age_s:
            stale[0] += 1  # summarised from the loop: a flood of stale targets must not become one of reports
            return
        with lock:
            try:
                if cmd.kind == "joint_position":
                    world.set_arm_target(cmd.joint_positions)
                elif cmd.kind == "gripper":
                    world.set_gripper(cmd.gripper_opening_m)
                else:
                    bus.report_error(key, f"the simulated arm takes joint_position and gripper targets, "
                                          f"not {cmd.kind}")
            except FirmwareRefusal:
                pass  # recorded by the firmware, reported from the loop below

    def on_loop(key, msg: LoopStatus):
        # The planner's status is latched: a restarted sim would otherwise hear the previous episode's end.
        if msg.final and msg.stamp_ns >= episode_start_ns:
            with lock:
                loop_end.append(msg)

    ids = {o.name: o.instance for o in world.objects}

    def score() -> tuple[float, list]:
        """(the episode's score, each scored object's mask IoU) in the reference view now."""
        with lock:
            snap = world.snapshot()
        seg = world.render("reference", noise=False, data=snap).seg
        per = [float(np.clip(mask_iou(goal.seg == ids[n], seg == ids[n]), 0, 1)) for n in ep.scored]
        return goal_iou(world, ep, goal.seg, seg), per

    start = score()
    iou_start = start[0]
    outcome_seq = [0]

    def publish_outcome(scored: tuple[float, list], end: LoopStatus | None = None) -> None:
        outcome_seq[0] += 1
        iou, per = scored
        names = {o.instance: o.name for o in world.objects}
        aside = [names[int(i)] for i in (end.set_aside if end is not None and end.set_aside is not None else [])
                 if names.get(int(i)) in ep.scored]
        msg = EpisodeOutcome(rig=cfg.rig, seq=outcome_seq[0], stamp_ns=time.time_ns(), task=cfg.task,
                             episode_seed=cfg.seed, iou_start=float(np.clip(iou_start, 0, 1)),
                             iou=float(np.clip(iou, 0, 1)), final=end is not None,
                             loop_state=end.state if end else "", actions_executed=end.actions_executed if end else 0,
                             reason=end.reason[:2000] if end else "", objects=list(ep.scored), object_iou=np.asarray(per, float),
                             set_aside=aside)
        bus.publish_latched(keys.episode(cfg.rig), msg)
        log.info("episode %s seed %d: IoU %.3f (start %.3f)%s", cfg.task, cfg.seed, iou, iou_start,
                 f", final after the loop ended {end.state}" if end else "")

    node.subscribe(keys.joint_target(cfg.rig, cfg.arm_id), on_target, expected=ArmCommand)
    node.subscribe(keys.loop_status(cfg.rig), on_loop, expected=LoopStatus, history=True)
    node.ready()
    names = {o.instance: o.category for o in world.objects}
    bus.publish_latched(keys.goal(cfg.rig), goal_message(cfg.rig, world, goal, time.time_ns()))
    publish_outcome(start)
    period = world.cfg.control_period_s
    halt = threading.Event()  # physics ends with the service, or when its frames are all out

    def physics():
        """Steps the world in real time and publishes the arm's measured state; rendering happens elsewhere
        (from snapshots), so a slow render never freezes the arm the controller is streaming to."""
        state_seq = 0
        next_stale_report = time.monotonic()
        every = max(1, int(round(1 / (cfg.state_rate_hz * period))))
        start = time.monotonic()
        sim_s = 0.0
        # How far the physics fell behind the wall clock, reported every 10 s when it did (a starved physics
        # thread catches up in bursts: the arm then follows its stream in jerks).
        lag = dict(max_s=0.0, catch_ups=0, dropped_s=0.0, since=start)
        while not (stop.is_set() or halt.is_set()):
            t0 = time.monotonic()
            # Real time: a thread starved for a while (a loaded host) catches up in bounded steps, so the
            # simulated arm keeps pace with the trajectories streamed to it in wall-clock time.
            behind = (t0 - start) - sim_s
            dt = min(max(period, behind), 5 * period)
            sim_s += dt
            lag["max_s"] = max(lag["max_s"], behind)
            lag["catch_ups"] += dt > 1.5 * period
            if (t0 - start) - sim_s > 1.0:
                lag["dropped_s"] += (t0 - start) - sim_s - 1.0
                sim_s = (t0 - start) - 1.0  # more than a second behind: drop it rather than race
            if t0 - lag["since"] >= 10.0:
                if lag["max_s"] > 0.05:
                    log.info("physics behind the wall clock by up to %.0f ms in the last %.0f s (%d catch-up "
                             "steps, %.1f s dropped)", 1000 * lag["max_s"], t0 - lag["since"], lag["catch_ups"],
                             lag["dropped_s"])
                lag.update(max_s=0.0, catch_ups=0, dropped_s=0.0, since=t0)
            with lock:
                world.step(dt)
                s = world.arm_state()
                tcp_base = world.mount.to_base(world.body_pose(TCP_LINK))
                refusals = list(world.firmware.refusals)
                world.firmware.refusals.clear()
            for reason in refusals[:4]:  # a flood of refused targets is summarised, not echoed
                bus.report_error(keys.joint_target(cfg.rig, cfg.arm_id), f"arm firmware: {reason}")
            if len(refusals) > 4:
                bus.report_error(keys.joint_target(cfg.rig, cfg.arm_id),
                                 f"arm firmware: {len(refusals) - 4} more targets refused")
            if stale[0] and t0 >= next_stale_report:
                n, stale[0] = stale[0], 0
                next_stale_report = t0 + 1.0
                bus.report_error(keys.joint_target(cfg.rig, cfg.arm_id),
                                 f"arm firmware: {n} joint targets older than {cfg.max_target_age_s} s dropped")
            state_seq += 1
            if state_seq % every == 0:
                bus.publish(keys.hardware_state(cfg.rig, cfg.arm_id),
                            ArmState(rig=cfg.rig, seq=state_seq, stamp_ns=time.time_ns(), arm_id=cfg.arm_id,
                                     mode="sim", gripper_opening_m=s.gripper_opening_m, joint_positions=s.q_rad,
                                     joint_velocities=s.dq_rad_s, tcp_pose=tcp_base))
            stop.wait(max(0.0, period - (time.monotonic() - t0)))

    stepper = threading.Thread(target=physics, name="sim-physics", daemon=True)
    stepper.start()
    sent = 0
    next_frame = time.monotonic()
    next_score = next_frame + cfg.score_period_s
    ended = False
    try:
        # Rendering stays in this thread: the renderer's GL context belongs to the thread that made it.
        while not stop.is_set() and stepper.is_alive():
            t0 = time.monotonic()
            if cfg.camera_rate_hz > 0 and t0 >= next_frame:
                next_frame = t0 + 1.0 / cfg.camera_rate_hz
                with lock:
                    snap = world.snapshot()
                stamp = time.time_ns()  # capture time: the state the snapshot holds
                rendered = world.render_all(data=snap)
                sent += 1
                for i, r in enumerate(rendered):
                    publish_frame(bus, cfg.rig, sent, stamp, str(i), r.color, r.depth_m, r.intrinsics,
                                  r.world_to_camera, r.seg if cfg.publish_masks else None, names)
                if cfg.max_frame_sets and sent >= cfg.max_frame_sets:
                    break
            with lock:
                end = loop_end.pop() if loop_end else None
                loop_end.clear()
            if end is not None and not ended:
                ended = True  # one final outcome per episode
                publish_outcome(score(), end)
            elif cfg.score_period_s > 0 and t0 >= next_score and not ended:
                next_score = t0 + cfg.score_period_s
                publish_outcome(score())
            stop.wait(0.02)
    finally:
        halt.set()
        stepper.join(2.0)
        node.close()
        world.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    return service_main("sim", SimServiceConfig, run, argv)
