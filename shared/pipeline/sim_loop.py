"""The closed loop's world in one process: the simulator, the extraction, fusion and tracker stages and the
arm's controller called in turn, in simulated time (a `LoopIO` of shared.pipeline.planner).

Each stage runs with its service's typed config (a deployment's, e.g. deploy/sim.yaml: see
`shared.apps.evaluation.stage_configs`) and does what its service does with it: the sim renders one frame set of
its cameras (RgbdFrame per camera, its segmentation as sim-oracle InstanceMasks when `publish_masks`), the
extractor computes each camera's FeatureMap (when fusion or the tracker takes `features: bus`), fusion fuses
the set into a KeypointSet (it publishes one for every complete set, so the tracker is offered every one),
the tracker tracks its reference into the set (`TrackerStage`, re-initialising by its own rules), and the
arm carries out each ArmCommand through the `ArmController` and its safety layer as the arm service does (its
`speed_scale`, `limits` and base frame; a refused or interrupted command is reported as the service reports
it).

What differs from the deployment is time. The services run side by side on the wall clock and the cameras
stream at `camera_rate_hz` while the arm moves; here the world stands still while a stage computes, a frame
set is rendered only when the loop asks for a track (or a frame set), one camera period after the last, and
every stamp is simulated time (ns: the wall clock at the start plus the simulated seconds since), so one seed
gives the same actions on every run.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from shared import keys
from shared.messages import ArmCommand, ArmState, ErrorReport, Goal, LoopStatus, Plan, RgbdFrame, Track

log = logging.getLogger("d3f.sim_loop")


@dataclasses.dataclass
class StageConfigs:
    """The typed configs of the deployment's stages: sim (SimServiceConfig), extractor (ExtractorServiceConfig, or
    None when no stage takes features from the bus), fusion, tracker, planner and arm (their *ServiceConfig)."""

    sim: object
    extractor: object | None
    fusion: object
    tracker: object
    planner: object
    arm: object


class SimLoopIO:
    """`LoopIO` over an in-process SimWorld (see the module doc). `world` is the episode's world at its start
    state, `goal` its GoalImage; `observer(stamp_ns, rendered)`, if given, sees every frame set as rendered
    (the simulator's views, ground truth included) before any stage does. After the loop: `plans`, `statuses`,
    `errors` (ErrorReport), `tracks` (every Track handed to the loop), `planned` ((Plan, the Track it was
    planned from) pairs) and `actions` (per executed motion command: its label and the world time).
    `tap(key, message)`, if given, hears every message the loop's stages would put on the bus, under the
    key the services use (frames, masks, keypoints, tracks, the goal, plans, loop status, errors, and the
    arm's state at every frame set): an in-process episode recorded like a deployment's."""

    def __init__(self, cfgs: StageConfigs, world, goal, observer=None, tap=None):
        from shared.drivers.arm import SimWorldArm
        from shared.pipeline.extraction import Extractor
        from shared.pipeline.fusion import FrameSetFuser, assembly_parts
        from shared.pipeline.tracker import TrackerStage
        from shared.robot.controller import ArmController
        from shared.robot.kinematics import Gen3Kinematics
        from shared.robot.mount import ArmMount
        from shared.robot.safety import SafetyLimits
        from shared.sim.episode import goal_message

        self.cfgs, self.world, self.observer, self.tap = cfgs, world, observer, tap
        self.rig = cfgs.planner.rig
        self._t0_ns, self._sim_t0 = time.time_ns(), float(world.data.time)
        self.mount = ArmMount(cfgs.arm.base_xyz_m, cfgs.arm.base_rpy_rad)
        self.kin = Gen3Kinematics(mount=self.mount)
        self.ctl = ArmController(SimWorldArm(world), self.kin, SafetyLimits(**cfgs.arm.limits))
        self.fusion_parts = assembly_parts(cfgs.fusion)
        needs_features = "features" in self.fusion_parts or "features" in cfgs.tracker.parts()
        if needs_features and cfgs.extractor is None:
            raise ValueError("fusion or the tracker takes features from the bus: the deployment needs an extractor")
        self.extractor = Extractor(cfgs.extractor) if needs_features else None
        self.fuser = FrameSetFuser(cfgs.fusion)
        self.tracker = TrackerStage(cfgs.tracker)
        self.names = {o.instance: o.category for o in world.objects}
        self._goal = goal_message(self.rig, world, goal, self.now_ns())
        self._emit(keys.goal(self.rig), self._goal)
        self.period_s = 1.0 / cfgs.sim.camera_rate_hz if cfgs.sim.camera_rate_hz > 0 else 1.0
        self.executed = 0
        self._frame_seq = self._keypoint_seq = self._state_seq = 0
        self._last_capture_ns: int | None = None
        self.plans: list[Plan] = []
        self.statuses: list[LoopStatus] = []
        self.errors: list[ErrorReport] = []
        self.tracks: list[Track] = []
        self.planned: list[tuple[Plan, Track]] = []
        self.keypoint_sets: int = 0
        self.actions: list[tuple[str, float]] = []

    # -- time ------------------------------------------------------------------------------------------------
    def now_ns(self) -> int:
        return self._t0_ns + int(round((float(self.world.data.time) - self._sim_t0) * 1e9))

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.world.step(seconds)

    def _until(self, stamp_ns: int) -> None:
        wait = (stamp_ns - self.now_ns()) * 1e-9
        if wait > 0:
            self.world.step(wait)

    # -- the arm (as the arm service handles a command) ------------------------------------------------------
    def _emit(self, key: str, msg) -> None:
        if self.tap is not None:
            self.tap(key, msg)

    def _error(self, key: str, message: str) -> None:
        self.errors.append(ErrorReport(rig=self.rig, seq=len(self.errors) + 1, stamp_ns=self.now_ns(), key=key,
                                       message=message[:4000]))
        self._emit(keys.errors(self.rig, "planner" if key == "tracks" else "arm"), self.errors[-1])

    def send(self, cmd: ArmCommand) -> None:
        from shared.robot.safety import SafetyError
        from shared.robot.trajectory import PlanningError

        arm = self.cfgs.arm
        scale = arm.speed_scale * cmd.max_velocity_scale
        try:
            self.ctl.estop.check()
            if cmd.kind == "gripper":
                self.ctl.command_gripper(cmd.gripper_opening_m)
                return
            if cmd.kind == "joint_position":
                rep = self.ctl.move_joints(cmd.joint_positions, scale)
            elif cmd.kind == "cartesian_pose":
                rep = self.ctl.move_tcp(self.mount.to_world(cmd.pose), scale)
            else:
                raise ValueError(f"{cmd.kind} is not a motion command")
            self.executed += 1
            self.actions.append((cmd.source, float(self.world.data.time)))
            if not rep.completed:
                self._error("arm/command", f"{cmd.kind} interrupted ({cmd.source}): {rep.reason}")
        except (SafetyError, PlanningError, ValueError) as exc:
            self._error("arm/command", f"{cmd.kind} refused: {exc}")

    def arm_state(self) -> ArmState:
        from shared.robot import description as gen3

        s = self.ctl.measure()
        ctl = self.ctl
        self._state_seq += 1
        mode = "fault" if not ctl.trusted else "estop" if ctl.estop.engaged else "ready"
        state = ArmState(rig=self.rig, seq=self._state_seq, stamp_ns=self.now_ns(), arm_id=self.cfgs.arm.arm_id,
                        mode=mode, estop=ctl.estop.engaged, trusted=ctl.trusted,
                        gripper_opening_m=float(np.clip(s.gripper_opening_m, 0, gen3.GRIPPER_STROKE_M)),
                        commands_executed=self.executed, joint_positions=np.asarray(s.q_rad, np.float64),
                        joint_velocities=np.asarray(s.dq_rad_s, np.float64),
                        tcp_pose=self.kin.fk_base(np.asarray(s.q_rad, float)))
        self._emit(keys.arm_state(self.rig, self.cfgs.arm.arm_id), state)
        return state

    def arm_errors_since(self, stamp_ns: int) -> list[ErrorReport]:
        return [e for e in self.errors if e.key == "arm/command" and e.stamp_ns >= stamp_ns]

    # -- the cameras, extraction, fusion and the tracker -----------------------------------------------------
    def _capture(self) -> tuple[int, dict]:
        """One frame set, a camera period after the previous one: {(camera, part): message}."""
        from shared.pipeline.frameset import camera_messages

        if self._last_capture_ns is not None:
            self._until(self._last_capture_ns + int(self.period_s * 1e9))
        stamp = self.now_ns()
        self._last_capture_ns = stamp
        self._frame_seq += 1
        entry = {}
        sim = self.cfgs.sim
        rendered = self.world.render_all()
        if self.observer is not None:
            self.observer(stamp, rendered)
        for i, r in enumerate(rendered):
            cam = str(i)
            frame, masks = camera_messages(self.rig, self._frame_seq, stamp, cam, r.color, r.depth_m, r.intrinsics,
                                           r.world_to_camera, r.seg if sim.publish_masks else None, self.names)
            entry[(cam, "rgbd")] = frame
            if masks is not None:
                entry[(cam, "masks")] = masks
            if self.extractor is not None:
                entry[(cam, "features")] = self.extractor(frame)[0]
        if self.tap is not None:
            for (cam, part), msg in entry.items():
                if part != "features":  # dense descriptors: the services' recordings hold them, a view does not
                    self._emit(getattr(keys, part)(self.rig, cam), msg)
            self.arm_state()
        return stamp, entry

    def _fuse(self, stamp: int, entry: dict) -> None:
        from shared.pipeline.fusion import keypoint_message

        try:
            fused = self.fuser(entry)
        except ValueError as exc:
            self._error("keypoints", f"frame set {stamp}: {exc}")
            return
        if not len(fused.keypoints.points):
            return
        self._keypoint_seq += 1
        self.keypoint_sets += 1
        kp = keypoint_message(self.rig, self._keypoint_seq, stamp, fused)
        self._emit(keys.keypoints(self.rig), kp)
        self.tracker.offer_keypoints(kp)

    def track_after(self, stamp_ns: int, timeout_s: float) -> Track | None:
        """The first Track of a frame set captured at or after stamp_ns (ns), trying frame sets a camera period
        apart for at most max(timeout_s, one period) of simulated time."""
        self._until(stamp_ns)
        deadline = self.now_ns() + int(max(timeout_s, self.period_s) * 1e9)
        while True:
            stamp, entry = self._capture()
            self._fuse(stamp, entry)
            try:
                out = self.tracker.step(stamp, entry)
            except ValueError as exc:
                self._error("tracks", f"frame set {stamp}: {exc}")
                out = None
            if out is not None and out.track is not None:
                self.tracks.append(out.track)
                self._emit(keys.tracks(self.rig), out.track)
                return out.track
            if out is not None and out.note:
                log.info("tracker: %s", out.note)
            if self.now_ns() >= deadline:
                return None

    def frame_set(self, cameras: list, timeout_s: float) -> list[RgbdFrame] | None:
        _, entry = self._capture()
        try:
            return [entry[(c, "rgbd")] for c in cameras]
        except KeyError:
            return None

    # -- the rest of LoopIO ----------------------------------------------------------------------------------
    def goal(self) -> Goal:
        return self._goal

    def publish_plan(self, plan: Plan) -> None:
        self.plans.append(plan)
        self._emit(keys.plan(self.rig), plan)
        if self.tracks:
            self.planned.append((plan, self.tracks[-1]))

    def publish_status(self, status: LoopStatus) -> None:
        self.statuses.append(status)
        self._emit(keys.loop_status(self.rig), status)

    def report_error(self, message: str) -> None:
        self._error("tracks", message)
