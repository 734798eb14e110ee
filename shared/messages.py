"""Typed messages carried between D³Fields services.

Every message has a header (`schema` version, `rig`, `seq`, `stamp_ns` = capture time in ns since the Unix
epoch) and a payload of scalar fields and numpy arrays. Field specifications live next to the class so the
codec (`shared.codec`) can validate a decoded message before any service sees it.

Frames: `world_to_camera` matrices map world points into the camera frame (x right, y down, z forward,
OpenCV convention). Intrinsics are 3×3 pinhole matrices in pixels, the centre of pixel column i / row j at
(u, v) = (i, j).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

SCHEMA_VERSION = 1

# Largest array any message may carry (elements) and largest single dimension. A 4K RGB image is 25 M
# elements; a 1024-channel feature map at 1/10 of 1080p is 22 M.
MAX_ARRAY_ELEMENTS = 64_000_000
MAX_DIMENSION = 16_384


class MessageError(ValueError):
    """A payload that is not a valid message; `field` names what is wrong."""

    def __init__(self, field_name: str, reason: str):
        self.field = field_name
        self.reason = reason
        super().__init__(f"{field_name}: {reason}")


@dataclass(frozen=True)
class ArraySpec:
    """What an array field may hold.

    shape: one entry per axis; an int fixes that axis, None leaves it free (within MAX_DIMENSION).
    dtypes: allowed numpy dtype names. finite: reject NaN/inf for float arrays.
    """

    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...]
    finite: bool = True
    optional: bool = False


def array_field(spec: ArraySpec, default: Any = dataclasses.MISSING):
    if spec.optional and default is dataclasses.MISSING:
        default = None
    return field(default=default, metadata={"array": spec})


FLOATS = ("float32", "float64")
FEATURE_DTYPES = ("float32", "float16")


@dataclass
class Message:
    """Header common to every message."""

    TYPE: ClassVar[str] = "message"
    rig: str = "default"
    seq: int = 0
    stamp_ns: int = 0

    def validate(self) -> None:
        """Cross-field checks beyond what the field specs say; raises MessageError."""

    @classmethod
    def array_specs(cls) -> dict[str, ArraySpec]:
        return {f.name: f.metadata["array"] for f in dataclasses.fields(cls) if "array" in f.metadata}

    @classmethod
    def scalar_fields(cls) -> dict[str, Any]:
        return {f.name: f.type for f in dataclasses.fields(cls) if "array" not in f.metadata}


@dataclass
class RgbdFrame(Message):
    """One RGB-D capture.

    color: (H, W, 3) uint8, RGB order. depth: (H, W) float32 metres, or uint16 raw units where
    `depth_scale_m` gives metres per unit (1e-3 for millimetres); 0 means no depth.
    intrinsics: (3, 3) pixels. world_to_camera: (4, 4) rigid transform, world → camera.
    """

    TYPE: ClassVar[str] = "rgbd_frame"
    camera_id: str = ""
    color: np.ndarray = array_field(ArraySpec(("uint8",), (None, None, 3)), None)
    depth: np.ndarray = array_field(ArraySpec(("float32", "uint16"), (None, None)), None)
    depth_scale_m: float = 1.0
    intrinsics: np.ndarray = array_field(ArraySpec(FLOATS, (3, 3)), None)
    world_to_camera: np.ndarray = array_field(ArraySpec(FLOATS, (4, 4)), None)

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32 (H, W); 0 where there is none."""
        if self.depth.dtype == np.uint16:
            return self.depth.astype(np.float32) * np.float32(self.depth_scale_m)
        return np.asarray(self.depth, dtype=np.float32)

    def validate(self) -> None:
        _check_camera_id(self.camera_id)
        _check_not_empty("color", self.color)
        if self.color.shape[:2] != self.depth.shape:
            raise MessageError("depth", f"shape {self.depth.shape} differs from color {self.color.shape[:2]}")
        if not (np.isfinite(self.depth_scale_m) and self.depth_scale_m > 0):
            raise MessageError("depth_scale_m", f"must be positive and finite, got {self.depth_scale_m}")
        if self.depth.dtype == np.float32 and (self.depth < 0).any():
            raise MessageError("depth", "negative depth values")
        _check_pinhole("intrinsics", self.intrinsics, self.color.shape[:2])
        _check_rigid("world_to_camera", self.world_to_camera)


@dataclass
class FeatureMap(Message):
    """Dense descriptors of one image: feats (h, w, C); `scale` = image pixels per map cell."""

    TYPE: ClassVar[str] = "feature_map"
    camera_id: str = ""
    frame_seq: int = 0
    backend: str = ""
    scale: float = 1.0
    feats: np.ndarray = array_field(ArraySpec(FEATURE_DTYPES, (None, None, None)), None)

    def validate(self) -> None:
        _check_camera_id(self.camera_id)
        _check_not_empty("feats", self.feats)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise MessageError("scale", f"must be positive, got {self.scale}")


@dataclass
class InstanceMasks(Message):
    """Instance segmentation of one image.

    Either `label_map` (H, W) with 0 = background and every other value one of `instance_ids`, or `probs`
    (M+1, H, W) float with channel 0 = background and channel k the instance `instance_ids[k-1]`.
    `labels`/`scores`/`instance_ids` describe the M instances, one entry each; ids are unique positive
    integers chosen by the producer (stable over time when it tracks identities), not necessarily 1..M.
    """

    TYPE: ClassVar[str] = "instance_masks"
    camera_id: str = ""
    frame_seq: int = 0
    backend: str = ""
    labels: list = field(default_factory=list)
    label_map: np.ndarray | None = array_field(ArraySpec(("int32", "uint8", "uint16"), (None, None), optional=True))
    probs: np.ndarray | None = array_field(ArraySpec(FEATURE_DTYPES, (None, None, None), optional=True))
    scores: np.ndarray = array_field(ArraySpec(("float32",), (None,)), None)
    instance_ids: np.ndarray = array_field(ArraySpec(("int32",), (None,)), None)

    def validate(self) -> None:
        if (self.label_map is None) == (self.probs is None):
            raise MessageError("label_map", "exactly one of label_map and probs must be given")
        _check_camera_id(self.camera_id)
        m = len(self.labels)
        if self.scores.shape != (m,) or self.instance_ids.shape != (m,):
            raise MessageError("scores", f"scores/instance_ids must have one entry per label ({m})")
        ids = self.instance_ids
        if m and int(ids.min()) <= 0:
            raise MessageError("instance_ids", f"must be positive (0 is the background), got {ids.tolist()[:8]}")
        if len(np.unique(ids)) != m:
            raise MessageError("instance_ids", f"must be unique, got {ids.tolist()[:16]}")
        if self.probs is not None:
            _check_not_empty("probs", self.probs)
            if self.probs.shape[0] != m + 1:
                raise MessageError("probs", f"expected {m + 1} channels (background + {m}), "
                                            f"got {self.probs.shape[0]}")
        else:
            _check_not_empty("label_map", self.label_map)
            # A label no instance describes would be an instance without a name, and a consumer sizing a
            # table by the largest label would let one pixel decide how much memory it takes.
            unknown = ~np.isin(self.label_map, np.concatenate([np.zeros(1, ids.dtype), ids]))
            if unknown.any():
                bad = np.unique(self.label_map[unknown])
                raise MessageError("label_map", f"labels without an instance: {bad.tolist()[:8]}"
                                                f"{' …' if len(bad) > 8 else ''} (instance_ids {ids.tolist()[:16]})")


@dataclass
class KeypointSet(Message):
    """Keypoints in the world frame: points (N, 3) metres, instance (N,) instance index k = 1..M (its name
    `labels[k-1]`), optional feats (N, C), and optionally `instance_ids` (M,): the producers' id of each
    index (InstanceMasks.instance_ids), so identities survive the dense re-indexing."""

    TYPE: ClassVar[str] = "keypoint_set"
    labels: list = field(default_factory=list)
    points: np.ndarray = array_field(ArraySpec(FLOATS, (None, 3)), None)
    instance: np.ndarray = array_field(ArraySpec(("int32",), (None,)), None)
    feats: np.ndarray | None = array_field(ArraySpec(FEATURE_DTYPES, (None, None), optional=True))
    instance_ids: np.ndarray | None = array_field(ArraySpec(("int32",), (None,), optional=True))

    def validate(self) -> None:
        n = self.points.shape[0]
        if self.instance.shape != (n,):
            raise MessageError("instance", f"expected ({n},), got {self.instance.shape}")
        if self.feats is not None and self.feats.shape[0] != n:
            raise MessageError("feats", f"expected {n} rows, got {self.feats.shape[0]}")
        if self.instance_ids is not None:
            m = len(self.labels)
            if self.instance_ids.shape != (m,):
                raise MessageError("instance_ids", f"expected one id per label ({m}), got {self.instance_ids.shape}")
            if n and (int(self.instance.min()) < 1 or int(self.instance.max()) > m):
                raise MessageError("instance", f"indices must lie in 1..{m} (one per instance_ids entry)")


@dataclass
class Track(Message):
    """Tracked keypoints: points (N, 3) world metres now; per-instance world poses (M, 4, 4) relative to start
    (x_now = T x_start, rigid). Optionally `instance_ids` (M,): the instance label of each row of `transforms`
    (shared.core.tracking.TrackResult.instance_ids), and `displacements` (N, 3) metres: each point's offset
    from its instance's rigid motion (the non-rigid mode)."""

    TYPE: ClassVar[str] = "track"
    source_seq: int = 0
    loss: float = 0.0
    points: np.ndarray = array_field(ArraySpec(FLOATS, (None, 3)), None)
    instance: np.ndarray = array_field(ArraySpec(("int32",), (None,)), None)
    transforms: np.ndarray = array_field(ArraySpec(FLOATS, (None, 4, 4)), None)
    instance_ids: np.ndarray | None = array_field(ArraySpec(("int32",), (None,), optional=True))
    displacements: np.ndarray | None = array_field(ArraySpec(FLOATS, (None, 3), optional=True))
    # The reference descriptors (N, C) of the tracked points (the KeypointSet the track started from), so
    # that a consumer can match them against a goal without the original set.
    feats: np.ndarray | None = array_field(ArraySpec(FEATURE_DTYPES, (None, None), optional=True))
    # The producers' id (InstanceMasks.instance_ids) of each row of `transforms` (M,), when known.
    source_instance_ids: np.ndarray | None = array_field(ArraySpec(("int32",), (None,), optional=True))

    def validate(self) -> None:
        if self.instance.shape != (self.points.shape[0],):
            raise MessageError("instance", "one instance index per point required")
        for k, mat in enumerate(self.transforms):
            _check_rigid(f"transforms[{k}]", mat)
        if self.instance_ids is not None:
            if self.instance_ids.shape != (self.transforms.shape[0],):
                raise MessageError("instance_ids", f"one label per transform: expected ({self.transforms.shape[0]},), "
                                                   f"got {self.instance_ids.shape}")
            if len(np.unique(self.instance_ids)) != len(self.instance_ids):
                raise MessageError("instance_ids", "labels must be unique")
            if not np.isin(self.instance, self.instance_ids).all():
                raise MessageError("instance", "every point's instance must have a transform in instance_ids")
        if self.displacements is not None and self.displacements.shape != self.points.shape:
            raise MessageError("displacements", f"expected {self.points.shape}, got {self.displacements.shape}")
        if self.feats is not None and self.feats.shape[0] != self.points.shape[0]:
            raise MessageError("feats", f"expected {self.points.shape[0]} rows, got {self.feats.shape[0]}")
        if self.source_instance_ids is not None and self.source_instance_ids.shape != (self.transforms.shape[0],):
            raise MessageError("source_instance_ids", f"one id per transform: expected "
                                                      f"({self.transforms.shape[0]},), got "
                                                      f"{self.source_instance_ids.shape}")


@dataclass
class Goal(Message):
    """A goal image seen from a reference camera with approximate intrinsics and world→camera extrinsics.
    Optionally `label_map` (H, W): the goal image's instance segmentation (0 = background, else the ids the
    mask producers use, InstanceMasks.instance_ids), restricting each keypoint's goal match to its instance."""

    TYPE: ClassVar[str] = "goal"
    camera_id: str = "reference"
    labels: list = field(default_factory=list)
    image: np.ndarray = array_field(ArraySpec(("uint8",), (None, None, 3)), None)
    intrinsics: np.ndarray = array_field(ArraySpec(FLOATS, (3, 3)), None)
    world_to_camera: np.ndarray = array_field(ArraySpec(FLOATS, (4, 4)), None)
    label_map: np.ndarray | None = array_field(ArraySpec(("int32",), (None, None), optional=True))

    def validate(self) -> None:
        _check_camera_id(self.camera_id)
        _check_not_empty("image", self.image)
        if self.label_map is not None and self.label_map.shape != self.image.shape[:2]:
            raise MessageError("label_map", f"shape {self.label_map.shape} differs from the image's "
                                            f"{self.image.shape[:2]}")
        _check_pinhole("intrinsics", self.intrinsics, self.image.shape[:2])
        _check_rigid("world_to_camera", self.world_to_camera)


@dataclass
class Plan(Message):
    """An action sequence: actions (T, A) in the units `action_type` names; predicted cost of the plan."""

    TYPE: ClassVar[str] = "plan"
    action_type: str = ""
    cost: float = 0.0
    actions: np.ndarray = array_field(ArraySpec(FLOATS, (None, None)), None)
    predicted_points: np.ndarray | None = array_field(ArraySpec(FLOATS, (None, None, 3), optional=True))


ARM_COMMAND_KINDS = ("joint_position", "cartesian_pose", "gripper", "stop", "estop")


@dataclass
class ArmCommand(Message):
    """A command to the arm, in Kinova's convention.

    joint_positions (7,) rad: a joint-space goal. pose (4, 4): the goal of the tool centre point (TCP,
    between the fingertips) in the **arm base frame** (base_link), like the Kortex Cartesian API; the arm
    service converts to the world once, from its calibrated mount. gripper_opening_m: metres between the
    fingers, 0 … GRIPPER_STROKE_M. max_velocity_scale in (0, 1]. `stamp_ns` is when the command was made:
    the arm drops commands older than its configured age. `source` names the sender (for the logs).
    Clearing the e-stop is not a network command: the operator runs `d3f arm clear-estop` on the robot host.
    """

    TYPE: ClassVar[str] = "arm_command"
    arm_id: str = "gen3"
    kind: str = "stop"
    source: str = ""
    gripper_opening_m: float = 0.0
    max_velocity_scale: float = 1.0
    joint_positions: np.ndarray | None = array_field(ArraySpec(("float64",), (7,), optional=True))
    pose: np.ndarray | None = array_field(ArraySpec(("float64",), (4, 4), optional=True))

    def validate(self) -> None:
        from shared.robot.description import GRIPPER_STROKE_M

        if self.kind == "clear_estop":
            raise MessageError("kind", "clear_estop is not accepted over the network; the operator clears the "
                                       "e-stop on the robot host with `d3f arm clear-estop`")
        if self.kind not in ARM_COMMAND_KINDS:
            raise MessageError("kind", f"unknown arm command kind {self.kind!r}; one of {ARM_COMMAND_KINDS}")
        if self.kind == "joint_position" and self.joint_positions is None:
            raise MessageError("joint_positions", "required for a joint_position command")
        if self.kind == "cartesian_pose":
            if self.pose is None:
                raise MessageError("pose", "required for a cartesian_pose command")
            _check_rigid("pose", self.pose)
        if self.kind == "gripper" and not (0.0 <= self.gripper_opening_m <= GRIPPER_STROKE_M):
            raise MessageError("gripper_opening_m", f"must be in [0, {GRIPPER_STROKE_M}] m, "
                                                    f"got {self.gripper_opening_m}")
        if not (0.0 < self.max_velocity_scale <= 1.0):
            raise MessageError("max_velocity_scale", f"must be in (0, 1], got {self.max_velocity_scale}")
        if len(self.source) > 200:
            raise MessageError("source", "longer than 200 characters")


ARM_MODES = ("idle", "ready", "moving", "estop", "fault", "sim", "hardware")


@dataclass
class ArmState(Message):
    """Measured arm state: joint positions (7,) rad, velocities (7,) rad/s, and `tcp_pose` (4, 4): the tool
    centre point in the **arm base frame** (Kinova's convention, the frame `ArmCommand.pose` uses).

    `trusted` is False when the arm service did not believe the measurement (a jump beyond the velocity
    limits, far from the command): the e-stop is then latched. gripper_opening_m is metres between the
    fingers; `gripper_known` False when no gripper reports. Counters are totals since the service started.
    """

    TYPE: ClassVar[str] = "arm_state"
    arm_id: str = "gen3"
    mode: str = "idle"
    estop: bool = False
    trusted: bool = True
    gripper_known: bool = True
    gripper_opening_m: float = 0.0
    commands_executed: int = 0
    commands_dropped: int = 0
    joint_positions: np.ndarray = array_field(ArraySpec(("float64",), (7,)), None)
    joint_velocities: np.ndarray = array_field(ArraySpec(("float64",), (7,)), None)
    tcp_pose: np.ndarray = array_field(ArraySpec(("float64",), (4, 4)), None)

    def validate(self) -> None:
        from shared.robot.description import GRIPPER_STROKE_M

        if self.mode not in ARM_MODES:
            raise MessageError("mode", f"unknown arm mode {self.mode!r}; one of {ARM_MODES}")
        if not (0.0 <= self.gripper_opening_m <= GRIPPER_STROKE_M):
            raise MessageError("gripper_opening_m", f"must be in [0, {GRIPPER_STROKE_M}] m, "
                                                    f"got {self.gripper_opening_m}")
        if self.commands_executed < 0 or self.commands_dropped < 0:
            raise MessageError("commands_dropped", "counters must be non-negative")
        _check_rigid("tcp_pose", self.tcp_pose)


@dataclass
class SafetyEvent(Message):
    """An e-stop engaged or cleared, or a fault, with who caused it (`source`) and why."""

    TYPE: ClassVar[str] = "safety_event"
    arm_id: str = "gen3"
    event: str = "estop_engaged"  # estop_engaged | estop_cleared
    source: str = ""
    reason: str = ""

    def validate(self) -> None:
        if self.event not in ("estop_engaged", "estop_cleared"):
            raise MessageError("event", f"unknown safety event {self.event!r}")


@dataclass
class ErrorReport(Message):
    """A problem a service met: `source` service, `key` it happened on, human-readable `message`."""

    TYPE: ClassVar[str] = "error"
    source: str = ""
    key: str = ""
    message: str = ""


@dataclass
class Heartbeat(Message):
    """Periodic liveness and status of a service."""

    TYPE: ClassVar[str] = "heartbeat"
    service: str = ""
    status: str = "ok"  # starting (not subscribed / models not loaded yet) | ok | degraded | error | estop
    uptime_s: float = 0.0
    detail: str = ""  # why, when not ok: the stalest input and its age, or the error


@dataclass
class PoolStats(Message):
    """What an extraction pool's dispatcher did since it started (totals), and where it stands now.

    received: frames accepted; dropped_stale: accepted frames replaced by a newer one of the same camera
    before any worker took them (latest wins), per camera in `dropped_per_camera` (one entry per `cameras`
    name); dispatched: jobs sent (first sends and re-sends); resent: jobs sent again after a worker left
    (`workers_lost`) or stalled (`timeouts`); completed: frames whose results were published (once each);
    failed: frames given up (a worker reported an error, or `max_attempts` sends got no result); duplicates:
    results discarded because the frame's result was already published; rejected: malformed or oversized
    frames. latency_*_ms: capture → results published, over the last `latency_window` frames.
    """

    TYPE: ClassVar[str] = "pool_stats"
    pool: str = ""
    workers: list = field(default_factory=list)  # live worker ids
    busy_workers: int = 0
    pending: int = 0
    received: int = 0
    dispatched: int = 0
    completed: int = 0
    dropped_stale: int = 0
    resent: int = 0
    timeouts: int = 0
    workers_lost: int = 0
    failed: int = 0
    duplicates: int = 0
    rejected: int = 0
    latency_window: int = 0
    latency_median_ms: float = 0.0
    latency_p95_ms: float = 0.0
    cameras: list = field(default_factory=list)
    dropped_per_camera: np.ndarray = array_field(ArraySpec(("int64",), (None,)), None)

    def validate(self) -> None:
        if self.dropped_per_camera.shape != (len(self.cameras),):
            raise MessageError("dropped_per_camera", f"one count per camera ({len(self.cameras)}), "
                                                     f"got shape {self.dropped_per_camera.shape}")
LOOP_STATES = ("waiting", "planning", "executing", "done", "refused", "limit", "failed")
LOOP_FINAL = ("done", "refused", "limit", "failed")


@dataclass
class LoopStatus(Message):
    """Where the closed loop stands, from the planner: `state` one of LOOP_STATES (the last four end the
    episode), `actions_executed` of at most `max_actions`, the Eq. 10 cost now (px², RMS `rms_px`), why
    (`reason`), and the instances it has left where they are (`set_aside`: their goal ids, the goal's
    label_map values, or without goal masks their producer ids)."""

    TYPE: ClassVar[str] = "loop_status"
    state: str = "waiting"
    actions_executed: int = 0
    max_actions: int = 0
    cost_px2: float = 0.0
    rms_px: float = 0.0
    reason: str = ""
    set_aside: np.ndarray | None = array_field(ArraySpec(("int32", "int64"), (None,), optional=True))

    @property
    def final(self) -> bool:
        return self.state in LOOP_FINAL

    def validate(self) -> None:
        if self.state not in LOOP_STATES:
            raise MessageError("state", f"unknown loop state {self.state!r}; one of {LOOP_STATES}")
        if self.actions_executed < 0 or self.max_actions < 0:
            raise MessageError("actions_executed", "counters must be non-negative")
        if len(self.reason) > 4000:
            raise MessageError("reason", "longer than 4000 characters")


@dataclass
class EpisodeOutcome(Message):
    """The simulator's ground-truth score of its episode: mean IoU of the objects' masks against the goal's
    in the reference view at the start (`iou_start`) and now (`iou`), per scored object (`objects`, their
    names, and `object_iou` in the same order); `final` once the loop has ended (`loop_state` and `reason`
    then say how, `set_aside` names the objects the loop left where they were)."""

    TYPE: ClassVar[str] = "episode_outcome"
    task: str = ""
    episode_seed: int = 0
    iou_start: float = 0.0
    iou: float = 0.0
    final: bool = False
    loop_state: str = ""
    actions_executed: int = 0
    reason: str = ""
    objects: list = field(default_factory=list)
    object_iou: np.ndarray | None = array_field(ArraySpec(FLOATS, (None,), optional=True))
    set_aside: list = field(default_factory=list)

    def validate(self) -> None:
        for name in ("iou_start", "iou"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise MessageError(name, f"an IoU lies in [0, 1], got {getattr(self, name)}")
        n = 0 if self.object_iou is None else len(self.object_iou)
        if n != len(self.objects):
            raise MessageError("object_iou", f"one IoU per object: {len(self.objects)} objects, {n} IoUs")
        if n and not ((self.object_iou >= 0.0) & (self.object_iou <= 1.0)).all():
            raise MessageError("object_iou", "an IoU lies in [0, 1]")
        if not set(self.set_aside) <= set(self.objects):
            raise MessageError("set_aside", f"names objects that are not scored: "
                                            f"{sorted(set(self.set_aside) - set(self.objects))}")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (RgbdFrame, FeatureMap, InstanceMasks, KeypointSet, Track, Goal, Plan, ArmCommand, ArmState,
                SafetyEvent, ErrorReport, Heartbeat, PoolStats, LoopStatus, EpisodeOutcome)
}


def _check_camera_id(value: str) -> None:
    if not value:
        raise MessageError("camera_id", "must be a non-empty string")


def _check_not_empty(name: str, arr: np.ndarray) -> None:
    """Every axis of an image-like array must have at least one entry."""
    if 0 in arr.shape:
        raise MessageError(name, f"empty array of shape {tuple(arr.shape)}")


def _check_pinhole(name: str, k: np.ndarray, image_hw: tuple[int, int]) -> None:
    """A 3×3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels for an image of (H, W): positive
    finite focal lengths, any skew s, principal point on the image (u ∈ [−0.5, W − 0.5], the same for v)."""
    if not np.isfinite(k).all():
        raise MessageError(name, "contains NaN or inf")
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if not (fx > 0 and fy > 0):
        raise MessageError(name, f"focal lengths must be positive, got fx={fx}, fy={fy}")
    if k[1, 0] != 0 or not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise MessageError(name, f"not a pinhole matrix: rows 2 and 3 must be [0, fy, cy] and [0, 0, 1], "
                                 f"got {np.asarray(k[1:]).tolist()}")
    h, w = image_hw
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise MessageError(name, f"principal point ({cx}, {cy}) lies outside the {w}×{h} image")


def _check_rigid(name: str, mat: np.ndarray) -> None:
    rot = mat[:3, :3]
    if not np.allclose(mat[3], [0, 0, 0, 1], atol=1e-6):
        raise MessageError(name, "last row must be [0, 0, 0, 1]")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise MessageError(name, "rotation part is not orthonormal with determinant +1")
