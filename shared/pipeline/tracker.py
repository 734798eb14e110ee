"""The tracker stage: keypoints (KeypointSet, from fusion) + frame sets (RgbdFrame per camera) → Track.

A KeypointSet is the reference: its points s⁰ (N, 3, world metres), instance indices (N,) and descriptors
f⁰ (N, C). Each later frame set is fused into a descriptor field and the keypoints are tracked into it
(paper Eq. 8, `shared.core.tracking.KeypointTracker`, warm-started by constant velocity). A result that
does not look like the reference any more (too few points seen by a camera, descriptors far from the
reference, an instance's cost above its limit) is a lost track: the stage drops it and re-initialises from
the next KeypointSet captured after the failure. A KeypointSet newer than `reinit_after_s` past the
reference also replaces it (so a long track cannot drift without bound).

The stage is pure (no Zenoh): the service files messages in, calls `step` in its worker thread, and
publishes what comes out.
"""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np

from shared.config import BusConfig
from shared.core.constants import DEFAULT_MU_M
from shared.core.fusion import DescriptorField, View
from shared.core.tracking import KeypointTracker, TrackerConfig
from shared.messages import KeypointSet, RgbdFrame, Track

log = logging.getLogger("d3f.tracker")


@dataclasses.dataclass
class TrackerServiceConfig:
    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    cameras: list = dataclasses.field(default_factory=lambda: ["0", "1", "2", "3"])
    mu: float = DEFAULT_MU_M
    # The descriptors tracked: "color" (the fused RGB, what fusion publishes with features: color), "bus"
    # (the extraction pool's FeatureMaps, what fusion fuses with features: bus: the same maps, computed once),
    # or a feature backend computed here from the frames, e.g. {"type": "daisy"}: it must match fusion's.
    features: object = "color"
    tracking: dict = dataclasses.field(default_factory=dict)  # TrackerConfig fields (feature_layer is set here)
    # A track is lost when fewer than this fraction of its points are seen by a camera ...
    min_valid_fraction: float = 0.5
    # ... or the median descriptor distance ‖F_f(x) − f⁰‖ exceeds this (the layer's units; colour: RGB in 0..1)
    max_feature_dist: float = 0.25
    # ... or an instance's cost E_m exceeds this.
    max_instance_cost: float = 0.5
    reinit_after_s: float = 0.0  # > 0: also adopt a KeypointSet this much newer than the reference
    set_tolerance_s: float = 0.05  # frames within this of a set's first one are the same capture
    stale_after_s: float = 2.0
    max_image_pixels: int = 1920 * 1080
    max_keypoints: int = 20000  # a KeypointSet with more points is refused (the solver's memory)
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        if not self.cameras:
            raise ValueError("cameras: at least one camera id is required")
        known = {f.name for f in dataclasses.fields(TrackerConfig)}
        unknown = set(self.tracking) - known
        if unknown:
            raise ValueError(f"tracking: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        self.tracker_config().check()
        if not 0 <= self.min_valid_fraction <= 1:
            raise ValueError(f"min_valid_fraction must be in [0, 1], got {self.min_valid_fraction}")
        if not (self.max_feature_dist > 0 and self.max_instance_cost > 0):
            raise ValueError("max_feature_dist and max_instance_cost must be > 0")
        if self.max_keypoints < 1 or self.max_image_pixels < 1:
            raise ValueError("max_keypoints and max_image_pixels must be ≥ 1")
        if isinstance(self.features, str) and self.features not in ("color", "bus"):
            raise ValueError(f"features must be 'color', 'bus' or a feature backend mapping {{type: ...}}, "
                             f"got {self.features!r}")

    def parts(self) -> tuple[str, ...]:
        """What a complete frame set holds per camera: "rgbd", and "features" with features: bus."""
        return ("rgbd", "features") if self.features == "bus" else ("rgbd",)

    def tracker_config(self) -> TrackerConfig:
        layer = "color" if self.features == "color" else "feats"
        return TrackerConfig(**{**self.tracking, "feature_layer": layer})


@dataclasses.dataclass
class TrackOutcome:
    """What one frame set gave: a Track to publish (or None), and why not / what happened (`note`)."""

    track: Track | None
    note: str = ""
    reinitialised: bool = False
    lost: bool = False


def check_keypoints(cfg: TrackerServiceConfig, ks: KeypointSet) -> str | None:
    """Why a KeypointSet cannot be a tracking reference, or None."""
    n = ks.points.shape[0]
    if n == 0:
        return f"KeypointSet {ks.seq}: no keypoints"
    if n > cfg.max_keypoints:
        return f"KeypointSet {ks.seq}: {n} keypoints exceed max_keypoints={cfg.max_keypoints}"
    if ks.feats is None:
        return f"KeypointSet {ks.seq}: no feats; the tracker compares descriptors"
    if ks.instance_ids is not None and len(ks.instance_ids) != len(ks.labels):
        return f"KeypointSet {ks.seq}: instance_ids and labels differ in length"
    return None


class TrackerStage:
    """Reference keypoints + frame sets → tracks; see the module doc. Thread-safe `offer_keypoints`."""

    def __init__(self, cfg: TrackerServiceConfig):
        from shared.perception.features import make_feature_backend

        self.cfg = cfg
        self.tcfg = cfg.tracker_config()
        self.backend = None if cfg.features in ("color", "bus") else make_feature_backend(cfg.features)
        self._lock = threading.Lock()
        self._offered: KeypointSet | None = None  # the newest KeypointSet received
        self.reference: KeypointSet | None = None
        self.tracker: KeypointTracker | None = None
        self.lost_at_ns: int | None = None  # capture time of the frame set the track was lost in
        self.seq = 0
        self.reinits = 0
        self.losses = 0

    def offer_keypoints(self, ks: KeypointSet) -> None:
        with self._lock:
            if self._offered is None or ks.stamp_ns >= self._offered.stamp_ns:
                self._offered = ks

    def _adopt(self, stamp_ns: int) -> KeypointSet | None:
        """The KeypointSet to re-initialise from for a frame set captured at stamp_ns, or None."""
        with self._lock:
            ks = self._offered
        if ks is None or ks.stamp_ns > stamp_ns:
            return None  # keypoints of a later capture than these frames: wait for frames that match
        if self.tracker is None:
            if self.lost_at_ns is not None and ks.stamp_ns < self.lost_at_ns:
                return None  # captured before the loss: it would be lost the same way
            return ks if self.reference is None or ks.stamp_ns > self.reference.stamp_ns else None
        if (self.cfg.reinit_after_s > 0 and
                ks.stamp_ns - self.reference.stamp_ns > self.cfg.reinit_after_s * 1e9):
            return ks
        return None

    def _field(self, entry: dict) -> DescriptorField:
        views = []
        for cam in self.cfg.cameras:
            f: RgbdFrame = entry[(cam, "rgbd")]
            views.append(View(f.depth_m(), f.intrinsics, f.world_to_camera, np.asarray(f.color), camera_id=cam))
        if self.cfg.features != "color":  # the colour layer would be built for nothing
            fld = DescriptorField([dataclasses.replace(v, color=None) for v in views], mu=self.cfg.mu)
        else:
            fld = DescriptorField(views, mu=self.cfg.mu)
        if self.cfg.features == "bus":
            from shared.pipeline.fusion import bus_features

            fld.add_layer("feats", bus_features(self.cfg.cameras, entry))
        elif self.backend is not None:
            fld.add_layer("feats", [self.backend.extract(v.color).feats for v in views])
        return fld

    def _message(self, stamp_ns: int, points, transforms, ids, loss: float) -> Track:
        ref = self.reference
        self.seq += 1
        source = None
        if ref.instance_ids is not None:
            # ids (M,) are instance indices 1..M of the reference; their producer ids, in the same order.
            source = np.asarray(ref.instance_ids, np.int32)[np.asarray(ids, np.int64) - 1]
        return Track(rig=self.cfg.rig, seq=self.seq, stamp_ns=int(stamp_ns), source_seq=ref.seq, loss=float(loss),
                     points=np.asarray(points, np.float32), instance=np.asarray(ref.instance, np.int32),
                     transforms=np.asarray(transforms, np.float64), instance_ids=np.asarray(ids, np.int32),
                     feats=np.asarray(ref.feats, np.float32), source_instance_ids=source)

    def step(self, stamp_ns: int, entry: dict) -> TrackOutcome:
        """One frame set {(camera, "rgbd"): RgbdFrame} (and {(camera, "features"): FeatureMap} with features:
        bus) captured at stamp_ns (ns) → a TrackOutcome. Raises
        ValueError for a set (or reference) the tracker cannot use."""
        fresh = self._adopt(stamp_ns)
        if fresh is not None:
            self.reference = fresh
            self.tracker = KeypointTracker(fresh.points, fresh.instance, fresh.feats, self.tcfg)
            self.lost_at_ns = None
            self.reinits += 1
            ids = self.tracker.instance_ids
            eye = np.repeat(np.eye(4)[None], len(ids), 0)
            if fresh.stamp_ns == stamp_ns or abs(fresh.stamp_ns - stamp_ns) <= self.cfg.set_tolerance_s * 1e9:
                # The reference was fused from this very capture: the track is the keypoints themselves.
                return TrackOutcome(self._message(stamp_ns, fresh.points, eye, ids, 0.0),
                                    f"initialised from keypoints {fresh.seq}", reinitialised=True)
        if self.tracker is None:
            return TrackOutcome(None, "waiting for keypoints" if self.lost_at_ns is None
                                else "track lost: waiting for keypoints captured after the loss")
        fld = self._field(entry)
        try:
            res = self.tracker.step(fld)
        except KeyError as exc:  # the reference's descriptors are not what this field holds
            raise ValueError(f"the field has no layer {exc} to compare the keypoints' feats with") from None
        valid = float(np.mean(res.valid)) if len(res.valid) else 0.0
        seen = res.feature_dist[res.valid] if res.valid.any() else np.zeros(0)
        med = float(np.median(seen)) if len(seen) else float("inf")
        worst = float(np.max(res.cost)) if len(res.cost) else 0.0
        why = ""
        if valid < self.cfg.min_valid_fraction:
            why = f"only {valid:.0%} of the keypoints seen (min {self.cfg.min_valid_fraction:.0%})"
        elif med > self.cfg.max_feature_dist:
            why = f"median descriptor distance {med:.3f} > {self.cfg.max_feature_dist}"
        elif worst > self.cfg.max_instance_cost:
            k = int(res.instance_ids[int(np.argmax(res.cost))])
            why = f"instance {k} cost {worst:.3f} > {self.cfg.max_instance_cost}"
        if why:
            self.tracker = None
            self.lost_at_ns = int(stamp_ns)
            self.losses += 1
            return TrackOutcome(None, f"track of keypoints {self.reference.seq} lost: {why}; re-initialising "
                                      f"from the next keypoints", lost=True)
        return TrackOutcome(self._message(stamp_ns, res.points, res.transforms, res.instance_ids,
                                          float(np.mean(res.cost)) if len(res.cost) else 0.0))
