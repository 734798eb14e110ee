"""The planner stage: a goal (image + reference camera) and freshly tracked keypoints → the next action →
arm commands, one action at a time, replanning after each (model-predictive control, paper Sec. 3.5).

Once per goal, before the first plan: the goal camera as given is corrected against one frame set of the
rig's cameras (`GoalModel.refine_camera`, the table they see). Per step: wait for a Track captured after the
arm came back home (so the keypoints show the scene the last action left); goal pixels from the planar
registration of each instance against its goal mask when the goal carries masks (its descriptors choosing
between the silhouette's minima), else by Eq. 9 from the goal image's descriptors and the track's reference
descriptors; instances whose corrections do not help are set aside; `Planner.plan` (CEM, every pose
safety-checked); the first action becomes a sequence of `ArmCommand`s — TCP poses in the arm base frame
(Kinova's convention), gripper openings, and the joint configuration "home" the arm started in — each sent
when the arm has executed the one before (`ArmState.commands_executed`), a refusal or an e-stop ending the
loop. The loop ends when the goal is reached (`done`), no safe action helps (`refused`), after
`max_actions` (`limit`), or when the arm does not carry out an action (`failed`); `LoopStatus` says which.

`ClosedLoop` holds the logic and talks to the world only through a small `LoopIO` (send a command, the
latest arm state, the next track, publish), so it runs the same over Zenoh and in tests.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import Protocol

import numpy as np

from shared.config import BusConfig
from shared.core.constants import DEFAULT_MU_M
from shared.messages import ArmCommand, ArmState, ErrorReport, Goal, LoopStatus, Plan, RgbdFrame, Track
from shared.robot import description as gen3

log = logging.getLogger("d3f.planner")


@dataclasses.dataclass
class PlannerServiceConfig:
    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    arm_id: str = "gen3"
    mode: str = "pick_place"  # pick_place | push | upright (stand lying instances up first, then pick_place)
    planning: dict = dataclasses.field(default_factory=dict)  # PlannerConfig fields (mode is set above)
    max_actions: int = 0  # 0: two per labelled object of the goal plus two (pushes: six)
    # Goal descriptors: "color" (the goal image at 1/goal_stride, RGB in 0..1, like fusion's colour
    # descriptors), or a feature backend spec; must match what the keypoints carry.
    features: object = "color"
    goal_stride: int = 4
    s: float = 0.0  # Eq. 9 temperature; 0: 0.5 for DINOv2 tokens, 30 for colour / unit-norm descriptors
    # Goal pixels from a planar rigid registration of each instance against its goal mask (the goal's
    # label_map), the descriptors choosing between poses the silhouette cannot tell apart; false, or a goal
    # without masks: Eq. 9 per keypoint alone.
    registration: bool = True
    feature_weight: float = 100.0  # px² per unit of descriptor distance in the registration's score
    # Each pose the registration compares turns the keypoints' descriptors as it turns the part in the goal
    # image, where the feature backend knows how (DAISY: not rotation invariant, but it turns by a rule).
    turn_descriptors: bool = True
    # What the goal asks of the keypoints: "keypoints", a goal pixel each (Eq. 9 and the registration), or
    # "region": the goal image's instances as one region to bring every keypoint into (granular material such
    # as debris, where no piece has a goal of its own; push mode only; shared.core.objective.RegionCost).
    objective: str = "keypoints"
    # The push model the MPC rolls out: "rigid" (shared.core.dynamics.RigidPush) or "learned": the GNN of
    # `d3f train-dynamics` (shared.core.gnn.LearnedPush) from dynamics_checkpoint (its dynamics.pt).
    dynamics: str = "rigid"
    dynamics_checkpoint: str = ""
    # The goal camera as given (a user's approximate calibration) corrected once per goal against the static
    # scene the rig's cameras see (shared.core.correspondence.refine_goal_camera): one frame set of `cameras`,
    # waited for at most frames_timeout_s (without one the camera is used as given).
    refine_goal_camera: bool = True
    cameras: list = dataclasses.field(default_factory=lambda: ["0", "1", "2", "3"])
    frames_timeout_s: float = 10.0
    mu: float = DEFAULT_MU_M  # truncation (m) of the field the refinement reads the table's colour from (as fusion's)
    # An instance near its goal (RMS at most correction_px before and after a correction) whose corrections
    # do not lower its error by a fifth set_aside_after times is left where it is (its error no longer
    # counts); 0: never. Farther off it is corrected again, whatever the last correction did: an object a
    # centimetre off its goal overlaps its goal mask by well under 0.8.
    set_aside_after: int = 2
    correction_px: float = 8.0
    # An instance seen at its goal (RMS within planning's tolerance_px) counts as settled: its error no
    # longer counts until it moves (its keypoints' centroid settled_move_m from where it settled: another
    # action knocked it) or reads above settled_px. Fresh keypoints give a resting instance an error that
    # wanders by a few pixels from look to look; without this a good placement is "corrected" on noise, and a
    # correction moves it by the placement's own error. 0: off.
    # An action also unsettles every instance within settled_contact_m (xy) of where the instance it acted on
    # now is: it may have touched them (a mug set on the pad of its goal shifts the pad by millimetres).
    settled_px: float = 6.0
    settled_move_m: float = 0.006
    settled_contact_m: float = 0.02
    # Picks of an instance that do not move it (its tracked centroid moves less than a third of what the plan
    # meant) before it is pushed instead; pushes of it that keep failing as often: it is set aside.
    grasp_retries: int = 2
    # Actions the arm refused or interrupted in a row (each followed by a return home and a fresh look) before
    # the loop ends `failed`; an e-stop, a fault or a motion timeout ends it at once.
    max_failed_actions: int = 3
    # The calibrated arm mount (as the arm service's): plans are checked and sent in its base frame.
    base_xyz_m: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_XYZ_M))
    base_rpy_rad: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_RPY_RAD))
    limits: dict = dataclasses.field(default_factory=dict)  # SafetyLimits fields (as the arm service's)
    home_joints_rad: list = dataclasses.field(default_factory=list)  # []: where the arm was at the start
    velocity_scale: float = 1.0  # ArmCommand.max_velocity_scale of the free motions (approach, transfer, home)
    # ... and this fraction of it where the fingers touch or hold a part (descents, lifts, pushes, retreats):
    # a part lifted or pushed fast slips and turns in the fingers and lands centimetres off.
    contact_velocity_scale: float = 0.35
    # After a gripper command: at least gripper_wait_s (the fingers' travel), then until the measured opening
    # moves less than gripper_still_m over 0.1 s (the fingers have stopped, on the part or at the target), for
    # at most gripper_timeout_s more. A fixed wait alone lifts a part the fingers are still closing on when
    # the arm runs late (a loaded host, a slow gripper): it slips, or stays behind.
    gripper_wait_s: float = 0.8
    gripper_still_m: float = 0.0005
    gripper_timeout_s: float = 2.0
    settle_s: float = 0.5  # after coming home, before the scene counts as settled
    motion_timeout_s: float = 60.0  # an action the arm does not report done by then ends the loop
    track_timeout_s: float = 60.0  # waiting for a fresh track after an action
    start_timeout_s: float = 0.0  # 0: wait for the goal, the arm and a track for ever
    stale_after_s: float = 2.0
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        from shared.core.planning import PlannerConfig
        from shared.robot.mount import ArmMount
        from shared.robot.safety import SafetyLimits

        from shared.core.planning import PLANNER_MODES

        if self.mode not in PLANNER_MODES:
            raise ValueError(f"mode must be one of {PLANNER_MODES}, got {self.mode!r}")
        known = {f.name for f in dataclasses.fields(PlannerConfig)}
        unknown = set(self.planning) - known
        if unknown:
            raise ValueError(f"planning: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        self.planner_config().validate()
        SafetyLimits(**self.limits).validate()
        ArmMount(self.base_xyz_m, self.base_rpy_rad)
        if self.home_joints_rad and len(self.home_joints_rad) != 7:
            raise ValueError(f"home_joints_rad: 7 joint angles (rad) or [], got {self.home_joints_rad}")
        if not (0 < self.velocity_scale <= 1 and 0 < self.contact_velocity_scale <= 1):
            raise ValueError(f"velocity_scale and contact_velocity_scale must be in (0, 1], got "
                             f"{self.velocity_scale}, {self.contact_velocity_scale}")
        if self.max_actions < 0 or self.goal_stride < 1:
            raise ValueError("max_actions must be ≥ 0 and goal_stride ≥ 1")
        if self.feature_weight < 0:
            raise ValueError(f"feature_weight must be ≥ 0, got {self.feature_weight}")
        if self.set_aside_after < 0 or self.correction_px <= 0:
            raise ValueError("set_aside_after must be ≥ 0 and correction_px > 0")
        if self.settled_px < 0 or self.settled_move_m <= 0 or self.settled_contact_m < 0:
            raise ValueError("settled_px must be ≥ 0 (0: off), settled_move_m > 0 and settled_contact_m ≥ 0")
        if self.gripper_wait_s < 0 or self.gripper_still_m <= 0 or self.gripper_timeout_s < 0:
            raise ValueError("gripper_wait_s and gripper_timeout_s must be ≥ 0, gripper_still_m > 0")
        if self.grasp_retries < 1 or self.max_failed_actions < 1:
            raise ValueError("grasp_retries and max_failed_actions must be ≥ 1")
        if self.refine_goal_camera and not self.cameras:
            raise ValueError("refine_goal_camera needs the rig's `cameras`")
        if self.objective not in ("keypoints", "region"):
            raise ValueError(f"objective must be keypoints or region, got {self.objective!r}")
        if self.objective == "region" and self.mode != "push":
            raise ValueError("objective region (granular material) is reached by pushing: set mode: push")
        if self.dynamics not in ("rigid", "learned"):
            raise ValueError(f"dynamics must be rigid or learned, got {self.dynamics!r}")
        if self.dynamics == "learned" and not self.dynamics_checkpoint:
            raise ValueError("dynamics learned needs dynamics_checkpoint: the dynamics.pt of d3f train-dynamics")

    def planner_config(self):
        from shared.core.planning import PlannerConfig

        return PlannerConfig(**{**self.planning, "mode": self.mode})


class LoopIO(Protocol):
    """What the loop needs from the world (the service implements it over the bus)."""

    def now_ns(self) -> int: ...  # the clock every stamp of the loop is on (ns since the epoch)

    def sleep(self, seconds: float) -> None: ...  # let the world go on (the bus: wait; a simulator: step it)

    def send(self, cmd: ArmCommand) -> None: ...

    def arm_state(self) -> ArmState | None: ...

    def arm_errors_since(self, stamp_ns: int) -> list[ErrorReport]: ...

    def track_after(self, stamp_ns: int, timeout_s: float) -> Track | None: ...

    def goal(self) -> Goal | None: ...

    def frame_set(self, cameras: list, timeout_s: float) -> list[RgbdFrame] | None: ...

    def publish_plan(self, plan: Plan) -> None: ...

    def publish_status(self, status: LoopStatus) -> None: ...

    def report_error(self, message: str) -> None: ...


class LoopStopped(Exception):
    """The service is stopping."""


class ActionFailed(Exception):
    """The arm did not carry out a command of an action. `retry`: it refused or interrupted the command (the
    loop goes home and looks again); otherwise (an e-stop, a fault, a timeout) the loop ends."""

    def __init__(self, message: str, retry: bool = False):
        super().__init__(message)
        self.retry = retry


@dataclasses.dataclass
class Step:
    """One arm command of an action: kind "pose" (TCP pose (4, 4) in the arm base frame), "gripper"
    (opening m) or "joints" (7,) rad; `contact`: a motion near or with the part, at contact_velocity_scale."""

    kind: str
    label: str
    pose: np.ndarray | None = None
    opening_m: float = 0.0
    joints: np.ndarray | None = None
    contact: bool = False


class GoalModel:
    """A goal's descriptors, computed once per goal: the feature map (h, w, C) of the image."""

    def __init__(self, cfg: PlannerServiceConfig, goal: Goal, backend=None):
        self.goal = goal
        self.registration, self.feature_weight = cfg.registration, cfg.feature_weight
        self.objective = cfg.objective
        self.turn = backend.turned if backend is not None and cfg.turn_descriptors else None
        # The goal camera the cost uses: as given, until refine_camera corrects it.
        self.intrinsics = np.asarray(goal.intrinsics, np.float64)
        self.world_to_camera = np.asarray(goal.world_to_camera, np.float64)
        image = np.asarray(goal.image)
        if backend is not None:
            self.feats = np.asarray(backend.extract(image).feats, np.float32)
        else:
            import cv2

            h, w = max(1, image.shape[0] // cfg.goal_stride), max(1, image.shape[1] // cfg.goal_stride)
            self.feats = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        is_dino = isinstance(cfg.features, dict) and cfg.features.get("type") == "dinov2"
        self.s = cfg.s if cfg.s > 0 else (0.5 if is_dino else 30.0)
        self._assoc_key, self._assoc = None, {}
        self.registrations: dict = {}

    def refine_camera(self, frames: list[RgbdFrame], mu: float, object_xy: np.ndarray | None):
        """Correct the goal camera against the static scene of one frame set (its table, away from the goal's
        instance masks and from object_xy (m, 2) world, where objects stand now). Returns the
        CameraRefinement (accepted or not)."""
        from shared.core.correspondence import refine_goal_camera
        from shared.core.fusion import DescriptorField, View

        views = [View(f.depth_m(), f.intrinsics, f.world_to_camera, np.asarray(f.color), camera_id=f.camera_id)
                 for f in frames]
        g = self.goal
        exclude = g.label_map > 0 if g.label_map is not None else None
        ref = refine_goal_camera(np.asarray(g.image), DescriptorField(views, mu=mu), self.intrinsics,
                                 self.world_to_camera, exclude, object_xy)
        if ref.accepted:
            self.intrinsics, self.world_to_camera = ref.intrinsics, ref.world_to_camera
        return ref

    def goal_ids(self, track: Track) -> dict | None:
        """{track instance index k: the goal's instance id it is}, or None when the goal has no label_map.
        Producer ids that are the goal's own (the simulator's) are kept; otherwise (a segmenter's ids, which
        also change when the tracker re-initialises) each instance is matched to the goal instance whose mean
        descriptor in the goal image is nearest to its mean keypoint descriptor (one assignment over all,
        made once per keypoint set). An instance left over has no goal."""
        g = self.goal
        if g.label_map is None or track.instance_ids is None:
            return None
        ids = [int(k) for k in track.instance_ids]
        src = [int(x) for x in (track.source_instance_ids if track.source_instance_ids is not None else ids)]
        goal_ids = {int(x) for x in np.unique(g.label_map) if x > 0}
        if all(x in goal_ids for x in src):
            return dict(zip(ids, src))
        if self._assoc_key != track.source_seq:
            self._assoc_key, self._assoc = track.source_seq, self._associate(track, sorted(goal_ids))
        return dict(self._assoc)

    def instance_masks(self, track: Track) -> dict | None:
        """{track instance index k: its goal mask (H, W) bool} (see goal_ids), or None without a label_map."""
        ids = self.goal_ids(track)
        return None if ids is None else {k: self.goal.label_map == gid for k, gid in ids.items()}

    def _associate(self, track: Track, goal_ids: list) -> dict:
        from scipy.optimize import linear_sum_assignment

        from shared.core.correspondence import mask_to_cells

        ks = [int(k) for k in track.instance_ids]
        if not ks or not goal_ids:
            return {}
        feats, inst = np.asarray(track.feats, np.float32), np.asarray(track.instance)
        cost = np.zeros((len(ks), len(goal_ids)))
        for j, gid in enumerate(goal_ids):
            goal_mean = self.feats[mask_to_cells(self.goal.label_map == gid, self.feats.shape[:2])].mean(0)
            for i, k in enumerate(ks):
                cost[i, j] = np.linalg.norm(feats[inst == k].mean(0) - goal_mean)
        rows, cols = linear_sum_assignment(cost)
        return {ks[r]: goal_ids[c] for r, c in zip(rows, cols)}

    def goal_pixels(self, track: Track, priors: dict | None = None):
        """Per keypoint of the track: Eq. 9's goal pixels and confidence (a GoalCorrespondence, in each
        instance's goal mask where it has one), and the registered ones against the goal masks (None when the
        goal has no masks or `registration` is off). priors {instance index: turn (rad)}: what the loop expects
        each instance's registration to turn it by (see register_planar's prior_theta). Keeps the
        registrations ({instance index: Registration}) in `registrations`."""
        from shared.core.correspondence import goal_correspondences, registered_correspondences

        self._check(track)
        feats = np.asarray(track.feats, np.float32)
        masks = self.instance_masks(track)
        eq9 = goal_correspondences(self.feats, feats, self.goal.image.shape[:2], track.instance, masks, self.s)
        reg = None
        if self.registration and masks and any(m.any() for m in masks.values()):
            reg, self.registrations = registered_correspondences(
                track.points, track.instance, masks, self.intrinsics, self.world_to_camera,
                [(feats, self.feats, self.feature_weight, self.turn)], occluders=[self.goal.label_map > 0],
                priors=priors)
        return eq9, reg

    def _check(self, track: Track) -> None:
        if track.feats is None:
            raise ValueError(f"track {track.seq} carries no feats to match against the goal")
        if track.feats.shape[1] != self.feats.shape[-1]:
            raise ValueError(f"track {track.seq}: {track.feats.shape[1]}-channel descriptors, the goal's have "
                             f"{self.feats.shape[-1]}: fusion's and the planner's `features` must match")

    def cost(self, track: Track, priors: dict | None = None):
        """The Eq. 10 cost over the track's keypoints (ReprojectionCost): goal pixels from the registration
        against the goal's instance masks where it has them (and `registration` is on), else Eq. 9. With the
        region objective: every keypoint's distance to the goal's masks taken as one region (RegionCost)."""
        from shared.core.objective import RegionCost, ReprojectionCost

        if self.objective == "region":
            self._check(track)
            if self.goal.label_map is None or not (self.goal.label_map > 0).any():
                raise ValueError("objective region needs the goal's instance masks (its label_map) to know the region")
            return RegionCost(self.goal.label_map > 0, self.intrinsics, self.world_to_camera,
                              np.ones(len(track.points)))
        eq9, reg = self.goal_pixels(track, priors)
        best = reg if reg is not None else eq9
        return ReprojectionCost(self.intrinsics, self.world_to_camera, best.uv, best.confidence,
                                self.goal.image.shape[:2])


def _planar_turn(before: np.ndarray, after: np.ndarray) -> float:
    """The turn (rad, about the vertical) of the rigid planar motion that best carries points before (n, 3) onto
    after (n, 3); 0 for fewer than two points."""
    if len(before) < 2:
        return 0.0
    a, b = before[:, :2] - before[:, :2].mean(0), after[:, :2] - after[:, :2].mean(0)
    return float(math.atan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum()))


def _producer_id(track: Track, k: int) -> int:
    """The producers' id of a track's instance index k (stable across re-initialisations), else k."""
    if track.instance_ids is not None and track.source_instance_ids is not None:
        hit = np.nonzero(np.asarray(track.instance_ids) == k)[0]
        if len(hit):
            return int(track.source_instance_ids[hit[0]])
    return int(k)


def push_model(cfg: PlannerServiceConfig):
    """The MPC's push model for `cfg.dynamics`: None (the planner's rigid default) or the learned GNN."""
    if cfg.dynamics != "learned":
        return None
    from pathlib import Path

    from shared.core.gnn import LearnedPush, load_checkpoint

    path = Path(cfg.dynamics_checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"dynamics_checkpoint {path} does not exist: train it with `d3f train-dynamics "
                                f"--task debris --out {path.parent}` (d3f eval --task debris does when absent)")
    model, meta = load_checkpoint(path)
    log.info("push dynamics: the GNN of %s (trained on %s)", path, meta.get("task", "?"))
    return LearnedPush(model)


class ClosedLoop:
    """The planner's control loop; see the module doc. `run()` until the loop ends or `stop` is set.

    Beyond one plan per look, the loop keeps per instance (by its goal id, or its producer id without goal
    masks) what its actions achieved, judged from the next track: an action that did not move the instance
    (its centroid moved less than a third of what the plan meant) counts against it, and after
    `grasp_retries` such picks it is pushed instead, after as many such pushes it is set aside; an instance
    near its goal whose corrections do not lower its error is set aside too (`set_aside_after`), and one seen at
    its goal is settled (its error no longer counts) until it moves, reads far off or an action lands beside it
    (`settled_px`). An action the
    arm refused or interrupted sends the arm home and counts against its instance the same way; after
    `max_failed_actions` in a row the loop ends `failed`."""

    def __init__(self, cfg: PlannerServiceConfig, io: LoopIO, stop: threading.Event | None = None):
        from shared.core.planning import Planner
        from shared.perception.features import make_feature_backend
        from shared.robot.kinematics import Gen3Kinematics
        from shared.robot.mount import ArmMount
        from shared.robot.safety import SafetyLimits, SafetyMonitor

        self.cfg, self.io = cfg, io
        self.stop = stop or threading.Event()
        self.mount = ArmMount(cfg.base_xyz_m, cfg.base_rpy_rad)
        self.kin = Gen3Kinematics(mount=self.mount)
        self.planner = Planner(self.kin, SafetyMonitor(self.kin, SafetyLimits(**cfg.limits)), cfg.planner_config(),
                               push_model=push_model(cfg))
        self.backend = None if cfg.features == "color" else make_feature_backend(cfg.features)
        self.home: np.ndarray | None = np.asarray(cfg.home_joints_rad, float) if cfg.home_joints_rad else None
        self.model: GoalModel | None = None  # the goal's model, once the goal is there
        self.executed = 0  # actions carried out, or attempted and refused
        self.max_actions = cfg.max_actions
        self.status = LoopStatus(rig=cfg.rig, state="waiting")
        self._seq = self._cmd_seq = 0
        self.set_aside: set[int] = set()  # instances left where they are (goal or producer ids)
        self.push_only: set[int] = set()  # instances whose picks do not move them
        self.settled: dict[int, np.ndarray] = {}  # instances seen at their goal → their centroid then (m)
        self._stalls: dict[int, int] = {}
        self._misses: dict[int, int] = {}  # actions that did not move an instance, since its last change of action
        self._failed_in_a_row = 0
        self._last_action: dict | None = None  # what the last action meant to do, judged on the next track
        self._turns: dict[int, float] = {}  # per instance, the turn (rad) its last registration found

    # -- reporting -------------------------------------------------------------------------------------------
    def _report(self, state: str, reason: str = "", cost: float | None = None) -> LoopStatus:
        self._seq += 1
        c = self.status.cost_px2 if cost is None else float(cost)
        self.status = LoopStatus(rig=self.cfg.rig, seq=self._seq, stamp_ns=self.io.now_ns(), state=state,
                                 actions_executed=self.executed, max_actions=self.max_actions, cost_px2=c,
                                 rms_px=float(np.sqrt(max(c, 0.0))), reason=reason[:4000],
                                 set_aside=np.array(sorted(self.set_aside), np.int64))
        log.info("loop %s (%d/%d actions, RMS %.1f px)%s", state, self.executed, self.max_actions,
                 self.status.rms_px, f": {reason}" if reason else "")
        self.io.publish_status(self.status)
        return self.status

    # -- waiting ---------------------------------------------------------------------------------------------
    def _wait(self, what: str, get, timeout_s: float):
        deadline = None if timeout_s <= 0 else time.monotonic() + timeout_s
        while not self.stop.is_set():
            value = get()
            if value is not None:
                return value
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"no {what} within {timeout_s:.0f} s")
            self.stop.wait(0.05)
        raise LoopStopped()

    def _sleep(self, seconds: float) -> None:
        self.io.sleep(seconds)
        if self.stop.is_set():
            raise LoopStopped()

    # -- actions ---------------------------------------------------------------------------------------------
    def action_steps(self, plan) -> list[Step]:
        """The first action of a PlanResult as arm commands (poses in the base frame)."""
        from shared.core.planning import ACTION_PICK_PLACE, decode_action
        from shared.robot.primitives import CLOSED_M, OPEN_M

        _, first, second = decode_action(plan.next_action, self.mount)
        base = self.mount.to_base
        if plan.action_type == ACTION_PICK_PLACE:
            lift = float(plan.lifts[0]) if len(plan.lifts) else None  # as high as the planner checked
            poses = self.planner.pick_place_poses(first, second, lift)
            pre, grasp, lift, pre_place, place, retreat = poses[:6]
            # Only as wide as the planner checked the fingers clear the neighbours at.
            opening = float(plan.openings[0]) if len(plan.openings) and plan.openings[0] > 0 else OPEN_M
            steps = [Step("gripper", "open", opening_m=opening), Step("pose", "approach", base(pre)),
                     Step("pose", "descend", base(grasp), contact=True),
                     Step("gripper", "close", opening_m=CLOSED_M), Step("pose", "lift", base(lift), contact=True),
                     Step("pose", "move", base(pre_place)),
                     Step("pose", "descend_place", base(place), contact=True),
                     Step("gripper", "release", opening_m=opening),
                     Step("pose", "retreat", base(retreat), contact=True)]
            if len(poses) > 6:  # after standing an instance up: the wrist turned back in joint space (a line
                # that turns the wrist by 90° runs slowly near the wrist's singularity), as the planner checked it
                sols = plan.joint_solutions[0] if plan.joint_solutions else []
                steps.append(Step("joints", "wrist back", joints=np.asarray(sols[6], float)) if len(sols) > 6
                             else Step("pose", "wrist back", base(poses[6])))
        else:
            approach, start, end, retreat = self.planner.push_poses(first, second)
            steps = [Step("gripper", "close", opening_m=CLOSED_M), Step("pose", "approach", base(approach)),
                     Step("pose", "descend", base(start), contact=True), Step("pose", "push", base(end), contact=True),
                     Step("pose", "retreat", base(retreat), contact=True)]
        return steps + [Step("joints", "home", joints=self.home.copy())]

    def _command(self, step: Step) -> ArmCommand:
        self._cmd_seq += 1
        scale = self.cfg.velocity_scale * (self.cfg.contact_velocity_scale if step.contact else 1.0)
        kw = dict(rig=self.cfg.rig, seq=self._cmd_seq, stamp_ns=self.io.now_ns(), arm_id=self.cfg.arm_id,
                  source=f"planner: action {self.executed + 1} {step.label}", max_velocity_scale=scale)
        if step.kind == "pose":
            return ArmCommand(kind="cartesian_pose", pose=np.asarray(step.pose, np.float64), **kw)
        if step.kind == "joints":
            return ArmCommand(kind="joint_position", joint_positions=np.asarray(step.joints, np.float64), **kw)
        return ArmCommand(kind="gripper", gripper_opening_m=float(step.opening_m), **kw)

    def _refused(self, step: Step, sent_ns: int) -> None:
        # Refused, interrupted, or dropped as stale (clocks apart, a slow link): either way not carried out.
        refused = [e for e in self.io.arm_errors_since(sent_ns)
                   if any(w in e.message for w in ("refused", "interrupted", "dropped"))]
        if refused:
            raise ActionFailed(f"{step.label}: the arm did not carry it out: {refused[0].message}", retry=True)

    def execute(self, step: Step) -> None:
        """Send one command and wait until the arm has carried it out; raises ActionFailed."""
        before = self._wait("arm state", self.io.arm_state, self.cfg.motion_timeout_s)
        cmd = self._command(step)
        sent_ns = cmd.stamp_ns
        self.io.send(cmd)
        if step.kind == "gripper":  # the arm reports no completion for it: the fingers are watched
            self._gripper_stopped(step, sent_ns)
            return
        deadline = time.monotonic() + self.cfg.motion_timeout_s
        while True:
            if self.stop.is_set():
                raise LoopStopped()
            s = self.io.arm_state()  # an e-stop first: the refusals it causes must not read as retryable
            if s is not None and (s.estop or s.mode in ("estop", "fault")):
                raise ActionFailed(f"{step.label}: the arm is in {s.mode} (e-stop)")
            self._refused(step, sent_ns)
            if s is not None and s.commands_executed > before.commands_executed and s.mode != "moving":
                return
            if time.monotonic() > deadline:
                raise ActionFailed(f"{step.label}: not executed within {self.cfg.motion_timeout_s:g} s")
            self.stop.wait(0.02)

    def _gripper_stopped(self, step: Step, sent_ns: int) -> None:
        """Wait gripper_wait_s, then until the measured opening moves less than gripper_still_m over 0.1 s (at
        most gripper_timeout_s more; the first look 0.1 s before the wait ends); raises ActionFailed on an
        e-stop or a refusal of the command."""
        cfg, poll_s = self.cfg, 0.1
        self._sleep(max(0.0, cfg.gripper_wait_s - poll_s))
        last, waited = None, 0.0
        while True:
            s = self.io.arm_state()
            if s is not None and (s.estop or s.mode in ("estop", "fault")):
                raise ActionFailed(f"{step.label}: the arm is in {s.mode} (e-stop)")
            self._refused(step, sent_ns)
            if s is None or not s.gripper_known:  # nothing reports the fingers: the fixed wait is all there is
                if last is None:
                    self._sleep(min(poll_s, cfg.gripper_wait_s))
                return
            opening = float(s.gripper_opening_m)
            if last is not None and abs(opening - last) <= cfg.gripper_still_m:
                if waited > poll_s + 1e-9:
                    log.info("%s: the fingers stopped at %.1f mm, %.1f s after the wait", step.label,
                             1000 * opening, waited - poll_s)
                return
            if waited >= cfg.gripper_timeout_s + poll_s - 1e-9:
                log.warning("%s: the fingers still move (%.1f mm) %.1f s after the command", step.label,
                            1000 * opening, max(0.0, cfg.gripper_wait_s - poll_s) + waited)
                return
            last = opening
            self._sleep(poll_s)
            waited += poll_s

    # -- the loop --------------------------------------------------------------------------------------------
    def run(self) -> LoopStatus:
        try:
            return self._run()
        except LoopStopped:
            return self.status

    def _run(self) -> LoopStatus:
        from shared.core.planning import decode_action

        cfg = self.cfg
        self._report("waiting", "for the goal, the arm state and a track")
        goal = self._wait("goal", self.io.goal, cfg.start_timeout_s)
        model = self.model = GoalModel(cfg, goal, self.backend)
        state = self._wait("arm state", self.io.arm_state, cfg.start_timeout_s)
        if self.home is None:
            self.home = np.asarray(state.joint_positions, float).copy()
        if not self.max_actions:
            self.max_actions = 6 if cfg.mode == "push" else 2 * max(1, len(goal.labels)) + 2
        ready_ns = 0  # any track will do for the first look
        first = True
        while True:
            try:
                track = self._wait("fresh track", lambda: self.io.track_after(ready_ns, 0.2),
                                   cfg.start_timeout_s if first else cfg.track_timeout_s)
            except TimeoutError as exc:
                return self._report("failed", str(exc))
            if first and cfg.refine_goal_camera:
                self._refine_camera(model, track)
            first = False
            self._report("planning", f"from track {track.seq} (keypoints {track.source_seq})")
            try:
                ident = self._identities(track)
                cost = model.cost(track, self._turn_priors(track, ident))
                self._turns = {ident[int(k)]: r.theta for k, r in model.registrations.items() if int(k) in ident}
                per = cost.instance_costs(track.points, track.instance)
                self._log_track(track, cost, per)
                acted = self._last_action["id"] if self._last_action is not None else None
                self._judge_last_action(track, per, ident)
                self._update_settled(track, per, ident, acted)
                cost = self._without_set_aside(track, cost, ident)
                q = self.io.arm_state().joint_positions
                push_only = {k for k, x in ident.items() if x in self.push_only}
                plan = self.planner.plan(track.points, track.instance, cost, q, push_only=push_only)
            except ValueError as exc:  # this track cannot be planned from: wait for the next one
                self.io.report_error(f"track {track.seq}: {exc}")
                ready_ns = track.stamp_ns + 1
                continue
            self.io.publish_plan(plan.to_message(cfg.rig, self._seq, self.io.now_ns()))
            if plan.status == "done":
                aside = f"; left where they are: instances {sorted(self.set_aside)}" if self.set_aside else ""
                if self.settled:  # their error no longer counts in the plan's RMS: say so, with what they read
                    settled = sorted((x, k) for k, x in ident.items() if x in self.settled and k in per)
                    aside += "; settled at their goal earlier: " + ", ".join(
                        f"instance {x} ({np.sqrt(per[k][0]):.1f} px now)" for x, k in settled)
                return self._report("done", (plan.reason or "goal reached") + aside, plan.cost)
            if plan.status != "action":
                return self._report("refused", plan.reason, plan.cost)
            if self.executed >= self.max_actions:
                return self._report("limit", f"{self.max_actions} actions executed", plan.cost)
            self._report("executing", f"action {self.executed + 1}: {plan.action_type}", plan.cost)
            k = decode_action(plan.next_action, self.mount)[0]
            sel = np.asarray(track.instance) == k
            now = np.asarray(track.points, float)[sel]
            predicted = np.asarray(plan.predicted_points[0], float) if len(plan.predicted_points) else None
            meant = predicted[sel] if predicted is not None and predicted.shape == track.points.shape else now
            self._last_action = dict(id=ident.get(int(k), int(k)), type=plan.action_type, failed=False,
                                     rms_px=float(np.sqrt(per.get(k, (0.0, 0.0))[0])),
                                     centroid=now.mean(0) if len(now) else np.zeros(3),
                                     meant_m=float(np.linalg.norm(meant.mean(0) - now.mean(0))) if len(now) else 0.0,
                                     turn=_planar_turn(now, meant))
            try:
                for step in self.action_steps(plan):
                    self.execute(step)
                self._failed_in_a_row = 0
            except ActionFailed as exc:
                self._home_quietly()
                self._failed_in_a_row += 1
                if not exc.retry or self._failed_in_a_row >= cfg.max_failed_actions:
                    return self._report("failed", str(exc), plan.cost)
                self._last_action["failed"] = True
                self.io.report_error(f"action {self.executed + 1} not carried out ({exc}); looking again")
            self.executed += 1  # attempted actions count against the budget too
            self._sleep(cfg.settle_s)
            ready_ns = self.io.now_ns()

    def _turn_priors(self, track: Track, ident: dict) -> dict:
        """{instance index: the turn its registration should find}: the last registration's, less the turn the
        last action meant to give the instance it acted on when that instance moved (so the registration does
        not flip between poses its silhouette cannot tell apart as the keypoints are found afresh)."""
        last = self._last_action
        out = {}
        for k, x in ident.items():
            if x not in self._turns:
                continue
            turn = 0.0
            if last is not None and last["id"] == x and not last["failed"]:
                now = np.asarray(track.points, float)[np.asarray(track.instance) == k]
                moved = float(np.linalg.norm(now.mean(0) - last["centroid"])) if len(now) else 0.0
                if moved >= last["meant_m"] / 3:
                    turn = last["turn"]
            out[k] = float(math.remainder(self._turns[x] - turn, 2 * math.pi))
        return out

    def _identities(self, track: Track) -> dict:
        """{track instance index k: the id the loop knows it by}: its goal id, else its producer id."""
        goal_ids = self.model.goal_ids(track) or {}
        return {int(k): goal_ids.get(int(k), _producer_id(track, int(k))) for k in np.unique(track.instance)}

    def _log_track(self, track: Track, cost, per: dict) -> None:
        moved = {}  # how far the tracker carried each instance's centroid since its keypoints (mm)
        for k, t in zip(track.instance_ids if track.instance_ids is not None else [], track.transforms):
            now = np.asarray(track.points, float)[track.instance == k]
            start = (now - t[:3, 3]) @ t[:3, :3]
            moved[int(k)] = 1000 * float(np.linalg.norm(now.mean(0) - start.mean(0))) if len(now) else 0.0
        log.info("track %d (keypoints %d): per instance RMS px (keypoints, confidence, mm tracked since the "
                 "keypoints): %s", track.seq, track.source_seq, ", ".join(
                     f"{int(k)}: {np.sqrt(c):.1f} ({int((track.instance == k).sum())}, "
                     f"{float(np.mean(cost.weights[track.instance == k])):.2f}, "
                     f"{moved.get(int(k), float('nan')):.0f})" for k, (c, _) in per.items()))

    def _judge_last_action(self, track: Track, per: dict, ident: dict) -> None:
        """Count the last action against its instance when it did not move it (a failed pick becomes pushes,
        failed pushes set it aside), or when, as a correction near the goal, it did not lower its error by a
        fifth (set_aside_after such corrections set it aside)."""
        from shared.core.planning import ACTION_PICK_PLACE

        last, self._last_action = self._last_action, None
        if last is None:
            return
        src = last["id"]
        by_id = {x: k for k, x in ident.items()}
        if src not in by_id:
            return  # not in this track (lost): nothing to judge it by
        k = by_id[src]
        now = np.asarray(track.points, float)[np.asarray(track.instance) == k]
        moved = float(np.linalg.norm(now.mean(0) - last["centroid"])) if len(now) else 0.0
        if last["failed"] or (last["meant_m"] > 0.02 and moved < last["meant_m"] / 3):
            self._misses[src] = self._misses.get(src, 0) + 1
            log.info("instance %d: the %s %s (moved %.0f of %.0f mm), %d in a row", src,
                     "pick" if last["type"] == ACTION_PICK_PLACE else "push",
                     "was not carried out" if last["failed"] else "did not move it", 1000 * moved,
                     1000 * last["meant_m"], self._misses[src])
            if self._misses[src] >= self.cfg.grasp_retries:
                self._misses[src] = 0
                if last["type"] == ACTION_PICK_PLACE and src not in self.push_only:
                    self.push_only.add(src)
                    log.info("instance %d: its picks do not move it; pushing it instead", src)
                elif src not in self.set_aside:
                    self.set_aside.add(src)
                    log.info("instance %d left where it is: nothing the planner does moves it", src)
            return
        self._misses[src] = 0
        rms_now = float(np.sqrt(per.get(k, (0.0, 0.0))[0]))
        if self.cfg.set_aside_after > 0 and max(last["rms_px"], rms_now) <= self.cfg.correction_px and \
                rms_now > 0.8 * last["rms_px"]:
            self._stalls[src] = self._stalls.get(src, 0) + 1
            if self._stalls[src] >= self.cfg.set_aside_after and src not in self.set_aside:
                self.set_aside.add(src)
                log.info("instance %d left where it is: %d corrections did not lower its error (%.1f px)",
                         src, self._stalls[src], rms_now)

    def _update_settled(self, track: Track, per: dict, ident: dict, acted: int | None) -> None:
        """Settle the instances at their goal now; unsettle the ones that moved, read above settled_px, or
        that the last action (on instance `acted`, by its id) may have touched (see
        PlannerServiceConfig.settled_px)."""
        cfg = self.cfg
        if cfg.settled_px <= 0:
            return
        tol = self.planner.cfg.tolerance_px
        points, inst = np.asarray(track.points, float), np.asarray(track.instance)
        by_id = {x: k for k, x in ident.items()}
        near = points[inst == by_id[acted], :2] if acted in by_id else np.zeros((0, 2))
        for k, x in ident.items():
            sel = inst == k
            if not sel.any() or k not in per:
                continue
            centroid = points[sel].mean(0)
            rms = float(np.sqrt(per[k][0]))
            if x in self.settled:
                moved = float(np.linalg.norm(centroid[:2] - self.settled[x][:2]))
                touched = x == acted or (len(near) > 0 and float(np.min(np.linalg.norm(
                    points[sel, None, :2] - near[None], axis=-1))) <= cfg.settled_contact_m)
                if moved > cfg.settled_move_m or rms > cfg.settled_px or touched:
                    del self.settled[x]
                    log.info("instance %d no longer settled: %s", x, f"moved {1000 * moved:.0f} mm"
                             if moved > cfg.settled_move_m else f"its error reads {rms:.1f} px"
                             if rms > cfg.settled_px else "the last action may have touched it")
                    continue
            if x not in self.settled and rms <= tol and per[k][1] > 0:
                self.settled[x] = centroid
                log.info("instance %d settled at its goal (%.1f px)", x, rms)

    def _without_set_aside(self, track: Track, cost, ident: dict):
        """The cost with the instances set aside, and those settled at their goal, weighing nothing."""
        quiet = self.set_aside | set(self.settled)
        if not quiet:
            return cost
        weights = np.array(cost.weights, np.float64, copy=True)
        for k, x in ident.items():
            if x in quiet:
                weights[np.asarray(track.instance) == k] = 0.0
        return cost.with_weights(weights)
    def _refine_camera(self, model: GoalModel, track: Track) -> None:
        """Once per goal, before the first plan (the arm at home, the objects at rest): the goal camera
        corrected against one frame set; without frames, or a correction out of bounds, it stays as given."""
        frames = self.io.frame_set(list(self.cfg.cameras), self.cfg.frames_timeout_s)
        if not frames:
            log.warning("goal camera used as given: no frame set of cameras %s within %.0f s", self.cfg.cameras,
                        self.cfg.frames_timeout_s)
            return
        ref = model.refine_camera(frames, self.cfg.mu, np.asarray(track.points)[:, :2])
        rot_deg, shift_mm = np.degrees(np.linalg.norm(ref.params[:3])), 1000 * np.linalg.norm(ref.params[3:6])
        log.info("goal camera %s: %.2f°, %.1f mm, focal ×%.3f (photometric cost %.4f → %.4f, %d table points)",
                 "refined" if ref.accepted else "used as given (correction refused)", rot_deg, shift_mm,
                 float(np.exp(ref.params[6])), ref.cost_before, ref.cost_after, ref.points)

    def _home_quietly(self) -> None:
        try:
            self.execute(Step("joints", "home after failure", joints=self.home.copy()))
        except (ActionFailed, LoopStopped) as exc:
            log.warning("could not return home: %s", exc)
